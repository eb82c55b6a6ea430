"""Corridor PoIs along a path, and where along it the corridor is first blocked.

A planner holds a path and asks whether the space along it is free. The corridor is the set
of points within `half_width` of the path (in the ground plane) and inside a height band,
sampled on stations along the path whose spacing grows with the distance travelled (fine near
the ego, coarse far away, also far past the 40 m box). Every point keeps the arc length of its
station, so the answer "first blocked at s metres" is one minimum over the occupied points.

Numpy in, numpy out; points in the path's frame (the node moves the path to base_frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .classes import CLASS_INDEX, FREE, IGNORE_INDEX

# Surfaces a vehicle drives or stands on: a corridor point of these classes does not block it
# (the height band above the ground keeps most of them out anyway; a kerb-high band edge may not).
GROUND_CLASSES: tuple[int, ...] = tuple(
    CLASS_INDEX[n] for n in ("driveable_surface", "other_flat", "sidewalk", "terrain")
)

# (up to this arc length in m, voxel size in m): 0.2 m for the first 10 m, 0.4 m to 30 m, 0.8 m beyond.
DEFAULT_STEPS: tuple[tuple[float, float], ...] = ((10.0, 0.2), (30.0, 0.4), (float("inf"), 0.8))


@dataclass(frozen=True)
class Corridor:
    """Corridor PoIs: points (P, 3) float32, the arc length (P,) of each point's station along
    the path, its lateral offset (P,) (left positive) and the voxel size (P,) it stands for."""

    points: np.ndarray
    arc: np.ndarray
    lateral: np.ndarray
    voxel: np.ndarray
    length: float  # the path length the corridor covers (m)


@dataclass(frozen=True)
class Blocked:
    """The first blocked station along a corridor, or free to the end (`blocked` False)."""

    blocked: bool
    arc: float  # m along the path where that station begins (the corridor's length when free)
    label: int  # the blocking point's class (FREE when free)
    confidence: float
    index: int  # the blocking point's row in the corridor (-1 when free)


def _check_steps(steps: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    out = [(float(u), float(v)) for u, v in steps]
    if not out:
        raise ValueError("voxel steps are empty: give (up_to_m, voxel_m) pairs")
    ups = [u for u, _ in out]
    if any(not v > 0 or not np.isfinite(v) for _, v in out) or any(b <= a for a, b in zip(ups, ups[1:], strict=False)):
        raise ValueError(f"voxel steps must have increasing distances and positive finite voxels, got {out}")
    return out


def voxel_at(arc: float, steps: Sequence[tuple[float, float]] = DEFAULT_STEPS) -> float:
    """The voxel size at an arc length: the first step whose distance is not yet passed (the
    last step's beyond its end)."""
    for up_to, voxel in steps:
        if arc < up_to:
            return voxel
    return steps[-1][1]


def _polyline(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kept (K, 2) xy vertices without repeats, cumulative arc (K,)) of a path."""
    xy = np.asarray(path, np.float64)
    if xy.ndim != 2 or xy.shape[1] not in (2, 3) or len(xy) == 0:
        raise ValueError(f"a path is (N, 2) or (N, 3) positions, got shape {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("the path holds NaN or Inf positions")
    xy = xy[:, :2]
    step = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    keep = np.concatenate([[True], step > 1e-6])  # repeated poses carry no direction
    xy = xy[keep]
    if len(xy) < 2:
        raise ValueError("the path has no length: it needs two distinct positions")
    return xy, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def stations(
    path: np.ndarray, max_length: float, steps: Sequence[tuple[float, float]] = DEFAULT_STEPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(arc (S,), position (S, 2), left normal (S, 2), voxel (S,)) of the stations along a
    path: consecutive extents of voxel(s) from the start to min(path length, max_length),
    each station at its extent's centre (past the path's end, along its last segment)."""
    steps = _check_steps(steps)
    xy, cum = _polyline(path)
    length = min(float(cum[-1]), float(max_length))
    if not length > 0:
        raise ValueError(f"max_length must be > 0, got {max_length}")
    arcs, voxels, edge = [], [], 0.0
    # Each station is the centre of its voxel's extent along the path. The sum of fifty 0.2 m
    # steps is a hair under 10 m: both tests carry a nanometre of slack so that no sliver station
    # of the next voxel size is added past a path that ends on a step boundary.
    while edge < length - 1e-9:
        v = voxel_at(edge + 1e-9, steps)
        arcs.append(edge + v / 2)
        voxels.append(v)
        edge += v
    arc = np.asarray(arcs, np.float64)
    seg = np.clip(np.searchsorted(cum, arc, side="right") - 1, 0, len(xy) - 2)
    d = xy[seg + 1] - xy[seg]
    tangent = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    pos = xy[seg] + tangent * (arc - cum[seg])[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return arc, pos, normal, np.asarray(voxels, np.float64)


def corridor_points(
    path: np.ndarray,
    half_width: float,
    z_band: tuple[float, float],
    max_length: float = 100.0,
    steps: Sequence[tuple[float, float]] = DEFAULT_STEPS,
    max_points: int | None = None,
) -> Corridor:
    """Voxel centres of the corridor along `path` (positions in a ground-aligned frame, z up):
    at each station, offsets across [-half_width, half_width] and heights across `z_band`
    (absolute z, e.g. Occ3D's -1..5.4 m in base_link), all at the station's voxel size.

    Raises ValueError for a bad path or band, and for more than `max_points` points (with the
    count), before building them.
    """
    zlo, zhi = float(z_band[0]), float(z_band[1])
    if not (np.isfinite(half_width) and half_width > 0 and np.isfinite(zlo) and np.isfinite(zhi) and zhi > zlo):
        raise ValueError(
            f"a corridor needs half_width > 0 and z_band (lo, hi) with hi > lo, got {half_width}, {z_band}"
        )
    arc, pos, normal, voxel = stations(path, max_length, steps)
    # Counted in float64 first: a huge band must be refused, not overflow int64 into nonsense.
    n_lat_f = np.maximum(1.0, np.round(2 * half_width / voxel))
    n_z_f = np.maximum(1.0, np.round((zhi - zlo) / voxel))
    total_f = float((n_lat_f * n_z_f).sum())
    limit = float(max_points) if max_points is not None else float(2**31)
    if total_f > limit:
        raise ValueError(f"the corridor holds {total_f:.0f} points, over the limit of {int(limit)}")
    n_lat, n_z = n_lat_f.astype(np.int64), n_z_f.astype(np.int64)
    total = int((n_lat * n_z).sum())
    rows = np.repeat(np.arange(len(arc)), n_lat * n_z)
    start = np.repeat(np.cumsum(n_lat * n_z) - n_lat * n_z, n_lat * n_z)
    k = np.arange(total) - start  # index within the station's lateral x height block
    i, j = k // n_z[rows], k % n_z[rows]
    v = voxel[rows]
    # Spacings of about one voxel that tile the band exactly, so that it is covered to its edges.
    lat = (i + 0.5) * (2 * half_width / n_lat[rows]) - half_width
    z = zlo + (j + 0.5) * (zhi - zlo) / n_z[rows]
    xy = pos[rows] + normal[rows] * lat[:, None]
    points = np.column_stack([xy, z]).astype(np.float32)
    length = float(min(_polyline(path)[1][-1], max_length))
    return Corridor(points, arc[rows].astype(np.float32), lat.astype(np.float32), v.astype(np.float32), length)


def without_footprint(corridor: Corridor, box: Sequence[float] | None) -> Corridor:
    """The corridor less its points inside the vehicle's own outline `box` [x_min, y_min, x_max,
    y_max] (the corridor's frame, ground plane; None keeps all): no camera sees inside the
    vehicle, so what the model says there means nothing to a planner. ValueError when no point
    is left."""
    if box is None:
        return corridor
    x0, y0, x1, y1 = (float(v) for v in box)
    p = corridor.points
    keep = ~((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1))
    if not keep.any():
        raise ValueError(f"the whole corridor lies inside the vehicle's footprint {[x0, y0, x1, y1]}")
    return Corridor(p[keep], corridor.arc[keep], corridor.lateral[keep], corridor.voxel[keep], corridor.length)


def first_blocked(
    corridor: Corridor,
    labels: np.ndarray,
    confidence: np.ndarray,
    min_confidence: float = 0.5,
    ignore: Sequence[int] = GROUND_CLASSES,
) -> Blocked:
    """The nearest station (smallest arc) holding a point of an obstacle class (not free, not
    unobserved, not in `ignore`) with confidence >= `min_confidence`; among that station's
    blocking points, the most confident one. Its distance is where the station begins (its
    centre less half its voxel): the nearest the obstacle can be, as a planner needs it."""
    labels, confidence = np.asarray(labels).reshape(-1), np.asarray(confidence, np.float64).reshape(-1)
    if len(labels) != len(corridor.arc) or len(confidence) != len(corridor.arc):
        raise ValueError(
            f"{len(labels)} labels and {len(confidence)} confidences for {len(corridor.arc)} corridor points"
        )
    obstacle = ~np.isin(labels, (FREE, IGNORE_INDEX, *ignore))
    hit = np.flatnonzero(obstacle & (confidence >= min_confidence))
    if len(hit) == 0:
        return Blocked(False, corridor.length, FREE, 0.0, -1)
    nearest = hit[corridor.arc[hit] == corridor.arc[hit].min()]
    best = int(nearest[np.argmax(confidence[nearest])])
    start = float(corridor.arc[best]) - float(corridor.voxel[best]) / 2
    return Blocked(True, start, int(labels[best]), float(confidence[best]), best)


def labels_at(
    points: np.ndarray,
    semantics: np.ndarray,
    mask_camera: np.ndarray,
    scene_range: Sequence[float],
    voxel_size: float,
) -> np.ndarray:
    """Ground-truth labels (P,) of an Occ3D volume at points, each its voxel's label: a free
    voxel no camera sees, and a point outside the grid, are IGNORE_INDEX (unknown, so never
    blocking); an occupied voxel blocks seen or not, as it does for the vehicle."""
    lo = np.asarray(scene_range[:3], np.float64)
    idx = np.floor((np.asarray(points, np.float64) - lo) / voxel_size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(semantics.shape)), axis=1)
    out = np.full(len(idx), IGNORE_INDEX, np.int64)
    i = tuple(idx[inside].T)
    sem = semantics[i].astype(np.int64)
    out[inside] = np.where(mask_camera[i].astype(bool) | (sem != FREE), sem, IGNORE_INDEX)
    return out


class CorridorScore:
    """How well a model finds the first obstacle along corridors, against the ground truth.

    Per corridor, with a tolerance of one voxel (the larger of the corridor's voxel at the true
    obstacle and the ground truth's own voxel): *found* (blocked within the tolerance of the true
    near face), *early* (blocked before it: a phantom obstacle or a dilated one, the planner
    brakes for nothing), *late* (blocked past it, or free: the planner drives into it), and on
    corridors free in truth, *free* or *phantom*."""

    def __init__(self, grid_voxel: float = 0.4) -> None:
        self.grid_voxel = float(grid_voxel)
        self.rows: list[dict] = []

    def update(self, corridor: Corridor, truth: Blocked, pred: Blocked) -> dict:
        """Score one corridor; returns its row (also kept for the summary)."""
        row: dict = {"truth_arc": round(truth.arc, 3) if truth.blocked else None,
                     "pred_arc": round(pred.arc, 3) if pred.blocked else None,
                     "truth_label": truth.label, "pred_label": pred.label}  # fmt: skip
        if truth.blocked:
            tol = max(self.grid_voxel, float(corridor.voxel[truth.index]))
            err = round(pred.arc - truth.arc, 3) if pred.blocked else None
            row["error"] = err
            row["outcome"] = "found" if err is not None and abs(err) <= tol + 1e-6 else (
                "early" if err is not None and err < 0 else "late")  # fmt: skip
            row["right_class"] = bool(pred.blocked and pred.label == truth.label)
        else:
            row["outcome"] = "phantom" if pred.blocked else "free"
        self.rows.append(row)
        return row

    def summary(self) -> dict:
        """Counts by outcome, the share found, and the error of the blocked ones (m)."""
        outcomes = [r["outcome"] for r in self.rows]
        blocked = [r for r in self.rows if r["truth_arc"] is not None]
        errors = [r["error"] for r in blocked if r["error"] is not None]
        counts = {k: outcomes.count(k) for k in ("found", "early", "late", "free", "phantom")}
        return {
            "corridors": len(self.rows),
            **counts,
            "found_share": counts["found"] / len(blocked) if blocked else None,
            "found_right_class": sum(r["outcome"] == "found" and r["right_class"] for r in blocked),
            "median_error_m": round(float(np.median(errors)), 3) if errors else None,
            "median_abs_error_m": round(float(np.median(np.abs(errors))), 3) if errors else None,
        }
