"""PoIs that follow the planner's path (`pois.mode path`), without a node.

The node (and osp replay) keeps the newest `~/input/path` (nav_msgs/Path) as a `PathInput` (or
the reason it cannot be used), and before each set asks `corridor_for_set` for that set's PoIs: the path
moved to base_frame at the set's anchor stamp, then the corridor along it
(osp_model/corridor.py) at the path.* shape. A path that is empty, stale, in a frame TF cannot
reach, or whose corridor is over `pois.max_points` gives no corridor but the reason; the node
then keeps its previous corridor (and says why in the log and diagnostics): `PathFollower`
holds both and is what the node and replay share.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from osp_model.corridor import Corridor, corridor_points, without_footprint

from .conversions import stamp_to_ns
from .path_query import PathDefaults, path_positions
from .query import QueryError

__all__ = ["PathFollower", "PathInput", "corridor_for_set", "path_input"]


@dataclass(frozen=True)
class PathInput:
    """The newest path message: its frame ('' = base_frame), stamp (its arrival on the node's
    clock when the header's is 0), and positions (N, 3) float64; or `error` when it cannot be
    used (then the other fields are empty)."""

    frame: str = ""
    stamp_ns: int = 0
    positions: np.ndarray | None = None
    error: str = ""
    poses: int = 0


def path_input(msg: Any, received_ns: int, max_poses: int) -> PathInput:
    """A PathInput of a nav_msgs/Path message received at `received_ns` (the node's clock)."""
    n = len(msg.poses)
    try:
        frame, xyz = path_positions(msg, max_poses)
        stamp = stamp_to_ns(msg.header.stamp)
    except (QueryError, ValueError) as exc:
        return PathInput(error=str(exc), poses=n)
    return PathInput(frame, stamp if stamp > 0 else int(received_ns), xyz, poses=n)


def corridor_for_set(
    newest: PathInput | None,
    anchor_ns: int,
    to_base: Callable[[str, int], np.ndarray],
    shape: PathDefaults,
    max_age_s: float,
    max_points: int,
) -> tuple[Corridor | None, str]:
    """(the corridor in base_frame, '') for a set at `anchor_ns`, or (None, why not).

    `to_base(frame, stamp_ns)` gives the 4x4 frame -> base_frame (KeyError with the reason when
    TF cannot); `shape` carries half-width, band, length and voxel steps; `max_age_s` 0 takes
    a path of any age.
    """
    if newest is None:
        return None, "no path received on ~/input/path yet"
    if newest.error:
        return None, f"the newest path ({newest.poses} poses) is unusable: {newest.error}"
    age = (anchor_ns - newest.stamp_ns) / 1e9
    if max_age_s > 0 and age > max_age_s:
        return None, f"the newest path is stale: {age:.2f} s older than the set, path.max_age {max_age_s:g} s"
    try:
        matrix = np.eye(4) if newest.frame == "" else np.asarray(to_base(newest.frame, anchor_ns), np.float64)
    except KeyError as exc:
        why = exc.args[0] if exc.args else exc
        return None, f"the path's frame {newest.frame!r} is unreachable at {anchor_ns / 1e9:.3f} s: {why}"
    base = newest.positions @ matrix[:3, :3].T + matrix[:3, 3]
    try:
        corridor = corridor_points(
            base[:, :2], shape.half_width, (shape.z_min, shape.z_max), shape.max_length, shape.steps, max_points
        )
        corridor = without_footprint(corridor, shape.footprint)
    except ValueError as exc:
        return None, str(exc).replace("the limit of", "pois.max_points")
    return corridor, ""


class PathFollower:
    """The newest path and the corridor in use, for one stream of sets (not thread-safe: the
    node holds its lock around each call). The path.* values come with each call: the node's
    may change between sets."""

    def __init__(self) -> None:
        self.newest: PathInput | None = None
        self.corridor: np.ndarray | None = None  # base_frame points, the same array while unchanged

    def add(self, msg: Any, received_ns: int, max_poses: int) -> None:
        """A path message received at `received_ns` (checked now; moved to base_frame per set)."""
        self.newest = path_input(msg, received_ns, max_poses)

    def points(
        self,
        anchor_ns: int,
        to_base: Callable[[str, int], np.ndarray],
        shape: PathDefaults,
        max_age_s: float,
        max_points: int,
    ) -> tuple[np.ndarray | None, str]:
        """(PoIs, why) of a set at `anchor_ns` (arguments as `corridor_for_set`): the newest
        path's corridor and ''; when it cannot be used, the previous corridor (None before the
        first) and the reason."""
        corridor, why = corridor_for_set(self.newest, anchor_ns, to_base, shape, max_age_s, max_points)
        if corridor is not None and (self.corridor is None or not np.array_equal(corridor.points, self.corridor)):
            self.corridor = corridor.points  # a new array only when it moved: masks and plans are kept by identity
        return self.corridor, why
