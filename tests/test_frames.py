"""Geometry a vehicle can trust (issue 26): no calibration is adopted on its own, frames are
checked, TF decides. In this process over a real DDS graph (its own domain) where the
timing matters (/tf_static arriving late, or never), by direct calls elsewhere."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from tf2_msgs.msg import TFMessage

from osp_interfaces.srv import QueryPoints
from osp_model.geometry import matrix_to_quaternion, rigid_transform
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.calibration import StaticTransformExtrinsics
from osp_ros.conversions import cloud_to_points, intrinsics_to_camera_info, stamp_to_ns, static_tf_message
from osp_ros.occupancy_node import OccupancyNode
from osp_ros.sync import Frame, FrameSet

from helpers import frames
from helpers.node import Reference, make_checkpoint, query_points, query_request
from helpers.procs import REPO, random_domain
from helpers.rig import CameraRig, rig_transforms
from helpers.ros_node import BackgroundNode
from helpers.timing import scaled, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NS = "/frames"
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny_random.pt"
    make_checkpoint(path)
    return path


class Graph(BackgroundNode):
    """The camera rig's publishers, a cloud and a diagnostics listener; the node joins (`add`)."""

    def __init__(self) -> None:
        super().__init__("osp_test_frames", random_domain(201, 230), partial(MultiThreadedExecutor, num_threads=3))
        self.rig = CameraRig(self.node, depth=10)
        self.clouds: list[PointCloud2] = []
        self.diags: list[DiagnosticArray] = []
        self.tf_pub = self.node.create_publisher(TFMessage, "/tf_static", LATCHED)
        self.node.create_subscription(PointCloud2, f"{NS}/occupancy_node/occupancy", self.store(self.clouds), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.store(self.diags), 10)
        self.start()

    def publish_for(self, seconds: float, first: int) -> int:
        """Frames first, first + 1, ... at ~10 Hz for scaled(seconds); returns the next number."""
        i, end = first, time.monotonic() + scaled(seconds)
        while time.monotonic() < end:
            self.rig.publish_frame(i)
            i += 1
            time.sleep(0.1)
        return i


@pytest.fixture()
def graph() -> Iterator[Graph]:
    g = Graph()
    try:
        yield g
    finally:
        g.close()


def _overrides(checkpoint: Path, **extra: Any) -> list[Parameter]:
    values = {"model.checkpoint": str(checkpoint), "model.threads": 1, "pois.mode": "boxes", **extra}
    return [Parameter(k, value=v) for k, v in values.items()]


def _remaps() -> list[str]:
    from osp_ros.topics import preset_remaps, remap_args

    return ["--ros-args", *remap_args(preset_remaps("nuscenes", CAMERA_NAMES))]


def _other_rig() -> dict[str, tuple]:
    """A rig that is not nuScenes': each camera 0.4 m higher and the whole rig turned 20 degrees
    about z (a forward camera looks 20 degrees left), as {camera: (rotation wxyz, translation)}."""
    turn = (math.cos(math.radians(10)), 0.0, 0.0, math.sin(math.radians(10)))
    out = {}
    for c in CAMERA_NAMES:
        m = rigid_transform(turn, [0.0, 0.0, 0.4]) @ NUSCENES_RIG[c].cam2ego
        out[c] = (matrix_to_quaternion(m[:3, :3]), m[:3, 3])
    return out


def _frame_set(i: int, size: tuple[int, int]) -> FrameSet:
    return FrameSet(
        frames.T0_NS + i * frames.PERIOD_NS,
        {c: Frame(c, frames.stamp(c, i), frames.jpeg(j, i, size)) for j, c in enumerate(CAMERA_NAMES)},
    )


def _feed_infos(node: Any, graph: Graph, frame_ids: dict[str, str] | None = None) -> None:
    for i, cam in enumerate(CAMERA_NAMES):
        fid = (frame_ids or {}).get(cam, cam)
        node._on_info(cam, intrinsics_to_camera_info(graph.rig.k[i], graph.rig.size, frame_id=fid))


