"""The occupancy node across real processes: a fake camera rig publishes six JPEG streams,
CameraInfo, /clock, /tf_static and the odometry of an ego at 15 m/s under nuScenes bag names;
the node runs in its own process with a random `tiny` checkpoint, in a namespace, with the
shipped `/**:` params file and the `nuscenes` remap preset, taking its extrinsics from the
live /tf_static and its ego motion from /odom; this process checks the cloud (equal to an
in-process pipeline on the YAML calibration given the same odometry: TF gives the same
extrinsics), the query service, remote parameter changes, QoS overrides, diagnostics, the
odometry stopping and coming back, and shutdown. Every process gets its own ROS_DOMAIN_ID and localhost-only discovery.

Also here, without ROS processes: the params file mirrors osp_ros.params, the launch file's
arguments and remaps (with stand-ins for launch and launch_ros, which are not on PyPI), the
Fast DDS profile is what its comment says.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import ReliabilityPolicy
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from osp_interfaces.srv import QueryPoints
from osp_model.classes import CLASS_NAMES, FREE
from osp_model.pois import box_points
from osp_model.rig import CAMERA_NAMES
from osp_ros.conversions import cloud_to_points, stamp_to_ns
from osp_ros.diagnostics import CameraStatus, DiagnosticsBuilder, NodeStatus, RateMeter
from osp_ros.params import DEFAULTS, PARAMS
from osp_ros.poi_params import parse_poi_params
from osp_ros.sync import Frame, FrameSet
from osp_ros.tools.load_test import cpu_seconds
from osp_ros.topics import preset_remaps, remap_args

from helpers import frames
from helpers.launch_fakes import fake_launch_modules
from helpers.node import BOX, VOXEL, Reference, make_checkpoint, query_points, query_request
from helpers.procs import random_domain, ros_env, stop
from helpers.ros_node import BackgroundNode
from helpers.timing import read_text, scaled, wait_for_text, wait_until

pytestmark = [pytest.mark.ros]

REPO = Path(__file__).resolve().parents[1]
HELPERS = Path(__file__).resolve().parent / "helpers"
SERVICE_MAX = 5000
NAMESPACE = "/perception"
NODE = f"{NAMESPACE}/occupancy_node"
RELIABLE_CAMERA = "CAM_FRONT_LEFT"  # its image subscription gets a QoS override to reliable


# -- files -----------------------------------------------------------------------------------


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_params_file_mirrors_the_declared_defaults() -> None:
    doc = yaml.safe_load((REPO / "config" / "osp.params.yaml").read_text())
    assert list(doc) == ["/**"]  # applies whatever the node's name and namespace
    values = _flatten(doc["/**"]["ros__parameters"])
    assert values == DEFAULTS
    for name, v in values.items():  # same types too: ROS parameters are statically typed
        assert type(v) is type(DEFAULTS[name]), name
    assert all(p.description for p in PARAMS)


def test_launch_file_arguments_namespace_and_remaps(monkeypatch, tmp_path: Path) -> None:
    for name, mod in fake_launch_modules(REPO).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("osp_launch", REPO / "launch" / "osp.launch.py")
    launch_file = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_file)
    desc = launch_file.generate_launch_description()
    actions = desc.args[0]
    declared = {a.kwargs.get("default_value", a.args[0] if a.args else None): a for a in actions}
    names = [a.args[0] for a in actions if type(a).__name__ == "DeclareLaunchArgument"]
    assert names == [
        "params_file",
        "namespace",
        "node_name",
        "inputs",
        "remaps_file",
        "use_sim_time",
        "lifecycle",
        "autostart",
        "shm",
    ]
    params = next(a for a in actions if a.args and a.args[0] == "params_file").kwargs["default_value"]
    assert params == str(REPO / "config" / "osp.params.yaml") and declared
    opaque = next(a for a in actions if type(a).__name__ == "OpaqueFunction").kwargs["function"]
    extra = tmp_path / "remaps.yaml"
    extra.write_text('"~/input/CAM_FRONT/image/compressed": /front/jpeg\n')
    config = dict(namespace="perception", node_name="occ", params_file=params, inputs="autoware")
    config.update(remaps_file=str(extra), use_sim_time="true", lifecycle="false", autostart="false", shm="false")
    (node,) = opaque(SimpleNamespace(launch_configurations=config))
    assert type(node).__name__ == "Node" and node.kwargs["executable"] == "occupancy_node"
    assert (node.kwargs["name"], node.kwargs["namespace"]) == ("occ", "perception")
    # The autoware preset's own parameter after the params file: Autoware localizes map -> base_link.
    assert node.kwargs["parameters"] == [params, {"ego_motion.odom_frame": "map"}, {"use_sim_time": True}]
    remaps = node.kwargs["remappings"]
    assert remaps[0] == ("~/input/CAM_FRONT/image/compressed", "/front/jpeg")  # the file's rule first: it wins
    assert ("~/input/CAM_BACK/camera_info", "/sensing/camera/camera3/camera_info") in remaps
    assert len(remaps) == 1 + 3 * len(CAMERA_NAMES) + 1  # the file's, the cameras', the odometry's
    config.update(lifecycle="true", inputs="none", remaps_file="")
    (node,) = opaque(SimpleNamespace(launch_configurations=config))
    assert type(node).__name__ == "LifecycleNode" and node.kwargs["executable"] == "occupancy_lifecycle_node"
    assert node.kwargs["remappings"] == []


def test_fastdds_profile_has_shm_and_udp_without_builtin_transports() -> None:
    text = (REPO / "config" / "fastdds_shm.xml").read_text()
    assert "FASTDDS_DEFAULT_PROFILES_FILE" in text.split("<dds")[0]  # usage in the top comment
    ns = {"d": "http://www.eprosima.com"}
    root = ET.fromstring(text)
    descs = {
        d.findtext("d:transport_id", namespaces=ns): d
        for d in root.iter("{http://www.eprosima.com}transport_descriptor")
    }
    types = {tid: d.findtext("d:type", namespaces=ns) for tid, d in descs.items()}
    assert sorted(types.values()) == ["SHM", "UDPv4"]
    shm = next(d for d in descs.values() if d.findtext("d:type", namespaces=ns) == "SHM")
    assert int(shm.findtext("d:segment_size", namespaces=ns)) == 64 * 1024 * 1024
    part = root.find(".//d:participant", ns)
    assert part.get("is_default_profile") == "true"
    assert part.findtext(".//d:useBuiltinTransports", namespaces=ns) == "false"
    assert [e.text for e in part.findall(".//d:userTransports/d:transport_id", ns)] == list(descs)


def _cams(**over) -> list[CameraStatus]:
    out = []
    for name in CAMERA_NAMES:
        kw = dict(name=name, rate_hz=10.0, age_s=0.05, has_info=True)
        kw.update(over.get(name, {}))
        out.append(CameraStatus(**kw))
    return out


def _levels(arr: DiagnosticArray) -> dict:
    return {s.name.split(": ", 1)[1]: (s.level, s.message) for s in arr.status}


def test_diagnostics_levels_and_messages() -> None:
    b = DiagnosticsBuilder("occupancy_node")
    lv = _levels(b.build(NodeStatus(_cams(), stale_timeout=1.0, frames_processed=7)))
    assert lv["occupancy"] == (DiagnosticStatus.OK, "ok, 7 frames")
    assert lv["camera CAM_BACK"] == (DiagnosticStatus.OK, "ok, 10.0 Hz")

    st = NodeStatus(
        _cams(CAM_BACK=dict(age_s=3.5), CAM_FRONT_LEFT=dict(has_info=False, info_error="K is all zeros")),
        stale_timeout=1.0,
        dropped={"missing CAM_BACK": 4},
        last_missing=("CAM_BACK", "CAM_FRONT_LEFT"),
    )
    lv = _levels(b.build(st))
    assert lv["camera CAM_BACK"] == (DiagnosticStatus.WARN, "stale: no image for 3.5 s")
    assert lv["camera CAM_FRONT_LEFT"] == (
        DiagnosticStatus.WARN,
        "no valid CameraInfo (K is all zeros): camera not used",
    )
    assert lv["occupancy"] == (
        DiagnosticStatus.WARN,
        "stale: CAM_BACK; no CameraInfo: CAM_FRONT_LEFT; 4 set(s) dropped (missing CAM_BACK: 4); "
        "degraded, last frame without CAM_BACK, CAM_FRONT_LEFT",
    )
    # Drops and bad images count as news once; the next report with the same totals is OK.
    st2 = NodeStatus(
        _cams(CAM_FRONT=dict(bad_images=2, last_image_error="bad image: truncated")),
        stale_timeout=1.0,
        dropped={"missing CAM_BACK": 4},
        frames_failed=0,
    )
    lv = _levels(b.build(st2))
    assert lv["camera CAM_FRONT"] == (DiagnosticStatus.WARN, "2 bad image(s): bad image: truncated")
    assert lv["occupancy"] == (DiagnosticStatus.WARN, "bad input: CAM_FRONT")
    lv = _levels(b.build(st2))
    assert lv["camera CAM_FRONT"][0] == DiagnosticStatus.OK and lv["occupancy"][0] == DiagnosticStatus.OK
    lv = _levels(
        b.build(
            NodeStatus(
                _cams(CAM_FRONT=dict(info_error="K is all zeros")),
                stale_timeout=1.0,
                frames_failed=1,
                last_failure="model.predict failed",
            )
        )
    )
    assert lv["camera CAM_FRONT"] == (
        DiagnosticStatus.WARN,
        "bad CameraInfo (K is all zeros): using the last valid one",
    )
    assert "1 frame(s) failed: model.predict failed" in lv["occupancy"][1]

    silent = {c: dict(age_s=None) for c in CAMERA_NAMES}
    silent["CAM_FRONT"] = dict(age_s=5.0)
    lv = _levels(b.build(NodeStatus(_cams(**silent), stale_timeout=1.0)))
    assert lv["occupancy"][0] == DiagnosticStatus.ERROR and lv["occupancy"][1].startswith(
        "all cameras stale; stale: CAM_FRONT, "
    )
    assert lv["camera CAM_BACK"] == (DiagnosticStatus.WARN, "no image received")


def test_diagnostics_values_and_rate_meter() -> None:
    arr = DiagnosticsBuilder("n").build(
        NodeStatus(
            _cams(),
            stale_timeout=1.0,
            inference_s=0.5,
            end_to_end_s=0.75,
            dropped={"late": 2, "missing CAM_BACK": 1},
            superseded=3,
        ),
        Header(frame_id="x"),
    )
    values = {kv.key: kv.value for kv in arr.status[-1].values}
    assert values["inference_ms"] == "500.0" and values["end_to_end_ms"] == "750.0"
    assert values["dropped_total"] == "3" and values["dropped[late]"] == "2" and values["sets_superseded"] == "3"
    assert arr.header.frame_id == "x" and all(s.hardware_id == "n" for s in arr.status)
    meter = RateMeter(window=2.0)
    assert meter.rate(0.0) == 0.0 and meter.age(0.0) is None
    for i in range(11):
        meter.tick(10.0 + 0.1 * i)
    assert meter.rate(11.0) == pytest.approx(10.0) and meter.age(11.5) == pytest.approx(0.5)
    assert meter.rate(13.5) == 0.0  # everything left the window


# -- processes ---------------------------------------------------------------------------------


def _env(domain: int) -> dict:
    return ros_env(domain)


def _domain() -> int:
    return random_domain(1, 100)


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    return stop(proc, timeout)


def _node_cmd(checkpoint: Path, *extra: str, script: Path | None = None) -> list[str]:
    head = [sys.executable, str(script)] if script else [sys.executable, "-m", "osp_ros.occupancy_node"]
    return head + [
        "--ros-args",
        "-r",
        f"__ns:={NAMESPACE}",
        *remap_args(preset_remaps("nuscenes", CAMERA_NAMES)),
        "--params-file",
        str(REPO / "config" / "osp.params.yaml"),
        "-p",
        f"qos_overrides./{RELIABLE_CAMERA}/image_rect_compressed.subscription.reliability:=reliable",
        "-p",
        f"model.checkpoint:={checkpoint}",
        "-p",
        "model.threads:=1",  # as Reference (helpers/node.py): clouds compare bit for bit
        "-p",
        "pois.mode:=boxes",
        "-p",
        "use_sim_time:=true",
        "-p",
        f"service.max_points:={SERVICE_MAX}",
        "-p",
        "cache_frames:=30",
        "-p",
        "stale_timeout:=1.0",
        *extra,
    ]


def _tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no file)"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny_random.pt"
    make_checkpoint(path)
    return path


def test_unloadable_checkpoint_exits_nonzero_with_the_reason(tmp_path: Path) -> None:
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(b"PK\x03\x04 not really a checkpoint")
    proc = subprocess.run(
        _node_cmd(bad), env=_env(_domain()), cwd=REPO, capture_output=True, text=True, timeout=scaled(120)
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "cannot load the model" in proc.stderr and "truncated or not a torch checkpoint" in proc.stderr
    assert "Traceback" not in proc.stderr


def _in_process_node(checkpoint: Path) -> tuple[Context, Any]:
    """A context of its own and an OccupancyNode in this process (small boxes of PoIs, yaml extrinsics)."""
    from osp_ros.occupancy_node import OccupancyNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=_domain())
    overrides = [
        Parameter("model.checkpoint", value=str(checkpoint)),
        Parameter("model.threads", value=1),  # as Reference (helpers/node.py)
        Parameter("pois.mode", value="boxes"),
        Parameter("extrinsics_source", value="yaml"),
    ]
    return ctx, OccupancyNode(context=ctx, parameter_overrides=overrides)


def test_a_failing_model_fails_that_frame_or_request_and_the_node_lives(checkpoint: Path, monkeypatch) -> None:
    """In this process: the node's own frame and service callbacks, with the model made to raise."""
    from osp_ros.conversions import intrinsics_to_camera_info

    ctx, node = _in_process_node(checkpoint)
    try:
        k, _, size = frames.rig()
        for i, cam in enumerate(CAMERA_NAMES):
            node._on_info(cam, intrinsics_to_camera_info(k[i], size, frame_id=cam))

        def frame_set(i: int) -> FrameSet:
            return FrameSet(
                frames.T0_NS + i * frames.PERIOD_NS,
                {c: Frame(c, frames.stamp(c, i), frames.jpeg(j, i, size)) for j, c in enumerate(CAMERA_NAMES)},
            )

        def oom(*_a, **_k):
            raise RuntimeError("CUDA out of memory. Tried to allocate 40.00 GiB")

        node._process(frame_set(0))
        assert node.node_status().frames_processed == 1
        with monkeypatch.context() as m:
            m.setattr(node.pipeline.model, "encode", oom)
            node._process(frame_set(1))  # must not raise
        st = node.node_status()
        assert (st.frames_processed, st.frames_failed) == (1, 1)
        assert "model.encode failed: RuntimeError: CUDA out of memory" in st.last_failure
        q = query_points()[:30]
        with monkeypatch.context() as m:
            m.setattr(node.pipeline.model, "predict", oom)
            resp = node._query_response(query_request(q), QueryPoints.Response())
        assert not resp.success and resp.message.startswith(
            "query of 27 points failed: RuntimeError: CUDA out of memory"
        ), resp.message
        assert resp.cloud.width == 0
        with monkeypatch.context() as m:  # an unexpected error type (a bug) still gets an answer
            m.setattr(node.pipeline, "query", lambda *a, **k: {}["missing"])
            resp = node._query_response(query_request(q), QueryPoints.Response())
        assert not resp.success and resp.message == "internal error: KeyError: 'missing'"
        good = node._query_response(query_request(q), QueryPoints.Response())  # the same request, model working again
        assert good.success and good.cloud.width == len(q)
        node._process(frame_set(2))
        st = node.node_status()
        assert (st.frames_processed, st.frames_failed, st.queries, st.queries_failed) == (2, 1, 3, 2)
        # A callback that raises (a bug) is logged and counted; it must not end the spin.
        with monkeypatch.context() as m:
            m.setattr(node.collector, "add", oom)
            node._guarded(node._on_image, "CAM_FRONT", frames.jpeg(0, 3, size))
        assert node.node_status().callback_errors == 1
        summary = DiagnosticsBuilder("occupancy_node").build(node.node_status()).status[-1]
        assert summary.level == DiagnosticStatus.WARN and "1 callback error(s)" in summary.message
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_a_query_taken_after_the_query_thread_stopped_is_refused(checkpoint: Path) -> None:
    """A request the executor takes while the node stops gets an answer, not an exception."""
    from concurrent.futures import ThreadPoolExecutor

    def answer(node) -> QueryPoints.Response:
        coro = node._on_query(query_request(query_points()[:10]), QueryPoints.Response())
        with pytest.raises(StopIteration) as stop:  # answered at once, without awaiting
            coro.send(None)
        return stop.value.value

    ctx, node = _in_process_node(checkpoint)
    try:
        shut = ThreadPoolExecutor(max_workers=1)
        shut.shutdown()
        node._stop_worker()
        for queries in (None, shut):  # stopped, or shut down between the check and the submit
            node._queries = queries
            resp = answer(node)
            assert not resp.success and resp.message == "the node is shutting down or deactivating"
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_a_slow_query_leaves_the_single_threaded_executor_free(checkpoint: Path, monkeypatch) -> None:
    """The node spins on one thread; a query answers on its own, so callbacks go on meanwhile."""
    import threading

    from rclpy.executors import SingleThreadedExecutor

    from osp_ros.pipeline import PipelineError

    ctx, node = _in_process_node(checkpoint)
    client_node = rclpy.create_node("osp_test_client", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    executor.add_node(client_node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    ticks: list[float] = []
    try:
        client_node.create_timer(0.02, lambda: ticks.append(time.monotonic()))

        def slow_query(*_a, **_k):
            time.sleep(1.0)
            raise PipelineError("no frame has been predicted yet")

        monkeypatch.setattr(node.pipeline, "frame_stamp", slow_query)  # the answer's first pipeline call
        client = client_node.create_client(QueryPoints, "/occupancy_node/query_points")
        spin.start()
        assert client.wait_for_service(timeout_sec=scaled(10))
        t0 = time.monotonic()
        future = client.call_async(query_request(query_points()[:10]))
        wait_until(future.done, scaled(30), "the query's answer")
        t1 = time.monotonic()
        resp = future.result()
        assert not resp.success and resp.message == "no frame has been predicted yet"
        assert t1 - t0 >= 1.0
        during = [t for t in ticks if t0 + 0.2 < t < t0 + 0.8]
        assert len(during) >= 10, f"{len(during)} timer callbacks in the 0.6 s inside a 1 s query"
        assert node.node_status().queries == 1
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        client_node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_sigterm_before_spin_shuts_down_cleanly(checkpoint: Path) -> None:
    proc = subprocess.run(
        _node_cmd(checkpoint, script=HELPERS / "early_sigterm.py"),
        env=_env(_domain()),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=scaled(120),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "ready:" not in proc.stderr  # it really stopped during start-up


# -- the graph ------------------------------------------------------------------------------------


class Checker(BackgroundNode):
    """This process's side of the graph: the node's cloud, diagnostics, service and parameter clients."""

    def __init__(self, domain: int) -> None:
        super().__init__("osp_test_checker", domain)
        self.clouds: list[PointCloud2] = []
        self.diags: list[DiagnosticArray] = []
        self.node.create_subscription(PointCloud2, f"{NODE}/occupancy", self.store(self.clouds), 10)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.store(self.diags), 10)
        self.query = self.node.create_client(QueryPoints, f"{NODE}/query_points")
        self.set_params = self.node.create_client(SetParameters, f"{NODE}/set_parameters")
        self.get_params = self.node.create_client(GetParameters, f"{NODE}/get_parameters")
        self.start()


@pytest.fixture(scope="module")
def graph(tmp_path_factory, checkpoint: Path):
    tmp = tmp_path_factory.mktemp("graph")
    control = tmp / "control"
    control.mkdir()
    domain = _domain()
    env = _env(domain)
    procs = []
    checker = None
    try:
        with open(tmp / "publisher.log", "wb") as log:
            pub = subprocess.Popen(
                [sys.executable, str(HELPERS / "publisher.py"), str(control), "--odometry"],
                env=env,
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        procs.append(pub)
        with open(tmp / "node.log", "wb") as log:
            # A generous ego_motion.wait: under load the odometry callback may run after the last image's.
            cmd = _node_cmd(checkpoint, "-p", "ego_motion.wait:=1.0")
            node = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        procs.append(node)
        checker = Checker(domain)
        g = SimpleNamespace(checker=checker, node=node, pub=pub, control=control, tmp=tmp, env=env)
        g.log = lambda: (
            f"\n--- node log ---\n{_tail(tmp / 'node.log')}\n--- publisher log "
            f"---\n{_tail(tmp / 'publisher.log', 1000)}"
        )
        g.ref = Reference(checkpoint, motion=True)
        try:
            checker.wait_for(checker.clouds, lambda m: True, timeout=90.0, what="first cloud")
        except AssertionError as exc:
            raise AssertionError(f"{exc}{g.log()}") from None
        yield g
    finally:
        if checker is not None:
            checker.close()
        for p in reversed(procs):
            _stop(p)


def _layout(msg: PointCloud2) -> list[tuple[str, int, int, int]]:
    return [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]


CLOUD_LAYOUT = [
    ("x", 0, PointField.FLOAT32, 1),
    ("y", 4, PointField.FLOAT32, 1),
    ("z", 8, PointField.FLOAT32, 1),
    ("confidence", 12, PointField.FLOAT32, 1),
    ("rgb", 16, PointField.FLOAT32, 1),
    ("label", 20, PointField.UINT32, 1),  # PCL's PointXYZRGBL label type
]


def test_cloud_layout_and_content_equal_the_in_process_pipeline(graph) -> None:
    # Under load the first sets may run degraded (a camera's CameraInfo not matched yet when
    # the start-up grace ends): compare a cloud of a frame all six cameras made.
    def from_full_rig(m: PointCloud2) -> bool:
        return m.width == len(graph.ref.process(stamp_to_ns(m.header.stamp))[0].label)

    cloud = graph.checker.wait_for(
        graph.checker.clouds,
        from_full_rig,
        timeout=90.0,
        start=len(graph.checker.clouds) - 1,
        what="cloud from all six cameras",
    )
    assert cloud.header.frame_id == "base_link"
    assert _layout(cloud) == CLOUD_LAYOUT
    assert cloud.point_step == 24 and cloud.height == 1 and not cloud.is_bigendian
    assert cloud.row_step == 24 * cloud.width and len(cloud.data) == cloud.row_step
    stamp = stamp_to_ns(cloud.header.stamp)
    frames.frame_index(stamp)  # the anchor (CAM_FRONT) image's stamp, exactly
    ref, _ = graph.ref.process(stamp)
    got = cloud_to_points(cloud)
    assert ref.cameras == CAMERA_NAMES and ref.ego_motion == "odometry /odom"
    assert 0 < len(ref.label) < ref.num_observed  # some free points were dropped: the count means something
    assert cloud.width == len(ref.label)  # the non-free predictions, no more, no less
    np.testing.assert_array_equal(got["xyz"], ref.xyz)
    np.testing.assert_array_equal(got["label"], ref.label)
    np.testing.assert_array_equal(got["confidence"], ref.confidence)
    np.testing.assert_array_equal(got["rgb"], ref.rgb)
    assert FREE not in got["label"]
    # The node moved its cameras by the ego's motion: the uncompensated pipeline differs.
    off, _ = graph.ref.process(stamp, motion=False)
    assert len(off.label) != len(ref.label) or not np.array_equal(off.confidence, got["confidence"])


def test_namespace_remapped_inputs_tf_and_qos_overrides(graph) -> None:
    """The clouds above came from the remapped nuScenes topics, under the namespace, with TF
    extrinsics (equal to the YAML's: the clouds equal the YAML pipeline's); here the rest."""
    log = wait_for_text(graph.tmp / "node.log", "extrinsics from /tf_static", timeout=10.0)
    assert "extrinsics from /tf_static: every camera's frame reaches base_link" in log
    assert "e.g. /CAM_FRONT/image_rect_compressed and /CAM_FRONT/camera_info" in log
    assert f"cloud on {NODE}/occupancy in base_link" in log
    ch = graph.checker
    names = ch.node.get_node_names_and_namespaces()
    assert ("occupancy_node", NAMESPACE) in names
    qos = {}
    for cam in CAMERA_NAMES:
        infos = ch.node.get_subscriptions_info_by_topic(f"/{cam}/image_rect_compressed")
        (mine,) = [i for i in infos if i.node_namespace == NAMESPACE and i.node_name == "occupancy_node"]
        qos[cam] = mine.qos_profile.reliability
    assert qos.pop(RELIABLE_CAMERA) == ReliabilityPolicy.RELIABLE  # qos_overrides.<topic>.subscription
    assert set(qos.values()) == {ReliabilityPolicy.BEST_EFFORT}  # the default (qos.reliability)
    override = f"qos_overrides./{RELIABLE_CAMERA}/image_rect_compressed.subscription.reliability"
    assert _get(ch, override, "class_names") == ["reliable", list(CLASS_NAMES)]
    (r,) = _set(ch, {"class_names": ["a", "b"]})
    assert not r.successful and "read-only" in r.reason.lower()


def test_query_service_answers_from_the_cache(graph) -> None:
    ch = graph.checker
    q = query_points()
    resp = ch.call(ch.query, query_request(q))  # zero stamp: the latest frame
    assert resp.success, resp.message
    latest = stamp_to_ns(resp.frame_stamp)
    _, pipe = graph.ref.process(latest)
    ref = pipe.query(q, latest)
    out = cloud_to_points(resp.cloud)
    assert resp.cloud.header.frame_id == "base_link" and stamp_to_ns(resp.cloud.header.stamp) == latest
    np.testing.assert_array_equal(out["xyz"], q)
    np.testing.assert_array_equal(out["label"], ref.labels)
    np.testing.assert_array_equal(out["confidence"], ref.confidence)
    assert out["label"][0] == 255 and out["confidence"][0] == 0.0
    unseen = int((~ref.observed).sum())
    assert 0 < unseen < len(q)
    assert (
        resp.message == f"{len(q)} points from frame {latest / 1e9:.9f} s; {unseen} seen by no camera of that frame "
        "(label 255, confidence 0)"
    )
    # A stamp near an earlier cloud's frame picks that frame.
    first = stamp_to_ns(ch.clouds[0].header.stamp)  # cache_frames 30 keeps it
    resp2 = ch.call(ch.query, query_request(q[:50], first + 30_000_000, frame_id=""))
    assert resp2.success, resp2.message
    assert stamp_to_ns(resp2.frame_stamp) == first


def _planner(graph, path: str, *args: str) -> dict:
    """The planner-side client (tests/helpers/planner_client.py, no osp imports) against the node."""
    cmd = [sys.executable, str(HELPERS / "planner_client.py"), f"{NODE}/query_path", path, *args]
    out = subprocess.run(cmd, env=graph.env, cwd=REPO, capture_output=True, text=True, timeout=scaled(120))
    assert out.returncode == 0, out.stdout + out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_path_service_answers_a_planner_as_the_python_api_does(graph) -> None:
    from osp_ros.path_query import answer_path, path_defaults, path_request

    got = _planner(graph, "0,0 20,0 20,15", "--half-width", "1.0")
    assert got["success"], got["message"]
    stamp = got["stamp_ns"]
    _, pipe = graph.ref.process(stamp)
    req = SimpleNamespace(
        path=SimpleNamespace(
            header=SimpleNamespace(frame_id="base_link", stamp=SimpleNamespace(sec=0, nanosec=0)),
            poses=[_pose(x, y) for x, y in ((0, 0), (20, 0), (20, 15))],
        ),
        half_width=1.0,
        z_min=0.0,
        z_max=0.0,
        max_length=0.0,
        min_confidence=0.0,
    )
    defaults = path_defaults(DEFAULTS)
    want = answer_path(pipe, path_request(req, defaults), np.eye(4), defaults)
    assert got["cloud_frame"] == "base_link" and got["cloud_points"] == len(want.corridor.points)
    assert got["fields"] == ["x", "y", "z", "confidence", "label", "arc"]
    assert got["length"] == pytest.approx(35.0)
    # Decisions on the same floats as the reference's (one torch thread in both processes).
    assert got["blocked"] == want.blocked.blocked and got["label"] == want.blocked.label
    assert got["distance"] == pytest.approx(want.blocked.arc, abs=1e-5)
    if want.blocked.blocked:
        np.testing.assert_allclose(got["point"], want.corridor.points[want.blocked.index], atol=1e-5)
        assert f"blocked at {want.blocked.arc:.2f} m" in got["message"]
    bad = _planner(graph, "0,0 20,0", "--frame", "no_such_frame")
    assert not bad["success"] and "frame_id 'no_such_frame': TF cannot reach it from 'base_link'" in bad["message"]
    short = _planner(graph, "3,3")
    assert not short["success"] and short["message"] == "the path has 1 pose(s): a corridor needs at least two"


def _pose(x: float, y: float) -> SimpleNamespace:
    position = SimpleNamespace(x=float(x), y=float(y), z=0.0)
    return SimpleNamespace(header=SimpleNamespace(frame_id=""), pose=SimpleNamespace(position=position))


def _cloud_with(fields: list[tuple[str, int]], step: int, n: int) -> PointCloud2:
    msg = PointCloud2()
    msg.height, msg.width, msg.point_step, msg.row_step = 1, n, step, step * n
    msg.fields = [PointField(name=name, offset=off, datatype=PointField.FLOAT32, count=1) for name, off in fields]
    msg.data = bytes(step * n)
    return msg


def test_query_service_rejects_hostile_requests_with_a_reason(graph) -> None:
    ch = graph.checker
    good = query_points()[:10]

    def ask(req) -> str:
        resp = ch.call(ch.query, req)
        assert not resp.success, f"accepted: {resp.message}"
        assert stamp_to_ns(resp.frame_stamp) == 0 and resp.cloud.width == 0
        return resp.message

    assert ask(query_request(np.zeros((0, 3)))) == "no query points (empty cloud)"
    nan = good.copy()
    nan[3, 1] = np.nan
    nan[7, 2] = np.inf
    assert ask(query_request(nan)) == "2 query point(s) have NaN/Inf coordinates (first at index 3)"
    assert (
        ask(query_request(np.zeros((SERVICE_MAX + 1, 3))))
        == f"{SERVICE_MAX + 1} points requested, service.max_points is {SERVICE_MAX}"
    )
    req = query_request(good)
    req.points = _cloud_with([("x", 0), ("y", 4)], 8, 10)
    assert "lacks field(s) z" in ask(req)
    req = query_request(good)
    req.points.point_step = 8
    req.points.row_step = 80
    assert "does not fit in point_step 8" in ask(req)
    req = query_request(good)
    req.points.data = req.points.data[:-4]
    assert "data has" in ask(req)
    msg = ask(query_request(good, frame_id="map"))
    assert msg.startswith("frame_id 'map': TF cannot reach it from 'base_link'")  # tests/test_frames.py: TF
    msg = ask(query_request(good, stamp_ns=frames.T0_NS - 100 * 10**9))
    assert msg.startswith("no cached frame within 0.5 s of stamp 900.000000000 s")
    # ... and the service is still fine afterwards.
    assert ch.call(ch.query, query_request(good)).success


def _set(ch: Checker, values: dict) -> list:
    req = SetParameters.Request()
    req.parameters = [Parameter(name, value=v).to_parameter_msg() for name, v in values.items()]
    return list(ch.call(ch.set_params, req).results)


def _get(ch: Checker, *names: str) -> list:
    values = ch.call(ch.get_params, GetParameters.Request(names=list(names))).values
    out = [parameter_value_to_python(v) for v in values]
    return [list(v) if hasattr(v, "tolist") or isinstance(v, tuple) else v for v in out]


NEW_BOX = [-10.0, -4.0, -1.0, -2.0, 4.0, 1.4]  # behind the car: CAM_BACK sees most of it


def _in_box(m: PointCloud2, box: list[float]) -> bool:
    xyz = cloud_to_points(m)["xyz"]
    return m.width > 0 and bool(np.all((xyz >= box[:3]) & (xyz <= box[3:])))


@pytest.fixture
def new_box(graph) -> None:
    """The graph's node on the PoIs of NEW_BOX, which the tests comparing its clouds with a
    reference pipeline use: set here, so that each of them also runs alone or in any order."""
    ch = graph.checker
    results = _set(ch, {"pois.boxes": NEW_BOX, "pois.mode": "boxes"})
    assert all(r.successful for r in results), [r.reason for r in results]
    # A set in flight when the change landed may still use the old PoIs; later ones follow.
    ch.wait_for(ch.clouds, lambda m: _in_box(m, NEW_BOX), timeout=60.0, start=len(ch.clouds), what="cloud in NEW_BOX")


def test_remote_set_parameters_moves_the_pois_and_rejects_bad_values(graph) -> None:
    ch = graph.checker
    (r,) = _set(ch, {"pois.boxes": [0.0, 0.0, 0.0, 1.0, 1.0]})
    assert not r.successful and r.reason == "pois.boxes must hold 6 numbers per box (a multiple of 6), got 5"
    (r,) = _set(ch, {"pois.voxel_size": 0.1})  # the 20 x 20 x 3.2 m box at 0.1 m
    assert not r.successful and r.reason == "pois.boxes at 0.1 m give 1280000 points, above pois.max_points 200000"
    (r,) = _set(ch, {"pois.mode": "voxels"})
    assert not r.successful and r.reason.startswith("pois.mode must be one of grid, visible_grid, boxes, points")
    (r,) = _set(ch, {"min_confidence": 2.0})  # outside the descriptor's range: rclpy says so
    assert not r.successful and r.reason
    (r,) = _set(ch, {"model.checkpoint": "/elsewhere.pt"})
    assert not r.successful and "read-only" in r.reason.lower()
    assert _get(ch, "pois.boxes", "pois.voxel_size", "pois.mode") == [BOX, VOXEL, "boxes"]

    (r,) = _set(ch, {"pois.boxes": NEW_BOX})
    assert r.successful, r.reason
    start = len(ch.clouds)
    inside = box_points(NEW_BOX, VOXEL)

    def in_new_box(m: PointCloud2) -> bool:
        return _in_box(m, NEW_BOX)

    # The frame in flight when the change landed may still use the old box; later ones follow.
    cloud = ch.wait_for(ch.clouds, in_new_box, timeout=60.0, start=start, what="cloud in the new box")
    later = ch.wait_for(
        ch.clouds,
        lambda m: m is not cloud and stamp_to_ns(m.header.stamp) > stamp_to_ns(cloud.header.stamp),
        timeout=60.0,
        start=start,
        what="next cloud",
    )
    assert in_new_box(later)
    ref, _ = graph.ref.process(stamp_to_ns(later.header.stamp), box=NEW_BOX)
    got = cloud_to_points(later)
    assert ref.num_pois == len(inside)
    np.testing.assert_array_equal(got["xyz"], ref.xyz)
    np.testing.assert_array_equal(got["label"], ref.label)

    # visible_grid, built lazily from the calibration and the CameraInfo sizes.
    small = [-8.0, -8.0, -1.0, 8.0, 8.0, 2.2]
    r1, r2 = _set(ch, {"pois.range": small, "pois.mode": "visible_grid"})  # range first: never a huge grid
    assert r1.successful and r2.successful, (r1.reason, r2.reason)
    spec = parse_poi_params(
        {
            "pois.mode": "visible_grid",
            "pois.range": small,
            "pois.voxel_size": VOXEL,
            "pois.boxes": NEW_BOX,
            "pois.points": [10.0, 0.0, 0.0],
            "pois.max_points": 200000,
        }
    )

    def in_small(m: PointCloud2) -> bool:
        xyz = cloud_to_points(m)["xyz"]
        return m.width > 0 and bool(np.all((xyz >= small[:3]) & (xyz <= small[3:]))) and not in_new_box(m)

    start = len(ch.clouds)
    first = ch.wait_for(ch.clouds, in_small, timeout=60.0, start=start, what="visible_grid cloud")
    vg = ch.wait_for(
        ch.clouds,
        lambda m: stamp_to_ns(m.header.stamp) > stamp_to_ns(first.header.stamp),
        timeout=60.0,
        start=start,
        what="next visible_grid cloud",
    )
    ref, pipe = graph.ref.process(stamp_to_ns(vg.header.stamp), box=spec)
    assert ref.num_pois == len(pipe.pois) < 20 * 20 * 4  # the invisible voxels were left out
    np.testing.assert_array_equal(cloud_to_points(vg)["xyz"], ref.xyz)
    np.testing.assert_array_equal(cloud_to_points(vg)["label"], ref.label)

    (r,) = _set(ch, {"pois.mode": "boxes"})
    assert r.successful
    start = len(ch.clouds)
    ch.wait_for(ch.clouds, in_new_box, timeout=60.0, start=start, what="cloud back in the box")


def _status(diag: DiagnosticArray, suffix: str) -> DiagnosticStatus | None:
    return next((s for s in diag.status if s.name.endswith(suffix)), None)


def test_diagnostics_warn_about_a_silent_camera_and_frames_run_degraded(graph, new_box) -> None:
    ch = graph.checker

    def all_ok(d: DiagnosticArray) -> bool:
        return all(
            (st := _status(d, f": camera {cam}")) is not None and st.level == DiagnosticStatus.OK
            for cam in CAMERA_NAMES
        )

    ok = ch.wait_for(
        ch.diags, all_ok, timeout=10.0, start=max(0, len(ch.diags) - 1), what="diagnostics with every camera OK"
    )
    assert _status(ok, ": camera CAM_BACK").message.startswith("ok, ")  # e.g. "ok, 10.0 Hz"
    start = len(ch.diags)
    (graph.control / "stop_CAM_BACK").touch()

    def warns_back(d: DiagnosticArray) -> bool:
        summary, back = _status(d, ": occupancy"), _status(d, ": camera CAM_BACK")
        return (
            summary is not None
            and summary.level == DiagnosticStatus.WARN
            and "stale: CAM_BACK" in summary.message
            and back is not None
            and back.level == DiagnosticStatus.WARN
            and back.message.startswith("stale")
        )

    try:
        diag = ch.wait_for(ch.diags, warns_back, timeout=30.0, start=start, what="WARN naming CAM_BACK")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; last: {[(s.name, s.level, s.message) for s in ch.diags[-1].status]}") from None
    # use_sim_time: the node's clock (the diagnostics stamp) is the rig's /clock, not wall time.
    t_diag = stamp_to_ns(diag.header.stamp)
    assert frames.T0_NS <= t_diag < frames.T0_NS + 3600 * 10**9
    for cam in CAMERA_NAMES:
        if cam != "CAM_BACK":
            assert _status(diag, f": camera {cam}").level == DiagnosticStatus.OK

    # The node keeps publishing, from the five cameras it has.
    cloud = ch.wait_for(
        ch.clouds,
        lambda m: stamp_to_ns(m.header.stamp) > t_diag + 500_000_000,
        timeout=60.0,
        start=0,
        what="degraded cloud",
    )
    stamp = stamp_to_ns(cloud.header.stamp)
    five = tuple(c for c in CAMERA_NAMES if c != "CAM_BACK")
    ref5, _ = graph.ref.process(stamp, box=NEW_BOX, cameras=five)
    ref6, _ = graph.ref.process(stamp, box=NEW_BOX)
    assert ref5.missing == ("CAM_BACK",) and ref5.num_observed < ref6.num_observed
    got = cloud_to_points(cloud)
    np.testing.assert_array_equal(got["xyz"], ref5.xyz)
    np.testing.assert_array_equal(got["label"], ref5.label)
    later = ch.wait_for(
        ch.diags,
        lambda d: "degraded, last frame without CAM_BACK" in _status(d, ": occupancy").message,
        timeout=30.0,
        start=start,
        what="degraded note",
    )
    back = _status(later, ": camera CAM_BACK")
    assert {kv.key: kv.value for kv in back.values}["used"] == "False"
    wait_for_text(
        graph.tmp / "node.log",
        "running without CAM_BACK: no image on /CAM_BACK/image_rect_compressed for 1 s",
        timeout=10.0,
    )
    (graph.control / "stop_CAM_BACK").unlink()

    # CAM_BACK returns: its diagnostics go OK again and the clouds use all six cameras.
    start_d, start_c = len(ch.diags), len(ch.clouds)
    ch.wait_for(ch.diags, all_ok, timeout=30.0, start=start_d, what="diagnostics OK after CAM_BACK returned")
    t_ok = stamp_to_ns(ch.diags[-1].header.stamp)
    cloud = ch.wait_for(
        ch.clouds, lambda m: stamp_to_ns(m.header.stamp) > t_ok, timeout=60.0, start=start_c, what="six-camera cloud"
    )
    ref6, _ = graph.ref.process(stamp_to_ns(cloud.header.stamp), box=NEW_BOX)
    assert ref6.missing == ()
    np.testing.assert_array_equal(cloud_to_points(cloud)["label"], ref6.label)
    wait_for_text(graph.tmp / "node.log", "CAM_BACK is back", timeout=10.0)


def test_all_cameras_stopping_gives_error_no_clouds_and_no_busy_loop(graph) -> None:
    ch = graph.checker
    start_d = len(ch.diags)
    for cam in CAMERA_NAMES:
        (graph.control / f"stop_{cam}").touch()
    try:

        def error(d: DiagnosticArray) -> bool:
            summary = _status(d, ": occupancy")
            return summary is not None and summary.level == DiagnosticStatus.ERROR

        diag = ch.wait_for(ch.diags, error, timeout=30.0, start=start_d, what="ERROR with every camera stopped")
        message = _status(diag, ": occupancy").message
        assert message.startswith("all cameras stale") and all(cam in message for cam in CAMERA_NAMES), message

        def processed(d: DiagnosticArray) -> str:
            return {kv.key: kv.value for kv in _status(d, ": occupancy").values}["frames_processed"]

        # A set already in the worker may still come out: wait for two reports in a row that agree.
        n = len(ch.diags)
        previous = [processed(ch.diags[n - 1])]

        def settled(d: DiagnosticArray) -> bool:
            same, previous[0] = processed(d) == previous[0], processed(d)
            return same

        ch.wait_for(ch.diags, settled, timeout=20.0, start=n, what="a settled frame count")
        clouds, diags = len(ch.clouds), len(ch.diags)
        shares = []
        for _ in range(2):  # a busy loop takes a core in every window; a stray GC pass does not
            cpu0, t0 = cpu_seconds(graph.node.pid), time.monotonic()
            time.sleep(3.0)
            shares.append((cpu_seconds(graph.node.pid) - cpu0) / (time.monotonic() - t0))
            if shares[-1] < 0.25:
                break
        assert len(ch.clouds) == clouds  # nothing to predict from: no output
        assert len(ch.diags) > diags and all(error(d) for d in ch.diags[diags:])  # still reporting, still ERROR
        assert min(shares) < 0.25, f"the idle node kept {shares} of a core busy"
    finally:
        for cam in CAMERA_NAMES:
            (graph.control / f"stop_{cam}").unlink(missing_ok=True)
    ch.wait_for(ch.clouds, lambda m: True, timeout=60.0, start=clouds, what="cloud after the cameras came back")
    assert graph.node.poll() is None


def test_stamps_jumping_back_reset_the_sync_and_the_frame_cache(graph, new_box) -> None:
    ch = graph.checker
    # The stream has run for a while (the jump's clouds must be told from the old ones).
    last = ch.wait_for(
        ch.clouds,
        lambda m: stamp_to_ns(m.header.stamp) > frames.T0_NS + 30 * frames.PERIOD_NS,
        timeout=60.0,
        start=len(ch.clouds),
        what="cloud 3 s into the stream, before the jump",
    )
    before = stamp_to_ns(last.header.stamp)
    start_c = len(ch.clouds)
    (graph.control / "jump_back").touch()  # the rig restarts at frame 0, /clock too (a bag loop)
    new = ch.wait_for(
        ch.clouds,
        lambda m: stamp_to_ns(m.header.stamp) < before,
        timeout=60.0,
        start=start_c,
        what="cloud of the restarted stream",
    )
    stamp = stamp_to_ns(new.header.stamp)
    assert stamp < frames.T0_NS + 20 * frames.PERIOD_NS
    # Clouds after the jump come from the new frames only, equal to a pipeline fed them fresh.
    ref, _ = graph.ref.process(stamp, box=NEW_BOX)
    np.testing.assert_array_equal(cloud_to_points(new)["label"], ref.label)
    # The old timeline's frames left the cache: a query at the pre-jump stamp is refused...
    q = query_points()[:20]
    old = ch.call(ch.query, query_request(q, stamp_ns=before))
    assert not old.success and old.message.startswith("no cached frame within 0.5 s"), old.message
    # ... and the latest frame is one of the new timeline.
    latest = ch.call(ch.query, query_request(q))
    assert latest.success and stamp_to_ns(latest.frame_stamp) < before
    log = wait_for_text(graph.tmp / "node.log", "jumped back: sync buffers reset", timeout=10.0)
    assert "Traceback" not in log
    start_d = len(ch.diags)
    ch.wait_for(
        ch.diags, lambda d: True, timeout=10.0, start=start_d, what="diagnostics after the jump"
    )  # timers survive the clock jump


def test_bad_images_and_camera_info_are_reported_and_the_node_goes_on(graph) -> None:
    ch = graph.checker
    start_d, start_c = len(ch.diags), len(ch.clouds)
    (graph.control / "corrupt_CAM_FRONT_LEFT").touch()
    (graph.control / "badinfo_CAM_FRONT_RIGHT").touch()
    try:

        def reported(d: DiagnosticArray) -> bool:
            left, right = _status(d, ": camera CAM_FRONT_LEFT"), _status(d, ": camera CAM_FRONT_RIGHT")
            return (
                left.level == DiagnosticStatus.WARN
                and "bad image(s): bad image: compressed image" in left.message
                and right.level == DiagnosticStatus.WARN
                and "bad CameraInfo" in right.message
                and "P is all zeros" in right.message
            )

        diag = ch.wait_for(ch.diags, reported, timeout=30.0, start=start_d, what="bad input WARN")
        summary = _status(diag, ": occupancy")
        assert (
            summary.level == DiagnosticStatus.WARN
            and "CAM_FRONT_LEFT" in summary.message
            and "CAM_FRONT_RIGHT" in summary.message
        )
        left = {kv.key: kv.value for kv in _status(diag, ": camera CAM_FRONT_LEFT").values}
        assert int(left["bad_images"]) > 0 and "truncated or corrupt" in left["last_image_error"]
        ch.wait_for(ch.clouds, lambda m: True, timeout=60.0, start=start_c, what="cloud despite bad input")
    finally:
        (graph.control / "corrupt_CAM_FRONT_LEFT").unlink()
        (graph.control / "badinfo_CAM_FRONT_RIGHT").unlink()
    assert graph.node.poll() is None
    # Logged with the reason: the node writes the line, this process reads the file, and on a
    # loaded machine the diagnostics above can arrive first.
    wait_for_text(graph.tmp / "node.log", "truncated or corrupt", timeout=10.0)


def _motion_value(d: DiagnosticArray) -> str | None:
    summary = _status(d, ": occupancy")
    return None if summary is None else {kv.key: kv.value for kv in summary.values}.get("ego_motion")


def test_odometry_stopping_leaves_sets_uncompensated_with_a_warn_then_it_recovers(graph, new_box) -> None:
    ch = graph.checker
    ch.wait_for(
        ch.diags,
        lambda d: _motion_value(d) == "odometry /odom",
        timeout=30.0,
        start=max(0, len(ch.diags) - 1),
        what="diagnostics: ego motion from odometry",
    )
    start_d, start_c = len(ch.diags), len(ch.clouds)
    (graph.control / "stop_odometry").touch()
    try:

        def warns(d: DiagnosticArray) -> bool:
            summary = _status(d, ": occupancy")
            return (
                summary is not None
                and summary.level == DiagnosticStatus.WARN
                and "no ego-motion compensation (odometry /odom: stamp" in summary.message
                and "after the newest sample" in summary.message
            )

        diag = ch.wait_for(ch.diags, warns, timeout=60.0, start=start_d, what="WARN: no ego-motion compensation")
        assert _motion_value(diag).startswith("none (no ego-motion compensation: odometry /odom: stamp")
        t_diag = stamp_to_ns(diag.header.stamp)
        # Sets keep coming (none blocked), at the calibrated extrinsics.
        cloud = ch.wait_for(
            ch.clouds, lambda m: stamp_to_ns(m.header.stamp) > t_diag, timeout=60.0, start=start_c, what="cloud"
        )
        ref, _ = graph.ref.process(stamp_to_ns(cloud.header.stamp), box=NEW_BOX, motion=False)
        assert ref.ego_motion == "none"
        got = cloud_to_points(cloud)
        np.testing.assert_array_equal(got["xyz"], ref.xyz)
        np.testing.assert_array_equal(got["label"], ref.label)
        np.testing.assert_array_equal(got["confidence"], ref.confidence)
        wait_for_text(graph.tmp / "node.log", "without ego-motion compensation: odometry /odom: stamp", timeout=10.0)
    finally:
        (graph.control / "stop_odometry").unlink(missing_ok=True)
    # The odometry is back: compensated again, and diagnostics say so.
    ok = ch.wait_for(
        ch.diags,
        lambda d: _motion_value(d) == "odometry /odom" and "ego-motion" not in _status(d, ": occupancy").message,
        timeout=60.0,
        start=len(ch.diags),
        what="diagnostics: compensated again",
    )
    t_ok = stamp_to_ns(ok.header.stamp)
    cloud = ch.wait_for(
        ch.clouds, lambda m: stamp_to_ns(m.header.stamp) > t_ok, timeout=60.0, start=start_c, what="cloud after"
    )
    ref, _ = graph.ref.process(stamp_to_ns(cloud.header.stamp), box=NEW_BOX)
    assert ref.ego_motion == "odometry /odom"
    np.testing.assert_array_equal(cloud_to_points(cloud)["confidence"], ref.confidence)
    wait_until(  # logged at start and again on its return
        lambda: read_text(graph.tmp / "node.log").count("ego-motion compensation from odometry /odom") >= 2,
        timeout=10.0,
        what="the log line of the odometry's return",
    )
    assert graph.node.poll() is None


def test_sigterm_stops_the_node_cleanly(graph) -> None:
    rc = _stop(graph.node, timeout=20.0)
    assert rc == 0, graph.log()
    log = _tail(graph.tmp / "node.log", 100000)
    assert "Traceback" not in log, graph.log()
