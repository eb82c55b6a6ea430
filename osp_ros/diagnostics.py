"""diagnostic_msgs content from the node's statistics (pure: messages only, no rclpy).

One DiagnosticStatus per camera (`<node>: camera <NAME>`) and one for the whole node
(`<node>: occupancy`), `<node>` being the node's fully qualified name (e.g.
/perception/occupancy_node), so that two instances never share a status name. Levels:

camera   OK     images arrive (age <= stale_timeout), CameraInfo is valid, extrinsics known
         WARN   no image yet, stale (no image for more than stale_timeout), no valid
                CameraInfo (the camera is not used), a rejected CameraInfo (the last valid
                one stays in use), no extrinsics (TF does not reach its frame), or bad
                images since the last report
node     ERROR  every camera stale or silent (nothing can be predicted)
         WARN   some camera WARN, sets dropped, frames failed or callbacks raised since the
                last report, a frame over the processing budget since the last report
                (naming its time), the last frame ran degraded (fewer cameras), or it ran
                without ego-motion compensation although a motion source was asked for or
                has data (stale, missing: "no ego-motion compensation (<why>)")
                Also WARN while they last: cameras waiting for /tf_static (naming their
                frames), a calibration_file in use that /tf_static contradicts (m, deg per
                camera), a camera frame that does not look like an optical frame.
         OK     otherwise (also while lazy mode idles: "idle (lazy ...)"); "no ego-motion
                compensation" is added when the node has no motion source at all

The node's message names the cameras at fault, e.g. "stale: CAM_BACK; 3 sets dropped".
Counters since start, per-reason drops, latencies and rates go into the values. Which
camera is silent and what that makes of the levels is osp_ros/camera_health.py's policy.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass, field, fields
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from .camera_health import camera_level, is_silent, node_level, node_message
from .topics import NODE_NAME

__all__ = ["CameraStatus", "DiagnosticsBuilder", "NodeCounters", "NodeStatus", "RateMeter", "camera_level"]


class RateMeter:
    """Events per second over a sliding window (monotonic seconds), thread-safe."""

    def __init__(self, window: float = 2.0) -> None:
        self.window = float(window)
        self._times: deque[float] = deque()
        self._lock = threading.Lock()
        self.last: float | None = None
        self.count = 0

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._times.append(now)
            self.last = now
            self.count += 1
            self._trim(now)

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window:
            self._times.popleft()

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._trim(now)
            n = len(self._times)
            if n < 2:
                return 0.0
            # n events span n-1 intervals; events older than the window are gone, so a
            # stream that stopped reads 0 once its last events leave the window.
            return (n - 1) / max(self._times[-1] - self._times[0], 1e-9)

    def age(self, now: float | None = None) -> float | None:
        """Seconds since the last event; None when there was none."""
        now = time.monotonic() if now is None else now
        return None if self.last is None else now - self.last


@dataclass
class CameraStatus:
    """What the node knows about one camera at report time."""

    name: str
    rate_hz: float
    age_s: float | None  # since the last image arrived; None: never
    has_info: bool
    info_error: str = ""  # why the last CameraInfo was rejected
    bad_images: int = 0  # since start
    last_image_error: str = ""
    used: bool = True  # part of the sets the node waits for (False: degraded without it)
    extrinsics_error: str = ""  # why its extrinsics are unknown ('' = known)


@dataclass(kw_only=True)
class NodeCounters:
    """What the node counts as it runs (under its stats lock); a NodeStatus is built from it."""

    dropped: Mapping[str, int] = field(default_factory=Counter)  # sets the node itself dropped, by reason
    frames_processed: int = 0
    frames_failed: int = 0
    last_failure: str = ""
    inference_s: float | None = None  # last frame, pipeline.process
    processing_s: float | None = None  # last frame, set taken -> cloud published
    slow_frames: int = 0  # frames over the budget, since start
    last_slow_s: float | None = None  # the time of the last of them
    skipped_lazy: int = 0  # sets lazy mode skipped, since start
    lazy_idle: bool = False  # lazy mode skipped the last set
    lazy_asleep: bool = False  # lazy mode dropped the image subscriptions (idle)
    end_to_end_s: float | None = None  # last frame, publish time - anchor stamp
    last_missing: Sequence[str] = ()  # cameras the last published frame ran without
    points_published: int = 0  # in the last cloud
    queries: int = 0
    queries_failed: int = 0
    callback_errors: int = 0  # callbacks that raised (caught: the node goes on)
    ego_motion: str = ""  # the last frame's motion source ("none": not compensated, "": no frame yet)
    ego_motion_reason: str = ""  # why it was not compensated although a source was asked for or has data
    pois_problem: str = ""  # pois.mode path: why the last set did not take the newest path ('' = it did)
    corridor_points: int | None = None  # pois.mode path: PoIs of the corridor in use (None = other modes)


@dataclass
class NodeStatus(NodeCounters):
    """A snapshot of the node's counters for one report, with what only the node knows."""

    cameras: Sequence[CameraStatus]
    stale_timeout: float
    _: KW_ONLY
    sets_emitted: int = 0
    # dropped (inherited): sync drops and the node's own, by reason, since start
    superseded: int = 0  # complete sets replaced before the worker took them
    resets: int = 0  # clock jumps back
    max_processing_time: float = 0.0  # the budget (0 = none)
    extrinsics: str = ""  # the extrinsics source in use (tf, yaml) or why none yet
    geometry: Sequence[str] = ()  # frame problems that last (waiting for TF, YAML vs TF, not optical)
    runtime: str = ""  # what runs the model (assembly.load_model's line)

    @classmethod
    def from_counters(cls, counters: NodeCounters, **rest: Any) -> NodeStatus:
        """A snapshot of `counters` (copied) plus the other fields; `rest` wins over a counter."""
        values = {f.name: getattr(counters, f.name) for f in fields(NodeCounters)}
        values["dropped"] = dict(values["dropped"])
        values.update(rest)
        return cls(**values)


