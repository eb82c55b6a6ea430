"""osp_ros.query: the ~/query_points request read into points, or QueryError with the reason."""

from __future__ import annotations

import array
import struct

import numpy as np
from builtin_interfaces.msg import Time
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import PointField
from std_msgs.msg import Header

from osp_interfaces.srv import QueryPoints
from osp_ros.conversions import points_to_cloud
from osp_ros.query import QueryError, query_points_from_request

from helpers.strategies import CASES, raises_exactly

S = 1_000_000_000
BASE = "base_link"


# -- bad input, requests: generated cases (hypothesis; helpers/strategies.py) ----------

_FOREIGN = st.one_of(
    st.sampled_from(["map", "odom", "CAM_FRONT", "base_link2", "base link", "//base_linkx"]),
    st.text(min_size=1, max_size=8),
).filter(lambda f: f.strip().lstrip("/") not in ("", BASE))
_SAME = st.sampled_from(["", BASE, "/" + BASE, f" {BASE} ", " "])
_MUTATIONS = [
    "none",
    "frame",
    "points_frame",
    "cap",
    "height_cap",
    "empty",
    "nan",
    "drop_field",
    "datatype",
    "count",
    "step_small",
    "offset",
    "row_step",
    "truncate",
    "grow_width",
    "grow_height",
    "dup",
    "bigendian",
    "stamp",
]