def _summary(node: Any) -> DiagnosticStatus:
    return node._diag.build(node.node_status()).status[-1]


def _same_cloud(cloud: PointCloud2, ref: Reference) -> bool:
    expect, _ = ref.process(stamp_to_ns(cloud.header.stamp))
    got = cloud_to_points(cloud)
    return got["xyz"].shape == expect.xyz.shape and bool(
        np.array_equal(got["xyz"], expect.xyz) and np.array_equal(got["label"], expect.label)
    )


def test_late_tf_static_of_another_rig_puts_every_later_cloud_in_that_rig(graph: Graph, checkpoint: Path) -> None:
    """The issue's drive: default parameters (auto, no calibration_file), /tf_static of a rig
    that is not nuScenes' published well after the node started: no cloud before it, every
    cloud after it in that rig's geometry, never in the shipped nuScenes calibration's."""
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        cli_args=_remaps(),
        parameter_overrides=_overrides(checkpoint, extrinsics_wait=0.3),
    )
    try:
        graph.add(node)
        nxt = graph.publish_for(2.0, 0)  # well past extrinsics_wait and the start-up grace
        assert graph.clouds == [] and node.node_status().frames_processed == 0
        dropped = node.node_status().dropped
        reason = "no extrinsics CAM_FRONT: waiting for /tf_static (frame 'CAM_FRONT' in 'base_link')"
        assert any(r.startswith(reason) for r in dropped), dropped
        assert node.extrinsics.choice is None  # the shipped nuScenes calibration was not taken

        other = _other_rig()
        graph.tf_pub.publish(static_tf_message(other, frames.T0_NS, "base_link"))
        wait_until(lambda: node.extrinsics.choice == "tf", 30.0, "the switch to /tf_static")
        first_after = len(graph.clouds)
        while len(graph.clouds) < first_after + 3:
            nxt = graph.publish_for(0.5, nxt)
            assert nxt < 400, "no clouds after /tf_static came"
        ref = Reference(checkpoint)
        nuscenes = Reference(checkpoint)
        tf = StaticTransformExtrinsics("base_link")
        tf.add(static_tf_message(other, 0, "base_link"))
        ref.extrinsics = tf
        clouds = list(graph.clouds)
        assert clouds, "no clouds"
        for cloud in clouds:  # every cloud: none was published before TF came
            assert _same_cloud(cloud, ref), f"cloud {stamp_to_ns(cloud.header.stamp)} not in the rig's geometry"
        assert not all(_same_cloud(c, nuscenes) for c in clouds)  # the test can tell the two rigs apart
        assert node.extrinsics.in_use == "tf"
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_tf_static_never_coming_and_no_calibration_file_gives_no_cloud_a_warn_and_no_crash(
    graph: Graph, checkpoint: Path
) -> None:
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        cli_args=_remaps(),
        parameter_overrides=_overrides(checkpoint, extrinsics_wait=0.2, **{"diagnostics.period": 0.2}),
    )
    try:
        graph.add(node)
        graph.publish_for(2.5, 0)
        assert graph.clouds == [] and node.node_status().frames_processed == 0
        st = node.node_status()
        assert st.extrinsics == "waiting for /tf_static"
        assert sum(n for r, n in st.dropped.items() if r.startswith("no extrinsics CAM_FRONT: waiting")) > 0

        def warned(d: DiagnosticArray) -> bool:
            s = d.status[-1]
            return s.level == DiagnosticStatus.WARN and "no extrinsics: waiting for /tf_static to reach" in s.message

        wait_until(lambda: any(warned(d) for d in list(graph.diags)), 30.0, "the WARN on /diagnostics")
        msg = next(d for d in graph.diags if warned(d)).status[-1].message
        assert "CAM_FRONT (frame 'CAM_FRONT')" in msg and "CAM_BACK_RIGHT (frame 'CAM_BACK_RIGHT')" in msg
        report = next(d for d in graph.diags if warned(d))
        # Status names carry the fully qualified node name: two namespaces never collide.
        assert [s.name for s in report.status] == [f"{NS}/occupancy_node: camera {c}" for c in CAMERA_NAMES] + [
            f"{NS}/occupancy_node: occupancy"
        ]
        values = {kv.key: kv.value for kv in report.status[-1].values}
        assert values["extrinsics"] == "waiting for /tf_static"
        # The node is alive and answers, with the reason.
        res = node._query_response(query_request(query_points()), QueryPoints.Response())
        assert not res.success and res.message
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_a_users_yaml_warns_while_tf_differs_and_gives_way_to_tf(graph: Graph, checkpoint: Path) -> None:
    calib = REPO / "config" / "calibration_nuscenes.yaml"  # the user's file (here, nuScenes')
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(checkpoint, calibration_file=str(calib), extrinsics_wait=0.0),
    )
    try:
        _feed_infos(node, graph)
        node._housekeeping()  # the wait (0 s) is over: the user's YAML until TF reaches every camera
        assert node.extrinsics.choice == "yaml" and "extrinsics" not in _summary(node).message
        other = _other_rig()
        node._on_tf_static(static_tf_message({c: other[c] for c in CAMERA_NAMES[:5]}, 0, "base_link"))
        node._housekeeping()
        summary = _summary(node)
        assert summary.level != DiagnosticStatus.OK and node.extrinsics.choice == "yaml"
        assert f"extrinsics in use ({calib}) differ from /tf_static: CAM_FRONT by " in summary.message
        assert "20.00 deg" in summary.message and "CAM_BACK_RIGHT by" not in summary.message
        node._on_tf_static(static_tf_message({"CAM_BACK_RIGHT": other["CAM_BACK_RIGHT"]}, 0, "base_link"))
        node._housekeeping()
        assert node.extrinsics.choice == "tf"
        values = {kv.key: kv.value for kv in _summary(node).values}
        assert values["extrinsics"].startswith(f"tf; switched from {calib} at ")
        for c in CAMERA_NAMES:
            np.testing.assert_allclose(node.extrinsics.get(c)[:3, 3], other[c][1], atol=1e-12)
        assert "differ from /tf_static" not in _summary(node).message
    finally:
        node.destroy_node()