def _kv(key: str, value: object) -> KeyValue:
    return KeyValue(key=key, value=str(value))


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{v * 1e3:.1f}"


def _motion_value(st: NodeStatus) -> str:
    if not st.ego_motion:
        return "n/a"
    if st.ego_motion == "none":
        return "none (no ego-motion compensation" + (f": {st.ego_motion_reason})" if st.ego_motion_reason else ")")
    return st.ego_motion


class DiagnosticsBuilder:
    """Builds DiagnosticArrays; remembers the last report's counters to see what is new."""

    def __init__(self, node_name: str = NODE_NAME, hardware_id: str = "") -> None:
        self.node_name = node_name
        self.hardware_id = hardware_id or node_name
        self._prev_dropped: Counter = Counter()
        self._prev_failed = 0
        self._prev_callback_errors = 0
        self._prev_slow = 0
        self._prev_bad: dict[str, int] = {}

    def build(self, status: NodeStatus, header: Header | None = None) -> DiagnosticArray:
        """The DiagnosticArray of one report (the header carries the node's clock stamp)."""
        out = DiagnosticArray()
        out.header = header if header is not None else Header()
        silent = []
        cam_problems: dict[str, str] = {}
        for cam in status.cameras:
            new_bad = max(0, cam.bad_images - self._prev_bad.get(cam.name, 0))  # a restarted counter is no news
            self._prev_bad[cam.name] = cam.bad_images
            level, msg = camera_level(cam, status.stale_timeout, new_bad)
            if status.lazy_asleep:  # no images by design: not subscribed
                level, msg = DiagnosticStatus.OK, "idle (lazy: not subscribed)"
            elif is_silent(cam.age_s, status.stale_timeout):
                silent.append(cam.name)
            if level != DiagnosticStatus.OK:
                cam_problems[cam.name] = msg
            s = DiagnosticStatus(
                level=level, name=f"{self.node_name}: camera {cam.name}", message=msg, hardware_id=self.hardware_id
            )
            s.values = [
                _kv("rate_hz", f"{cam.rate_hz:.2f}"),
                _kv("age_s", "never" if cam.age_s is None else f"{cam.age_s:.3f}"),
                _kv("camera_info", "ok" if cam.has_info else (cam.info_error or "missing")),
                _kv("bad_images", cam.bad_images),
                _kv("last_image_error", cam.last_image_error or "none"),
                _kv("used", cam.used),
                _kv("extrinsics", cam.extrinsics_error or "ok"),
            ]
            out.status.append(s)
        out.status.append(self._summary(status, silent, cam_problems))
        return out

    def _summary(self, st: NodeStatus, silent: list[str], cam_problems: dict[str, str]) -> DiagnosticStatus:
        dropped = Counter(st.dropped)
        level, parts = node_level(len(st.cameras), silent, self._problems(st, dropped, silent, cam_problems))
        msg = node_message(parts, st.lazy_idle or st.lazy_asleep, st.frames_processed, st.ego_motion)
        s = DiagnosticStatus(
            level=level, name=f"{self.node_name}: occupancy", message=msg, hardware_id=self.hardware_id
        )
        s.values = _summary_values(st, dropped)
        return s

    def _problems(self, st: NodeStatus, dropped: Counter, silent: list[str], cam_problems: dict[str, str]) -> list:
        """The node's problems, what is new since the last report counted as news once."""
        new_drops = dropped - self._prev_dropped
        self._prev_dropped = dropped
        new_failed = max(0, st.frames_failed - self._prev_failed)
        self._prev_failed = st.frames_failed
        parts = []
        stale = list(silent)
        no_info = [c.name for c in st.cameras if not c.has_info and c.name not in silent]
        if stale:
            parts.append("stale: " + ", ".join(stale))
        if no_info:
            parts.append("no CameraInfo: " + ", ".join(no_info))
        others = [c for c in cam_problems if c not in stale and c not in no_info]
        if others:
            parts.append("bad input: " + ", ".join(others))
        if new_drops:
            n = sum(new_drops.values())
            parts.append(f"{n} set(s) dropped (" + ", ".join(f"{r}: {k}" for r, k in sorted(new_drops.items())) + ")")
        if new_failed:
            parts.append(f"{new_failed} frame(s) failed: {st.last_failure}")
        new_errors = max(0, st.callback_errors - self._prev_callback_errors)
        self._prev_callback_errors = st.callback_errors
        if new_errors:
            parts.append(f"{new_errors} callback error(s), see the log")
        new_slow = max(0, st.slow_frames - self._prev_slow)
        self._prev_slow = st.slow_frames
        if new_slow and st.last_slow_s is not None:
            parts.append(
                f"{new_slow} frame(s) over diagnostics.max_processing_time {st.max_processing_time:g} s "
                f"(last {st.last_slow_s:.3f} s)"
            )
        if st.last_missing:
            parts.append("degraded, last frame without " + ", ".join(st.last_missing))
        if st.ego_motion_reason:
            parts.append(f"no ego-motion compensation ({st.ego_motion_reason})")
        if st.pois_problem:
            parts.append(f"pois.mode path: {st.pois_problem}")
        parts.extend(st.geometry)  # WARN while they last, not as news once
        return parts


