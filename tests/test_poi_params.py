"""osp_ros.poi_params: every mode, every rejection with its reason, the max_points cap."""

from __future__ import annotations

import array

import numpy as np
import pytest

from osp_model.pois import box_points, grid_centers, visible_grid
from osp_model.rig import rig_arrays
from osp_ros.params import DEFAULTS
from osp_ros.poi_params import PARAM_NAMES, CameraGeometry, PoiError, parse_poi_params, validate_poi_params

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
    np.testing.assert_array_equal(spec.build([front2]), spec.build([cams[0]]))


@pytest.mark.parametrize(
    "kw, expected",
    [
        (dict(mode="voxels"), "pois.mode must be one of grid, visible_grid, boxes, points, got 'voxels'"),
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