def test_a_body_frame_in_place_of_an_optical_frame_warns(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx, namespace=NS, parameter_overrides=_overrides(checkpoint, extrinsics_source="tf")
    )
    try:
        _feed_infos(node, graph, {"CAM_FRONT": "camera_link"})
        tf = {c: t for c, t in rig_transforms().items() if c != "CAM_FRONT"}
        tf["camera_link"] = ((1.0, 0.0, 0.0, 0.0), tuple(NUSCENES_RIG["CAM_FRONT"].translation))  # x fwd, z up
        node._on_tf_static(static_tf_message(tf, 0, "base_link"))
        summary = _summary(node)
        assert summary.level != DiagnosticStatus.OK  # (no image came either: ERROR, all stale)
        assert "CAM_FRONT: frame 'camera_link' does not look like an optical frame" in summary.message
        assert "x forward, y left, z up" in summary.message
        assert summary.message.count("does not look like an optical frame") == 1  # the optical ones pass
    finally:
        node.destroy_node()


def test_camera_info_size_mismatch_drops_that_camera_and_new_intrinsics_are_taken(
    graph: Graph, checkpoint: Path
) -> None:
    node = OccupancyNode(
        context=graph.ctx, namespace=NS, parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml")
    )
    try:
        _feed_infos(node, graph)
        h, w = graph.rig.size
        k_half = graph.rig.k[3].copy()
        k_half[:2] /= 2
        half = intrinsics_to_camera_info(k_half, (h // 2, w // 2), frame_id="CAM_BACK")
        node._on_info("CAM_BACK", half)  # CameraInfo for half-size images; the images stay full size
        node._process(_frame_set(0, graph.rig.size))
        cams = {c.name: c for c in node.node_status().cameras}
        assert cams["CAM_BACK"].bad_images == 1
        assert cams["CAM_BACK"].last_image_error == (
            f"bad image: it is {w}x{h} but its CameraInfo says {w // 2}x{h // 2}"
        )
        assert list(node.node_status().last_missing) == ["CAM_BACK"]  # the set ran without it
        # Intrinsics that change at run time are taken (a zoom, a re-calibration).
        k = graph.rig.k[0].copy()
        k[0, 0] *= 1.1
        node._on_info("CAM_FRONT", intrinsics_to_camera_info(k, graph.rig.size, frame_id="CAM_FRONT"))
        np.testing.assert_array_equal(node.pipeline.intrinsics("CAM_FRONT")[0], k)
        node._on_info("CAM_BACK", intrinsics_to_camera_info(graph.rig.k[3], graph.rig.size, frame_id="CAM_BACK"))
        node._process(_frame_set(1, graph.rig.size))
        st = node.node_status()
        assert st.frames_processed == 2 and list(st.last_missing) == []
    finally:
        node.destroy_node()


def _tf_samples(stamps_ns: list[int], xs: list[float], parent: str = "map") -> TFMessage:
    """/tf of `parent` -> base_link: the ego turned 90 degrees, at x = xs[i], y = 50 at each stamp."""
    from geometry_msgs.msg import TransformStamped

    from osp_ros.conversions import ns_to_stamp

    out = TFMessage()
    for stamp, x in zip(stamps_ns, xs, strict=True):
        t = TransformStamped()
        t.header.stamp, t.header.frame_id, t.child_frame_id = ns_to_stamp(stamp), parent, "base_link"
        t.transform.translation.x, t.transform.translation.y = x, 50.0
        t.transform.rotation.w = t.transform.rotation.z = math.sqrt(0.5)
        out.transforms.append(t)
    return out


def _map_from_base(x: float) -> np.ndarray:
    return rigid_transform((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), [x, 50.0, 0.0])


def test_output_frame_moves_the_cloud_through_tf_at_the_anchor_stamp(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml", output_frame="map"),
    )
    ref = Reference(checkpoint)
    try:
        _feed_infos(node, graph)
        graph.add(node)
        wait_until(lambda: node.cloud_pub.get_subscription_count() > 0, 30.0, "the cloud subscriber")
        node._process(_frame_set(0, graph.rig.size))  # no /tf yet: map is unreachable
        reason = "output_frame 'map' unreachable from 'base_link'"
        assert node.node_status().dropped == {reason: 1} and node.node_status().frames_processed == 0
        anchor = frames.T0_NS + frames.PERIOD_NS
        node._on_tf(_tf_samples([anchor - 50_000_000, anchor + 50_000_000], [100.0, 101.0]))
        node._process(_frame_set(1, graph.rig.size))
        wait_until(lambda: graph.clouds, 30.0, "the cloud")
        cloud = graph.clouds[-1]
        assert cloud.header.frame_id == "map" and stamp_to_ns(cloud.header.stamp) == anchor
        expect, _ = ref.process(anchor)
        got = cloud_to_points(cloud)
        m = _map_from_base(100.5)  # halfway between the two samples
        np.testing.assert_allclose(got["xyz"], expect.xyz @ m[:3, :3].T + m[:3, 3], atol=1e-4)
        np.testing.assert_array_equal(got["label"], expect.label)
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_query_points_are_answered_in_the_requests_frame(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx, namespace=NS, parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml")
    )
    try:
        _feed_infos(node, graph)
        node._process(_frame_set(0, graph.rig.size))
        anchor = frames.T0_NS
        node._on_tf(_tf_samples([anchor - 50_000_000, anchor + 50_000_000], [200.0, 200.0], parent="odom"))
        q = query_points()
        in_base = node._query_response(query_request(q, anchor), QueryPoints.Response())
        assert in_base.success, in_base.message
        m = _map_from_base(200.0)
        q_odom = (q.astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        in_odom = node._query_response(query_request(q_odom, anchor, frame_id="odom"), QueryPoints.Response())
        assert in_odom.success, in_odom.message
        assert in_odom.cloud.header.frame_id == "odom"
        a, b = cloud_to_points(in_base.cloud), cloud_to_points(in_odom.cloud)
        np.testing.assert_array_equal(b["xyz"], q_odom)  # the points as given
        assert (a["label"] == b["label"]).mean() >= 0.99  # the same places (to float32 rounding)
        np.testing.assert_allclose(a["confidence"], b["confidence"], atol=2e-3)
        assert (b["label"] != 255).sum() > 100  # most points are seen
        bad = node._query_response(query_request(q, anchor, frame_id="nowhere"), QueryPoints.Response())
        assert not bad.success
        assert bad.message.startswith("frame_id 'nowhere': TF cannot reach it from 'base_link' at 1000.000000000 s")
    finally:
        node.destroy_node()


def test_waits_run_on_the_nodes_clock(graph: Graph, checkpoint: Path, monkeypatch) -> None:
    """tf2's semantics: extrinsics_wait and ego_motion.wait count on the node's clock (sim time
    under a bag), not on the wall: a clock running fast ends them sooner in wall terms."""
    from osp_ros import ego_motion
    from osp_ros.ego_motion import EgoMotion, OdometryMotion

    calib = REPO / "config" / "calibration_nuscenes.yaml"
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(checkpoint, calibration_file=str(calib), extrinsics_wait=5.0),
    )
    try:
        clock = [100 * 10**9]
        monkeypatch.setattr(node, "_clock_ns", lambda: clock[0])
        node._clock_start_ns = clock[0]
        node._housekeeping()
        assert node.extrinsics.choice is None  # 0 s of the node's clock
        clock[0] += 6 * 10**9  # six seconds of sim time pass (a bag played fast): the wall barely moved
        node._housekeeping()
        assert node.extrinsics.choice == "yaml"
    finally:
        node.destroy_node()

    # ego_motion.wait: each wait on the condition is short (the clock is polled), and the wait
    # ends when the node's clock, not the wall, has run timeout_s.
    motion = EgoMotion("auto", odometry=OdometryMotion("/odom", "base_link"))
    for msg in frames.odometry(0):
        motion.add_odometry(msg)  # samples of frame 0: frame 50 is not covered
    fake = {"clock": 10**9, "wall": 0.0}
    waits: list[float] = []

    def wait(timeout: float) -> bool:
        waits.append(timeout)
        fake["clock"] += 20_000_000  # the node's clock runs 20 ms per wait ...
        fake["wall"] += 0.001  # ... while the wall runs 1 ms
        return False

    monkeypatch.setattr(motion._cond, "wait", wait)
    monkeypatch.setattr(ego_motion.time, "monotonic", lambda: fake["wall"])
    far = frames.T0_NS + 50 * frames.PERIOD_NS
    assert motion.wait_for(far, 0.05, clock_ns=lambda: fake["clock"]) is False
    assert len(waits) == 3 and max(waits) <= ego_motion.CLOCK_POLL_S  # 60 ms of clock, 3 ms of wall
    waits.clear()
    # A clock that does not run (paused sim time): the wall cap ends it.
    fake["wall"] = 0.0

    def wall_only(timeout: float) -> bool:
        waits.append(timeout)
        fake["wall"] += timeout
        return False

    monkeypatch.setattr(motion._cond, "wait", wall_only)
    assert motion.wait_for(far, 0.05, clock_ns=lambda: 7) is False
    assert fake["wall"] == pytest.approx(min(0.5, ego_motion.WALL_CAP_S), abs=0.01)  # 10 x timeout, capped
    fake["wall"] = 0.0
    assert motion.wait_for(far, 0.05, clock_ns=lambda: 0) is False  # no /clock yet: wall time
    assert fake["wall"] == pytest.approx(0.05, abs=1e-9)
