"""Ego motion between a set's exposures: every camera expressed at the anchor image's stamp.

Pure Python (no rclpy): the node feeds it /tf and nav_msgs/Odometry messages, replay the
same messages from a bag, and the pipeline asks it once per frame set.

The cameras of a rig fire one after another (nuScenes: CAM_FRONT first, CAM_FRONT_LEFT about
42 ms later), and a moving ego has moved on in between: at 15 m/s, 0.6 m. The model is trained
with each camera at its own exposure expressed in the ego frame of the keyframe instant (the
official `sensor2lidar` recipe, osp_model/data/occ3d.py), so the node gives it the same. For
camera c with image stamp t_c in a set whose anchor image has stamp t_a,

    cam2anchor_c = inv(P(t_a)) @ P(t_c) @ cam2base_c      (`Compensation.apply`)

where P(t) maps base_frame coordinates at time t into a fixed frame (odom) and cam2base_c is
the camera's calibrated extrinsic (/tf_static or the YAML). The PoIs and the published cloud
are in base_frame at t_a; the anchor camera itself is left exactly as calibrated.

Sources, in this order of preference (`ego_motion.source: auto`; tf, odometry or none force
one):

    tf        P(t) = the TF lookup fixed_frame <- base_frame at t, in a transforms.TransformBuffer
              fed with /tf (time-stamped samples, interpolated) and /tf_static (frames between).
    odometry  nav_msgs/Odometry: the pose of child_frame_id in header.frame_id at header.stamp,
              interpolated between messages the same way (translation linear, rotation slerp).
              A child_frame_id other than base_frame is moved onto base_frame through the
              static transform between them (/tf_static), when there is one.
    none      no compensation: every camera at its calibrated extrinsic.

A source answers a stamp when its nearest sample is at most `max_extrapolation` away: it
interpolates between the two samples around the stamp when they are at most twice that
apart, else (past its newest or oldest sample, or in a wider gap) it extrapolates at the
rate of the nearer side's two samples. A set is answered by the first source that answers
all its stamps (the anchor's and every camera's); when none does, the set runs uncompensated
and the Compensation's `reason` says why (stale, missing, before the first sample): the node
logs that as a WARN and shows it in diagnostics. With no source at all (auto, nothing ever
received) the node runs as before and says so once. A max_extrapolation of 0 is tf2's rule:
no extrapolation, interpolation across any gap. No set waits for motion longer than the
bounded `wait_for` the node calls before it runs a set.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .transforms import (
    DynamicEdge,
    TransformBuffer,
    TransformError,
    norm_frame,
    pose_arrays,
    stamp_ns_of,
)

__all__ = [
    "MODES",
    "NO_COMPENSATION",
    "Compensation",
    "EgoMotion",
    "MotionUnavailable",
    "OdometryMotion",
    "TfMotion",
    "invert",
    "max_gap",
]

MODES = ("auto", "tf", "odometry", "none")
WALL_CAP_S = 1.0  # the longest wall time a wait on the node's clock may take (a paused bag)
CLOCK_POLL_S = 0.005  # how often such a wait looks at the clock (it may run faster than the wall)


class MotionUnavailable(LookupError):
    """A source cannot give the ego's pose at a stamp; the message says why."""


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def max_gap(extrapolation_ns: int) -> int | None:
    """The widest gap between two samples still interpolated across: twice the extrapolation
    limit (0: no limit on either side, tf2's rule)."""
    return 2 * extrapolation_ns if extrapolation_ns > 0 else None


@dataclass(frozen=True)
class Compensation:
    """How one frame set's cameras are moved to the anchor stamp."""

    source: str  # "tf", "odometry" or "none"
    label: str  # e.g. "tf odom -> base_link", "odometry /odom", "none"
    motions: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera -> base at t_c -> base at t_a
    reason: str = ""  # why none although a source was asked for or has data ('' = nothing wrong)

    def apply(self, camera: str, cam2base: np.ndarray) -> np.ndarray:
        """The camera's extrinsic at the anchor stamp (cam2base itself without a motion)."""
        m = self.motions.get(camera)
        return cam2base if m is None else m @ cam2base


NO_COMPENSATION = Compensation("none", "none")


