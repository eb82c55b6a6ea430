"""Bad input, property-based (issue #8): every malformed image, CameraInfo, query request,
parameter or checkpoint gets an error of its module's own type whose message names the
problem, never another exception (IndexError, struct.error, a numpy or Pillow error...),
and the object it was given to goes on working.

Generated cases (hypothesis, derandomized, no deadline; max_examples of each test):

    images
        test_raw_image_fields                          250
        test_compressed_random_bytes                   150
        test_compressed_damaged_jpeg_png               150
    camera info
        test_camera_info_fields                        200
        test_camera_info_from_a_bag_with_a_bad_k        60
        test_set_intrinsics_rejects_unusable_k          60
    pipeline frames
        test_pipeline_leaves_out_bad_cameras            80
    query service
        test_query_request_mutations                   200
        test_query_request_random_layout               150
        test_pipeline_query_stamps_and_points           60
    parameters
        test_poi_params_bad_values                     250
        test_poi_counts_and_max_points                 150
        test_poi_uncountable_grid                       30
        test_check_value                               250
        test_on_set_parameters                         100
    checkpoints
        test_checkpoint_damaged                        100
        test_checkpoint_random_contents                 60
        test_checkpoint_pickle_with_code                40
        test_checkpoint_missing_path                    30
        test_checkpoint_wrong_preset                    30
                                                      ----
    total                                             2400

plus 10 explicit @example cases (the bugs this file found, kept whatever the generator
draws) and test_a_good_checkpoint_loads_after_the_bad_ones (one real checkpoint, after them all).
The ROS side is plain messages and functions: no graph is started (tests/test_node.py checks
the same service messages across real processes).
"""

from __future__ import annotations

import array
import itertools
import math
import os
import pickle
import struct
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from builtin_interfaces.msg import Time
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointField
from std_msgs.msg import Header
from test_pipeline import BOX, REPO, SMALL, VOXEL, make_model, new_pipeline

from osp_interfaces.srv import QueryPoints
from osp_model.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from osp_model.pois import box_points
from osp_model.rig import CAMERA_NAMES
from osp_ros import assembly
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import (
    IMAGE_ENCODINGS,
    camera_info_to_intrinsics,
    compressed_to_rgb,
    image_to_rgb,
    points_to_cloud,
    rgb_to_compressed_msg,
    rgb_to_image_msg,
)
from osp_ros.occupancy_node import OccupancyNode
from osp_ros.params import DEFAULTS, PARAMS, check_value
from osp_ros.pipeline import UNOBSERVED, OccupancyPipeline, PipelineError
from osp_ros.poi_params import MODES, PARAM_NAMES, PoiError, parse_poi_params, validate_poi_params
from osp_ros.query import QueryError, query_points_from_request
from osp_ros.sync import Frame, FrameSet

from helpers.frames import render, rig

# deadline=None: examples that run the model take tens of ms on two shared cores.
CASES = dict(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
S = 1_000_000_000
BASE = "base_link"

# -------------------------------------------------------------------------------- helpers

any_float = st.floats(allow_nan=True, allow_infinity=True)
junk_scalar = st.one_of(st.none(), st.booleans(), st.integers(), any_float, st.text(max_size=6), st.binary(max_size=4))
junk = st.recursive(
    junk_scalar,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=3), inner, max_size=3)),
    max_leaves=6,
)


def _raises(kind: type, call, *args, **kw) -> BaseException:
    """The exception `call` raises, which must be exactly `kind` (not a subclass, not another)."""
    with pytest.raises(Exception) as info:
        call(*args, **kw)
    assert type(info.value) is kind, f"{type(info.value).__name__}: {info.value}"
    return info.value


def _names_one_of(message: str, words) -> None:
    assert any(w in message for w in words), f"{message!r} names none of {list(words)}"


# ------------------------------------------------------------------------------------ images

_ENCODINGS = list(IMAGE_ENCODINGS) + ["RGB8", " bgr8 ", "16UC1", "yuv422", "bayer_rggb8", "rgb16", "32FC1", "jpeg", ""]


@st.composite
def raw_images(draw) -> Image:
    enc = draw(st.one_of(st.sampled_from(_ENCODINGS), st.text(max_size=8)))
    ch = IMAGE_ENCODINGS.get(enc.strip().lower(), 3)
    h, w = draw(st.integers(0, 5)), draw(st.integers(0, 5))
    step = draw(st.one_of(st.just(w * ch), st.integers(0, w * ch + 6)))
    n = draw(st.one_of(st.just(h * step), st.integers(0, h * step + 12)))
    data = draw(st.binary(min_size=n, max_size=n))
    return Image(
        height=h, width=w, encoding=enc, step=step, is_bigendian=draw(st.integers(0, 1)), data=array.array("B", data)
    )


@settings(max_examples=250, **CASES)
@given(raw_images())
def test_raw_image_fields(msg: Image) -> None:
    """Encoding, zero size, step below width * channels, data below height * step: ValueError
    naming the field; anything else decodes to the pixels the bytes hold."""
    enc = msg.encoding.strip().lower()
    h, w, step, data = msg.height, msg.width, msg.step, bytes(msg.data)
    problems = []
    if enc not in IMAGE_ENCODINGS:
        problems.append("encoding")
    else:
        ch = IMAGE_ENCODINGS[enc]
        if h == 0 or w == 0:
            problems.append("zero size")
        if step < w * ch:
            problems.append(f"step {step} is smaller than width * channels")
        if len(data) < h * step:
            problems.append(f"image data has {len(data)} bytes, fewer than height * step")
    if problems:
        _names_one_of(str(_raises(ValueError, image_to_rgb, msg)), problems)
        return
    out = image_to_rgb(msg)
    rows = np.array([list(data[r * step : r * step + w * ch]) for r in range(h)], np.uint8).reshape(h, w, ch)
    expect = {
        "rgb8": rows,
        "rgba8": rows[..., :3],
        "bgr8": rows[..., ::-1],
        "bgra8": rows[..., 2::-1],
        "mono8": np.repeat(rows, 3, axis=2),
    }[enc]
    assert out.dtype == np.uint8 and out.shape == (h, w, 3)
    np.testing.assert_array_equal(out, expect)


_IMG = np.random.default_rng(0).integers(0, 256, (12, 16, 3)).astype(np.uint8)
_ENCODED = {fmt: bytes(rgb_to_compressed_msg(_IMG, fmt).data) for fmt in ("jpeg", "png")}
_MAGIC = {"jpeg": b"\xff\xd8", "png": b"\x89PNG\r\n\x1a\n"}
# Headers of formats Pillow knows but a CompressedImage does not carry (JPEG/PNG only).
_OTHER_MAGIC = [
    b"BM",
    b"GIF89a",
    b"II*\x00",
    b"MM\x00*",
    b"P6\n16 12\n255\n",
    b"\x00\x00\x01\x00",
    b"RIFF\x00\x00\x00\x00WEBP",
    b"\x0a\x05\x01\x08",
]


