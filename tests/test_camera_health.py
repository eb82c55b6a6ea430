"""Camera health policy (osp_ros/camera_health.py): a fake clock of plain seconds drives it."""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest
from diagnostic_msgs.msg import DiagnosticStatus

from osp_ros.camera_health import (
    CameraHealth,
    CameraState,
    camera_level,
    is_silent,
    node_level,
    node_message,
)
from osp_ros.diagnostics import CameraStatus

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR
CAMS = ("CAM_FRONT", "CAM_BACK", "CAM_LEFT")
TIMEOUT = 1.0
START = 100.0  # the fake monotonic clock at activation


@dataclass
class FakeRig:
    """Last image time per camera on a fake clock; the states the node would hand over."""

    now: float = START
    last: dict | None = None
    info: dict | None = None
    extrinsics: dict | None = None

    def __post_init__(self) -> None:
        self.last = self.last or {}
        self.info = self.info or {c: True for c in CAMS}
        self.extrinsics = self.extrinsics or {c: "" for c in CAMS}

    def image(self, *cams: str) -> None:
        for c in cams:
            self.last[c] = self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds

    def states(self) -> list[CameraState]:
        return [
            CameraState(
                name=c,
                age_s=None if c not in self.last else self.now - self.last[c],
                has_info=self.info[c],
                extrinsics_error=self.extrinsics[c],
                image_topic=f"/{c}/image",
                info_topic=f"/{c}/camera_info",
            )
            for c in CAMS
        ]


def _health(min_cameras: int = 1) -> CameraHealth:
    return CameraHealth(CAMS, TIMEOUT, min_cameras, start=START)


def test_nothing_is_decided_during_the_start_up_grace() -> None:
    health, rig = _health(), FakeRig()
    rig.advance(TIMEOUT)  # exactly the grace: still inside it
    assert health.in_grace(rig.now)
    assert health.update(rig.states(), rig.now) is None
    assert health.excluded == frozenset()


def test_a_camera_that_never_sent_an_image_is_stale_only_after_the_grace() -> None:
    health, rig = _health(), FakeRig()
    rig.image("CAM_FRONT", "CAM_BACK")
    rig.advance(0.5)
    assert not health.stale(None, rig.now)
    rig.advance(0.6)  # 1.1 s since start
    rig.image("CAM_FRONT", "CAM_BACK")
    assert health.stale(None, rig.now)
    update = health.update(rig.states(), rig.now)
    assert update.unusable == {"CAM_LEFT": "no image on /CAM_LEFT/image for 1 s"}
    assert update.excluded == {"CAM_LEFT"}
    assert update.left == {"CAM_LEFT": "no image on /CAM_LEFT/image for 1 s"} and update.back == ()
    assert update.changed


def test_a_camera_that_stops_leaves_and_returns() -> None:
    health, rig = _health(), FakeRig()
    rig.image(*CAMS)
    rig.advance(1.05)
    rig.image("CAM_FRONT", "CAM_LEFT")  # CAM_BACK's last image is 1.05 s old
    first = health.update(rig.states(), rig.now)
    assert first.excluded == {"CAM_BACK"} and list(first.left) == ["CAM_BACK"]
    rig.advance(0.1)
    rig.image("CAM_FRONT", "CAM_LEFT")
    again = health.update(rig.states(), rig.now)
    assert again.excluded == {"CAM_BACK"} and not again.changed  # logged once, not every tick
    assert again.unusable == {"CAM_BACK": "no image on /CAM_BACK/image for 1 s"}  # still named each tick
    rig.image("CAM_BACK")
    back = health.update(rig.states(), rig.now)
    assert back.excluded == frozenset() and back.back == ("CAM_BACK",) and back.left == {}


def test_an_age_of_exactly_the_timeout_is_not_stale() -> None:
    health = _health()
    now = START + 5.0
    assert not health.stale(TIMEOUT, now) and health.stale(TIMEOUT + 1e-6, now)
    assert not is_silent(TIMEOUT, TIMEOUT) and is_silent(TIMEOUT + 1e-6, TIMEOUT) and is_silent(None, TIMEOUT)


def test_reasons_name_the_camera_info_else_the_extrinsics_and_staleness() -> None:
    rig = FakeRig(info={"CAM_FRONT": False, "CAM_BACK": True, "CAM_LEFT": True})
    rig.extrinsics["CAM_FRONT"] = "no tf yet"  # no CameraInfo wins over no extrinsics
    rig.extrinsics["CAM_BACK"] = "frame cam_back unreachable"
    rig.image("CAM_BACK", "CAM_LEFT")
    rig.advance(2.0)
    rig.image("CAM_LEFT")
    states = [replace(s, info_error="K is all zeros") if s.name == "CAM_FRONT" else s for s in rig.states()]
    assert _health().unusable(states, rig.now) == {
        "CAM_FRONT": "no valid CameraInfo on /CAM_FRONT/camera_info (K is all zeros) and no image on "
        "/CAM_FRONT/image for 1 s",
        "CAM_BACK": "no extrinsics (frame cam_back unreachable) and no image on /CAM_BACK/image for 1 s",
    }


