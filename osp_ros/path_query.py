"""The ~/query_path service without a node: request checks, the corridor's answer, the reply.

A planner sends a `nav_msgs/Path`; the answer is the corridor along it (osp_model/corridor.py)
decoded on one cached frame, and the first station where it is blocked. Pure functions over
message objects, numpy and the pipeline, so that the tests drive them without a ROS graph:
`path_request` makes every check before any work (raising `QueryError` with the service's
message), `answer_path` decodes, `fill_path_response` writes the reply in the path's frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from osp_model.corridor import DEFAULT_STEPS, Blocked, Corridor, corridor_points, first_blocked, without_footprint

from .conversions import ns_to_stamp, stamp_to_ns
from .query import QueryError
from .transforms import norm_frame

__all__ = [
    "PathDefaults",
    "PathRequest",
    "PathAnswer",
    "path_defaults",
    "voxel_steps",
    "footprint_box",
    "path_positions",
    "path_request",
    "query_path_request",
    "answer_path",
    "fill_path_response",
]


@dataclass(frozen=True)
class PathDefaults:
    """What a request's zero fields stand for, and the limits (the node's path.* parameters)."""

    half_width: float = 1.2
    z_min: float = 0.2  # above a ground at z 0 in base_frame (REP 105's base_link on the ground)
    z_max: float = 2.2
    max_length: float = 60.0
    min_confidence: float = 0.5
    max_points: int = 200_000  # corridor points per request
    max_poses: int = 10_000
    steps: tuple[tuple[float, float], ...] = DEFAULT_STEPS
    footprint: tuple[float, float, float, float] | None = None  # the vehicle's outline in base_frame


def voxel_steps(flat: Any) -> tuple[tuple[float, float], ...]:
    """corridor steps ((up to m, voxel m), ...) of the path.voxels parameter [voxel, up to,
    voxel, up to, ..., voxel beyond]; ValueError with the reason."""
    try:
        v = [float(x) for x in flat]
    except (TypeError, ValueError):
        raise ValueError(f"path.voxels must be a list of numbers, got {flat!r}") from None
    if len(v) % 2 == 0:
        raise ValueError(
            f"path.voxels must be [voxel, up to m, ..., voxel beyond] (an odd count), got {len(v)} numbers"
        )
    voxels, ups = v[0::2], v[1::2]
    if not all(np.isfinite(x) and 0.01 <= x <= 100.0 for x in voxels):
        raise ValueError(f"path.voxels: each voxel must be in [0.01, 100] m, got {voxels}")
    if not all(np.isfinite(u) and u > 0 for u in ups) or any(b <= a for a, b in zip(ups, ups[1:], strict=False)):
        raise ValueError(f"path.voxels: the distances must be finite, > 0 and increasing, got {ups}")
    return tuple(zip([*ups, float("inf")], voxels, strict=True))


def footprint_box(flat: Any) -> tuple[float, float, float, float] | None:
    """The path.footprint parameter [x_min, y_min, x_max, y_max] (m, base_frame) as a box, None
    for all zeros (no footprint); ValueError with the reason."""
    try:
        v = [float(x) for x in flat]
    except (TypeError, ValueError):
        raise ValueError(f"path.footprint must be a list of numbers, got {flat!r}") from None
    if len(v) != 4:
        raise ValueError(f"path.footprint must be [x_min, y_min, x_max, y_max] (4 numbers), got {len(v)}")
    if all(x == 0.0 for x in v):
        return None
    if not all(np.isfinite(x) and abs(x) <= 100.0 for x in v) or not (v[2] > v[0] and v[3] > v[1]):
        raise ValueError(f"path.footprint must be finite, within 100 m, with x_max > x_min and y_max > y_min, got {v}")
    return (v[0], v[1], v[2], v[3])


def path_defaults(values: Any) -> PathDefaults:
    """The node's path.* parameter values (osp_ros/params.py) as PathDefaults."""
    return PathDefaults(
        half_width=float(values["path.half_width"]),
        z_min=float(values["path.z_min"]),
        z_max=float(values["path.z_max"]),
        max_length=float(values["path.max_length"]),
        min_confidence=float(values["path.min_confidence"]),
        max_points=int(values["path.max_points"]),
        max_poses=int(values["path.max_poses"]),
        steps=voxel_steps(values["path.voxels"]),
        footprint=footprint_box(values["path.footprint"]),
    )


