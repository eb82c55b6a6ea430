"""Multi-camera time synchronisation: an anchor-camera collector and a latest-only slot.

Pure Python (no rclpy): the live node, offline replay and the tests feed it the same way.

`SetCollector` takes frames `(camera, stamp_ns, payload)` in arrival order. Every frame of
the *anchor* camera opens a candidate set at its stamp `a`; the set is complete when every
*required* camera has a frame with `-max_time_before <= stamp - a <= max_time_diff` (the
nearest one is chosen). The window is asymmetric because rolling-shutter rigs fire their
cameras in sequence: on nuScenes the anchor CAM_FRONT fires first and CAM_FRONT_LEFT ~42 ms
later, about as far from the anchor as its previous frame (~41 ms before), so a symmetric
window would pair the previous sweep's image. Choose the first-firing camera as anchor and
a small `max_time_before` (default 0.01 s); hardware-triggered rigs have equal stamps and
any window works. A set is decided

- as soon as it is complete and no nearer frame can still come (each camera's chosen frame
  is the one nearest `a` and that camera has already delivered a frame at or after `a`;
  frames of one camera are assumed to arrive in stamp order), or
- when its wait window closes: a newer anchor frame has arrived *and* the stream time
  (newest stamp seen from any camera) has passed `a + max_time_diff + wait`. It is then
  emitted if complete, otherwise dropped with the reason `"missing CAM_X[, CAM_Y]"`.

Nothing incomplete is queued. Frames that can no longer belong to an undecided set are
dropped as `"late"`; a stamp older than the newest seen by more than `reset_threshold`
(a bag that loops, a simulator that restarts) resets every buffer, drops the pending sets
as `"clock jump back"` and counts a reset. Sets come out in anchor-stamp order.

`required` cameras can change at run time (`set_required`): the node takes a camera that
went stale out of it so that the rest keep producing sets (degraded mode, see pipeline.py);
the anchor camera is always required.

`LatestSlot` holds at most one item for a consumer thread: a `put` over an item nobody took
replaces it and counts it as `"superseded"`, so a slow consumer always gets the newest set
and the producer never blocks.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

__all__ = ["Frame", "FrameSet", "LatestSlot", "SetCollector", "SyncStats"]

_NS = 1_000_000_000

REASON_LATE = "late"
REASON_JUMP = "clock jump back"
REASON_DUPLICATE = "duplicate"
REASON_SUPERSEDED = "superseded"


@dataclass(frozen=True)
class Frame:
    """One camera's message: its header stamp and an opaque payload (a message, an array)."""

    camera: str
    stamp_ns: int
    payload: Any


@dataclass(frozen=True)
class FrameSet:
    """A synchronised set: the anchor stamp and one frame per camera that made it."""

    stamp_ns: int
    frames: dict[str, Frame]

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.frames)

    def max_offset_ns(self) -> int:
        """Largest |frame stamp - anchor stamp| in the set."""
        return max((abs(f.stamp_ns - self.stamp_ns) for f in self.frames.values()), default=0)


@dataclass
class SyncStats:
    """Counters of a collector; `dropped` counts sets (and late frames) by reason."""

    frames: Counter = field(default_factory=Counter)  # per camera, accepted into the buffers
    emitted: int = 0
    dropped: Counter = field(default_factory=Counter)  # reason -> count
    late: Counter = field(default_factory=Counter)  # per camera
    resets: int = 0
    # (anchor stamp, reason) of each dropped set, newest last; bounded by the collector's
    # drop_log (a long-running node keeps the last ones only, a replay all of them).
    dropped_sets: deque = field(default_factory=deque)

    def snapshot(self) -> SyncStats:
        return SyncStats(Counter(self.frames), self.emitted, Counter(self.dropped), Counter(self.late), self.resets)


