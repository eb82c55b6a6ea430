"""The ~/query_points request checks, without a node: which points, asked at which stamp.

Pure (message types and numpy, no rclpy graph): `query_points_from_request` makes every check
the service makes before it asks the pipeline, in the service's order, and raises
`QueryError` whose message is the service's answer. The node (`OccupancyNode._answer`)
calls it; the tests call it on generated requests.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .conversions import cloud_to_points, stamp_to_ns
from .transforms import norm_frame

__all__ = ["QueryError", "query_points_from_request", "request_frame"]


class QueryError(ValueError):
    """A query request that cannot be answered; the message is the reason the service gives."""


def request_frame(request: Any, base_frame: str) -> str:
    """The frame a request's points are in: the request header's frame_id, else the points'
    own header frame_id, else base_frame (a leading '/' is ignored)."""
    return norm_frame(request.header.frame_id) or norm_frame(request.points.header.frame_id) or norm_frame(base_frame)


def query_points_from_request(
    request: Any, base_frame: str, max_points: int, any_frame: bool = False
) -> tuple[np.ndarray, int]:
    """(xyz (N, 3) float32, all finite, in the request's frame; stamp in ns) of a QueryPoints
    request; QueryError.

    Without `any_frame` the points must be in base_frame (`request_frame`); with it (the node,
    which looks the frame up in TF) any frame passes here. The point count (width * height)
    is checked against `max_points` before the cloud is read, so an oversized request
    allocates nothing. Stamp 0 asks the newest frame.
    """
    base = norm_frame(base_frame)
    frame = request_frame(request, base)
    if frame != base and not any_frame:
        raise QueryError(
            f"frame_id {frame!r} is not supported: give the points in {base!r} "
            "(or leave frame_id empty); this node does not transform between frames"
        )
    cloud = request.points
    n_claimed = int(cloud.width) * int(cloud.height)
    limit = int(max_points)
    if n_claimed > limit:
        raise QueryError(f"{n_claimed} points requested, service.max_points is {limit}")
    if n_claimed == 0:
        raise QueryError("no query points (empty cloud)")
    try:
        stamp = stamp_to_ns(request.header.stamp)
        xyz = cloud_to_points(cloud)["xyz"]
    except ValueError as exc:
        raise QueryError(f"malformed request: {exc}") from None
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise QueryError(
            f"{int(bad.sum())} query point(s) have NaN/Inf coordinates (first at index {int(np.argmax(bad))})"
        )
    return xyz, stamp
