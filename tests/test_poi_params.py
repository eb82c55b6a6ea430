"""osp_ros.poi_params: every mode, every rejection with its reason, the max_points cap."""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from osp_model.pois import box_points, grid_centers, visible_grid
from osp_model.rig import rig_arrays
from osp_ros.params import DEFAULTS
from osp_ros.poi_params import MODES, PARAM_NAMES, CameraGeometry, PoiError, parse_poi_params, validate_poi_params

from helpers.strategies import CASES, raises_exactly

BASE = {
    "pois.mode": "grid",
    "pois.range": [-4.0, -4.0, -1.0, 4.0, 4.0, 1.4],
    "pois.voxel_size": 0.8,
    "pois.boxes": [0.0, 0.0, 0.0, 1.6, 0.8, 0.8],
    "pois.points": [1.0, 2.0, 3.0],
    "pois.max_points": 1000,
}


def params(**kw):
    out = dict(BASE)
    out.update({f"pois.{k}": v for k, v in kw.items()})
    return out


def reason(**kw) -> str:
    spec, why = validate_poi_params(params(**kw))
    assert spec is None, f"accepted {kw}"
    return why


def test_the_node_defaults_are_valid() -> None:
    spec = parse_poi_params({k: DEFAULTS[k] for k in PARAM_NAMES})
    assert spec.mode == "visible_grid" and spec.count == 100 * 100 * 8


def test_grid_mode() -> None:
    spec = parse_poi_params(params())
    pts = spec.build()
    np.testing.assert_array_equal(pts, grid_centers(BASE["pois.range"], 0.8))
    assert spec.count == len(pts) == 10 * 10 * 3 and not spec.needs_calibration


def test_boxes_mode_concatenates_boxes() -> None:
    spec = parse_poi_params(
        params(mode="boxes", boxes=[0.0, 0.0, 0.0, 1.6, 0.8, 0.8, 10.0, 10.0, 0.0, 10.8, 10.8, 0.8])
    )
    pts = spec.build()
    ref = np.concatenate([box_points([0, 0, 0, 1.6, 0.8, 0.8], 0.8), box_points([10, 10, 0, 10.8, 10.8, 0.8], 0.8)])
    np.testing.assert_array_equal(pts, ref)
    assert spec.count == len(pts) == 3


def test_points_mode_accepts_ints_and_arrays() -> None:
    spec = parse_poi_params(params(mode="points", points=array.array("d", [1.0, 2.0, 3.0, -4.0, 5.0, 6.5])))
    np.testing.assert_array_equal(spec.build(), np.array([[1, 2, 3], [-4, 5, 6.5]], np.float32))
    assert parse_poi_params(params(mode="points", points=[1, 2, 3])).count == 1


def test_visible_grid_needs_calibration_and_matches_osp_model() -> None:
    spec = parse_poi_params(params(mode="visible_grid", range=[-8.0, -8.0, -1.0, 8.0, 8.0, 2.2], max_points=1600))
    assert spec.needs_calibration
    with pytest.raises(PoiError, match="needs camera intrinsics"):
        spec.build()
    with pytest.raises(PoiError, match="needs camera intrinsics"):
        spec.build([])
    k, t, size = rig_arrays(0.2)
    cams = [CameraGeometry(k[i], t[i], size) for i in range(6)]
    pts = spec.build(cams)
    np.testing.assert_array_equal(pts, visible_grid(k, t, size, [-8, -8, -1, 8, 8, 2.2], 0.8))
    assert 0 < len(pts) < spec.count
    # Per-camera image sizes: the front camera alone at twice the resolution sees the same.
    front2 = CameraGeometry(k[0] * np.array([[2], [2], [1]]), t[0], (size[0] * 2, size[1] * 2))
    # exact: doubling K's first two rows and the size doubles every pixel coordinate without rounding
    np.testing.assert_array_equal(spec.build([front2]), spec.build([cams[0]]))