class SetCollector:
    """Anchor-camera set collector; see the module docstring for the rules."""

    def __init__(
        self,
        cameras: Iterable[str],
        anchor: str,
        max_time_diff: float = 0.06,
        wait: float = 0.0,
        reset_threshold: float = 1.0,
        buffer_size: int = 16,
        max_time_before: float | None = None,
        drop_log: int | None = 100,
    ) -> None:
        self.cameras: tuple[str, ...] = tuple(cameras)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names, got {list(self.cameras)}")
        if anchor not in self.cameras:
            raise ValueError(f"anchor camera {anchor!r} is not one of the cameras {list(self.cameras)}")
        if not max_time_diff > 0 or wait < 0 or not reset_threshold > 0 or buffer_size < 1:
            raise ValueError("need max_time_diff > 0, wait >= 0, reset_threshold > 0, buffer_size >= 1")
        self.anchor = anchor
        self.max_diff_ns = int(round(max_time_diff * _NS))
        before = max_time_diff if max_time_before is None else max_time_before
        if before < 0:
            raise ValueError("need max_time_before >= 0")
        self.before_ns = int(round(before * _NS))
        self.wait_ns = int(round(wait * _NS))
        self.reset_ns = int(round(reset_threshold * _NS))
        self.buffer_size = buffer_size
        self._required: tuple[str, ...] = self.cameras
        self.stats = SyncStats(dropped_sets=deque(maxlen=drop_log))
        self._clear()

    def _clear(self) -> None:
        self._buf: dict[str, deque[Frame]] = {c: deque(maxlen=self.buffer_size) for c in self.cameras}
        self._pending: deque[Frame] = deque()  # undecided anchor frames, stamp order
        self._newest: int | None = None  # newest stamp seen from any camera
        self._decided: int | None = None  # stamp of the newest decided anchor

    # -- configuration -------------------------------------------------------------------
    @property
    def required(self) -> tuple[str, ...]:
        return self._required

    def set_required(self, cameras: Iterable[str]) -> list[FrameSet]:
        """Cameras a set needs (the anchor is always added). Returns sets this completes."""
        want = set(cameras) | {self.anchor}
        unknown = want - set(self.cameras)
        if unknown:
            raise ValueError(f"unknown camera(s) {sorted(unknown)}; known: {list(self.cameras)}")
        self._required = tuple(c for c in self.cameras if c in want)
        return self._resolve(final=False)

    # -- input -----------------------------------------------------------------------------
    def add(self, camera: str, stamp_ns: int, payload: Any = None) -> list[FrameSet]:
        """Feed one frame; returns the sets it completes (oldest first), maybe none."""
        if camera not in self._buf:
            raise ValueError(f"unknown camera {camera!r}; known: {list(self.cameras)}")
        stamp_ns = int(stamp_ns)
        if self._newest is not None and stamp_ns < self._newest - self.reset_ns:
            self._reset()
        frame = Frame(camera, stamp_ns, payload)
        if self._is_late(frame):
            self.stats.dropped[REASON_LATE] += 1
            self.stats.late[camera] += 1
            return []
        buf = self._buf[camera]
        if any(f.stamp_ns == stamp_ns for f in buf):
            self.stats.dropped[REASON_DUPLICATE] += 1
            return []
        # Keep each buffer sorted, so a frame that overtook another on the wire still fits.
        if buf and stamp_ns < buf[-1].stamp_ns:
            items = sorted([*buf, frame], key=lambda f: f.stamp_ns)
            buf.clear()
            buf.extend(items[-self.buffer_size :])
        else:
            buf.append(frame)
        self.stats.frames[camera] += 1
        if camera == self.anchor:
            self._pending.append(frame)
            if len(self._pending) > 1 and self._pending[-2].stamp_ns > stamp_ns:
                self._pending = deque(sorted(self._pending, key=lambda f: f.stamp_ns))
        self._newest = stamp_ns if self._newest is None else max(self._newest, stamp_ns)
        return self._resolve(final=False)

    def flush(self) -> list[FrameSet]:
        """End of stream (offline replay): decide every pending set now."""
        return self._resolve(final=True)

    def reset(self) -> None:
        """Forget all buffered frames and pending sets (counted as a reset)."""
        self._reset()

    def clear(self) -> None:
        """Forget all buffered frames and pending sets, not counted (lazy mode going idle)."""
        self._clear()

    # -- internals -------------------------------------------------------------------------
    def _reset(self) -> None:
        if self._pending:
            self.stats.dropped[REASON_JUMP] += len(self._pending)
            self.stats.dropped_sets.extend((f.stamp_ns, REASON_JUMP) for f in self._pending)
        self.stats.resets += 1
        self._clear()

    def _is_late(self, frame: Frame) -> bool:
        if self._decided is None:
            return False
        if frame.camera == self.anchor:
            return frame.stamp_ns <= self._decided
        # It arrived after a set later than it was decided: its own set is gone.
        return frame.stamp_ns < self._decided

    def _nearest(self, camera: str, a: int) -> Frame | None:
        best = None
        for f in self._buf[camera]:
            off = f.stamp_ns - a
            if -self.before_ns <= off <= self.max_diff_ns and (best is None or abs(off) < abs(best.stamp_ns - a)):
                best = f
        return best

    def _resolve(self, final: bool) -> list[FrameSet]:
        out: list[FrameSet] = []
        while self._pending:
            anchor = self._pending[0]
            a = anchor.stamp_ns
            chosen: dict[str, Frame] = {}
            missing: list[str] = []
            settled = True
            for cam in self._required:
                f = anchor if cam == self.anchor else self._nearest(cam, a)
                if f is None:
                    missing.append(cam)
                    continue
                chosen[cam] = f
                # A nearer frame can still come unless the camera has reached the anchor time.
                if cam != self.anchor and self._buf[cam][-1].stamp_ns < a:
                    settled = False
            newer_anchor = len(self._pending) > 1
            window_closed = (newer_anchor and self._newest > a + self.max_diff_ns + self.wait_ns) or len(
                self._pending
            ) > self.buffer_size
            if not missing and (settled or window_closed or final):
                out.append(FrameSet(a, chosen))
                self.stats.emitted += 1
            elif missing and (window_closed or final):
                reason = "missing " + ", ".join(missing)
                self.stats.dropped[reason] += 1
                self.stats.dropped_sets.append((a, reason))
            else:
                break  # oldest pending set still open; later ones wait behind it
            self._pending.popleft()
            self._decided = a
            self._prune(a)
        return out

    def _prune(self, decided: int) -> None:
        # Frames that no later anchor can use (they would precede it by more than the window).
        horizon = decided - self.before_ns
        for buf in self._buf.values():
            while buf and buf[0].stamp_ns < horizon:
                buf.popleft()


T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A one-item mailbox between threads: `put` never blocks, `take` gets the newest item."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has = False
        self._closed = False
        self.superseded = 0

    def put(self, item: T) -> bool:
        """Store `item`; returns True when it replaced one nobody took (counted as superseded)."""
        with self._cond:
            replaced = self._has
            if replaced:
                self.superseded += 1
            self._item, self._has = item, True
            self._cond.notify()
            return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item (removing it), waiting up to `timeout` s; None on timeout or close."""
        with self._cond:
            if not self._has and not self._closed:
                self._cond.wait(timeout)
            if not self._has:
                return None
            item, self._item, self._has = self._item, None, False
            return item

    def close(self) -> None:
        """Wake every waiting `take` (they return None unless an item is there)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