def test_too_few_usable_cameras_exclude_none() -> None:
    health, rig = _health(min_cameras=2), FakeRig()
    rig.image(*CAMS)
    rig.advance(1.5)
    rig.image("CAM_FRONT", "CAM_BACK")
    assert health.update(rig.states(), rig.now).excluded == {"CAM_LEFT"}  # 2 remain: degraded
    rig.advance(1.5)
    rig.image("CAM_FRONT")  # CAM_BACK stops too: 1 left, fewer than min_cameras
    update = health.update(rig.states(), rig.now)
    assert set(update.unusable) == {"CAM_BACK", "CAM_LEFT"}
    assert update.excluded == frozenset() and update.back == ("CAM_LEFT",)  # the sets wait for all


def test_restart_opens_a_new_grace_and_a_new_timeout_applies_at_once() -> None:
    health, rig = _health(), FakeRig()
    rig.advance(5.0)
    rig.image("CAM_FRONT", "CAM_BACK")
    assert health.update(rig.states(), rig.now).excluded == {"CAM_LEFT"}
    health.restart(rig.now)  # an activation: a new grace, the exclusions stay
    health.stale_timeout = 2.0  # the parameter changed
    rig.advance(1.5)
    rig.image("CAM_FRONT")
    assert health.update(rig.states(), rig.now) is None and health.excluded == {"CAM_LEFT"}
    rig.advance(0.6)  # 2.1 s since the restart: CAM_FRONT 0.6 s old, CAM_BACK 2.1 s, CAM_LEFT never
    update = health.update(rig.states(), rig.now)
    assert update.excluded == {"CAM_BACK", "CAM_LEFT"}
    assert update.left == {"CAM_BACK": "no image on /CAM_BACK/image for 2 s"} and update.back == ()
    rig.image("CAM_LEFT", "CAM_BACK")
    update = health.update(rig.states(), rig.now)
    assert update.excluded == frozenset() and update.back == ("CAM_BACK", "CAM_LEFT")


def test_every_camera_unusable_excludes_none() -> None:
    health, rig = _health(), FakeRig()
    rig.advance(5.0)  # no camera ever sent an image
    update = health.update(rig.states(), rig.now)
    assert set(update.unusable) == set(CAMS) and update.excluded == frozenset() and not update.changed


def _status(name: str, age_s: float | None, **kw) -> CameraStatus:
    return CameraStatus(name=name, rate_hz=12.0, age_s=age_s, has_info=kw.pop("has_info", True), **kw)


@pytest.mark.parametrize(
    ("status", "level", "message"),
    [
        (_status("A", 0.05), OK, "ok, 12.0 Hz"),
        (_status("A", None), WARN, "no image received"),
        (_status("A", 1.25), WARN, "stale: no image for 1.2 s"),
        (_status("A", 0.05, has_info=False), WARN, "no valid CameraInfo: camera not used"),
        (_status("A", 0.05, info_error="P is NaN"), WARN, "bad CameraInfo (P is NaN): using the last valid one"),
        (_status("A", 0.05, extrinsics_error="no tf"), WARN, "no extrinsics (no tf): camera not used"),
    ],
    ids=["ok", "no image", "stale", "no camera info", "bad camera info", "no extrinsics"],
)
def test_camera_level(status: CameraStatus, level: int, message: str) -> None:
    assert camera_level(status, TIMEOUT) == (level, message)


def test_camera_level_counts_new_bad_images() -> None:
    cam = _status("A", 0.05, bad_images=4, last_image_error="bad image: truncated JPEG")
    assert camera_level(cam, TIMEOUT, new_bad=2) == (WARN, "2 bad image(s): bad image: truncated JPEG")


def test_all_cameras_silent_is_an_error_some_is_a_warning() -> None:
    assert node_level(3, ["A", "B", "C"], ["stale: A, B, C"]) == (ERROR, ["all cameras stale", "stale: A, B, C"])
    assert node_level(3, ["A"], ["stale: A"]) == (WARN, ["stale: A"])
    assert node_level(3, [], []) == (OK, [])
    assert node_level(0, [], []) == (OK, [])  # no cameras: nothing to call silent


def test_idle_is_ok_and_named_only_without_problems() -> None:
    assert node_message([], True, 7, "tf") == "idle (lazy: no cloud subscriber, no query), 7 frames"
    assert node_message([], False, 7, "tf") == "ok, 7 frames"
    assert node_message([], False, 7, "none") == "ok, 7 frames; no ego-motion compensation"
    assert node_message(["stale: A", "2 set(s) dropped"], True, 7, "none") == "stale: A; 2 set(s) dropped"
