"""The node's modes, in this process over a real DDS graph (its own domain): the lifecycle
(managed) variant driven through its lifecycle services, lazy mode, the processing budget in
diagnostics, TF extrinsics (sets dropped until /tf_static reaches every camera, then the
clouds of the YAML calibration exactly), and pois.mode path (the corridor of ~/input/path)."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Path as NavPath
from rclpy.executors import MultiThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2

from osp_interfaces.srv import QueryPoints
from osp_model.corridor import DEFAULT_STEPS, corridor_points
from osp_model.rig import CAMERA_NAMES
from osp_ros.conversions import cloud_to_points, intrinsics_to_camera_info, ns_to_stamp, stamp_to_ns, static_tf_message
from osp_ros.diagnostics import DiagnosticsBuilder
from osp_ros.lifecycle_node import OccupancyLifecycleNode
from osp_ros.occupancy_node import OccupancyNode
from osp_ros.sync import Frame, FrameSet
from osp_ros.topics import nuscenes_image_topic, preset_remaps, remap_args

from helpers import frames
from helpers.node import Reference, make_checkpoint, query_points, query_request
from helpers.procs import random_domain
from helpers.rig import CameraRig, rig_transforms
from helpers.ros_node import BackgroundNode
from helpers.timing import scaled, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NS = "/modes"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny_random.pt"
    make_checkpoint(path)
    return path


class Graph(BackgroundNode):
    """A helper node (the camera rig's publishers, a cloud listener, clients) spinning; the
    node under test joins its executor (`add`)."""

    def __init__(self) -> None:
        super().__init__(
            "osp_test_modes", random_domain(201, 230), executor=partial(MultiThreadedExecutor, num_threads=3)
        )
        self.helper = self.node
        self.rig = CameraRig(self.helper, depth=10)
        self.clouds: list[PointCloud2] = []
        self._cloud_sub = None
        self.start()

    def listen(self, topic: str) -> None:
        self._cloud_sub = self.helper.create_subscription(PointCloud2, topic, self.clouds.append, 10)

    def unlisten(self) -> None:
        self.helper.destroy_subscription(self._cloud_sub)
        self._cloud_sub = None

    def publish_frame(self, i: int) -> None:
        self.rig.publish_frame(i)

    def publish_until(self, done: Any, first: int, timeout: float, what: str, expect_timeout: bool = False) -> int:
        """Publish frames first, first + 1, ... at ~10 Hz until done() (or, with expect_timeout,
        for scaled(timeout) seconds); returns the next frame number."""
        count = [first]

        def step() -> bool:
            if done():
                return True
            self.publish_frame(count[0])
            count[0] += 1
            return False

        try:
            wait_until(step, timeout, what, interval=0.1)
        except AssertionError:
            if not expect_timeout:
                raise
        return count[0]

    def subscriptions_of(self, topic: str, node_name: str = "occupancy_node") -> int:
        infos = self.helper.get_subscriptions_info_by_topic(topic)
        return sum(1 for i in infos if i.node_name == node_name and i.node_namespace == NS)

    def call(self, client: Any, request: Any, timeout: float = 60.0) -> Any:
        return super().call(client, request, timeout)


@pytest.fixture()
def graph() -> Iterator[Graph]:
    g = Graph()
    try:
        yield g
    finally:
        g.close()


def _overrides(checkpoint: Path, **extra: Any) -> list[Parameter]:
    # model.threads 1, as Reference: its clouds compare with Reference's bit for bit
    values = {"model.checkpoint": str(checkpoint), "model.threads": 1, "pois.mode": "boxes", **extra}
    return [Parameter(k, value=v) for k, v in values.items()]


def _frame_set(i: int, size: tuple[int, int]) -> FrameSet:
    return FrameSet(
        frames.T0_NS + i * frames.PERIOD_NS,
        {c: Frame(c, frames.stamp(c, i), frames.jpeg(j, i, size)) for j, c in enumerate(CAMERA_NAMES)},
    )


def _live(st: Any) -> Any:
    """A status with every camera fresh (these tests call _process, not the image callbacks)."""
    return dataclasses.replace(st, cameras=[dataclasses.replace(c, age_s=0.05) for c in st.cameras])


def _feed_infos(node: Any, graph: Graph) -> None:
    for i, cam in enumerate(CAMERA_NAMES):
        node._on_info(cam, intrinsics_to_camera_info(graph.rig.k[i], graph.rig.size, frame_id=cam))


def test_lifecycle_transitions_through_the_lifecycle_services(graph: Graph, checkpoint: Path) -> None:
    args = ["--ros-args", *remap_args(preset_remaps("nuscenes", CAMERA_NAMES))]
    node = OccupancyLifecycleNode(
        context=graph.ctx,
        namespace=NS,
        cli_args=args,
        parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml"),
    )
    graph.add(node)
    fqn = f"{NS}/occupancy_node"
    change = graph.helper.create_client(ChangeState, f"{fqn}/change_state")
    get_state = graph.helper.create_client(GetState, f"{fqn}/get_state")
    image_topic = nuscenes_image_topic("CAM_FRONT")

    def transition(tid: int) -> bool:
        return graph.call(change, ChangeState.Request(transition=Transition(id=tid))).success

    def state() -> int:
        return graph.call(get_state, GetState.Request()).current_state.id

    def has_query_service() -> bool:
        return any(n == f"{fqn}/query_points" for n, _ in graph.helper.get_service_names_and_types())

    try:
        assert state() == State.PRIMARY_STATE_UNCONFIGURED
        assert node.has_parameter("pois.mode") and node.pipeline is None  # declared at construction
        assert transition(Transition.TRANSITION_CONFIGURE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        assert node.get_parameter("pois.mode").value == "boxes" and node.pipeline is not None  # the model is loaded
        assert graph.subscriptions_of(image_topic) == 0 and not has_query_service()

        graph.listen(f"{fqn}/occupancy")
        assert transition(Transition.TRANSITION_ACTIVATE)
        assert state() == State.PRIMARY_STATE_ACTIVE
        wait_until(lambda: graph.subscriptions_of(image_topic) == 1, 30.0, "the image subscription")
        wait_until(has_query_service, 30.0, "the query service")
        sent = graph.publish_until(lambda: graph.clouds, 0, 120.0, "a cloud while active")
        cloud = graph.clouds[-1]
        ref, _ = Reference(checkpoint).process(stamp_to_ns(cloud.header.stamp))
        np.testing.assert_array_equal(cloud_to_points(cloud)["label"], ref.label)

        assert transition(Transition.TRANSITION_DEACTIVATE)
        assert state() == State.PRIMARY_STATE_INACTIVE
        wait_until(lambda: graph.subscriptions_of(image_topic) == 0, 30.0, "the subscription gone")
        processed, clouds = node.node_status().frames_processed, len(graph.clouds)
        # Two seconds of frames (a set takes well under that): none may reach the inactive node.
        graph.publish_until(lambda: False, sent, 2.0, "", expect_timeout=True)
        assert node.node_status().frames_processed == processed and len(graph.clouds) == clouds
        assert node._worker is not None and not node._worker.is_alive()

        assert transition(Transition.TRANSITION_CLEANUP)
        assert state() == State.PRIMARY_STATE_UNCONFIGURED and node.pipeline is None
        assert transition(Transition.TRANSITION_CONFIGURE)  # configure again: the model reloads
        assert state() == State.PRIMARY_STATE_INACTIVE and node.pipeline is not None
        assert transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
        assert state() == State.PRIMARY_STATE_FINALIZED
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_lifecycle_parameters_before_configure_and_diagnostics_while_not_active(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyLifecycleNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml", **{"diagnostics.period": 0.1}),
    )
    reports: list = []
    sub = graph.helper.create_subscription(DiagnosticArray, "/diagnostics", graph.store(reports), 50)
    fqn = f"{NS}/occupancy_node"

    def said(text: str) -> bool:
        return any(s.name == f"{fqn}: occupancy" and s.message.startswith(text) for d in reports for s in d.status)

    try:
        # `ros2 param set` before configure: declared at construction, validated, read at configure.
        assert node.set_parameters([Parameter("pois.voxel_size", value=0.4)])[0].successful
        bad = node.set_parameters([Parameter("pois.voxel_size", value=-1.0)])[0]
        assert not bad.successful
        graph.add(node)
        wait_until(lambda: said("unconfigured (lifecycle): no inputs, no inference"), 30.0, "the unconfigured report")
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.pipeline.pois is not None and node.values["pois.voxel_size"] == 0.4
        wait_until(lambda: said("inactive (lifecycle): no inputs, no inference; activate"), 30.0, "the inactive report")
        status = next(s for d in reports for s in d.status if s.message.startswith("inactive"))
        assert status.level == DiagnosticStatus.OK and {kv.key: kv.value for kv in status.values} == {
            "lifecycle_state": "inactive"
        }
    finally:
        graph.helper.destroy_subscription(sub)
        graph.executor.remove_node(node)
        node.destroy_node()


def test_lifecycle_configure_fails_with_the_reason(graph: Graph, tmp_path: Path) -> None:
    bad = tmp_path / "missing.pt"
    node = OccupancyLifecycleNode(context=graph.ctx, namespace=NS, parameter_overrides=_overrides(bad))
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.pipeline is None and node.cloud_pub is None
    finally:
        node.destroy_node()


def test_lazy_mode_skips_inference_without_subscriber_or_query(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml", lazy=True, lazy_timeout=600.0),
    )
    graph.add(node)
    topic = f"{NS}/occupancy_node/occupancy"
    try:
        _feed_infos(node, graph)
        node._process(_frame_set(0, graph.rig.size))
        st = node.node_status()
        assert (st.skipped_lazy, st.frames_processed, st.lazy_idle) == (1, 0, True)
        # (The frames here go straight to _process: cameras fresh as a live rig's would be.)
        summary = DiagnosticsBuilder().build(_live(st)).status[-1]
        assert summary.level == DiagnosticStatus.OK and summary.message.startswith("idle (lazy: no cloud subscriber")

        graph.listen(topic)
        wait_until(lambda: node.cloud_pub.get_subscription_count() > 0, 30.0, "the cloud subscriber")
        node._process(_frame_set(1, graph.rig.size))
        wait_until(lambda: graph.clouds, 30.0, "the cloud")
        st = node.node_status()
        assert (st.skipped_lazy, st.frames_processed, st.lazy_idle) == (1, 1, False)

        graph.unlisten()
        wait_until(lambda: node.cloud_pub.get_subscription_count() == 0, 30.0, "no cloud subscriber")
        node._process(_frame_set(2, graph.rig.size))
        assert node.node_status().skipped_lazy == 2

        # A zero-stamp query after the idle wakes it but would get frame 1, from before the idle:
        # it waits service.lazy_wait for a newer frame, and none comes here, so it is refused.
        node.set_parameters([Parameter("service.lazy_wait", value=0.3)])
        resp = node._query_response(query_request(query_points()[:20]), QueryPoints.Response())
        assert not resp.success and "lazy: the newest cached frame is from before the node idled" in resp.message
        assert "no new frame came within service.lazy_wait (0.3 s)" in resp.message
        one = node.pipeline.frame_stamp(0, 0)  # frame 1 is still there for a query that names it
        old = node._query_response(query_request(query_points()[:20], stamp_ns=one), QueryPoints.Response())
        assert old.success and stamp_to_ns(old.frame_stamp) == one, old.message
        node._process(_frame_set(3, graph.rig.size))  # the query woke it: frame 3 is inferred
        st = node.node_status()
        assert (st.skipped_lazy, st.frames_processed) == (2, 2)
        resp = node._query_response(query_request(query_points()[:20]), QueryPoints.Response())
        assert resp.success and stamp_to_ns(resp.frame_stamp) == node.pipeline.frame_stamp(0, 0) != one
        # While a query waits, a frame that comes in time answers it.
        node.set_parameters([Parameter("lazy_timeout", value=0.0), Parameter("service.lazy_wait", value=30.0)])
        node._process(_frame_set(4, graph.rig.size))  # idle again (skipped)
        node.set_parameters([Parameter("lazy_timeout", value=600.0)])
        waiter = threading.Timer(0.3, lambda: node._process(_frame_set(5, graph.rig.size)))
        waiter.start()
        resp = node._query_response(query_request(query_points()[:20]), QueryPoints.Response())
        waiter.join()
        assert resp.success and stamp_to_ns(resp.frame_stamp) == node.pipeline.frame_stamp(0, 0), resp.message
        assert node.node_status().frames_processed == 3
        node.set_parameters([Parameter("service.lazy_wait", value=2.0)])
        node.set_parameters([Parameter("lazy_timeout", value=0.0)])  # the query is now too long ago
        node._process(_frame_set(6, graph.rig.size))
        assert node.node_status().skipped_lazy == 4
        node.set_parameters([Parameter("lazy", value=False)])
        node._process(_frame_set(7, graph.rig.size))
        assert node.node_status().frames_processed == 4
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_lazy_mode_drops_the_image_subscriptions_while_idle(graph: Graph, checkpoint: Path) -> None:
    args = ["--ros-args", *remap_args(preset_remaps("nuscenes", CAMERA_NAMES))]
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        cli_args=args,
        parameter_overrides=_overrides(checkpoint, extrinsics_source="yaml", lazy=True, lazy_timeout=0.5),
    )
    graph.add(node)
    image, info = nuscenes_image_topic("CAM_BACK"), "/CAM_BACK/camera_info"
    try:
        wait_until(lambda: node.node_status().lazy_asleep, 30.0, "lazy mode asleep")
        wait_until(lambda: graph.subscriptions_of(info) == 1, 30.0, "the CameraInfo subscription")
        # The graph sees no image subscription while CameraInfo's stays (small; the intrinsics stay fresh).
        wait_until(lambda: graph.subscriptions_of(image) == 0, 30.0, "the image subscription dropped")
        _feed_infos(node, graph)
        st = _live(node.node_status())
        assert st.lazy_asleep and st.frames_processed == 0
        report = DiagnosticsBuilder().build(st)
        assert [s.level for s in report.status] == [DiagnosticStatus.OK] * 7, [s.message for s in report.status]
        assert report.status[0].message == "idle (lazy: not subscribed)"
        assert report.status[-1].message.startswith("idle (lazy")
        values = {kv.key: kv.value for kv in report.status[-1].values}
        assert values["lazy_subscribed"] == "False"

        graph.listen(f"{NS}/occupancy_node/occupancy")  # a subscriber wakes it
        wait_until(lambda: graph.subscriptions_of(image) == 1, 30.0, "the image subscription back")
        nxt = graph.publish_until(lambda: graph.clouds, 0, 120.0, "a cloud after waking")
        st = node.node_status()
        assert not st.lazy_asleep and list(st.last_missing) == []  # the first set after waking: all six
        graph.unlisten()
        wait_until(lambda: graph.subscriptions_of(image) == 0, 30.0, "dropped again")

        # A query wakes it, and waits (service.lazy_wait) for a frame from after the idle.
        before = node.pipeline.frame_stamp(0, 0)
        node.set_parameters([Parameter("service.lazy_wait", value=float(scaled(60.0)))])
        got: list = []
        ask = threading.Thread(target=lambda: got.append(node._query_response(query_request(query_points()[:20]),
                                                                              QueryPoints.Response())))  # fmt: skip
        ask.start()
        wait_until(lambda: graph.subscriptions_of(image) == 1, 30.0, "back for the query")
        graph.publish_until(lambda: not ask.is_alive(), nxt, 120.0, "the query answered after waking")
        ask.join()
        assert got[0].success and stamp_to_ns(got[0].frame_stamp) > before, got[0].message
        wait_until(lambda: graph.subscriptions_of(image) == 0, 30.0, "dropped after lazy_timeout")
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def test_a_frame_over_the_processing_budget_makes_diagnostics_warn(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx,
        namespace=NS,
        parameter_overrides=_overrides(
            checkpoint, **{"extrinsics_source": "yaml", "diagnostics.max_processing_time": 0.0}
        ),
    )
    try:
        _feed_infos(node, graph)
        builder = DiagnosticsBuilder()
        node._process(_frame_set(0, graph.rig.size))
        summary = builder.build(_live(node.node_status())).status[-1]
        assert summary.level == DiagnosticStatus.OK  # no budget
        node.set_parameters([Parameter("diagnostics.max_processing_time", value=1e-6)])
        node._process(_frame_set(1, graph.rig.size))
        st = _live(node.node_status())
        assert st.slow_frames == 1 and st.last_slow_s == st.processing_s > 1e-6
        summary = builder.build(st).status[-1]
        assert summary.level == DiagnosticStatus.WARN
        assert (
            f"1 frame(s) over diagnostics.max_processing_time 1e-06 s (last {st.last_slow_s:.3f} s)" in summary.message
        )
        values = {kv.key: kv.value for kv in summary.values}
        assert values["slow_frames"] == "1" and float(values["processing_ms"]) == pytest.approx(
            st.processing_s * 1e3, abs=0.1
        )
        assert builder.build(st).status[-1].level == DiagnosticStatus.OK  # news once: the next report is OK
    finally:
        node.destroy_node()


def test_tf_extrinsics_drop_sets_until_tf_static_reaches_every_camera(graph: Graph, checkpoint: Path) -> None:
    node = OccupancyNode(
        context=graph.ctx, namespace=NS, parameter_overrides=_overrides(checkpoint, extrinsics_source="tf")
    )
    ref = Reference(checkpoint)
    try:
        _feed_infos(node, graph)
        node._process(_frame_set(0, graph.rig.size))
        st = node.node_status()
        assert st.frames_processed == 0
        assert st.dropped == {
            "no extrinsics "
            + "; ".join(f"{c}: waiting for /tf_static (frame {c!r} in 'base_link')" for c in CAMERA_NAMES): 1
        }
        rig = rig_transforms()
        node._on_tf_static(static_tf_message({c: rig[c] for c in CAMERA_NAMES[:5]}, 0, "base_link"))
        node._process(_frame_set(1, graph.rig.size))
        reason = "no extrinsics CAM_BACK_RIGHT: waiting for /tf_static (frame 'CAM_BACK_RIGHT' in 'base_link')"
        assert node.node_status().dropped[reason] == 1
        node._on_tf_static(static_tf_message({"CAM_BACK_RIGHT": rig["CAM_BACK_RIGHT"]}, 0, "/base_link"))
        for cam in CAMERA_NAMES:  # /tf_static gives exactly the YAML calibration's matrices
            np.testing.assert_array_equal(node.extrinsics.get(cam), ref.extrinsics.get(cam))
        graph.listen(f"{NS}/occupancy_node/occupancy")
        graph.add(node)
        wait_until(lambda: node.cloud_pub.get_subscription_count() > 0, 30.0, "the cloud subscriber")
        node._process(_frame_set(2, graph.rig.size))
        wait_until(lambda: graph.clouds, 30.0, "the cloud")
        expect, _ = ref.process(frames.T0_NS + 2 * frames.PERIOD_NS)
        got = cloud_to_points(graph.clouds[-1])
        np.testing.assert_array_equal(got["xyz"], expect.xyz)
        np.testing.assert_array_equal(got["label"], expect.label)
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()


def _path_msg(xy: list[tuple[float, float]], frame: str, stamp_ns: int) -> NavPath:
    msg = NavPath()
    msg.header.frame_id, msg.header.stamp = frame, ns_to_stamp(stamp_ns)
    for x, y in xy:
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y = float(x), float(y)
        msg.poses.append(p)
    return msg


def test_path_mode_follows_the_newest_path_and_keeps_the_corridor_of_a_bad_one(graph: Graph, checkpoint: Path) -> None:
    over = _overrides(
        checkpoint, extrinsics_source="yaml", publish_free=True, **{"pois.mode": "path", "path.max_length": 12.0}
    )
    node = OccupancyNode(context=graph.ctx, namespace=NS, parameter_overrides=over)
    ref = Reference(checkpoint)
    stamp = [frames.T0_NS + i * frames.PERIOD_NS for i in range(6)]
    try:
        _feed_infos(node, graph)
        node._process(_frame_set(0, graph.rig.size))  # no path yet: the set is dropped, saying why
        st = node.node_status()
        assert st.frames_processed == 0 and st.dropped == {"pois.mode path: no usable path yet": 1}
        assert st.pois_problem == "no path received on ~/input/path yet" and st.corridor_points is None

        graph.listen(f"{NS}/occupancy_node/occupancy")
        graph.add(node)
        wait_until(lambda: node.cloud_pub.get_subscription_count() > 0, 30.0, "the cloud subscriber")
        # The path arrives over DDS on ~/input/path, a curve ahead and to the left.
        xy = [(2.0, 0.0), (6.0, 0.5), (10.0, 2.0), (14.0, 4.0)]
        pub = graph.helper.create_publisher(NavPath, f"{NS}/occupancy_node/input/path", 1)
        wait_until(lambda: pub.get_subscription_count() > 0, 30.0, "the node's path subscription")
        pub.publish(_path_msg(xy, "base_link", stamp[1]))
        wait_until(lambda: node._path is not None, 30.0, "the path at the node")
        node._process(_frame_set(1, graph.rig.size))
        wait_until(lambda: graph.clouds, 30.0, "the cloud")
        corridor = corridor_points(np.array(xy), 1.2, (0.2, 2.2), 12.0, DEFAULT_STEPS)
        st = node.node_status()
        assert (st.pois_problem, st.corridor_points) == ("", len(corridor.points))
        ref.pipeline(corridor.points).configure(publish_free=True)  # as the node's publish_free
        expect, _ = ref.process(stamp[1], box=corridor.points)
        got = cloud_to_points(graph.clouds[-1])
        assert len(got["xyz"]) > 0.5 * len(corridor.points)  # most of it in front of CAM_FRONT
        np.testing.assert_array_equal(got["xyz"], expect.xyz)
        np.testing.assert_array_equal(got["label"], expect.label)

        # An unusable newest path: the previous corridor stays, diagnostics WARN with the reason.
        for bad, reason in (
            (_path_msg([(3.0, 0.0)], "base_link", stamp[2]), "the path has 1 pose(s)"),
            (_path_msg(xy, "map", stamp[2]), "the path's frame 'map' is unreachable"),
            (_path_msg(xy, "base_link", stamp[2] - 3 * 10**9), "stale: 3.00 s older than the set"),
        ):
            node._on_path(bad)
            n = len(graph.clouds)
            node._process(_frame_set(2, graph.rig.size))
            wait_until(lambda n=n: len(graph.clouds) > n, 30.0, "the cloud")
            np.testing.assert_array_equal(cloud_to_points(graph.clouds[-1])["xyz"], expect.xyz)
            st = node.node_status()
            assert reason in st.pois_problem and st.corridor_points == len(corridor.points)
            summary = DiagnosticsBuilder().build(_live(st)).status[-1]
            assert summary.level == DiagnosticStatus.WARN and "pois.mode path: " + st.pois_problem in summary.message

        # A new path, and the next set decodes its corridor; the band is the parameters'.
        node.set_parameters([Parameter("path.z_max", value=1.4), Parameter("path.voxels", value=[0.4])])
        node._on_path(_path_msg([(0.0, -1.0), (8.0, -1.0)], "base_link", stamp[3]))
        n = len(graph.clouds)
        node._process(_frame_set(3, graph.rig.size))
        wait_until(lambda: len(graph.clouds) > n, 30.0, "the cloud")
        second = corridor_points(np.array([(0.0, -1.0), (8.0, -1.0)]), 1.2, (0.2, 1.4), 12.0, ((np.inf, 0.4),))
        assert node.node_status().corridor_points == len(second.points) == 20 * 6 * 3
        got = cloud_to_points(graph.clouds[-1])["xyz"]
        assert set(map(tuple, got)) <= set(map(tuple, second.points)) and len(got) > 0
        bad = node.set_parameters([Parameter("path.voxels", value=[0.4, 10.0])])[0]
        assert not bad.successful and "odd count" in bad.reason
        bad = node.set_parameters([Parameter("path.footprint", value=[3.9, -1.0, -1.0, 1.0])])[0]
        assert not bad.successful and "x_max > x_min" in bad.reason and node.values["path.footprint"] == [0.0] * 4
    finally:
        graph.executor.remove_node(node)
        node.destroy_node()
