"""A small transform tree in pure Python: tf2_ros is not on PyPI, and the node needs little of it.

`TransformBuffer` keeps one edge per child frame (parent = header.frame_id, child =
child_frame_id) from geometry_msgs/TransformStamped messages, as /tf_static carries them in
tf2_msgs/TFMessage, and answers `lookup(target, source, stamp_ns)` with the 4x4 float64
transform that maps points in `source` coordinates into `target` coordinates, through the
two frames' common ancestor, as tf2's lookupTransform does. A frame id is compared as tf2
does (a leading '/' ignored); a later transform for the same child replaces the earlier one.

Edges hold their value with `at(stamp_ns)`. A `StaticEdge` (/tf_static) ignores the stamp. A
`DynamicEdge` (/tf, e.g. `odom -> base_link`) keeps time-stamped samples and interpolates
between the two around the stamp (translation linearly, rotation by slerp); a stamp outside
its samples is extrapolated from the nearest two only up to `extrapolation_ns`, else the
lookup raises `ExtrapolationError` (a KeyError). A stamp of None asks the newest sample.
Samples older than the newest by more than `cache_s` are forgotten (tf2's cache: 10 s); one
older than the newest by more than `jump_s` means the clock jumped back (a bag loop, a
simulator reset): the edge starts over with it, so no lookup mixes two timelines.

`lookup` multiplies only the edges below the two frames' first common ancestor, so a camera's
static extrinsics stay bit for bit the same whatever moves above base_link.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Iterable
from typing import Any

import numpy as np

from osp_model.geometry import rigid_transform

__all__ = [
    "DynamicEdge",
    "ExtrapolationError",
    "StaticEdge",
    "TransformBuffer",
    "TransformError",
    "norm_frame",
    "pose_arrays",
    "transform_points",
    "slerp",
    "stamp_ns_of",
    "transform_to_matrix",
]

UNIT_TOLERANCE = 1e-3  # allowed | |q| - 1 | of a message's quaternion
CACHE_S = 10.0  # seconds of samples a dynamic edge keeps (tf2's default cache)


class TransformError(ValueError):
    """A transform message that cannot be used; the message says why."""


class ExtrapolationError(KeyError):
    """A lookup at a stamp a time-varying edge cannot answer (outside its samples)."""


def norm_frame(frame: Any) -> str:
    """A frame id as tf2 compares it: blanks and a leading '/' (ROS 1 style) dropped."""
    return str(frame).strip().lstrip("/")


def _finite(values: list[Any], where: str) -> np.ndarray:
    try:
        arr = np.array([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError):
        raise TransformError(f"{where} must be numbers, got {values!r}") from None
    if not np.all(np.isfinite(arr)):
        raise TransformError(f"{where} has non-finite values: {arr.tolist()}")
    return arr


def stamp_ns_of(stamp: Any, where: str = "stamp") -> int:
    """Nanoseconds of a builtin_interfaces/Time (sec, nanosec); TransformError when invalid."""
    try:
        sec, nsec = int(stamp.sec), int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError):
        raise TransformError(f"{where} must have integer sec and nanosec, got {stamp!r}") from None
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise TransformError(f"{where} must have sec >= 0 and nanosec in [0, 1e9), got {sec}, {nsec}")
    return sec * 1_000_000_000 + nsec


def pose_arrays(translation: Any, rotation: Any, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(q (w, x, y, z), t) of geometry_msgs Vector3/Point and Quaternion fields; TransformError
    for non-finite numbers or a quaternion not unit length to 1e-3 (renormalised, a unit one
    kept bit for bit)."""
    t = _finite([translation.x, translation.y, translation.z], f"{where}: translation")
    # geometry_msgs quaternions are (x, y, z, w); osp_model.geometry takes (w, x, y, z).
    q = _finite([rotation.w, rotation.x, rotation.y, rotation.z], f"{where}: rotation")
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or abs(norm - 1.0) > UNIT_TOLERANCE:
        raise TransformError(f"{where}: rotation is not a unit quaternion (norm {norm:.6g}): {q.tolist()}")
    if abs(norm - 1.0) >= 1e-12:
        q = q / norm
    return q, t