@dataclass(frozen=True)
class PathRequest:
    """A checked request: the path's frame ('' none given), stamp (0: newest frame), positions
    (N, 3) float64 in that frame, and the corridor's shape."""

    frame: str
    stamp_ns: int
    positions: np.ndarray
    half_width: float
    z_band: tuple[float, float]
    max_length: float
    min_confidence: float


@dataclass(frozen=True)
class PathAnswer:
    """The corridor (in base_frame), its decoded labels and confidence, and the first block."""

    corridor: Corridor
    labels: np.ndarray
    confidence: np.ndarray
    frame_stamp_ns: int
    blocked: Blocked
    unseen: int


def _field(value: float, default: float, name: str, positive: bool = True) -> float:
    v = float(value)
    if not np.isfinite(v):
        raise QueryError(f"{name} is {v}: give a finite number (0 for the default)")
    if v == 0.0:
        return float(default)
    if positive and v < 0:
        raise QueryError(f"{name} must be > 0 (0 for the default {default:g}), got {v:g}")
    return v


def path_positions(path: Any, max_poses: int) -> tuple[str, np.ndarray]:
    """(frame '' when none, positions (N, 3) float64) of a nav_msgs/Path, checked: at least two
    and at most `max_poses` poses, finite, one frame; QueryError with the reason."""
    n = len(path.poses)
    if n > max_poses:
        raise QueryError(f"{n} poses in the path, path.max_poses is {max_poses}")
    if n < 2:
        raise QueryError(f"the path has {n} pose(s): a corridor needs at least two")
    xyz = np.array([(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in path.poses], np.float64)
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise QueryError(f"{int(bad.sum())} path pose(s) have NaN/Inf positions (first at index {int(np.argmax(bad))})")
    frames = {norm_frame(p.header.frame_id) for p in path.poses} - {""}
    frame = norm_frame(path.header.frame_id)
    if frames - {frame}:
        raise QueryError(f"the poses name frames {sorted(frames)} but the path {frame!r}: give one frame")
    return frame, xyz


def path_request(request: Any, defaults: PathDefaults) -> PathRequest:
    """Check a QueryPath request (size, finiteness, corridor shape) before any work; QueryError."""
    path = request.path
    frame, xyz = path_positions(path, defaults.max_poses)
    half = _field(request.half_width, defaults.half_width, "half_width")
    zlo = _field(request.z_min, defaults.z_min, "z_min", positive=False)
    zhi = _field(request.z_max, defaults.z_max, "z_max", positive=False)
    if not zhi > zlo:
        raise QueryError(f"z_max ({zhi:g}) must be above z_min ({zlo:g})")
    length = _field(request.max_length, defaults.max_length, "max_length")
    # The parameters' own ranges (osp_ros/params.py): a corridor wider or taller is no corridor.
    for name, value, lo, hi in (("half_width", half, 0.05, 50.0), ("z_min", zlo, -100.0, 100.0),
                                ("z_max", zhi, -100.0, 100.0), ("max_length", length, 0.1, 10_000.0)):  # fmt: skip
        if not lo <= value <= hi:
            raise QueryError(f"{name} {value:g} is outside [{lo:g}, {hi:g}]")
    conf = _field(request.min_confidence, defaults.min_confidence, "min_confidence")
    if conf > 1.0:
        raise QueryError(f"min_confidence is a probability in (0, 1], got {conf:g}")
    try:
        stamp = stamp_to_ns(path.header.stamp)
    except ValueError as exc:
        raise QueryError(f"malformed request: {exc}") from None
    return PathRequest(frame, stamp, xyz, half, (zlo, zhi), length, conf)


def query_path_request(xy: Sequence[tuple[float, float]], half_width: float = 0.0, frame_id: str = "base_link") -> Any:
    """A QueryPath request for the path through `xy` (m) in `frame_id` (half_width 0: the
    node's path.half_width), as a planner would send it."""
    from geometry_msgs.msg import PoseStamped

    from osp_interfaces.srv import QueryPath

    req = QueryPath.Request()
    req.path.header.frame_id = frame_id
    for x, y in xy:
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y = float(x), float(y)
        req.path.poses.append(p)
    req.half_width = float(half_width)
    return req


def answer_path(
    pipeline: Any, req: PathRequest, to_base: np.ndarray, defaults: PathDefaults, tolerance_ns: int | None = None
) -> PathAnswer:
    """Decode the corridor of a checked request on a cached frame. `to_base` (4, 4) moves the
    path's frame to base_frame (at the request's stamp). QueryError for a corridor over
    `max_points` or a path with no length; the pipeline's own errors (no frame yet, no frame
    near the stamp) propagate as they are."""
    base = req.positions @ to_base[:3, :3].T + to_base[:3, 3]
    try:
        corridor = corridor_points(
            base[:, :2], req.half_width, req.z_band, req.max_length, defaults.steps, max_points=defaults.max_points
        )
        corridor = without_footprint(corridor, defaults.footprint)
    except ValueError as exc:
        raise QueryError(str(exc).replace("the limit of", "path.max_points,")) from None
    res = pipeline.query(corridor.points, req.stamp_ns, tolerance_ns=tolerance_ns)
    blocked = first_blocked(corridor, res.labels, res.confidence, req.min_confidence)
    return PathAnswer(corridor, res.labels, res.confidence, res.frame_stamp_ns, blocked, int((~res.observed).sum()))


def fill_path_response(response: Any, answer: PathAnswer, from_base: np.ndarray, frame_id: str) -> str:
    """Write a QueryPath response (points moved by `from_base`, base_frame -> the path's frame);
    returns the status message."""
    from geometry_msgs.msg import Point
    from sensor_msgs.msg import PointField
    from std_msgs.msg import Header

    from .conversions import points_to_cloud

    c, b = answer.corridor, answer.blocked
    xyz = c.points.astype(np.float64) @ from_base[:3, :3].T + from_base[:3, 3]
    stamp = ns_to_stamp(answer.frame_stamp_ns)
    response.frame_stamp = stamp
    response.blocked, response.distance, response.length = b.blocked, b.arc, c.length
    response.label, response.confidence = int(b.label), float(b.confidence)
    response.point = Point(**dict(zip("xyz", map(float, xyz[b.index]), strict=True))) if b.blocked else Point()
    cloud = points_to_cloud(
        xyz, Header(stamp=stamp, frame_id=frame_id), label=answer.labels, confidence=answer.confidence
    )
    _append_float_field(cloud, "arc", c.arc, PointField)
    response.cloud = cloud
    where = f"blocked at {b.arc:.2f} m" if b.blocked else f"free for {c.length:.2f} m"
    msg = f"{len(xyz)} corridor points from frame {answer.frame_stamp_ns / 1e9:.9f} s: {where}"
    return msg + (f"; {answer.unseen} seen by no camera (label 255)" if answer.unseen else "")


def _append_float_field(cloud: Any, name: str, values: np.ndarray, point_field: Any) -> None:
    """Add a FLOAT32 field at the end of each point of an unorganised cloud."""
    n, step = cloud.width, cloud.point_step
    old = np.frombuffer(bytes(cloud.data), np.uint8).reshape(n, step)
    new = np.empty((n, step + 4), np.uint8)
    new[:, :step] = old
    new[:, step:] = np.asarray(values, "<f4").reshape(n, 1).view(np.uint8)
    cloud.fields = list(cloud.fields) + [point_field(name=name, offset=step, datatype=point_field.FLOAT32, count=1)]
    cloud.point_step, cloud.row_step = step + 4, (step + 4) * n
    cloud.data = new.tobytes()