def _compressed(data: bytes, fmt: str = "jpeg") -> CompressedImage:
    return CompressedImage(format=fmt, data=array.array("B", data))


def _png_with_size(width: int, height: int) -> bytes:
    """The test PNG with its IHDR claiming another size (CRC fixed, so only the size lies)."""
    png = _ENCODED["png"]
    body = b"IHDR" + struct.pack(">II", width, height) + png[24:29]
    return png[:8] + struct.pack(">I", 13) + body + struct.pack(">I", zlib.crc32(body)) + png[33:]


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # Pillow's, before the refusal
@settings(max_examples=150, **CASES)
@given(
    st.one_of(
        st.binary(max_size=200),
        st.tuples(st.sampled_from(_OTHER_MAGIC), st.binary(max_size=200)).map(b"".join),
        st.tuples(st.sampled_from(list(_MAGIC.values())), st.binary(max_size=200)).map(b"".join),
        st.tuples(st.integers(1, 2**31 - 1), st.integers(1, 2**31 - 1)).map(lambda s: _png_with_size(*s)),
    )
)
@example(b"\x00\x00\x02" + bytes(9) + b"\x02\x00\x02\x00\x18\x00" + bytes(12))  # a 2x2 TGA: no magic number
@example(_png_with_size(12000, 9000))  # 108 Mpx: Pillow would only warn, then allocate it
def test_compressed_random_bytes(data: bytes) -> None:
    """Random bytes, other formats' headers, JPEG/PNG magic with junk, PNGs claiming any size:
    ValueError ('no data', 'not a JPEG/PNG', 'truncated or corrupt', 'too large'), or RGB."""
    msg = _compressed(data)
    try:
        out = compressed_to_rgb(msg)
    except ValueError as exc:
        assert type(exc) is ValueError
        text = str(exc)
        if not data:
            assert "has no data" in text
        elif (
            data.startswith(_MAGIC["png"])
            and data[12:16] == b"IHDR"
            and math.prod(struct.unpack(">II", data[16:24])) > 89478485
        ):
            assert "too large" in text  # refused before the pixels are allocated
        elif not data.startswith(tuple(_MAGIC.values())):
            assert "is not a JPEG/PNG image" in text  # never decoded by another Pillow plugin
        else:
            _names_one_of(text, ["is not a JPEG/PNG image", "truncated or corrupt", "too large"])
        assert "format 'jpeg'" in text
        return
    assert data.startswith(tuple(_MAGIC.values())), "only JPEG and PNG decode"
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3 and out.size > 0


@settings(max_examples=150, **CASES)
@given(
    st.sampled_from(["jpeg", "png"]),
    st.one_of(st.none(), st.floats(0.0, 0.999)),
    st.lists(st.tuples(st.floats(0.0, 0.999), st.integers(0, 255)), max_size=6),
)
def test_compressed_damaged_jpeg_png(fmt: str, cut, flips) -> None:
    """A real JPEG/PNG cut short or with bytes overwritten: ValueError with the reason, or an
    image; a cut one never decodes to anything but the original image (PNG: exactly)."""
    data = bytearray(_ENCODED[fmt])
    for pos, value in flips:
        data[int(pos * len(data))] = value
    if cut is not None:
        data = data[: int(cut * len(data))]
    try:
        out = compressed_to_rgb(_compressed(bytes(data), fmt))
    except ValueError as exc:
        assert type(exc) is ValueError
        _names_one_of(str(exc), ["has no data", "is not a JPEG/PNG image", "truncated or corrupt", "too large"])
        assert f"format '{fmt}'" in str(exc)
        return
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3
    if cut is not None and not flips:
        assert out.shape == _IMG.shape
        if fmt == "png":
            np.testing.assert_array_equal(out, _IMG)


# ------------------------------------------------------------------------------- camera info

_bad_focal = st.one_of(
    st.sampled_from([0.0, -0.0, -1.0, float("nan"), float("inf"), -float("inf")]), st.floats(max_value=0.0)
)
_bad_rows = st.sampled_from(
    [(0.0, 0.0, 0.0), (1.0, 0.0, 1.0), (0.0, 0.0, 2.0), (float("nan"), 0.0, 1.0), (0.0, float("inf"), 1.0)]
)


@st.composite
def camera_infos(draw) -> tuple[CameraInfo, bool]:
    """(CameraInfo, rectified): a calibrated K (fx, fy > 0, any principal point and skew) with at
    most one defect, in P (rectified) or K."""
    fx, fy = draw(st.floats(1e-6, 1e6)), draw(st.floats(1e-6, 1e6))
    skew, k10, bottom = draw(st.sampled_from([0.0, 0.5, -2.0])), 0.0, (0.0, 0.0, 1.0)
    defect = draw(st.sampled_from(["none"] * 4 + ["fx", "fy", "both", "k10", "skew", "row", "zeros"]))
    if defect in ("fx", "both"):
        fx = draw(_bad_focal)
    if defect in ("fy", "both"):
        fy = draw(_bad_focal)
    if defect == "k10":
        k10 = draw(st.sampled_from([3.0, -1.0, float("nan")]))
    if defect == "skew":
        skew = draw(st.sampled_from([float("nan"), float("inf")]))
    if defect == "row":
        bottom = draw(_bad_rows)
    k = [fx, skew, draw(st.floats(-1e4, 1e4)), k10, fy, draw(st.floats(-1e4, 1e4)), *bottom]
    if defect == "zeros":
        k = [0.0] * 9  # an uncalibrated camera
    msg = CameraInfo(
        height=draw(st.one_of(st.integers(1, 2000), st.just(0))),
        width=draw(st.one_of(st.integers(1, 2000), st.just(0))),
    )
    msg.header.frame_id = draw(st.sampled_from(["CAM_FRONT", "", "cam/x"]))
    # The matrix read is P = [k | 0] (rectified images, the default) or K (raw): the drawn k
    # goes there, garbage into the other one, and into D and R (not read here): harmless.
    rectified = draw(st.booleans())
    garbage = st.lists(any_float, min_size=12 if not rectified else 9, max_size=12 if not rectified else 9)
    if rectified:
        msg.p = [*k[0:3], 0.0, *k[3:6], 0.0, *k[6:9], 0.0]
        msg.k = draw(garbage)
    else:
        msg.k = k
        msg.p = draw(garbage)
    msg.d = draw(st.lists(any_float, max_size=8))
    msg.r = draw(st.lists(any_float, min_size=9, max_size=9))
    msg.binning_x, msg.binning_y = (
        draw(st.sampled_from([0, 1, 2, 4, 5000, 2**32 - 1])),
        draw(st.sampled_from([0, 1, 2, 4, 5000])),
    )
    if draw(st.booleans()):  # a region of interest, inside the image or overhanging it by up to 2 pixels
        msg.roi.x_offset, msg.roi.y_offset = draw(st.integers(0, msg.width)), draw(st.integers(0, msg.height))
        msg.roi.width = draw(st.integers(0, msg.width - msg.roi.x_offset + 2))
        msg.roi.height = draw(st.integers(0, msg.height - msg.roi.y_offset + 2))
    return msg, rectified