@pytest.mark.parametrize(
    "kw, expected",
    [
        (dict(mode="voxels"), "pois.mode must be one of grid, visible_grid, boxes, points, path, got 'voxels'"),
        (dict(voxel_size=0.0), "pois.voxel_size must be > 0 m, got 0.0"),
        (dict(voxel_size=-1.0), "pois.voxel_size must be > 0 m"),
        (dict(voxel_size="big"), "pois.voxel_size must be a number"),
        (dict(voxel_size=float("nan")), "pois.voxel_size must be finite"),
        (dict(range=[0.0, 0.0, 0.0, 1.0, 1.0]), "pois.range must be 6 numbers"),
        (dict(range=[0.0, 0.0, 0.0, 1.0, 1.0, float("inf")]), "pois.range has NaN or Inf"),
        (dict(range=[0.0, 0.0, 0.0, -1.6, 1.6, 1.6]), "max > min"),
        (dict(range=[0.0, 0.0, 0.0, 1.0, 1.6, 1.6]), "not a whole number of 0.8 m voxels"),
        (dict(range="everywhere"), "pois.range must be a list of numbers"),
        (dict(boxes=[0.0] * 7), "pois.boxes must hold 6 numbers per box (a multiple of 6), got 7"),
        (dict(boxes=[0.0, "a", 0.0, 1.0, 1.0, 1.0]), "pois.boxes must be a list of numbers"),
        (dict(points=[1.0, 2.0]), "pois.points must hold 3 numbers per point (a multiple of 3), got 2"),
        (dict(points=[1.0, 2.0, float("nan")]), "pois.points has NaN or Inf"),
        (dict(max_points=0), "pois.max_points must be an integer >= 1"),
        (dict(max_points=2.5), "pois.max_points must be an integer >= 1"),
        (dict(mode="boxes", boxes=[]), "pois.mode boxes needs at least one box"),
        (dict(mode="boxes", boxes=[0.0, 0.0, 0.0, 1.0, 0.8, 0.8]), "pois.boxes box 0"),
        (dict(mode="boxes", boxes=[0.0, 0.0, 0.0, 0.8, 0.8, 0.8, 5.0, 0.0, 0.0, 4.2, 0.8, 0.8]), "pois.boxes box 1"),
        (dict(mode="points", points=[]), "pois.mode points needs at least one point"),
    ],
)
def test_rejections_give_the_reason(kw, expected) -> None:
    assert expected in reason(**kw)


def test_missing_parameters_are_named() -> None:
    values = dict(BASE)
    del values["pois.boxes"]
    spec, why = validate_poi_params(values)
    assert spec is None and why == "missing parameter(s) pois.boxes"


def test_fields_of_other_modes_are_still_checked() -> None:
    # A malformed list is an error even while its mode is not active (it would bite later).
    assert "multiple of 3" in reason(mode="grid", points=[1.0])


def test_max_points_cap_rejects_big_grids_with_the_count() -> None:
    why = reason(range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size=0.4, max_points=200000)
    assert why == (
        "pois.range [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4] at 0.4 m is 200x200x16 = 640000 points, "
        "above pois.max_points 200000"
    )
    # visible_grid is capped on the whole grid (the projection work) too.
    assert "640000 points" in reason(
        mode="visible_grid", range=[-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size=0.4, max_points=200000
    )
    assert reason(mode="boxes", boxes=[0.0, 0.0, 0.0, 8.0, 8.0, 8.0], max_points=999) == (
        "pois.boxes at 0.8 m give 1000 points, above pois.max_points 999"
    )
    assert reason(mode="points", points=[0.0] * 9, max_points=2) == "pois.points has 3 points, above pois.max_points 2"
    # Exactly at the cap is fine.
    assert parse_poi_params(params(max_points=300)).count == 300
    assert "300 points" in reason(max_points=299)


# -- bad input, PoI parameters: generated cases (hypothesis; helpers/strategies.py) ----------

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
    exc = raises_exactly(PoiError, parse_poi_params, values)
    assert name in str(exc), f"{str(exc)!r} does not name {name}"
    assert validate_poi_params(values) == (None, str(exc))


@st.composite
def counted_pois(draw):
    """(values, exact point count), grids of up to 2**66 points."""
    mode = draw(st.sampled_from([m for m in MODES if m != "path"]))  # path: per set (tests/test_path_pois.py)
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
    exc = raises_exactly(PoiError, parse_poi_params, values)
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
    exc = raises_exactly(PoiError, parse_poi_params, values)
    assert "too large" in str(exc) and ("pois.range" if mode != "boxes" else "pois.boxes") in str(exc)