@st.composite
def query_cases(draw):
    """(request, max_points, expected message or None, the points asked)."""
    n = draw(st.integers(1, 12))
    xyz = np.asarray(
        draw(st.lists(st.floats(-1e6, 1e6, width=32), min_size=3 * n, max_size=3 * n)), np.float32
    ).reshape(n, 3)
    mutation = draw(st.sampled_from(_MUTATIONS))
    if mutation == "nan":
        rows = draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True))
        for r in rows:
            xyz[r, draw(st.integers(0, 2))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    extras = {}
    if draw(st.booleans()):
        extras["label"] = np.zeros(n, np.uint8)
    if draw(st.booleans()):
        extras["confidence"] = np.ones(n, np.float32)
    if draw(st.booleans()):
        extras["rgb"] = np.zeros((n, 3), np.uint8)
    req = QueryPoints.Request()
    sec, nsec = draw(st.integers(0, 2**31 - 1)), draw(st.integers(0, S - 1))
    req.header = Header(frame_id=draw(_SAME), stamp=Time(sec=sec, nanosec=nsec))
    req.points = points_to_cloud(xyz, Header(frame_id=draw(_SAME)), **extras)
    cloud, step = req.points, req.points.point_step
    max_points = draw(st.integers(n, 64))
    expect = None
    if mutation == "frame":
        req.header.frame_id = draw(_FOREIGN)
    elif mutation == "points_frame":
        req.header.frame_id = draw(st.sampled_from(["", " ", "/"]))
        req.points.header.frame_id = draw(_FOREIGN)
    if mutation in ("frame", "points_frame"):
        frame = req.header.frame_id.strip().lstrip("/") or req.points.header.frame_id.strip().lstrip("/")
        expect = f"frame_id {frame!r} is not supported: give the points in {BASE!r} (or leave frame_id empty)"
    elif mutation in ("cap", "height_cap"):
        if mutation == "cap":
            cloud.width = max_points + draw(st.integers(1, 2**32 - 1 - max_points))
        else:
            cloud.height = draw(st.integers(max_points // n + 1, 2**32 - 1))
        expect = f"{cloud.width * cloud.height} points requested, service.max_points is {max_points}"
    elif mutation == "empty":
        if draw(st.booleans()):
            cloud.width = 0
        else:
            cloud.height = 0
        expect = "no query points (empty cloud)"
    elif mutation == "nan":
        bad = ~np.isfinite(xyz).all(axis=1)
        expect = f"{int(bad.sum())} query point(s) have NaN/Inf coordinates (first at index {int(np.argmax(bad))})"
    elif mutation == "drop_field":
        gone = draw(st.sets(st.sampled_from("xyz"), min_size=1))
        cloud.fields = [f for f in cloud.fields if f.name not in gone]
        expect = f"malformed request: PointCloud2 lacks field(s) {', '.join(c for c in 'xyz' if c in gone)}"
    elif mutation == "datatype":
        f = cloud.fields[draw(st.integers(0, 2))]
        f.datatype = draw(st.integers(0, 255).filter(lambda d: d != PointField.FLOAT32))
        expect = (
            f"field {f.name!r} must be FLOAT32"
            if 1 <= f.datatype <= 8
            else f"field {f.name!r} has unknown datatype {f.datatype}"
        )
    elif mutation == "count":
        f = cloud.fields[draw(st.integers(0, 2))]
        f.count = draw(st.integers(2, 16))
        expect = f"field {f.name!r} has count {f.count}; only scalar fields are read"
    elif mutation == "step_small":
        cloud.point_step = draw(st.integers(0, 11))
        cloud.row_step = cloud.point_step * cloud.width
        expect = f"does not fit in point_step {cloud.point_step}"
    elif mutation == "offset":
        f = cloud.fields[draw(st.integers(0, 2))]
        f.offset = draw(st.integers(step - 3, 2**32 - 1))
        expect = f"field {f.name!r} (4 bytes at offset {f.offset}) does not fit in point_step {step}"
    elif mutation == "row_step":
        cloud.row_step = draw(st.integers(0, n * step - 1))
        expect = f"row_step {cloud.row_step} is smaller than width * point_step = {n} * {step}"
    elif mutation == "truncate":
        keep = draw(st.integers(0, n * step - 1))
        cloud.data = cloud.data[:keep]
        expect = f"PointCloud2 data has {keep} bytes, needs {n * step}"
    elif mutation == "grow_width":
        cloud.width = draw(st.integers(n + 1, max(n + 1, max_points)))
        cloud.row_step = cloud.width * step
        if cloud.width > max_points:
            expect = f"{cloud.width} points requested, service.max_points is {max_points}"
        else:
            expect = f"PointCloud2 data has {n * step} bytes, needs {cloud.width * step}"
    elif mutation == "grow_height":
        cloud.height = draw(st.integers(2, 4))
        if n * cloud.height > max_points:
            expect = f"{n * cloud.height} points requested, service.max_points is {max_points}"
        else:
            expect = f"PointCloud2 data has {n * step} bytes, needs {(cloud.height - 1) * cloud.row_step + n * step}"
    elif mutation == "dup":
        f = cloud.fields[draw(st.integers(0, len(cloud.fields) - 1))]
        cloud.fields = list(cloud.fields) + [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=1)]
        expect = f"PointCloud2 has field {f.name!r} twice"
    elif mutation == "bigendian":
        cloud.is_bigendian = True
        expect = "malformed request: big-endian PointCloud2 is not supported"
    elif mutation == "stamp":
        req.header.stamp.nanosec = draw(st.integers(S, 2**32 - 1))
        expect = f"malformed request: stamp nanosec must be in [0, 1e9), got {req.header.stamp.nanosec}"
    return req, max_points, expect, xyz


@settings(max_examples=200, **CASES)
@given(query_cases())
def test_query_request_mutations(case) -> None:
    """A good request with one thing wrong (frame_id, size above the cap, empty, NaN/Inf,
    missing or mistyped fields, point_step, row_step, data length, big-endian, a bad
    stamp): QueryError with the service's exact reason; an intact one gives its points."""
    req, max_points, expect, xyz = case
    if expect is None:
        got, stamp = query_points_from_request(req, BASE, max_points)
        np.testing.assert_array_equal(got, xyz)
        assert got.dtype == np.float32 and stamp == req.header.stamp.sec * S + req.header.stamp.nanosec
        return
    exc = raises_exactly(QueryError, query_points_from_request, req, BASE, max_points)
    assert expect in str(exc), f"{str(exc)!r} lacks {expect!r}"


_LAYOUT_NAMES = ["x", "y", "z", "intensity", "ring"]


_DATATYPES = st.sampled_from([PointField.FLOAT32] * 4 + [0, 1, 2, 6, 8, 9, 200])


@st.composite
def random_clouds(draw):
    if draw(st.sampled_from([True, True, False])):  # mostly x, y, z FLOAT32 anywhere, so reading gets tested
        offsets = draw(st.permutations([0, 4, 8, 12, 16]))
        fields = [
            PointField(name=c, offset=o, datatype=PointField.FLOAT32, count=1)
            for c, o in zip("xyz", offsets, strict=False)
        ]
        if draw(st.booleans()):  # a field that is not read, of any datatype
            fields.append(
                PointField(
                    name=draw(st.sampled_from(["intensity", "ring"])),
                    offset=offsets[3],
                    datatype=draw(_DATATYPES),
                    count=1,
                )
            )
        fields = draw(st.permutations(fields))
        step = draw(st.one_of(st.just(max(offsets[:3]) + 4 + draw(st.integers(0, 8))), st.integers(0, 28)))
    else:  # anything: names repeated or missing, any offsets, datatypes and counts
        fields = [
            PointField(
                name=draw(st.sampled_from(_LAYOUT_NAMES)),
                offset=draw(st.integers(0, 24)),
                datatype=draw(_DATATYPES),
                count=draw(st.sampled_from([1, 1, 1, 0, 2])),
            )
            for _ in range(draw(st.integers(0, 6)))
        ]
        step = draw(st.integers(0, 28))
    w, h = draw(st.integers(1, 6)), draw(st.integers(1, 3))
    if draw(st.sampled_from([False] * 9 + [True])):  # now and then an empty cloud
        w, h = (0, h) if draw(st.booleans()) else (w, 0)
    row_step = draw(
        st.one_of(st.just(w * step), st.just(w * step + draw(st.integers(1, 9))), st.integers(0, 6 * 28 + 8))
    )
    need = (h - 1) * row_step + w * step if w * h else 0
    n_bytes = draw(st.one_of(st.just(need), st.just(need + draw(st.integers(1, 9))), st.integers(0, 600)))
    data = draw(st.binary(min_size=n_bytes, max_size=n_bytes))
    msg = points_to_cloud(np.zeros((0, 3), np.float32), Header(frame_id=BASE))
    msg.fields, msg.width, msg.height, msg.point_step, msg.row_step = fields, w, h, step, row_step
    msg.is_bigendian = draw(st.sampled_from([False] * 9 + [True]))
    msg.data = array.array("B", data)
    return msg


@settings(max_examples=150, **CASES)
@given(random_clouds())
def test_query_request_random_layout(cloud) -> None:
    """Any fields, offsets, datatypes, counts, point_step, row_step, sizes and data: exactly the
    well-formed clouds are read, each point's x, y, z from its bytes (struct, by hand); the
    rest get QueryError 'malformed request: ...', 'no query points' or the NaN/Inf count."""
    req = QueryPoints.Request()
    req.points = cloud
    w, h, step, row_step, data = cloud.width, cloud.height, cloud.point_step, cloud.row_step, bytes(cloud.data)
    names = [f.name for f in cloud.fields]
    by = {f.name: f for f in cloud.fields}
    well_formed = (
        not cloud.is_bigendian
        and len(set(names)) == len(names)
        and all(c in by for c in "xyz")
        and all(by[c].datatype == PointField.FLOAT32 and by[c].count <= 1 and by[c].offset + 4 <= step for c in "xyz")
    )
    n = w * h
    if n == 0:
        assert (
            str(raises_exactly(QueryError, query_points_from_request, req, BASE, 1000))
            == "no query points (empty cloud)"
        )
        return
    well_formed = well_formed and row_step >= w * step and len(data) >= (h - 1) * row_step + w * step
    if not well_formed:
        text = str(raises_exactly(QueryError, query_points_from_request, req, BASE, 1000))
        assert text.startswith("malformed request: ") and "PointCloud2" in text
        return
    expect = np.array(
        [
            [struct.unpack_from("<f", data, r * row_step + c * step + by[a].offset)[0] for a in "xyz"]
            for r in range(h)
            for c in range(w)
        ],
        np.float32,
    )
    bad = ~np.isfinite(expect).all(axis=1)
    if bad.any():
        exc = raises_exactly(QueryError, query_points_from_request, req, BASE, 1000)
        assert (
            str(exc)
            == f"{int(bad.sum())} query point(s) have NaN/Inf coordinates (first at index {int(np.argmax(bad))})"
        )
        return
    got, stamp = query_points_from_request(req, BASE, 1000)
    np.testing.assert_array_equal(got, expect)
    assert stamp == 0