class TfMotion:
    """Ego poses from TF: `fixed_frame` <- `base_frame` looked up at each stamp."""

    name = "tf"

    def __init__(self, buffer: TransformBuffer, fixed_frame: str, base_frame: str) -> None:
        self.buffer = buffer
        self.fixed_frame, self.base_frame = norm_frame(fixed_frame), norm_frame(base_frame)
        self.label = f"tf {self.fixed_frame} -> {self.base_frame}"

    def add(self, msg: Any) -> int:
        """A /tf TFMessage (or TransformStamped): samples of dynamic edges. TransformError."""
        return self.buffer.add(msg, static=False)

    def has_data(self) -> bool:
        return self.buffer.span(self.fixed_frame, self.base_frame) is not None

    def missing(self) -> str:
        return f"no /tf between {self.fixed_frame!r} and {self.base_frame!r}"

    def covers(self, stamp_ns: int) -> bool:
        span = self.buffer.span(self.fixed_frame, self.base_frame)
        return span is not None and span[0] <= stamp_ns <= span[1]

    def pose(self, stamp_ns: int, extrapolation_ns: int) -> np.ndarray:
        try:
            return self.buffer.lookup(
                self.fixed_frame, self.base_frame, stamp_ns, extrapolation_ns, max_gap(extrapolation_ns)
            )
        except KeyError as exc:
            raise MotionUnavailable(str(exc.args[0]) if exc.args else str(exc)) from None


class OdometryMotion:
    """Ego poses from nav_msgs/Odometry messages, interpolated between them."""

    name = "odometry"

    def __init__(
        self,
        topic: str,
        base_frame: str,
        static_lookup: Callable[[str, str], np.ndarray] | None = None,
        cache_s: float | None = 10.0,
        jump_s: float | None = None,
    ) -> None:
        self.topic = topic
        self.base_frame = norm_frame(base_frame)
        self.label = f"odometry {topic}"
        self._static_lookup = static_lookup  # (target, source) -> 4x4, KeyError when unknown
        self._cache_s, self._jump_s = cache_s, jump_s
        self._lock = threading.Lock()
        self._track: DynamicEdge | None = None
        self._child = ""  # child_frame_id of the messages ('' = base_frame)

    def add(self, msg: Any) -> bool:
        """One Odometry message; True when it added a sample. ValueError (TransformError) for a
        message without frame ids, with non-finite numbers, a non-unit quaternion or a bad stamp."""
        parent = norm_frame(msg.header.frame_id)
        child = norm_frame(msg.child_frame_id) or self.base_frame
        if not parent:
            raise TransformError(f"odometry on {self.topic}: header.frame_id (the fixed frame) must be set")
        if parent == child:
            raise TransformError(f"odometry on {self.topic}: header.frame_id and child_frame_id are both {parent!r}")
        where = f"odometry on {self.topic} ({parent!r} -> {child!r})"
        pose = msg.pose.pose
        q, t = pose_arrays(pose.position, pose.orientation, where)
        stamp = stamp_ns_of(msg.header.stamp, f"{where}: header.stamp")
        with self._lock:
            if self._track is None or self._track.parent != parent or self._child != child:
                self._track = DynamicEdge(parent, self._cache_s, self._jump_s)  # a new odometry
                self._child = child
            return self._track.add(stamp, q, t)

    def has_data(self) -> bool:
        with self._lock:
            return self._track is not None and len(self._track) > 0

    def missing(self) -> str:
        return f"no message on {self.topic}"

    def covers(self, stamp_ns: int) -> bool:
        with self._lock:
            span = None if self._track is None else self._track.span
        return span is not None and span[0] <= stamp_ns <= span[1]

    def pose(self, stamp_ns: int, extrapolation_ns: int) -> np.ndarray:
        with self._lock:
            if self._track is None:
                raise MotionUnavailable(self.missing())
            child = self._child
            try:
                child_pose = self._track.at(stamp_ns, extrapolation_ns, max_gap(extrapolation_ns))
            except KeyError as exc:
                raise MotionUnavailable(str(exc.args[0]) if exc.args else str(exc)) from None
        if child == self.base_frame:
            return child_pose
        # The odometry tracks another body frame: base_frame's pose is that one's times base -> child.
        try:
            if self._static_lookup is None:
                raise KeyError("no transform tree")
            base_in_child = self._static_lookup(child, self.base_frame)
        except KeyError as exc:
            raise MotionUnavailable(
                f"its child_frame_id {child!r} is not base_frame {self.base_frame!r} and no static transform "
                f"connects them ({exc.args[0] if exc.args else exc})"
            ) from None
        return child_pose @ base_in_child