def _frames_of(msg: Any) -> tuple[str, str, str]:
    parent, child = norm_frame(msg.header.frame_id), norm_frame(msg.child_frame_id)
    where = f"transform {parent!r} -> {child!r}"
    if not parent or not child:
        raise TransformError(f"{where}: header.frame_id and child_frame_id must be set")
    if parent == child:
        raise TransformError(f"{where}: a frame cannot be its own parent")
    return parent, child, where


def transform_to_matrix(msg: Any) -> tuple[str, str, np.ndarray]:
    """(parent, child, 4x4 child -> parent) of a geometry_msgs/TransformStamped.

    TransformError for empty or equal frame ids, non-finite numbers or a quaternion that is
    not unit length to 1e-3 (a unit one is used bit for bit, else renormalised).
    """
    parent, child, where = _frames_of(msg)
    q, t = pose_arrays(msg.transform.translation, msg.transform.rotation, where)
    return parent, child, rigid_transform(q, t)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """The rotation a fraction u of the way from q0 to q1 (w, x, y, z) along the shorter arc;
    u outside [0, 1] continues the same rotation (extrapolation at a constant rate)."""
    rel = _qmul(np.array([q0[0], -q0[1], -q0[2], -q0[3]]), q1)  # q0^-1 q1
    if rel[0] < 0:  # q and -q are one rotation: take the short way
        rel = -rel
    sin_half = float(np.linalg.norm(rel[1:]))
    half = math.atan2(sin_half, float(rel[0]))
    if sin_half < 1e-12:
        return np.asarray(q0, np.float64)
    axis = rel[1:] / sin_half
    step = np.concatenate([[math.cos(u * half)], math.sin(u * half) * axis])
    out = _qmul(np.asarray(q0, np.float64), step)
    return out / np.linalg.norm(out)


class StaticEdge:
    """A parent -> child edge that holds at every stamp (/tf_static)."""

    __slots__ = ("parent", "matrix")

    def __init__(self, parent: str, matrix: np.ndarray) -> None:
        self.parent = parent
        self.matrix = matrix

    def at(self, stamp_ns: int | None, extrapolation_ns: int = 0, max_gap_ns: int | None = None) -> np.ndarray:
        """child -> parent at `stamp_ns` (any stamp: the edge is static)."""
        return self.matrix


