"""A small transform tree in pure Python: tf2_ros is not on PyPI, and the node needs little of it.

`TransformBuffer` keeps one edge per child frame (parent = header.frame_id, child =
child_frame_id) from geometry_msgs/TransformStamped messages, as /tf_static carries them in
tf2_msgs/TFMessage, and answers `lookup(target, source, stamp_ns)` with the 4x4 float64
transform that maps points in `source` coordinates into `target` coordinates, through the
two frames' common ancestor, as tf2's lookupTransform does. A frame id is compared as tf2
does (a leading '/' ignored); a later transform for the same child replaces the earlier one.

Edges hold their value with `at(stamp_ns)`. Static edges (this module's only kind today)
ignore the stamp. Ego-motion compensation (time-varying `odom -> base_link` from /tf) adds an
edge kind that interpolates its samples in `at`, and asks `lookup` at each image's stamp;
nothing else here changes for that.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from typing import Any

import numpy as np

from osp_model.geometry import rigid_transform

__all__ = ["StaticEdge", "TransformBuffer", "TransformError", "norm_frame", "transform_to_matrix"]

UNIT_TOLERANCE = 1e-3  # allowed | |q| - 1 | of a message's quaternion


class TransformError(ValueError):
    """A transform message that cannot be used; the message says why."""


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


def transform_to_matrix(msg: Any) -> tuple[str, str, np.ndarray]:
    """(parent, child, 4x4 child -> parent) of a geometry_msgs/TransformStamped.

    TransformError for empty or equal frame ids, non-finite numbers or a quaternion that is
    not unit length to 1e-3 (a unit one is used bit for bit, else renormalised).
    """
    parent, child = norm_frame(msg.header.frame_id), norm_frame(msg.child_frame_id)
    where = f"transform {parent!r} -> {child!r}"
    if not parent or not child:
        raise TransformError(f"{where}: header.frame_id and child_frame_id must be set")
    if parent == child:
        raise TransformError(f"{where}: a frame cannot be its own parent")
    tr, rot = msg.transform.translation, msg.transform.rotation
    t = _finite([tr.x, tr.y, tr.z], f"{where}: translation")
    # geometry_msgs quaternions are (x, y, z, w); osp_model.geometry takes (w, x, y, z).
    q = _finite([rot.w, rot.x, rot.y, rot.z], f"{where}: rotation")
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or abs(norm - 1.0) > UNIT_TOLERANCE:
        raise TransformError(f"{where}: rotation is not a unit quaternion (norm {norm:.6g}): {q.tolist()}")
    if abs(norm - 1.0) >= 1e-12:
        q = q / norm
    return parent, child, rigid_transform(q, t)


class StaticEdge:
    """A parent -> child edge that holds at every stamp (/tf_static)."""

    __slots__ = ("parent", "matrix")

    def __init__(self, parent: str, matrix: np.ndarray) -> None:
        self.parent = parent
        self.matrix = matrix

    def at(self, stamp_ns: int | None) -> np.ndarray:
        """child -> parent at `stamp_ns` (any stamp: the edge is static)."""
        return self.matrix


class TransformBuffer:
    """Transform tree of TransformStamped messages; thread-safe; see the module doc."""

    def __init__(self) -> None:
        self._edges: dict[str, StaticEdge] = {}  # child -> edge to its parent
        self._lock = threading.Lock()
        self.version = 0  # changes whenever an edge does: cached lookups are stale then

    def set_transform(self, msg: Any) -> bool:
        """Add one static TransformStamped; True when it changed the tree. TransformError."""
        parent, child, matrix = transform_to_matrix(msg)
        with self._lock:
            old = self._edges.get(child)
            if old is not None and old.parent == parent and np.array_equal(old.matrix, matrix):
                return False
            self._edges[child] = StaticEdge(parent, matrix)
            self.version += 1
            return True

    def add(self, msg: Any) -> int:
        """Add a TFMessage (`.transforms`) or one TransformStamped; returns how many changed.

        A bad transform raises TransformError after the good ones before it were added."""
        items: Iterable[Any] = msg.transforms if hasattr(msg, "transforms") else [msg]
        return sum(self.set_transform(t) for t in items)

    @property
    def frames(self) -> tuple[str, ...]:
        """Every frame that is the child of an edge."""
        with self._lock:
            return tuple(self._edges)

    def _to_root(self, frame: str, stamp_ns: int | None) -> list[tuple[str, np.ndarray]]:
        """[(frame, frame -> that chain's root)] from `frame` up to the root; KeyError on a loop."""
        out = [(frame, np.eye(4))]
        seen = {frame}
        node = frame
        while node in self._edges:
            edge = self._edges[node]
            if edge.parent in seen:
                raise KeyError(f"the transforms above {frame!r} form a loop at {edge.parent!r}")
            seen.add(edge.parent)
            # Each step needs frame -> parent-of-node: the accumulated frame -> node, then node -> parent.
            out.append((edge.parent, edge.at(stamp_ns) @ out[-1][1]))
            node = edge.parent
        return out

    def lookup(self, target: str, source: str, stamp_ns: int | None = None) -> np.ndarray:
        """4x4 float64 transform mapping `source` coordinates into `target` coordinates.

        KeyError naming the frames when the two are not connected (no common ancestor).
        """
        target, source = norm_frame(target), norm_frame(source)
        if target == source:
            return np.eye(4)
        with self._lock:
            up_source = self._to_root(source, stamp_ns)
            up_target = self._to_root(target, stamp_ns)
        at_target = {f: m for f, m in up_target}  # target -> f
        for frame, source_to_frame in up_source:
            if frame in at_target:
                target_to_frame = at_target[frame]
                if frame == target:
                    return source_to_frame
                return _invert(target_to_frame) @ source_to_frame
        known = ", ".join(sorted(self.frames)) or "none"
        raise KeyError(
            f"no transform between {source!r} and {target!r} (from {source!r} the tree reaches "
            f"{up_source[-1][0]!r}, from {target!r} it reaches {up_target[-1][0]!r}; child frames known: {known})"
        )

    def can_transform(self, target: str, source: str, stamp_ns: int | None = None) -> bool:
        """Whether `lookup` would succeed."""
        try:
            self.lookup(target, source, stamp_ns)
        except KeyError:
            return False
        return True


def _invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out