@settings(max_examples=200, **CASES)
@given(camera_infos())
@example((CameraInfo(height=900, width=1600, k=[1000.0, 0, 800, 0, 1000.0, 450, 0, 0, 1], binning_x=2000), False))
def test_camera_info_fields(case: tuple[CameraInfo, bool]) -> None:
    """Zero, negative, NaN or Inf focal lengths, a wrong last row, all zeros, zero size, an
    ROI outside the image, binning to nothing: ValueError naming it and the frame; else P's
    (or K's, for raw images) 3x3 and the size of the (cropped, binned) images."""
    msg, rectified = case
    K = np.asarray(msg.p, np.float64).reshape(3, 4)[:, :3] if rectified else np.asarray(msg.k, np.float64).reshape(3, 3)
    h, w = msg.height, msg.width
    problems = []
    if not np.all(np.isfinite(K)):
        problems.append("non-finite")
    else:
        if not K.any():
            problems.append("all zeros")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            problems.append("focal lengths must be positive")
        if not np.allclose(K[2], (0, 0, 1)) or not np.isclose(K[1, 0], 0):
            problems.append("row-major")
    if h == 0 or w == 0:
        problems.append("image size must be positive")
    roi = msg.roi
    crop = roi.width > 0 and roi.height > 0 and (roi.width, roi.height) != (w, h)
    if crop and (roi.x_offset + roi.width > w or roi.y_offset + roi.height > h):
        problems.append("ROI")
    ch, cw = (roi.height, roi.width) if crop else (h, w)
    bx, by = max(msg.binning_x, 1), max(msg.binning_y, 1)
    if ch < by or cw < bx:
        problems.append("leaves no pixels")
    if problems:
        exc = _raises(ValueError, camera_info_to_intrinsics, msg, rectified)
        _names_one_of(str(exc), problems)
        assert f"frame {msg.header.frame_id!r}" in str(exc)
        return
    k_out, size = camera_info_to_intrinsics(msg, rectified)
    assert size == (ch // by, cw // bx) and min(size) > 0
    expect = K.copy()
    if crop:
        expect[0, 2] -= roi.x_offset
        expect[1, 2] -= roi.y_offset
    expect[0] /= bx
    expect[1] /= by
    np.testing.assert_array_equal(k_out, expect)


@settings(max_examples=60, **CASES)
@given(
    st.one_of(
        st.lists(st.floats(1.0, 100.0), max_size=20).filter(lambda k: len(k) != 9),
        st.lists(
            st.one_of(st.floats(1.0, 100.0), st.sampled_from(["fx", "", "1,0"]), st.just({})), min_size=9, max_size=9
        ).filter(lambda k: any(not isinstance(v, float) for v in k)),
    )
)
def test_camera_info_from_a_bag_with_a_bad_k(k: list) -> None:
    """Messages read from bags (rosbags, mcap) carry K as any-length arrays: ValueError 'K'."""
    msg = SimpleNamespace(
        header=SimpleNamespace(frame_id="CAM_FRONT"),
        k=k,
        height=900,
        width=1600,
        roi=SimpleNamespace(x_offset=0, y_offset=0, width=0, height=0),
        binning_x=0,
        binning_y=0,
    )
    exc = _raises(ValueError, camera_info_to_intrinsics, msg, False)
    _names_one_of(str(exc), ["K must have 9 values", "K must be 9 numbers"])


# ------------------------------------------------------------------------- pipeline frames

CAMS = ("CAM_FRONT", "CAM_BACK")
_K, _, _SIZE = rig()
Q = box_points([-8.0, -4.0, -0.6, 8.0, 4.0, 1.0], VOXEL)  # query points around the car


@pytest.fixture(scope="module")
def model():
    return make_model()


@pytest.fixture(scope="module")
def extrinsics() -> YamlExtrinsics:
    return YamlExtrinsics(REPO / "config" / "calibration_nuscenes.yaml")


def _good_rgb(cam: str) -> np.ndarray:
    return render(CAMERA_NAMES.index(cam), 0, _SIZE)


def _good_set(stamp: int, cams=CAMS) -> FrameSet:
    return FrameSet(stamp, {c: Frame(c, stamp, _good_rgb(c)) for c in cams})


@pytest.fixture(scope="module")
def reference(model, extrinsics) -> dict:
    """(labels, xyz) of good frames for each camera subset, from a pipeline that saw nothing bad."""
    pipe = new_pipeline(model, extrinsics, cameras=CAMS)
    out = {}
    for i, cams in enumerate([("CAM_FRONT",), ("CAM_BACK",), CAMS]):
        res = pipe.process(_good_set((i + 1) * S, cams))
        out[cams] = (res.label, res.xyz)
    return out


@st.composite
def bad_payloads(draw, cam: str):
    """(payload, words its camera error must contain)."""
    h, w = _SIZE
    kind = draw(
        st.sampled_from(
            [
                "size_raw",
                "size_array",
                "size_png",
                "array",
                "encoding",
                "step",
                "data",
                "jpeg_cut",
                "garbage",
                "empty",
                "object",
            ]
        )
    )
    if kind.startswith("size"):
        sh, sw = draw(st.tuples(st.integers(1, 24), st.integers(1, 24)))
        payload = render(CAMERA_NAMES.index(cam), 0, (sh, sw))
        if kind == "size_raw":
            payload = rgb_to_image_msg(payload, encoding=draw(st.sampled_from(["rgb8", "bgra8", "bgr8"])))
        elif kind == "size_png":
            payload = rgb_to_compressed_msg(payload, "png")
        return payload, [f"bad image: it is {sw}x{sh} but its CameraInfo says {w}x{h}"]
    if kind == "array":
        shape, dtype = draw(
            st.sampled_from(
                [
                    ((h, w), np.uint8),
                    ((h, w, 4), np.uint8),
                    ((h, w, 3), np.float32),
                    ((h, w, 3), np.uint16),
                    ((3,), np.uint8),
                ]
            )
        )
        return np.zeros(shape, dtype), ["image array must be (H, W, 3) uint8"]
    msg = rgb_to_image_msg(_good_rgb(cam))
    if kind == "encoding":
        msg.encoding = draw(st.text(max_size=6).filter(lambda e: e.strip().lower() not in IMAGE_ENCODINGS))
        return msg, ["unsupported image encoding"]
    if kind == "step":
        msg.step = draw(st.integers(0, w * 3 - 1))
        return msg, ["is smaller than width * channels"]
    if kind == "data":
        msg.data = msg.data[: draw(st.integers(0, h * w * 3 - 1))]
        return msg, ["fewer than height * step"]
    if kind == "jpeg_cut":
        full = rgb_to_compressed_msg(_good_rgb(cam), "jpeg", 90)
        full.data = full.data[: draw(st.integers(1, len(full.data) - 3))]
        return full, ["truncated or corrupt", "is not a JPEG/PNG image"]
    if kind == "garbage":
        data = draw(st.binary(min_size=1, max_size=64).filter(lambda b: not b.startswith((b"\xff\xd8", b"\x89PNG"))))
        return _compressed(data), ["is not a JPEG/PNG image"]
    if kind == "empty":
        return CompressedImage(format="png"), ["has no data"]
    obj = draw(st.sampled_from([None, 42, "image.jpg", b"\xff\xd8", [1, 2, 3]]))
    return obj, [f"cannot read an image from a {type(obj).__name__}"]


@pytest.fixture(scope="module")
def frame_pipes(model, extrinsics) -> dict:
    both = new_pipeline(model, extrinsics, cameras=CAMS)
    front_info_only = OccupancyPipeline(model, extrinsics, CAMS, pois=box_points(BOX, VOXEL))
    front_info_only.set_intrinsics("CAM_FRONT", _K[0], _SIZE)  # CAM_BACK's CameraInfo never arrives
    return {"both": both, "front_info_only": front_info_only, "stamp": itertools.count(100)}


@settings(max_examples=80, **CASES)
@given(st.data())
def test_pipeline_leaves_out_bad_cameras(frame_pipes, reference, data) -> None:
    """A camera with a bad image (any of the kinds above, or an image of another size than its
    CameraInfo) or without CameraInfo is left out with the reason; the frame runs with the
    others and equals a frame of those cameras alone; with none left it fails with
    PipelineError naming every camera's reason, and the next good frame set is exact."""
    which = data.draw(st.sampled_from(["both", "front_info_only"]))
    pipe = frame_pipes[which]
    stamp = next(frame_pipes["stamp"]) * S
    present = data.draw(st.sampled_from([CAMS, ("CAM_FRONT",), ("CAM_BACK",)]))
    frames, expect_err = {}, {}
    for cam in present:
        has_info = which == "both" or cam == "CAM_FRONT"
        if data.draw(st.booleans()):
            payload, words = data.draw(bad_payloads(cam))
            frames[cam] = Frame(cam, stamp, payload)
            if has_info:
                expect_err[cam] = words
        else:
            kind = data.draw(st.sampled_from(["array", "rgb8", "bgr8", "png"]))  # all lossless
            rgb = _good_rgb(cam)
            frames[cam] = Frame(
                cam,
                stamp,
                rgb
                if kind == "array"
                else rgb_to_compressed_msg(rgb, "png")
                if kind == "png"
                else rgb_to_image_msg(rgb, encoding=kind),
            )
        if not has_info:
            expect_err[cam] = ["no CameraInfo received"]
    usable = tuple(c for c in present if c not in expect_err)
    assert assembly.no_info_reason(pipe, FrameSet(stamp, frames)) == (
        "no CameraInfo CAM_BACK" if which == "front_info_only" and "CAM_BACK" in present else None
    )
    if not usable:
        exc = _raises(PipelineError, pipe.process, FrameSet(stamp, frames))
        assert "0 usable camera(s), need 1" in str(exc)
        for cam, words in expect_err.items():
            assert f"{cam}: " in str(exc)
            _names_one_of(str(exc), words)
        stamp += 1
        ok = pipe.process(_good_set(stamp, ("CAM_FRONT",)))  # and the pipeline goes on
        np.testing.assert_array_equal(ok.label, reference[("CAM_FRONT",)][0])
        return
    res = pipe.process(FrameSet(stamp, frames))
    assert res.cameras == usable and set(res.camera_errors) == set(expect_err)
    for cam, words in expect_err.items():
        _names_one_of(res.camera_errors[cam], words)
    assert res.missing == tuple(c for c in CAMS if c not in usable)
    labels, xyz = reference[usable]
    np.testing.assert_array_equal(res.label, labels)
    np.testing.assert_array_equal(res.xyz, xyz)


@st.composite
def intrinsics(draw):
    k = np.array(_K[0], np.float64)
    kind = draw(st.sampled_from(["entry", "shape", "size"]))
    size = _SIZE
    if kind == "entry":  # any entry set to anything: only a finite K with fx, fy > 0 is kept
        k[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = draw(
            st.one_of(st.sampled_from([0.0, -1.0, float("nan"), float("inf")]), st.floats())
        )
    elif kind == "shape":
        k = np.ones(draw(st.sampled_from([(2, 2), (9,), (3, 4), (0,), (3, 3, 1), (1, 3, 3)])))
    else:
        size = (draw(st.integers(-3, 400)), draw(st.integers(-3, 400)))
    return k, size


@settings(max_examples=60, **CASES)
@given(intrinsics())
def test_set_intrinsics_rejects_unusable_k(frame_pipes, reference, case) -> None:
    """set_intrinsics refuses a K that is not a finite (3, 3) with focal lengths > 0, or a size
    <= 0, with ValueError naming the camera; the old intrinsics stay and frames are exact."""
    k, size = case
    pipe = frame_pipes["both"]
    usable_k = k.shape == (3, 3) and np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0
    if usable_k and min(size) > 0:
        assert pipe.set_intrinsics("CAM_FRONT", k, size) is not (np.array_equal(k, _K[0]) and size == _SIZE)
    else:
        exc = _raises(ValueError, pipe.set_intrinsics, "CAM_FRONT", k, size)
        assert str(exc).startswith("CAM_FRONT: ")
        _names_one_of(str(exc), ["K must be a finite (3, 3) matrix", "image size"])
    pipe.set_intrinsics("CAM_FRONT", _K[0], _SIZE)
    res = pipe.process(_good_set(next(frame_pipes["stamp"]) * S, ("CAM_FRONT",)))
    np.testing.assert_array_equal(res.label, reference[("CAM_FRONT",)][0])


# ------------------------------------------------------------------------------ query service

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
    exc = _raises(QueryError, query_points_from_request, req, BASE, max_points)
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
        assert str(_raises(QueryError, query_points_from_request, req, BASE, 1000)) == "no query points (empty cloud)"
        return
    well_formed = well_formed and row_step >= w * step and len(data) >= (h - 1) * row_step + w * step
    if not well_formed:
        text = str(_raises(QueryError, query_points_from_request, req, BASE, 1000))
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
        exc = _raises(QueryError, query_points_from_request, req, BASE, 1000)
        assert (
            str(exc)
            == f"{int(bad.sum())} query point(s) have NaN/Inf coordinates (first at index {int(np.argmax(bad))})"
        )
        return
    got, stamp = query_points_from_request(req, BASE, 1000)
    np.testing.assert_array_equal(got, expect)
    assert stamp == 0


@pytest.fixture(scope="module")
def query_pipe(model, extrinsics):
    pipe = new_pipeline(model, extrinsics, cameras=CAMS, cache_frames=3)
    with pytest.raises(PipelineError, match="no frame has been predicted yet"):
        pipe.query(Q, 0)
    for stamp in (10 * S, 11 * S, 13 * S):
        pipe.process(_good_set(stamp))
    ref = {s: pipe.query(Q, s) for s in (10 * S, 11 * S, 13 * S)}
    assert all(r.observed.any() and not r.observed.all() for r in ref.values())  # both kinds of answer
    return pipe, {s: r.labels for s, r in ref.items()}


@settings(max_examples=60, **CASES)
@given(
    st.one_of(st.just(0), st.integers(1, 30 * S), st.sampled_from([10 * S, 11 * S, 13 * S, 12 * S, 13 * S + 1])),
    st.one_of(st.none(), st.integers(0, 3 * S)),
    st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=3, max_size=60),
)
def test_pipeline_query_stamps_and_points(query_pipe, stamp, tolerance, coords) -> None:
    """A stamp with no cached frame within the tolerance: PipelineError naming it; NaN/Inf
    points: PipelineError; other points (any magnitude): a label per point, 255 and
    confidence 0 for the unseen, from the nearest cached frame; the cache is untouched."""
    pipe, ref = query_pipe
    pts = np.asarray(coords[: len(coords) // 3 * 3], np.float32).reshape(-1, 3)
    cached = pipe.cached_stamps()
    frame = cached[-1] if stamp == 0 else min(cached, key=lambda c: abs(c - stamp))
    if not np.isfinite(pts).all():
        assert str(_raises(PipelineError, pipe.query, pts, stamp, tolerance)) == "query points contain NaN or Inf"
    elif stamp and tolerance is not None and abs(frame - stamp) > tolerance:
        exc = _raises(PipelineError, pipe.query, pts, stamp, tolerance)
        assert str(exc).startswith(f"no cached frame within {tolerance / 1e9:g} s of stamp {stamp / 1e9:.9f} s")
    else:
        res = pipe.query(pts, stamp, tolerance)
        assert res.frame_stamp_ns == frame
        assert res.labels.dtype == np.uint8 and len(res.labels) == len(pts)
        np.testing.assert_array_equal(res.labels == UNOBSERVED, ~res.observed)
        assert (res.labels[res.observed] < 18).all() and (res.confidence[~res.observed] == 0).all()
        assert np.isfinite(res.confidence).all() and ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert pipe.cached_stamps() == [10 * S, 11 * S, 13 * S]
    np.testing.assert_array_equal(pipe.query(Q, 11 * S).labels, ref[11 * S])  # still answers


# -------------------------------------------------------------------------------- parameters

_GOOD_POIS = {
    "pois.mode": "grid",
    "pois.range": [-4.0, -4.0, -1.0, 4.0, 4.0, 2.2],
    "pois.voxel_size": 0.8,
    "pois.boxes": [0.0, 0.0, 0.0, 1.6, 0.8, 0.8],
    "pois.points": [1.0, 2.0, 3.0],
    "pois.max_points": 10**6,
}
_not_number = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=5),
    st.lists(st.floats(0.1, 1), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)
_bad_item = st.one_of(
    st.text(max_size=3),
    st.none(),
    st.booleans(),
    st.lists(st.floats(0, 1), max_size=2),
    st.sampled_from([float("nan"), float("inf"), -float("inf")]),
)


def _bad_list(multiple: int):
    """Lists a `multiple`-numbers-per-entry parameter must refuse: wrong length, a non-number
    or non-finite item, or not a list at all."""
    wrong_len = st.lists(st.floats(-10, 10), max_size=20).filter(lambda v: len(v) % multiple != 0)
    bad_item = st.tuples(st.lists(st.floats(-10, 10), max_size=11), _bad_item, st.integers(0, 11)).map(
        lambda t: t[0][: t[2]] + [t[1]] + t[0][t[2] :]
    )
    not_list = st.one_of(st.none(), st.text(max_size=6), st.integers(), st.floats(), st.booleans())
    return st.one_of(wrong_len, bad_item, not_list)


@st.composite
def bad_poi_values(draw):
    """(values, the parameter the reason must name)."""
    values = dict(_GOOD_POIS, **{"pois.mode": draw(st.sampled_from(MODES))})
    name = draw(st.sampled_from(PARAM_NAMES + ("geometry", "empty")))
    if name == "pois.mode":
        values[name] = draw(
            st.one_of(
                st.text(max_size=12).filter(lambda m: m not in MODES),
                _not_number,
                st.sampled_from(
                    [
                        "Grid",
                        "grid ",
                        "box",
                        b"grid",
                        ["grid"],
                        ("grid",),
                        np.array(["grid"]),
                        np.array(["grid", "points"]),
                        None,
                        0,
                        True,
                    ]
                ),
            )
        )
    elif name == "pois.max_points":
        values[name] = draw(
            st.one_of(st.integers(max_value=0), st.floats(), st.booleans(), st.text(max_size=4), st.none())
        )
    elif name == "pois.voxel_size":
        values[name] = draw(
            st.one_of(st.floats(max_value=0.0), st.sampled_from([float("nan"), float("inf")]), _not_number)
        )
    elif name in ("pois.range", "pois.boxes", "pois.points"):
        values[name] = (
            draw(_bad_list(3 if name == "pois.points" else 6))
            if name != "pois.range"
            else draw(st.one_of(_bad_list(6), st.lists(st.floats(-10, 10), min_size=12, max_size=12)))
        )
    elif name == "geometry":  # well-typed numbers that make no grid or box of whole voxels
        which = draw(st.sampled_from(["pois.range", "pois.boxes"]))
        values["pois.mode"] = draw(st.sampled_from(["grid", "visible_grid"])) if which == "pois.range" else "boxes"
        lo = draw(st.lists(st.floats(-10, 10), min_size=3, max_size=3))
        size = draw(
            st.lists(st.one_of(st.floats(-5, 0), st.floats(0.01, 0.79), st.floats(0.81, 1.59)), min_size=3, max_size=3)
        )
        values[which] = lo + [a + s for a, s in zip(lo, size, strict=False)]
        name = which
    else:  # an empty set for the mode that uses it
        values["pois.mode"] = draw(st.sampled_from(["boxes", "points"]))
        name = f"pois.{values['pois.mode']}"
        values[name] = []
    return values, name


@settings(max_examples=250, **CASES)
@given(bad_poi_values())
@example((dict(_GOOD_POIS, **{"pois.mode": np.array(["grid"])}), "pois.mode"))
@example((dict(_GOOD_POIS, **{"pois.mode": np.array(["grid", "points"])}), "pois.mode"))
def test_poi_params_bad_values(case) -> None:
    """Wrong types (strings, bools, None, nested lists, dicts, arrays), NaN/Inf, voxel sizes
    <= 0, lists not a multiple of 6 (boxes, range of 6) or 3 (points), min >= max, ranges not
    a whole number of voxels, empty boxes/points: PoiError naming the parameter."""
    values, name = case
    exc = _raises(PoiError, parse_poi_params, values)
    assert name in str(exc), f"{str(exc)!r} does not name {name}"
    assert validate_poi_params(values) == (None, str(exc))


@st.composite
def counted_pois(draw):
    """(values, exact point count), grids of up to 2**66 points."""
    mode = draw(st.sampled_from(MODES))
    voxel = draw(st.sampled_from([0.125, 0.25, 0.5, 1.0, 2.0]))  # exact binary fractions: exact ranges
    axis = st.one_of(
        st.integers(1, 60), st.integers(1, 2**22), st.integers(2**21, 2**22)
    )  # the last: past 2**63 in all

    def box() -> tuple[list[float], int]:
        lo = [draw(st.integers(-400, 400)) * voxel for _ in range(3)]
        dims = [draw(axis) for _ in range(3)]
        return lo + [a + d * voxel for a, d in zip(lo, dims, strict=False)], math.prod(dims)

    values = dict(
        _GOOD_POIS,
        **{
            "pois.mode": mode,
            "pois.voxel_size": voxel,
            "pois.max_points": draw(st.one_of(st.integers(1, 10**7), st.integers(1, 2**63))),
        },
    )
    if mode in ("grid", "visible_grid"):
        values["pois.range"], count = box()
    elif mode == "boxes":
        boxes = [box() for _ in range(draw(st.integers(1, 3)))]
        values["pois.boxes"], count = [v for b, _ in boxes for v in b], sum(c for _, c in boxes)
    else:
        count = draw(st.integers(1, 40))
        values["pois.points"] = draw(st.lists(st.floats(-100, 100), min_size=3 * count, max_size=3 * count))
        values["pois.max_points"] = draw(st.integers(1, 60))
    return values, count


@settings(max_examples=150, **CASES)
@given(counted_pois())
@example(
    (dict(_GOOD_POIS, **{"pois.range": [0.0, 0.0, 0.0, 2.0**19, 2.0**19, 2.0**19], "pois.voxel_size": 0.125}), 2**66)
)  # 0 in int64
def test_poi_counts_and_max_points(case) -> None:
    """A grid, boxes or points with more points than pois.max_points: PoiError with the exact
    count and the cap (no integer wrap-around for huge grids); at or below it: the count."""
    values, count = case
    cap = values["pois.max_points"]
    if count <= cap:
        assert parse_poi_params(values).count == count
        return
    exc = _raises(PoiError, parse_poi_params, values)
    assert f"{count} points, above pois.max_points {cap}" in str(exc)


@settings(max_examples=30, **CASES)
@given(
    st.one_of(
        st.integers(53, 1023).map(lambda e: [0.0, 0.0, 0.0, 2.0**e, 1.0, 1.0]),
        st.just([-1e308, 0.0, 0.0, 1e308, 1.0, 1.0]),
    ),
    st.sampled_from(["grid", "visible_grid", "boxes"]),
)
def test_poi_uncountable_grid(span: list, mode: str) -> None:
    """A range of 2**53 voxels or more along an axis (past whole floats and near the end of
    int64, or an Inf width): PoiError 'too large' naming the parameter, not a cast overflow."""
    values = dict(_GOOD_POIS, **{"pois.mode": mode, "pois.voxel_size": 1.0, "pois.range": span, "pois.boxes": span})
    exc = _raises(PoiError, parse_poi_params, values)
    assert "too large" in str(exc) and ("pois.range" if mode != "boxes" else "pois.boxes") in str(exc)


def _value_ok(name: str, value) -> bool:
    """check_value's contract, spelled out per parameter type."""
    p = next((q for q in PARAMS if q.name == name), None)
    if p is None:
        return False
    d = p.default
    if isinstance(d, bool):
        return isinstance(value, bool)
    if isinstance(d, (int, float)):
        if type(value) not in ((int,) if isinstance(d, int) else (int, float)):
            return False
        return (
            p.range is None
            or (math.isfinite(value) if isinstance(value, float) else True)
            and p.range[0] <= value <= p.range[1]
        )
    if isinstance(d, str):
        return type(value) is str and (p.choices is None or value in p.choices)
    kinds = (str,) if isinstance(d[0], str) else (int, float)
    return type(value) is list and all(type(v) in kinds for v in value)


_check_values = st.one_of(
    junk,
    st.integers(),
    st.integers(-(10**400), 10**400),
    st.floats(),
    st.lists(st.one_of(st.floats(), st.integers(), st.text(max_size=3)), max_size=6),
    st.sampled_from(["compressed", "raw", "cpu", "cuda", "best_effort", "grid", "visible_grid"]),
    st.sampled_from([p.default for p in PARAMS]),
)


@settings(max_examples=250, **CASES)
@given(st.sampled_from([p.name for p in PARAMS] + ["pois.nope", "use_sim_time"]), _check_values)
@example("cache_frames", "3")
@example("service.max_points", 10**400)
@example("cameras", {"CAM_FRONT": 1})
@example("pois.range", None)
def test_check_value(name: str, value) -> None:
    """check_value (the node's per-parameter check): '' exactly for a value of the parameter's
    type (an int does for a double), choices and range; else the reason, starting with the
    name; never an exception (huge ints, NaN, nested lists, dicts included)."""
    reason = check_value(name, value)
    assert isinstance(reason, str)
    assert (reason == "") == _value_ok(name, value), f"{name}={value!r}: {reason!r}"
    if reason:
        assert reason.startswith(name) or reason == f"unknown parameter {name!r}"


_set_values = {
    "pois.voxel_size": st.one_of(st.floats(0.01, 100.0), st.sampled_from([0.1, 0.4, 0.05, 0.0, -1.0, float("nan")])),
    "pois.mode": st.one_of(st.sampled_from(MODES), st.sampled_from(["voxels", ""])),
    "pois.boxes": st.one_of(st.just([-10.0, -4.0, -1.0, -2.0, 4.0, 1.4]), st.lists(st.floats(-20, 20), max_size=13)),
    "pois.points": st.one_of(st.just([10.0, 0.0, 0.0]), st.lists(st.floats(-20, 20), max_size=7)),
    "pois.range": st.one_of(
        st.just([-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]), st.lists(st.floats(-50, 50), min_size=5, max_size=7)
    ),
    "pois.max_points": st.one_of(st.integers(1, 10**7), st.integers(-5, 0), st.just(10**8)),
    "min_confidence": st.one_of(st.floats(0, 1), st.floats(1.0001, 10), st.just(float("nan"))),
    "cache_frames": st.integers(-3, 200),
    "service.max_points": st.one_of(st.integers(1, 10**7), st.just(0)),
    "stale_timeout": st.one_of(st.floats(0.05, 3600), st.just(0.0)),
    "use_sim_time": st.booleans(),  # rclpy's own: not checked here
}


@settings(max_examples=100, **CASES)
@given(
    st.dictionaries(st.sampled_from(sorted(_set_values)), st.none(), min_size=1, max_size=3).flatmap(
        lambda d: st.fixed_dictionaries({k: _set_values[k] for k in d})
    )
)
def test_on_set_parameters(changes: dict) -> None:
    """The node's set-parameters callback (no graph: called on a stand-in holding the values):
    a change set is accepted exactly when every value passes check_value and the merged PoI
    settings parse (e.g. a voxel size that makes the boxes exceed pois.max_points is refused
    with that reason); the node's values are left as they were either way."""
    values = {k: (list(v) if isinstance(v, list) else v) for k, v in DEFAULTS.items()}
    before = {k: (list(v) if isinstance(v, list) else v) for k, v in values.items()}
    node = SimpleNamespace(values=values)
    params = [SimpleNamespace(name=k, value=v) for k, v in changes.items()]
    result = OccupancyNode._on_set_parameters(node, params)
    reasons = [check_value(k, v) for k, v in changes.items() if k in DEFAULTS]
    merged = {n: changes.get(n, values[n]) for n in PARAM_NAMES}
    poi_reason = validate_poi_params(merged)[1] if any(k in PARAM_NAMES for k in changes) else ""
    first = next((r for r in reasons if r), "") or poi_reason
    assert result.successful == (first == ""), (changes, result.reason)
    assert result.reason == first
    assert values == before


# ------------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory) -> dict:
    """Small osp-format files (a Linear layer's weights: cheap to damage and re-read), zip and
    legacy, and one real checkpoint of the SMALL test model."""
    d = tmp_path_factory.mktemp("ckpt")
    zip_path, legacy_path, real = d / "small.pt", d / "legacy.pt", d / "real.pt"
    save_checkpoint(zip_path, torch.nn.Linear(3, 2), SMALL, meta={"seed": 1})
    torch.save(
        {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": torch.nn.Linear(3, 2).state_dict()},
        legacy_path,
        _use_new_zipfile_serialization=False,
    )
    torch.manual_seed(0)
    from osp_model.model import OSP

    save_checkpoint(real, OSP(SMALL), SMALL)
    return {"dir": d, "seeds": [zip_path.read_bytes(), legacy_path.read_bytes()], "real": real, "n": itertools.count()}


_CKPT_REASONS = [
    "truncated or not a torch checkpoint",
    "refused",
    "is not an osp checkpoint",
    "has checkpoint version",
    "lacks '",
    "bad config",
    "'model' is not a state dict",
    "weights do not fit",
]


def _fresh(ckpt_dir: dict, suffix: str = ".pt") -> Path:
    return ckpt_dir["dir"] / f"case{next(ckpt_dir['n'])}{suffix}"


@settings(max_examples=100, **CASES)
@given(
    st.integers(0, 1),
    st.one_of(st.none(), st.floats(0, 0.9999)),
    st.lists(st.tuples(st.floats(0, 0.9999), st.integers(0, 255)), max_size=6),
    st.binary(max_size=16),
)
def test_checkpoint_damaged(ckpt_dir, seed: int, cut, flips, tail: bytes) -> None:
    """Checkpoints cut short, with bytes overwritten or junk appended (zip and legacy torch
    formats): CheckpointError with a reason, from read_checkpoint, load_model and, as
    ConfigError, from the node's loader; never an error from inside torch or zipfile."""
    data = bytearray(ckpt_dir["seeds"][seed])
    for pos, value in flips:
        data[int(pos * len(data))] = value
    if cut is not None:
        data = data[: int(cut * len(data))]
    path = _fresh(ckpt_dir)
    path.write_bytes(bytes(data) + tail)
    try:
        read_checkpoint(path)
    except CheckpointError as exc:
        assert type(exc) is CheckpointError
        _names_one_of(str(exc), _CKPT_REASONS)
        if cut is not None and not flips and not tail and seed == 0:
            assert "truncated or not a torch checkpoint" in str(exc)  # a cut zip lacks its directory
    # Whatever read_checkpoint made of it, its 'model' is a Linear layer's: it never loads.
    _names_one_of(str(_raises(CheckpointError, load_model, path)), _CKPT_REASONS)
    _names_one_of(str(_raises(assembly.ConfigError, assembly.load_checkpoint, str(path))), ["cannot load the model: "])


_plain = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-5, 5),
        st.floats(),
        st.text(max_size=4),
        st.sampled_from([torch.zeros(2), torch.ones(1, dtype=torch.int64)]),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=3),
        st.dictionaries(st.one_of(st.text(max_size=3), st.integers(0, 3)), inner, max_size=3),
    ),
    max_leaves=5,
)
# Config fields whose bad values the dataclass checks catch, before any layer is built.
_checked_fields = {
    "depth": st.one_of(st.integers(-3, 200), _plain),
    "fpn_stages": st.one_of(st.lists(st.integers(-2, 6), max_size=4), _plain),
    "num_levels": st.integers(-3, 2),
    "num_heads": st.sampled_from([0, 3, 5, 7]),
    "image_size": st.one_of(st.lists(st.integers(1, 100), min_size=2, max_size=2), _plain),
    "resnet_style": st.one_of(st.text(max_size=5), _plain),
    "scene_range": st.lists(st.floats(), max_size=5),
}