def _summary_values(st: NodeStatus, dropped: Counter) -> list[KeyValue]:
    return [
        _kv("frames_processed", st.frames_processed),
        _kv("frames_failed", st.frames_failed),
        _kv("sets_emitted", st.sets_emitted),
        _kv("sets_superseded", st.superseded),
        _kv("sync_resets", st.resets),
        _kv("dropped_total", sum(dropped.values())),
        *[_kv(f"dropped[{r}]", k) for r, k in sorted(dropped.items())],
        _kv("inference_ms", _ms(st.inference_s)),
        _kv("processing_ms", _ms(st.processing_s)),
        _kv("max_processing_time_s", f"{st.max_processing_time:g}"),
        _kv("slow_frames", st.slow_frames),
        _kv("sets_skipped_lazy", st.skipped_lazy),
        _kv("lazy_subscribed", not st.lazy_asleep),
        _kv("extrinsics", st.extrinsics or "n/a"),
        _kv("end_to_end_ms", _ms(st.end_to_end_s)),
        _kv("points_published", st.points_published),
        _kv("queries", st.queries),
        _kv("queries_failed", st.queries_failed),
        _kv("callback_errors", st.callback_errors),
        _kv("last_frame_missing", ", ".join(st.last_missing) or "none"),
        _kv("ego_motion", _motion_value(st)),
        _kv("model_runtime", st.runtime or "n/a"),
        _kv("corridor_points", "n/a" if st.corridor_points is None else st.corridor_points),
        _kv("pois_problem", st.pois_problem or "none"),
    ]