class DynamicEdge:
    """A parent -> child edge from time-stamped samples (/tf), interpolated (module doc)."""

    def __init__(self, parent: str, cache_s: float | None = CACHE_S, jump_s: float | None = None) -> None:
        self.parent = parent
        self.cache_ns = None if cache_s is None else int(round(cache_s * 1e9))
        self.jump_ns = None if jump_s is None else int(round(jump_s * 1e9))
        self._stamps: list[int] = []
        self._poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (q, t, matrix) per stamp

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def span(self) -> tuple[int, int] | None:
        """(oldest, newest) sample stamp, or None without samples."""
        return (self._stamps[0], self._stamps[-1]) if self._stamps else None

    def add(self, stamp_ns: int, q: np.ndarray, t: np.ndarray) -> bool:
        """Add a sample (q (w, x, y, z), t: child -> parent); True when it changed the edge."""
        stamp_ns = int(stamp_ns)
        if self._stamps and self.jump_ns is not None and stamp_ns < self._stamps[-1] - self.jump_ns:
            self._stamps, self._poses = [], []  # the clock jumped back: a new timeline
        q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
        i = bisect.bisect_left(self._stamps, stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == stamp_ns:
            old = self._poses[i]
            if np.array_equal(old[0], q) and np.array_equal(old[1], t):
                return False
            self._poses[i] = (q, t, rigid_transform(q, t))
        else:
            self._stamps.insert(i, stamp_ns)
            self._poses.insert(i, (q, t, rigid_transform(q, t)))
        if self.cache_ns is not None:
            cut = bisect.bisect_left(self._stamps, self._stamps[-1] - self.cache_ns)
            del self._stamps[:cut], self._poses[:cut]
        return True

    def at(self, stamp_ns: int | None, extrapolation_ns: int = 0, max_gap_ns: int | None = None) -> np.ndarray:
        """child -> parent at `stamp_ns` (None: the newest sample); ExtrapolationError.

        Between two samples at most `max_gap_ns` apart (None: any) it interpolates; past an
        end, or in a wider gap, it extrapolates from the nearer side's two samples when the
        nearest sample is at most `extrapolation_ns` away."""
        n = len(self._stamps)
        if n == 0:
            raise ExtrapolationError(f"the transform {self.parent!r} -> child has no samples")
        if stamp_ns is None:
            return self._poses[-1][2]
        stamps = self._stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < n and stamps[i] == stamp_ns:
            return self._poses[i][2]
        inside = 0 < i < n
        if inside and (max_gap_ns is None or stamps[i] - stamps[i - 1] <= max_gap_ns):
            return self._between(i - 1, i, stamp_ns)
        after = i == n or (inside and stamp_ns - stamps[i - 1] <= stamps[i] - stamp_ns)
        k = i - 1 if after else i  # the nearest sample, on the side extrapolated from
        dist = abs(stamp_ns - stamps[k])
        if dist > extrapolation_ns:
            if inside:
                where = f"from the nearest sample (a gap of {(stamps[i] - stamps[i - 1]) / 1e9:.3f} s in the samples)"
            else:
                where = "after the newest sample" if after else "before the oldest sample"
            raise ExtrapolationError(
                f"stamp {stamp_ns / 1e9:.6f} s is {dist / 1e9:.3f} s {where} of the transform from "
                f"{self.parent!r} ({n} samples, {stamps[0] / 1e9:.6f} .. {stamps[-1] / 1e9:.6f} s)"
            )
        pair = (k - 1, k) if after else (k, k + 1)
        if pair[0] < 0 or pair[1] >= n:
            return self._poses[k][2]
        return self._between(*pair, stamp_ns)

    def _between(self, i: int, j: int, stamp_ns: int) -> np.ndarray:
        s0, s1 = self._stamps[i], self._stamps[j]
        u = (stamp_ns - s0) / (s1 - s0)
        (q0, t0, _), (q1, t1, _) = self._poses[i], self._poses[j]
        return rigid_transform(slerp(q0, q1, u), t0 + u * (t1 - t0))


class TransformBuffer:
    """Transform tree of TransformStamped messages; thread-safe; see the module doc.

    `cache_s` and `jump_s` are the dynamic edges' (None: keep every sample / never reset)."""

    def __init__(self, cache_s: float | None = CACHE_S, jump_s: float | None = None) -> None:
        self._edges: dict[str, StaticEdge | DynamicEdge] = {}  # child -> edge to its parent
        self._lock = threading.Lock()
        self.cache_s, self.jump_s = cache_s, jump_s
        self.version = 0  # changes whenever an edge does: cached lookups are stale then

    def set_transform(self, msg: Any, static: bool = True) -> bool:
        """Add one TransformStamped, static (/tf_static) or a sample of a dynamic edge (/tf,
        at its header stamp); True when it changed the tree. TransformError."""
        if static:
            parent, child, matrix = transform_to_matrix(msg)
            with self._lock:
                old = self._edges.get(child)
                if isinstance(old, StaticEdge) and old.parent == parent and np.array_equal(old.matrix, matrix):
                    return False
                self._edges[child] = StaticEdge(parent, matrix)
                self.version += 1
                return True
        parent, child, where = _frames_of(msg)
        q, t = pose_arrays(msg.transform.translation, msg.transform.rotation, where)
        stamp = stamp_ns_of(msg.header.stamp, f"{where}: header.stamp")
        with self._lock:
            edge = self._edges.get(child)
            if not isinstance(edge, DynamicEdge) or edge.parent != parent:
                edge = self._edges[child] = DynamicEdge(parent, self.cache_s, self.jump_s)
            changed = edge.add(stamp, q, t)
            self.version += changed
            return changed

    def add(self, msg: Any, static: bool = True) -> int:
        """Add a TFMessage (`.transforms`) or one TransformStamped; returns how many changed.

        A bad transform raises TransformError after the good ones before it were added."""
        items: Iterable[Any] = msg.transforms if hasattr(msg, "transforms") else [msg]
        return sum(self.set_transform(t, static) for t in items)

    def clear_dynamic(self) -> None:
        """Forget every dynamic edge (a new timeline); static ones stay."""
        with self._lock:
            self._edges = {c: e for c, e in self._edges.items() if isinstance(e, StaticEdge)}
            self.version += 1

    def span(self, target: str, source: str) -> tuple[int, int] | None:
        """(oldest, newest) stamp every dynamic edge between the two frames has samples in, or
        None when none of them has a sample (or the frames are not connected)."""
        target, source = norm_frame(target), norm_frame(source)
        with self._lock:
            try:
                chain = self._path(target, source)
            except KeyError:
                return None
            spans = [e.span for e in (self._edges[f] for f in chain) if isinstance(e, DynamicEdge)]
        if not spans or any(s is None for s in spans):
            return None
        return max(s[0] for s in spans), min(s[1] for s in spans)

    @property
    def frames(self) -> tuple[str, ...]:
        """Every frame that is the child of an edge."""
        with self._lock:
            return tuple(self._edges)

    def _ancestors(self, frame: str) -> list[str]:
        """`frame`, its parent, ... up to the root; KeyError on a loop."""
        out = [frame]
        seen = {frame}
        while out[-1] in self._edges:
            parent = self._edges[out[-1]].parent
            if parent in seen:
                raise KeyError(f"the transforms above {frame!r} form a loop at {parent!r}")
            seen.add(parent)
            out.append(parent)
        return out

    def _common(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """(source's frames up to the first common ancestor, target's likewise); KeyError."""
        up_source, up_target = self._ancestors(source), self._ancestors(target)
        at_target = {f: i for i, f in enumerate(up_target)}
        for i, frame in enumerate(up_source):
            if frame in at_target:
                return up_source[: i + 1], up_target[: at_target[frame] + 1]
        known = ", ".join(sorted(self._edges)) or "none"
        raise KeyError(
            f"no transform between {source!r} and {target!r} (from {source!r} the tree reaches "
            f"{up_source[-1]!r}, from {target!r} it reaches {up_target[-1]!r}; child frames known: {known})"
        )

    def _path(self, target: str, source: str) -> list[str]:
        """The child frames of every edge between the two frames."""
        s, t = self._common(target, source)
        return s[:-1] + t[:-1]

    def _product(
        self, chain: list[str], stamp_ns: int | None, extrapolation_ns: int, max_gap_ns: int | None
    ) -> np.ndarray:
        """chain[0] -> chain[-1] through the edges in between."""
        out = np.eye(4)
        for node in chain[:-1]:
            out = self._edges[node].at(stamp_ns, extrapolation_ns, max_gap_ns) @ out
        return out

    def lookup(
        self,
        target: str,
        source: str,
        stamp_ns: int | None = None,
        extrapolation_ns: int = 0,
        max_gap_ns: int | None = None,
    ) -> np.ndarray:
        """4x4 float64 transform mapping `source` coordinates into `target` coordinates at
        `stamp_ns` (static edges ignore it; dynamic ones interpolate, None: their newest sample;
        `extrapolation_ns` and `max_gap_ns` as in DynamicEdge.at).

        KeyError naming the frames when the two are not connected (no common ancestor);
        ExtrapolationError (a KeyError) when a dynamic edge has no samples around the stamp.
        """
        target, source = norm_frame(target), norm_frame(source)
        if target == source:
            return np.eye(4)
        with self._lock:
            up_source, up_target = self._common(target, source)
            source_to_common = self._product(up_source, stamp_ns, extrapolation_ns, max_gap_ns)
            if up_target[-1] == target:
                return source_to_common
            target_to_common = self._product(up_target, stamp_ns, extrapolation_ns, max_gap_ns)
        return _invert(target_to_common) @ source_to_common

    def can_transform(self, target: str, source: str, stamp_ns: int | None = None, extrapolation_ns: int = 0) -> bool:
        """Whether `lookup` would succeed."""
        try:
            self.lookup(target, source, stamp_ns, extrapolation_ns)
        except KeyError:
            return False
        return True


def transform_points(xyz: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points mapped by a 4x4 transform (computed in float64)."""
    m = np.asarray(matrix, np.float64)
    return (np.asarray(xyz, np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def _invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out