@st.composite
def checkpoint_contents(draw):
    kind = draw(st.sampled_from(["random", "entries", "config"]))
    good = {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": {"w": torch.zeros(2)}}
    if kind == "random":
        return draw(st.one_of(_plain, st.dictionaries(st.sampled_from(list(good) + ["meta"]), _plain, max_size=5)))
    if kind == "entries":  # one of the four entries missing or replaced by a random value
        key = draw(st.sampled_from(list(good)))
        if draw(st.booleans()):
            del good[key]
        else:
            good[key] = draw(
                _plain.filter(
                    lambda v: not (key == "model" and isinstance(v, dict) and all(isinstance(k, str) for k in v))
                )
            )
        return good
    field = draw(st.sampled_from(sorted(_checked_fields) + ["unknown"]))
    good["config"] = dict(good["config"])
    if field == "unknown":
        good["config"][draw(st.text(min_size=1, max_size=6).filter(lambda k: k not in good["config"]))] = draw(_plain)
    else:
        good["config"][field] = draw(_checked_fields[field])
    return good


@settings(max_examples=60, **CASES)
@given(checkpoint_contents())
def test_checkpoint_random_contents(ckpt_dir, content) -> None:
    """Loadable files whose contents are not an osp checkpoint (anything, entries missing or
    of the wrong type, tensors where strings belong, configs with wrong values or unknown
    keys, num_heads 0): CheckpointError with the reason, no model is built from them."""
    path = _fresh(ckpt_dir)
    torch.save(content, path)
    exc = _raises(CheckpointError, load_model, path)
    _names_one_of(str(exc), _CKPT_REASONS[2:])
    assert str(path) in str(exc)


def _marker_call(kind: str, marker: Path):
    return {
        "exec": (exec, (f"open({str(marker)!r}, 'w').write('pwned')",)),
        "eval": (eval, (f"open({str(marker)!r}, 'w')",)),
        "system": (os.system, (f"touch {marker}",)),
        "open": (open, (str(marker), "w")),
        "touch": (Path.touch, (marker,)),
    }[kind]


class _Evil:
    def __init__(self, call) -> None:
        self.call = call

    def __reduce__(self):
        return self.call


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")  # torch's, for protocols 3 to 5
@settings(max_examples=40, **CASES)
@given(
    st.sampled_from(["exec", "eval", "system", "open", "touch"]),
    st.sampled_from(["zip", "legacy", "pickle"]),
    st.integers(0, 5),
    st.sampled_from(["top", "meta", "model", "config", "deep"]),
)
def test_checkpoint_pickle_with_code(ckpt_dir, call: str, how: str, protocol: int, where: str) -> None:
    """A file whose unpickling would call code (exec, eval, os.system, open, Path.touch; at
    the top or nested; torch zip, legacy torch, or plain pickle of any protocol) is refused
    with CheckpointError and the code never runs: its marker file does not appear."""
    marker = ckpt_dir["dir"] / f"pwned{next(ckpt_dir['n'])}"
    evil = _Evil(_marker_call(call, marker))
    content = {"format": "osp", "version": 1, "config": SMALL.to_dict(), "model": {}}
    if where == "top":
        content = evil
    elif where == "deep":
        content["meta"] = {"a": [1, {"b": (evil,)}]}
    else:
        content[where] = evil
    path = _fresh(ckpt_dir)
    if how == "pickle":
        path.write_bytes(pickle.dumps(content, protocol=protocol))
    else:
        torch.save(content, path, _use_new_zipfile_serialization=how == "zip")
    for load in (read_checkpoint, load_model):
        exc = _raises(CheckpointError, load, path)
        if how != "pickle" or protocol >= 2:  # protocols 0 and 1 have no header: 'not a torch checkpoint'
            assert "needs arbitrary code to load" in str(exc)
        else:
            assert "truncated or not a torch checkpoint" in str(exc)
    _raises(assembly.ConfigError, assembly.load_checkpoint, str(path))
    assert not marker.exists()


@settings(max_examples=30, **CASES)
@given(st.one_of(st.text(alphabet="abc_.-/ é\x00", min_size=1, max_size=12), st.just("subdir")))
def test_checkpoint_missing_path(ckpt_dir, name: str) -> None:
    """A path with no file (or a directory, or a NUL byte): CheckpointError 'not found', and the
    node's ConfigError 'cannot load the model'."""
    (ckpt_dir["dir"] / "subdir").mkdir(exist_ok=True)
    path = ckpt_dir["dir"] / "missing" / name if name != "subdir" else ckpt_dir["dir"] / name
    exc = _raises(CheckpointError, load_model, path)
    assert str(exc).startswith("checkpoint not found: ")
    exc = _raises(assembly.ConfigError, assembly.load_checkpoint, str(path))
    assert str(exc).startswith("cannot load the model: checkpoint not found")


@settings(max_examples=30, **CASES)
@given(
    st.one_of(st.sampled_from(["tiny", "paper_r101", "test_small ", "TEST_SMALL", ""]), st.text(max_size=10)).filter(
        lambda p: p != SMALL.name
    )
)
def test_checkpoint_wrong_preset(ckpt_dir, preset: str) -> None:
    """A checkpoint of preset test_small loaded where another preset is expected:
    CheckpointError naming both (before any model is built)."""
    path = ckpt_dir["dir"] / "small.pt"
    exc = _raises(CheckpointError, load_model, path, expect_preset=preset)
    assert f"holds preset {SMALL.name!r}, expected {preset!r}" in str(exc)


def test_a_good_checkpoint_loads_after_the_bad_ones(ckpt_dir) -> None:
    """After all of the above, the real checkpoint still loads, by preset and through the node's loader."""
    model, _ = load_model(ckpt_dir["real"], expect_preset=SMALL.name)
    node_model, path = assembly.load_checkpoint(str(ckpt_dir["real"]))
    assert path == str(ckpt_dir["real"]) and model.cfg == node_model.cfg == SMALL
    assert all(
        torch.equal(a, b) for a, b in zip(model.state_dict().values(), node_model.state_dict().values(), strict=False)
    )