class EgoMotion:
    """The sources of one node in their order of preference, and the per-set choice (module doc)."""

    def __init__(
        self,
        mode: str,
        tf: TfMotion | None = None,
        odometry: OdometryMotion | None = None,
        max_extrapolation: float = 0.1,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"ego_motion.source must be one of {', '.join(MODES)}, got {mode!r}")
        if max_extrapolation < 0:
            raise ValueError(f"ego_motion.max_extrapolation must be >= 0, got {max_extrapolation}")
        if mode in ("tf", "odometry") and {"tf": tf, "odometry": odometry}[mode] is None:
            raise ValueError(f"ego_motion.source {mode} needs a {mode} source")
        self.mode = mode
        candidates: Sequence[Any] = [s for s in (tf, odometry) if s is not None]
        self.sources = [s for s in candidates if mode in ("auto", s.name)]
        self.tf, self.odometry = tf, odometry
        self.extrapolation_ns = int(round(max_extrapolation * 1e9))
        self._cond = threading.Condition()
        self._last: str | None = None  # label of the last set's compensation

    # -- inputs ---------------------------------------------------------------------------------
    def add_tf(self, msg: Any) -> int:
        """A /tf message; TransformError for a bad transform (the good ones before it are kept)."""
        if self.tf is None:
            return 0
        try:
            return self.tf.add(msg)
        finally:
            self._notify()

    def add_odometry(self, msg: Any) -> bool:
        """An Odometry message; ValueError (TransformError) for a bad one."""
        if self.odometry is None:
            return False
        changed = self.odometry.add(msg)
        self._notify()
        return changed

    def _notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    # -- the choice ------------------------------------------------------------------------------
    def has_data(self) -> bool:
        """Whether some source this mode may use has received anything."""
        return any(s.has_data() for s in self.sources)

    def idle_reason(self) -> str:
        """Why no source can compensate when none has data ('' when one has)."""
        if self.mode == "none":
            return "ego_motion.source is none"
        if self.has_data():
            return ""
        return ", ".join(s.missing() for s in self.sources) or "no source"

    def wait_for(self, stamp_ns: int, timeout_s: float, clock_ns: Callable[[], int] | None = None) -> bool:
        """Wait at most timeout_s until some source has samples around stamp_ns; returns
        whether one has. No wait when no source has any data.

        With `clock_ns` (the node's clock: sim time under a bag) the timeout is on that clock,
        as tf2's are: a bag played at 2x waits half the wall time. In wall time the wait is
        never longer than 10 x timeout_s nor WALL_CAP_S (a paused bag cannot hold a set); a
        clock at 0 (sim time before any /clock) means wall time."""
        timeout_s = max(0.0, timeout_s)
        start_ns = clock_ns() if clock_ns is not None else 0
        if start_ns <= 0:  # no clock, or sim time before any /clock: the wall it is
            clock_ns = None
        cap = timeout_s if clock_ns is None else min(10 * timeout_s, WALL_CAP_S)
        wall_deadline = time.monotonic() + cap
        deadline_ns = None if clock_ns is None else start_ns + int(round(timeout_s * 1e9))
        with self._cond:
            while True:
                if not self.has_data():
                    return False
                if any(s.covers(stamp_ns) for s in self.sources):
                    return True
                now = time.monotonic()
                if now >= wall_deadline or (deadline_ns is not None and clock_ns() >= deadline_ns):
                    return False
                left = wall_deadline - now
                self._cond.wait(left if deadline_ns is None else min(left, CLOCK_POLL_S))

    def compensation(self, anchor_ns: int, stamps: Mapping[str, int]) -> Compensation:
        """The motions of a set (camera -> image stamp) to its anchor stamp, from the first
        source that has them; NO_COMPENSATION-like with the reason when none has."""
        if self.mode == "none":
            return NO_COMPENSATION
        reasons = []
        for src in self.sources:
            if not src.has_data():
                if self.mode != "auto":
                    reasons.append(f"{src.label}: {src.missing()}")
                continue
            try:
                return Compensation(src.name, src.label, self._motions(src, int(anchor_ns), stamps))
            except MotionUnavailable as exc:
                reasons.append(f"{src.label}: {exc}")
        return Compensation("none", "none", {}, "; ".join(reasons))

    def _motions(self, src: Any, anchor_ns: int, stamps: Mapping[str, int]) -> dict[str, np.ndarray]:
        back = invert(src.pose(anchor_ns, self.extrapolation_ns))  # fixed -> base at the anchor stamp
        out = {}
        for cam, stamp in stamps.items():
            # The anchor itself (and any camera fired with it) stays exactly as calibrated.
            out[cam] = np.eye(4) if int(stamp) == anchor_ns else back @ src.pose(int(stamp), self.extrapolation_ns)
        return out

    def transition(self, label: str, reason: str = "") -> tuple[bool, str] | None:
        """(warn, line) to log when a set's compensation (its label and reason, as FrameResult
        has them) comes from another source than the last set's; None otherwise. Losing every
        source is a warning unless ego_motion.source is none; a reason is the caller's to warn."""
        if label == self._last:
            return None
        self._last = label
        if label != "none":
            return False, f"ego-motion compensation from {label}: each camera at the anchor image's stamp"
        if reason:
            return None  # the caller WARNs with the reason
        line = f"no ego-motion compensation ({self.idle_reason()}): cameras at their calibrated extrinsics"
        return self.mode != "none", line
