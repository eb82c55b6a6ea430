"""Ego-motion compensation (osp_ros/ego_motion.py, transforms.DynamicEdge) without a ROS graph:
interpolation and its limits, the choice of source, the pipeline moving each camera to the
anchor stamp (a point seen by CAM_FRONT_LEFT of an ego at 15 m/s lands on the pixel the
renderer drew it at only with compensation), and stale or missing sources degrading to no
compensation with the reason, never to an error."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticStatus

from msg_fixtures.make_fixtures import ego_samples, motion_messages
from osp_model.config import get_preset
from osp_model.data import render as R
from osp_model.data.world import render_frame
from osp_model.geometry import project_points, rigid_transform
from osp_model.model import OSP
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import odometry_msg, static_tf_message, tf_message, transform_msg
from osp_ros.diagnostics import CameraStatus, DiagnosticsBuilder, NodeStatus
from osp_ros.ego_motion import EgoMotion, OdometryMotion, TfMotion
from osp_ros.pipeline import OccupancyPipeline
from osp_ros.sync import Frame, FrameSet
from osp_ros.transforms import DynamicEdge, ExtrapolationError, TransformBuffer, TransformError

from helpers.motion import moving_ego_scene
from helpers.timing import scaled

SEC = 1_000_000_000
T0 = 1_000 * SEC
CAL = YamlExtrinsics(Path(__file__).resolve().parents[1] / "config" / "calibration_nuscenes.yaml")


def _yaw(deg: float) -> np.ndarray:
    h = math.radians(deg) / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    return rigid_transform(_yaw(yaw_deg), [x, 0.0, 0.0])


def _motion(mode: str = "auto", extrapolation: float = 0.1, jump_s: float | None = None) -> EgoMotion:
    buf = TransformBuffer(jump_s=jump_s)
    return EgoMotion(mode, TfMotion(buf, "odom", "base_link"), OdometryMotion("/odom", "base_link"), extrapolation)


def _straight(em: EgoMotion, topic: str, t0: int, t1: int, speed: float = 15.0, period: int = 20_000_000) -> None:
    """Samples of an ego driving along x at `speed` m/s from t0 to t1 (ns)."""
    for t in range(t0, t1 + 1, period):
        pose = _pose(speed * (t - T0) / SEC)
        if topic == "/tf":
            em.add_tf(tf_message([transform_msg(pose, t, "odom", "base_link")]))
        else:
            em.add_odometry(odometry_msg(pose, t, "odom", "base_link"))


# -- interpolation ---------------------------------------------------------------------------------


def test_dynamic_edge_interpolates_slerps_and_extrapolates_within_the_limit() -> None:
    edge = DynamicEdge("odom")
    edge.add(0, _yaw(0.0), [0.0, 0.0, 0.0])
    edge.add(SEC, _yaw(90.0), [10.0, 2.0, 0.0])
    np.testing.assert_array_equal(edge.at(SEC), rigid_transform(_yaw(90.0), [10.0, 2.0, 0.0]))  # a sample: exact
    np.testing.assert_allclose(edge.at(SEC // 4), rigid_transform(_yaw(22.5), [2.5, 0.5, 0.0]), atol=1e-12)
    assert edge.at(None) is edge.at(SEC)  # None: the newest sample
    # 50 ms past the newest, at the rate of the last two: 94.5 degrees, x 10.5.
    np.testing.assert_allclose(
        edge.at(SEC + SEC // 20, extrapolation_ns=SEC // 10), rigid_transform(_yaw(94.5), [10.5, 2.1, 0.0]), atol=1e-12
    )
    np.testing.assert_allclose(
        edge.at(-SEC // 10, extrapolation_ns=SEC // 10), rigid_transform(_yaw(-9.0), [-1.0, -0.2, 0.0]), atol=1e-12
    )
    with pytest.raises(ExtrapolationError, match=r"0\.200 s after the newest sample"):
        edge.at(SEC + SEC // 5, extrapolation_ns=SEC // 10)
    with pytest.raises(ExtrapolationError, match=r"0\.001 s before the oldest sample"):
        edge.at(-1_000_000)  # no extrapolation allowed by default (as tf2)


def test_dynamic_edge_does_not_interpolate_across_a_gap_in_the_samples() -> None:
    edge = DynamicEdge("odom")
    for k in (0, 1, 2, 50, 51):  # 20 ms samples of an ego at 10 m/s, then none for 0.96 s
        edge.add(k * 20_000_000, _yaw(0.0), [0.2 * k, 0.0, 0.0])
    limit, gap = 100_000_000, 200_000_000
    # 60 ms after the last sample before the gap: extrapolated from that side (10 m/s).
    np.testing.assert_allclose(edge.at(100_000_000, limit, gap)[0, 3], 1.0, atol=1e-12)
    # 40 ms before the first after it: extrapolated back from that side.
    np.testing.assert_allclose(edge.at(960_000_000, limit, gap)[0, 3], 9.6, atol=1e-12)
    with pytest.raises(ExtrapolationError, match=r"0\.460 s from the nearest sample \(a gap of 0\.960 s"):
        edge.at(500_000_000, limit, gap)
    assert edge.at(500_000_000)[0, 3] == pytest.approx(5.0)  # without a gap limit: interpolated, as tf2 does


def test_dynamic_edge_keeps_its_cache_and_starts_over_when_stamps_jump_back() -> None:
    edge = DynamicEdge("odom", cache_s=2.0, jump_s=1.0)
    for k in range(6):
        edge.add(k * SEC, _yaw(0.0), [float(k), 0.0, 0.0])
    assert edge.span == (3 * SEC, 5 * SEC) and len(edge) == 3  # 2 s of samples kept
    edge.add(int(4.5 * SEC), _yaw(0.0), [4.5, 0.0, 0.0])  # a late sample within the window: sorted in
    assert len(edge) == 4 and edge.at(int(4.5 * SEC))[0, 3] == 4.5  # a sample: exact
    assert not edge.add(5 * SEC, _yaw(0.0), [5.0, 0.0, 0.0])  # the same sample again: no change
    edge.add(int(0.2 * SEC), _yaw(0.0), [100.0, 0.0, 0.0])  # 4.8 s back: a new timeline
    assert edge.span == (int(0.2 * SEC), int(0.2 * SEC))
    np.testing.assert_array_equal(edge.at(int(0.2 * SEC))[:3, 3], [100.0, 0.0, 0.0])


def test_camera_extrinsics_stay_exact_while_odom_moves_above_base_link() -> None:
    buf = TransformBuffer()
    rig = {c: (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in CAMERA_NAMES}
    buf.add(static_tf_message(rig, 0, "base_link"))
    before = {c: buf.lookup("base_link", c) for c in CAMERA_NAMES}
    for k in range(3):
        buf.add(
            tf_message([transform_msg(_pose(1234.5 + k, 10.0 * k), T0 + k * SEC, "odom", "base_link")]), static=False
        )
    for c in CAMERA_NAMES:
        np.testing.assert_array_equal(buf.lookup("base_link", c), before[c])  # bit for bit
    # Through the moving edge: odom <- base_link at 1.5 s, then base_link <- camera.
    want = rigid_transform(_yaw(15.0), [1236.0, 0.0, 0.0]) @ NUSCENES_RIG["CAM_BACK"].cam2ego
    np.testing.assert_allclose(buf.lookup("odom", "CAM_BACK", T0 + 3 * SEC // 2), want, atol=1e-9)
    assert buf.span("odom", "CAM_BACK") == (T0, T0 + 2 * SEC) and buf.span("base_link", "CAM_BACK") is None
    with pytest.raises(ExtrapolationError):
        buf.lookup("odom", "CAM_BACK", T0 + 3 * SEC)
    bad = transform_msg(_pose(0.0), T0, "odom", "base_link")
    bad.header.stamp.sec = -1
    with pytest.raises(TransformError, match="sec >= 0"):
        buf.set_transform(bad, static=False)


# -- the pipeline at 15 m/s --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def moving_frame():
    """Frame 12 of an ego at 15 m/s (0.18 scale), its stamps, and its motion as /tf and /odom."""
    scene = moving_ego_scene(15.0)
    fr = render_frame(scene, 12, scale=0.18, with_gt=False)
    stamps = {c: int(s) * 1000 for c, s in zip(CAMERA_NAMES, fr.camera_times_us(), strict=True)}
    anchor = stamps["CAM_FRONT"]
    msgs = motion_messages(scene, 0, ego_samples(scene, 0, anchor - SEC, anchor + SEC // 10))
    torch.manual_seed(0)
    model = OSP(get_preset("tiny")).eval()
    return SimpleNamespace(frame=fr, stamps=stamps, anchor=anchor, msgs=msgs, model=model)


def _pipeline(mf, motion: EgoMotion | None, pois: np.ndarray | None = None) -> OccupancyPipeline:
    pts = np.zeros((1, 3), np.float32) if pois is None else pois
    pipe = OccupancyPipeline(mf.model, CAL, CAMERA_NAMES, pois=pts, motion=motion)
    for i, c in enumerate(CAMERA_NAMES):
        pipe.set_intrinsics(c, mf.frame.intrinsics[i], mf.frame.images.shape[1:3])
    return pipe


def _frame_set(mf) -> FrameSet:
    return FrameSet(mf.anchor, {c: Frame(c, mf.stamps[c], mf.frame.images[i]) for i, c in enumerate(CAMERA_NAMES)})


def _fed(mf, mode: str, topics: tuple[str, ...] = ("/tf", "/odom"), until: int | None = None) -> EgoMotion:
    em = _motion(mode)
    for stamp, topic, msg in mf.msgs:
        if topic in topics and (until is None or stamp <= until):
            (em.add_tf if topic == "/tf" else em.add_odometry)(msg)
    return em


@pytest.mark.slow
@pytest.mark.parametrize("source", ["tf", "odometry"])
def test_front_left_projects_where_the_renderer_put_it_only_with_compensation(moving_frame, source) -> None:
    mf, fr = moving_frame, moving_frame.frame
    late = CAMERA_NAMES.index("CAM_FRONT_LEFT")  # fires 42 ms after CAM_FRONT: 0.64 m further on
    # Every surface point CAM_FRONT_LEFT drew, in base_link at the anchor (CAM_FRONT) stamp.
    _, dirs, origins, cos = R._pixel_rays(0.18)
    n, h, w = fr.classes.shape
    dist = np.where(np.isfinite(fr.depth[late]), fr.depth[late] / cos[late], np.inf).reshape(-1)
    seen = np.isfinite(dist)
    at_exposure = origins[late] + dist[seen, None] * dirs[late * h * w : (late + 1) * h * w][seen]
    m = fr.cam2frame[late] @ np.linalg.inv(fr.cam2ego[late])
    points = at_exposure @ m[:3, :3].T + m[:3, 3]
    vv, uu = np.mgrid[0:h, 0:w]
    drawn = np.stack([uu.reshape(-1)[seen] + 0.5, vv.reshape(-1)[seen] + 0.5], 1)  # pixel centres
    assert len(points) > 10_000

    err = {}
    for name, motion in (("with", _fed(mf, source)), ("without", None)):
        res = _pipeline(mf, motion).process(_frame_set(mf))
        assert res.ego_motion == ("none" if motion is None else motion.sources[0].label) and not res.ego_motion_reason
        proj = project_points(points, fr.intrinsics[late][None], res.extrinsics["CAM_FRONT_LEFT"][None], (h, w))
        err[name] = np.linalg.norm(proj.uv[0] - drawn, axis=1)
        np.testing.assert_array_equal(res.extrinsics["CAM_FRONT"], CAL.get("CAM_FRONT"))  # the anchor as calibrated
    # Measured: with 7e-6 px median, 5e-5 px max (50 Hz samples interpolated on a curve);
    # without 12.9 px median, 35 px max at 288x162 (the 38 px median at 1600x900).
    assert np.median(err["with"]) < 1e-3 and err["with"].max() < 1e-2, err["with"].max()
    assert np.median(err["without"]) > 8.0 and err["without"].max() > 25.0, np.median(err["without"])


@pytest.mark.slow
def test_stale_or_missing_motion_runs_the_set_uncompensated_with_the_reason(moving_frame) -> None:
    mf = moving_frame
    pois = np.stack(np.meshgrid(np.arange(-8, 8, 1.6), np.arange(-8, 8, 1.6), [0.2], indexing="ij"), -1)
    pois = pois.reshape(-1, 3).astype(np.float32)
    plain = _pipeline(mf, None, pois).process(_frame_set(mf))
    # Odometry that stopped 0.5 s before the set: stale beyond max_extrapolation (0.1 s).
    stale = _fed(mf, "auto", ("/odom",), until=mf.anchor - SEC // 2)
    assert stale.has_data()
    res = _pipeline(mf, stale, pois).process(_frame_set(mf))
    assert res.ego_motion == "none" and "odometry /odom: stamp" in res.ego_motion_reason
    assert "after the newest sample" in res.ego_motion_reason
    # exact: both run uncompensated, the same computation on the same inputs in this process
    np.testing.assert_array_equal(res.xyz, plain.xyz)
    np.testing.assert_array_equal(res.label, plain.label)
    np.testing.assert_array_equal(res.confidence, plain.confidence)
    # Nothing ever received (auto): as before, without a reason to warn about.
    none = _motion("auto")
    res = _pipeline(mf, none, pois).process(_frame_set(mf))
    assert res.ego_motion == "none" and res.ego_motion_reason == ""
    assert none.idle_reason() == "no /tf between 'odom' and 'base_link', no message on /odom"
    np.testing.assert_array_equal(res.confidence, plain.confidence)
    # Asked for odometry, none came: a reason.
    forced = _motion("odometry")
    assert forced.compensation(mf.anchor, mf.stamps).reason == "odometry /odom: no message on /odom"
    # Stale TF, fresh odometry: the next source in order answers.
    both = _fed(mf, "auto", ("/odom",))
    both.add_tf(tf_message([transform_msg(np.eye(4), mf.anchor - 2 * SEC, "odom", "base_link")]))
    comp = both.compensation(mf.anchor, mf.stamps)
    assert comp.source == "odometry" and comp.label == "odometry /odom"
    assert both.compensation(mf.anchor, mf.stamps).reason == ""
    assert _motion("none").compensation(mf.anchor, mf.stamps).label == "none"


def test_odometry_of_another_body_frame_goes_through_the_static_transform() -> None:
    buf = TransformBuffer()
    lift = rigid_transform(_yaw(0.0), [0.0, 0.0, -0.3])  # base_link 0.3 m below base_footprint, say
    buf.add(static_tf_message({"base_link": ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -0.3))}, 0, "base_footprint"))
    odom = OdometryMotion("/odom", "base_link", lambda target, source: buf.lookup(target, source))
    direct = OdometryMotion("/odom", "base_link")
    for k in range(3):
        footprint = _pose(15.0 * k * 0.02, 2.0 * k)
        odom.add(odometry_msg(footprint, T0 + k * 20_000_000, "odom", "base_footprint"))
        direct.add(odometry_msg(footprint @ lift, T0 + k * 20_000_000, "odom", "base_link"))
    t = T0 + 30_000_000
    np.testing.assert_allclose(odom.pose(t, 0), direct.pose(t, 0), atol=1e-12)
    alone = OdometryMotion("/odom", "base_link")
    alone.add(odometry_msg(np.eye(4), T0, "odom", "base_footprint"))
    with pytest.raises(LookupError, match="child_frame_id 'base_footprint' is not base_frame 'base_link'"):
        alone.pose(T0, 0)


def test_bad_odometry_and_tf_messages_are_refused_with_the_reason() -> None:
    em = _motion()
    good = odometry_msg(_pose(1.0), T0)
    nan = odometry_msg(_pose(1.0), T0)
    nan.pose.pose.position.x = float("nan")
    with pytest.raises(ValueError, match="translation has non-finite values"):
        em.add_odometry(nan)
    skew = odometry_msg(_pose(1.0), T0)
    skew.pose.pose.orientation.w = 2.0
    with pytest.raises(ValueError, match="not a unit quaternion"):
        em.add_odometry(skew)
    nofix = odometry_msg(_pose(1.0), T0, parent="")
    with pytest.raises(ValueError, match="header.frame_id .the fixed frame. must be set"):
        em.add_odometry(nofix)
    same = odometry_msg(_pose(1.0), T0, parent="base_link")
    with pytest.raises(ValueError, match="both 'base_link'"):
        em.add_odometry(same)
    assert not em.has_data()  # none of them got in
    assert em.add_odometry(good) and em.has_data()
    with pytest.raises(ValueError, match="a frame cannot be its own parent"):
        em.add_tf(tf_message([transform_msg(np.eye(4), T0, "odom", "odom")]))


def test_wait_for_is_bounded_and_returns_when_the_motion_arrives() -> None:
    em = _motion()
    t = time.monotonic()
    assert not em.wait_for(T0, 5.0) and time.monotonic() - t < 1.0  # no source: no wait at all
    _straight(em, "/odom", T0, T0 + 40_000_000)
    assert em.wait_for(T0 + 30_000_000, 0.0)  # covered already
    t = time.monotonic()
    assert not em.wait_for(T0 + SEC, 0.2)  # not covered: gives up after the wait
    assert 0.15 < time.monotonic() - t < scaled(5.0)
    later = threading.Timer(0.1, lambda: _straight(em, "/odom", T0 + 60_000_000, T0 + SEC + 20_000_000))
    later.start()
    try:
        assert em.wait_for(T0 + SEC, scaled(10.0))
    finally:
        later.join()


def test_transition_lines_and_diagnostics() -> None:
    em = _motion()
    assert em.transition("none") == (
        True,  # a WARN: nothing to compensate with although ego_motion.source is auto
        "no ego-motion compensation (no /tf between 'odom' and 'base_link', no message on /odom): cameras at their "
        "calibrated extrinsics",
    )
    assert em.transition("none") is None  # once
    warn, line = em.transition("tf odom -> base_link")
    assert not warn and line.startswith("ego-motion compensation from tf odom -> base_link")
    assert em.transition("none", "tf odom -> base_link: stale") is None  # the caller WARNs with the reason
    assert _motion("none").transition("none") == (
        False,
        "no ego-motion compensation (ego_motion.source is none): cameras at their calibrated extrinsics",
    )
    cams = [CameraStatus(c, 12.0, 0.05, True) for c in CAMERA_NAMES]
    b = DiagnosticsBuilder("n")
    summary = b.build(NodeStatus(cams, 1.0, frames_processed=3, ego_motion="none")).status[-1]
    assert (summary.level, summary.message) == (DiagnosticStatus.OK, "ok, 3 frames; no ego-motion compensation")
    reason = "odometry /odom: stamp 10.000000 s is 2.000 s after the newest sample"
    summary = b.build(NodeStatus(cams, 1.0, frames_processed=4, ego_motion="none", ego_motion_reason=reason)).status[-1]
    assert summary.level == DiagnosticStatus.WARN and summary.message == f"no ego-motion compensation ({reason})"
    values = {kv.key: kv.value for kv in summary.values}
    assert values["ego_motion"] == f"none (no ego-motion compensation: {reason})"
    summary = b.build(NodeStatus(cams, 1.0, frames_processed=5, ego_motion="tf odom -> base_link")).status[-1]
    assert summary.message == "ok, 5 frames" and {kv.key: kv.value for kv in summary.values}["ego_motion"] == (
        "tf odom -> base_link"
    )
