"""Camera health: which cameras are silent, stale or unusable, and the levels that follow.

Pure policy: no rclpy, no clock (callers pass monotonic seconds), so tests drive it with
numbers. The node (osp_ros/occupancy_node.py) feeds it what it knows of each camera and acts
on the answer; diagnostics (osp_ros/diagnostics.py) take the levels from here.

- *silent* (a report): no image yet, or none for more than `stale_timeout`. A silent camera
  is WARN; every camera silent makes the node ERROR ("all cameras stale").
- *stale* (the sets): the same, except that a camera that never sent an image only counts
  once `stale_timeout` has passed since start (the start-up grace: every camera gets its
  chance to appear).
- *unusable*: no valid CameraInfo, else no extrinsics; and/or stale. After the grace the
  unusable cameras are taken out of the set the collector waits for (degraded mode) as long
  as at least `min_cameras` remain; with fewer, none is taken out (the sets wait for all).
- *idle*: nothing wrong and lazy mode skipped the last set: OK, "idle (lazy ...)".
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus

__all__ = [
    "CameraHealth",
    "CameraState",
    "HealthUpdate",
    "camera_level",
    "is_silent",
    "node_level",
    "node_message",
]

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@dataclass(frozen=True)
class CameraState:
    """What the node knows of one camera at one moment."""

    name: str
    age_s: float | None = None  # since its last image; None: never
    has_info: bool = False  # a valid CameraInfo is in use
    info_error: str = ""  # why the last CameraInfo was rejected
    extrinsics_error: str = ""  # why its extrinsics are unknown ('' = known)
    image_topic: str = ""
    info_topic: str = ""


@dataclass(frozen=True)
class HealthUpdate:
    """One decision after the grace: the cameras a set cannot wait for and what changed."""

    unusable: Mapping[str, str]  # {camera: why}, every unusable camera
    excluded: frozenset[str]  # taken out of the sets (empty when too few would remain)
    left: Mapping[str, str]  # newly excluded: {camera: why}, in name order
    back: tuple[str, ...]  # newly included again, in name order

    @property
    def changed(self) -> bool:
        return bool(self.left or self.back)


def is_silent(age_s: float | None, stale_timeout: float) -> bool:
    """A report's view: no image yet, or the last one older than stale_timeout."""
    return age_s is None or age_s > stale_timeout


class CameraHealth:
    """Decides which cameras the sets wait for; remembers the last decision to see changes."""

    def __init__(self, cameras: Sequence[str], stale_timeout: float, min_cameras: int, start: float = 0.0) -> None:
        self.cameras = tuple(cameras)
        self.stale_timeout = float(stale_timeout)  # the node sets it again when the parameter changes
        self.min_cameras = int(min_cameras)
        self.start = float(start)
        self.excluded: frozenset[str] = frozenset()

    def restart(self, start: float) -> None:
        """The grace counts from `start` again (an activation); the exclusions stay."""
        self.start = float(start)

    def wake(self, start: float) -> None:
        """Lazy mode subscribes again: every camera is awaited afresh, with a new grace."""
        self.start = float(start)
        self.excluded = frozenset()

    def in_grace(self, now: float) -> bool:
        return now - self.start <= self.stale_timeout

    def stale(self, age_s: float | None, now: float) -> bool:
        """A set's view: silent, but a camera that never sent an image only after the grace."""
        if age_s is None:
            return not self.in_grace(now)
        return age_s > self.stale_timeout

    def unusable(self, cameras: Iterable[CameraState], now: float) -> dict[str, str]:
        """{camera: why} of the cameras a set cannot wait for."""
        bad = {}
        for cam in cameras:
            why = []
            if not cam.has_info:
                why.append(
                    f"no valid CameraInfo on {cam.info_topic}" + (f" ({cam.info_error})" if cam.info_error else "")
                )
            elif cam.extrinsics_error:
                why.append(f"no extrinsics ({cam.extrinsics_error})")
            if self.stale(cam.age_s, now):
                why.append(f"no image on {cam.image_topic} for {self.stale_timeout:g} s")
            if why:
                bad[cam.name] = " and ".join(why)
        return bad

    def update(self, cameras: Iterable[CameraState], now: float) -> HealthUpdate | None:
        """The cameras to leave out now; None during the start-up grace (nothing decided)."""
        if self.in_grace(now):
            return None
        bad = self.unusable(cameras, now)
        usable = [c for c in self.cameras if c not in bad]
        excluded = frozenset() if len(usable) < self.min_cameras else frozenset(bad)
        left = {c: bad[c] for c in sorted(excluded - self.excluded)}
        back = tuple(sorted(self.excluded - excluded))
        self.excluded = excluded
        return HealthUpdate(unusable=bad, excluded=excluded, left=left, back=back)


def camera_level(cam: Any, stale_timeout: float, new_bad: int = 0) -> tuple[int, str]:
    """(level, message) of one camera's report; `cam` is a diagnostics.CameraStatus."""
    problems = []
    if cam.age_s is None:
        problems.append("no image received")
    elif cam.age_s > stale_timeout:
        problems.append(f"stale: no image for {cam.age_s:.1f} s")
    if not cam.has_info:
        problems.append(
            "no valid CameraInfo" + (f" ({cam.info_error})" if cam.info_error else "") + ": camera not used"
        )
    elif cam.info_error:
        problems.append(f"bad CameraInfo ({cam.info_error}): using the last valid one")
    if cam.extrinsics_error:
        problems.append(f"no extrinsics ({cam.extrinsics_error}): camera not used")
    if new_bad:
        problems.append(f"{new_bad} bad image(s): {cam.last_image_error}")
    if problems:
        return WARN, "; ".join(problems)
    return OK, f"ok, {cam.rate_hz:.1f} Hz"


def node_level(n_cameras: int, silent: Sequence[str], problems: Sequence[str]) -> tuple[int, list[str]]:
    """(level, problems): ERROR with "all cameras stale" first when every camera is silent,
    WARN with any problem, else OK."""
    parts = list(problems)
    if n_cameras and len(silent) == n_cameras:
        return ERROR, ["all cameras stale", *parts]
    return (WARN if parts else OK), parts


def node_message(problems: Sequence[str], lazy_idle: bool, frames: int, ego_motion: str) -> str:
    """The node's report message: its problems, else idle (lazy) or ok."""
    if problems:
        return "; ".join(problems)
    msg = f"idle (lazy: no cloud subscriber, no query), {frames} frames" if lazy_idle else f"ok, {frames} frames"
    if ego_motion == "none":
        msg += "; no ego-motion compensation"
    return msg
