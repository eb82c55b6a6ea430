"""Points of Interest from node parameters: validation with a reason, then the point array.

Pure (numpy + osp_model.pois). Parameters, all under `pois.`:

    mode        grid | visible_grid | boxes | points | path
    range       [xmin, ymin, zmin, xmax, ymax, zmax], metres in the base frame (grid modes)
    voxel_size  > 0 m, the grid pitch (grid modes and boxes); the range (each box) must be a
                whole number of voxels
    boxes       flat list, 6 numbers per box, voxel centres of every box (mode boxes)
    points      flat list, 3 finite numbers per point (mode points)
    max_points  safety cap: a set larger than this is rejected, with its count

Every field is checked whatever the mode (a malformed list is an error even while unused);
counts are checked for the active mode only. `path` takes its points from the newest
`~/input/path` each set (the node builds that corridor: osp_ros/path_pois.py), so its spec
holds no points of its own (`build` gives none, `count` is 0). `visible_grid` is the grid minus the voxels no
camera sees by frustum; the cap applies to the whole grid before that selection (it bounds
the projection work), and the selection needs intrinsics, so `PoiSpec.build` takes them when
they are known (`needs_calibration`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from osp_model.pois import box_points, grid_centers, grid_shape, manual_points, visible_mask

__all__ = ["MODES", "PARAM_NAMES", "PoiError", "PoiSpec", "parse_poi_params", "validate_poi_params", "CameraGeometry"]

MODES = ("grid", "visible_grid", "boxes", "points", "path")
PARAM_NAMES = ("pois.mode", "pois.range", "pois.voxel_size", "pois.boxes", "pois.points", "pois.max_points")


class PoiError(ValueError):
    """PoI parameters that cannot be used; the message is the reason."""


@dataclass(frozen=True)
class CameraGeometry:
    """What `visible_grid` needs of one camera: K for images of `image_size` and cam2base."""

    intrinsics: np.ndarray  # (3, 3)
    cam2base: np.ndarray  # (4, 4)
    image_size: tuple[int, int]  # (height, width)


@dataclass(frozen=True)
class PoiSpec:
    """Validated PoI parameters; `build` turns them into points (P, 3) float32."""

    mode: str
    range: tuple[float, ...]
    voxel_size: float
    boxes: tuple[tuple[float, ...], ...]
    points: tuple[float, ...]
    max_points: int
    count: int  # points of the active mode (for visible_grid: of the whole grid)

    @property
    def needs_calibration(self) -> bool:
        return self.mode == "visible_grid"

    def build(self, cameras: Sequence[CameraGeometry] | None = None) -> np.ndarray:
        """The PoIs. visible_grid needs `cameras` (every camera whose frustum counts)."""
        if self.mode == "grid":
            return grid_centers(self.range, self.voxel_size)
        if self.mode == "visible_grid":
            if not cameras:
                raise PoiError("pois.mode visible_grid needs camera intrinsics (no CameraInfo received yet)")
            pts = grid_centers(self.range, self.voxel_size)
            seen = np.zeros(len(pts), bool)
            for cam in cameras:  # per camera: each may have its own image size
                seen |= visible_mask(pts, cam.intrinsics[None], cam.cam2base[None], cam.image_size)
            return pts[seen]
        if self.mode == "path":  # the node gives each set its corridor (osp_ros/path_pois.py)
            return np.zeros((0, 3), np.float32)
        if self.mode == "boxes":
            return np.concatenate([box_points(b, self.voxel_size) for b in self.boxes])
        return manual_points(np.asarray(self.points, np.float32).reshape(-1, 3))


def _floats(name: str, value: Any) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise PoiError(f"{name} must be a list of numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PoiError(f"{name} must be a list of numbers, got an item {v!r}")
        out.append(float(v))
    if not all(math.isfinite(v) for v in out):
        raise PoiError(f"{name} has NaN or Inf values")
    return tuple(out)


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PoiError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise PoiError(f"{name} must be finite, got {v}")
    return v


def _grid_count(what: str, box: Sequence[float], voxel: float) -> int:
    try:
        shape = grid_shape(box, voxel)
    except ValueError as exc:
        raise PoiError(f"{what}: {exc}") from None
    return math.prod(shape)  # Python ints: np.prod would wrap around int64 for a huge grid


def parse_poi_params(values: Mapping[str, Any]) -> PoiSpec:
    """PoiSpec from the six `pois.*` values (keys with the `pois.` prefix); raises PoiError."""
    missing = [n for n in PARAM_NAMES if n not in values]
    if missing:
        raise PoiError(f"missing parameter(s) {', '.join(missing)}")
    mode = values["pois.mode"]
    if not isinstance(mode, str) or mode not in MODES:  # str first: `in` on an array is elementwise
        raise PoiError(f"pois.mode must be one of {', '.join(MODES)}, got {mode!r}")
    max_points = values["pois.max_points"]
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or max_points < 1:
        raise PoiError(f"pois.max_points must be an integer >= 1, got {max_points!r}")
    max_points = int(max_points)
    voxel = _number("pois.voxel_size", values["pois.voxel_size"])
    if voxel <= 0:
        raise PoiError(f"pois.voxel_size must be > 0 m, got {voxel}")
    rng = _floats("pois.range", values["pois.range"])
    if len(rng) != 6:
        raise PoiError(f"pois.range must be 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {len(rng)}")
    flat_boxes = _floats("pois.boxes", values["pois.boxes"])
    if len(flat_boxes) % 6:
        raise PoiError(f"pois.boxes must hold 6 numbers per box (a multiple of 6), got {len(flat_boxes)}")
    boxes = tuple(flat_boxes[i : i + 6] for i in range(0, len(flat_boxes), 6))
    points = _floats("pois.points", values["pois.points"])
    if len(points) % 3:
        raise PoiError(f"pois.points must hold 3 numbers per point (a multiple of 3), got {len(points)}")

    if mode in ("grid", "visible_grid"):
        count = _grid_count(f"pois.range at pois.voxel_size {voxel:g} m", rng, voxel)
        if count > max_points:
            nx, ny, nz = grid_shape(rng, voxel)
            raise PoiError(
                f"pois.range {list(rng)} at {voxel:g} m is {nx}x{ny}x{nz} = {count} points, "
                f"above pois.max_points {max_points}"
            )
    elif mode == "boxes":
        if not boxes:
            raise PoiError("pois.mode boxes needs at least one box in pois.boxes")
        count = sum(_grid_count(f"pois.boxes box {i} {list(b)} at {voxel:g} m", b, voxel) for i, b in enumerate(boxes))
        if count > max_points:
            raise PoiError(f"pois.boxes at {voxel:g} m give {count} points, above pois.max_points {max_points}")
    elif mode == "path":
        count = 0  # the corridor's size is checked against max_points per path (path_pois.py)
    else:
        count = len(points) // 3
        if count == 0:
            raise PoiError("pois.mode points needs at least one point in pois.points")
        if count > max_points:
            raise PoiError(f"pois.points has {count} points, above pois.max_points {max_points}")
    return PoiSpec(mode, rng, voxel, boxes, points, max_points, count)


def validate_poi_params(values: Mapping[str, Any]) -> tuple[PoiSpec | None, str]:
    """(spec, '') when the values are usable, else (None, the reason)."""
    try:
        return parse_poi_params(values), ""
    except PoiError as exc:
        return None, str(exc)
