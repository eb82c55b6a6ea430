"""The occupancy node: six camera streams in, a semantic occupancy PointCloud2 out.

    occupancy_node --ros-args --params-file config/osp.params.yaml $(osp remaps nuscenes)

Contract (node `occupancy_node`; private names follow its namespace; README, "The node"):
    subscribes  ~/input/<camera>/image[/compressed], ~/input/<camera>/camera_info,
                /tf_static, /tf, ~/input/odometry, ~/input/path (nav_msgs/Path, pois.mode path)
    publishes   ~/occupancy (PointCloud2 in output_frame, default base_frame, the anchor image's
                stamp), /diagnostics
    serves      ~/query_points (osp_interfaces/srv/QueryPoints), ~/query_path (QueryPath)
    exits       1 on a start-up error (parameters, QoS overrides, calibration, checkpoint);
                0 on SIGINT/SIGTERM, also during start-up

These classes only wire the stages: sync (sets) -> pipeline (inference) -> conversions
(cloud); camera_health decides which cameras the sets wait for, diagnostics builds the
reports, settings holds the parameters the node reads, process_tuning what it sets on the
process. `_OccupancyCore` is shared with the managed node (lifecycle_node.py).
Threading: one single-threaded executor runs the camera/TF callbacks, housekeeping and
diagnostics (rclpy's MultiThreadedExecutor cost the inference thread a third of its speed
under six 12 Hz streams: README, Reliability); inference runs in a worker thread that takes
the newest set; a query is answered on a thread of its own (one at a time) while the
executor goes on taking images (the pipeline has no model lock: pipeline.py).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import InvalidQosOverridesError, QoSOverridingOptions
from rclpy.task import Future
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from osp_interfaces.srv import QueryPath, QueryPoints
from osp_model.model import Cancelled

from . import assembly
from .assembly import NODE_NAME
from .calibration import CalibrationError, YamlExtrinsics
from .camera_health import CameraHealth, CameraState
from .conversions import ns_to_stamp, points_to_cloud, stamp_to_ns
from .diagnostics import CameraStatus, DiagnosticsBuilder, NodeCounters, NodeStatus, RateMeter
from .ego_motion import max_gap
from .extrinsics import DIFF_DEG, DIFF_M, NodeExtrinsics, optical_frame_problem
from .params import DEFAULTS, REMOVED, check_value, declare_all, default_calibration_file
from .path_pois import PathFollower
from .path_query import answer_path, fill_path_response, footprint_box, path_defaults, path_request, voxel_steps
from .pipeline import PipelineError
from .poi_params import PARAM_NAMES as POI_PARAMS
from .poi_params import validate_poi_params
from .process_tuning import set_torch_threads, tune_process
from .query import QueryError, query_points_from_request, request_frame
from .settings import NodeSettings
from .sync import FrameSet, LatestSlot
from .topics import CLOUD_NAME, ODOMETRY_NAME, PATH_INPUT_NAME, PATH_QUERY_NAME, QUERY_NAME, camera_topics
from .transforms import norm_frame, transform_points

__all__ = ["NODE_NAME", "OccupancyNode", "StartupError", "main", "run"]

HOUSEKEEPING_PERIOD = 0.1  # s, how often staleness decides which cameras a set needs
LOG_THROTTLE = 10.0  # s between repeats of one warning
TF_STATIC_QOS = QoSProfile(  # what tf2_ros' static listener asks for: latched, reliable
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
TF_QOS = QoSProfile(  # tf2_ros' listener's: reliable, volatile, a deep queue
    history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
)


def _path_qos() -> QoSProfile:
    """A fresh profile: reliable (a planner that publishes only on a new plan must not lose
    it), the newest path only."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)


def _odometry_qos() -> QoSProfile:
    """A fresh profile (overrides are applied in place): best effort matches reliable and
    best-effort publishers alike; deep enough for 50 Hz odometry behind a busy executor."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)


# Runtime parameters the pipeline applies (the rest are read by the node itself).
_PIPELINE_PARAMS = ("confidence_threshold", "publish_free", "min_confidence", "cache_frames")
_QOS_ERRORS = (InvalidQosOverridesError, ParameterException, RuntimeError, ValueError, TypeError, KeyError)


class StartupError(RuntimeError):
    """The node cannot run with its parameters, calibration or checkpoint."""


@dataclass
class _Camera:
    name: str
    image_topic: str
    info_topic: str
    rate: RateMeter = field(default_factory=RateMeter)
    info_error: str = ""
    bad_images: int = 0
    last_image_error: str = ""


class _OccupancyCore:
    """The node's work, shared by OccupancyNode and the lifecycle node; `self` is the rclpy node."""

    # -- configure --------------------------------------------------------------------------
    def _init_core(self) -> None:
        self._start = time.monotonic()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._queries: ThreadPoolExecutor | None = None  # the query thread (`_on_query`), while active
        self._entities: list[tuple[str, Any]] = []  # what activate created: (kind, handle)
        self._declared: dict[str, Any] | None = None
        self.pipeline = None
        self.cloud_pub = None
        self.diag_pub = None

    def _declare(self) -> dict[str, Any]:
        """Declare the parameters (once per node) and return their current values."""
        if self._declared is None:
            overrides = getattr(self, "_parameter_overrides", {})  # rclpy has no public accessor
            for name, why in REMOVED.items():
                if name in overrides:
                    raise StartupError(f"parameter {name} was removed: {why}")
            try:
                self._declared = declare_all(self)
            except ParameterException as exc:  # e.g. an override of the wrong type in the params file
                raise StartupError(f"bad parameter: {exc}") from None
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self.add_post_set_parameters_callback(lambda params: self._guarded(self._after_set_parameters, params))
            return self._declared
        return {p: self._value(self.get_parameter(p).value) for p in DEFAULTS}

    @staticmethod
    def _value(value: Any) -> Any:
        return list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value

    def _configure(self) -> None:
        """Parameters, extrinsics, model, pipeline, sync and publishers; no inputs yet."""
        v = self._declare()
        self.values = v  # every parameter by name: the assembly's recipe (shared with replay) takes them so
        try:
            assembly.check_values(v)
            self.settings = s = NodeSettings.from_values(v)
            self.base_frame = s.base_frame
            self.extrinsics = self._build_extrinsics(v)
            self.motion = self._build_motion(v)
            self.cameras = self._resolve_cameras(v)
            spec = assembly.poi_spec(v)
            set_torch_threads(s.model_threads)
            model, self.runtime = assembly.load_model(v, s.model_device)
            self.pipeline = assembly.build_pipeline(v, model, self.extrinsics, spec, self.motion)
            self.collector = assembly.build_collector(v)
        except assembly.ConfigError as exc:
            raise StartupError(str(exc)) from None
        self.get_logger().info(f"model runtime {self.runtime}; PoIs {spec.mode} ({spec.count} points before selection)")
        self._reset_stats()
        self._diag = DiagnosticsBuilder(self.get_fully_qualified_name())  # two namespaces never collide
        try:
            self.cloud_pub = self._create_cloud_publisher(
                PointCloud2,
                CLOUD_NAME,
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE),
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )
        except _QOS_ERRORS as exc:
            raise StartupError(f"qos_overrides of {self.resolve_topic_name(CLOUD_NAME)}: {exc}") from None
        self.diag_pub = self._create_diagnostics_publisher()

    def _create_diagnostics_publisher(self) -> Any:
        return self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _create_cloud_publisher(self, *args: Any, **kwargs: Any) -> Any:
        return self.create_publisher(*args, **kwargs)

    def _build_extrinsics(self, v: dict[str, Any]) -> NodeExtrinsics:
        mode, cams = self.settings.extrinsics_source, list(self.settings.cameras)
        yaml_ext = None
        # auto never falls back to the shipped nuScenes file on its own: only a file the user
        # named is a calibration to trust; `yaml` with '' is the user asking for the shipped one.
        path = v["calibration_file"] or (str(default_calibration_file()) if mode == "yaml" else "")
        if mode != "tf" and path:
            try:
                yaml_ext = YamlExtrinsics(path)
                assembly.camera_frames(v, yaml_ext)  # base_frame and every camera in the file
            except (CalibrationError, OSError, assembly.ConfigError) as exc:
                raise assembly.ConfigError(f"calibration_file: {exc}") from None
        ext = NodeExtrinsics(mode, self.base_frame, cams, yaml_ext, self.settings.extrinsics_wait)
        if mode == "yaml":
            self.get_logger().info(f"extrinsics from {yaml_ext.path} (extrinsics_source yaml)")
        elif mode == "tf":
            self.get_logger().info(f"extrinsics from /tf_static in {self.base_frame} (extrinsics_source tf)")
        elif yaml_ext is None:
            self.get_logger().info(
                f"extrinsics_source auto without calibration_file: waiting for /tf_static to reach every camera's "
                f"frame from {self.base_frame} (no set runs before)"
            )
        return ext

    def _build_motion(self, v: dict[str, Any]) -> Any:
        buffer = self.extrinsics.tf.buffer  # /tf joins /tf_static's tree: frames in between are found
        topic = self.resolve_topic_name(ODOMETRY_NAME)
        motion = assembly.build_motion(v, buffer, topic, lambda target, source: buffer.lookup(target, source))
        mode = self.settings.ego_motion_source
        if mode == "none":
            self.get_logger().info("no ego-motion compensation (ego_motion.source none)")
        else:
            order = " else ".join(s.label for s in motion.sources)
            self.get_logger().info(f"ego motion ({mode}): {order}, at each image's stamp")
        return motion

    def _resolve_cameras(self, v: dict[str, Any]) -> dict[str, _Camera]:
        def resolve(name: str) -> str:
            return self.resolve_topic_name(name)

        def expand(name: str) -> str:
            return self.resolve_topic_name(name, only_expand=True)

        out = {}
        for cam in self.settings.cameras:
            ct = camera_topics(cam, self.settings.image_transport, resolve, expand)
            out[cam] = _Camera(cam, ct.image, ct.info)
        return out

    def _reset_stats(self) -> None:
        self._sync_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._slot: LatestSlot[FrameSet] = LatestSlot()
        s = self.settings
        self._health = CameraHealth(list(self.cameras), s.stale_timeout, s.min_cameras, self._start)
        self._resets_seen = 0
        self._counters = NodeCounters()  # under _stats_lock
        self._last_query = -float("inf")
        # lazy: when the node last idled, and when it last cached a frame (monotonic s): a
        # zero-stamp query waits for a frame newer than an idle stretch (`_lazy_fresh_frame`)
        self._idle_mono = self._frame_mono = -float("inf")
        self._path_lock = threading.Lock()
        self._path = PathFollower()  # pois.mode path: the newest ~/input/path and the corridor in use
        self._geometry_logged: set[str] = set()
        self._cam_log = {c: self.get_logger().get_child(c) for c in self.cameras}  # own throttle state each

    # -- activate / deactivate ---------------------------------------------------------------------
    def _camera_qos(self) -> QoSProfile:
        s = self.settings
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=s.qos_depth,
            reliability=ReliabilityPolicy.RELIABLE if s.qos_reliable else ReliabilityPolicy.BEST_EFFORT,
        )

    def _subscribe(self, msg_type: Any, topic: str, callback: Any, group: Any, qos: QoSProfile | None = None) -> None:
        try:
            sub = self.create_subscription(
                msg_type,
                topic,
                callback,
                qos or self._camera_qos(),  # a fresh profile: the overrides are applied to it in place
                callback_group=group,
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )
        except _QOS_ERRORS as exc:
            raise StartupError(f"qos_overrides of {topic}: {exc}") from None
        self._entities.append(("subscription", sub))

    def _activate(self) -> None:
        """Subscriptions, service, timers and the inference thread."""
        s = self.settings
        self._start = time.monotonic()  # the start-up grace counts from here
        self._clock_start_ns = self._clock_ns()  # extrinsics_wait counts on the node's clock
        self._health.restart(self._start)
        self._stop = threading.Event()
        self._slot = LatestSlot()
        sensors, service = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        self._sensors = sensors
        self._image_subs = None
        self._subscribe_images()  # also when lazy: a bad QoS override fails the start; idle drops them
        for cam in self.cameras.values():
            self._subscribe(
                CameraInfo, cam.info_topic, lambda m, c=cam.name: self._guarded(self._on_info, c, m), sensors
            )
        motion = s.ego_motion_source
        # /tf_static and /tf always: besides extrinsics, motion and output_frame, the services
        # take points and paths in any frame TF reaches, which no parameter names in advance.
        for topic, qos, on in (("/tf_static", TF_STATIC_QOS, self._on_tf_static), ("/tf", TF_QOS, self._on_tf)):
            cb = lambda m, on=on: self._guarded(on, m)  # noqa: E731
            self._entities.append(
                ("subscription", self.create_subscription(TFMessage, topic, cb, qos, callback_group=sensors))
            )
        if motion in ("auto", "odometry"):
            cb = lambda m: self._guarded(self._on_odometry, m)  # noqa: E731
            self._subscribe(Odometry, self.motion.odometry.topic, cb, sensors, _odometry_qos())
        # Whatever the mode: pois.mode may become path at run time and take the newest path then.
        on_path = lambda m: self._guarded(self._on_path, m)  # noqa: E731
        self._subscribe(PathMsg, self.resolve_topic_name(PATH_INPUT_NAME), on_path, sensors, _path_qos())
        self._entities += [
            ("service", self.create_service(QueryPoints, QUERY_NAME, self._on_query, callback_group=service)),
            ("service", self.create_service(QueryPath, PATH_QUERY_NAME, self._on_query_path, callback_group=service)),
            ("timer", self.create_timer(HOUSEKEEPING_PERIOD, lambda: self._guarded(self._housekeeping), sensors)),
            ("timer", self.create_timer(s.diagnostics_period, lambda: self._guarded(self._diagnose))),
        ]
        self._worker = threading.Thread(target=self._work, name="osp-inference", daemon=True)
        self._worker.start()
        self._queries = ThreadPoolExecutor(max_workers=1, thread_name_prefix="osp-query")
        first = self.cameras[next(iter(self.cameras))]
        self.get_logger().info(
            f"ready: {len(self.cameras)} cameras ({s.image_transport}, e.g. {first.image_topic} and "
            f"{first.info_topic}), anchor {s.anchor_camera}, cloud on {self.cloud_pub.topic_name} in "
            f"{self.base_frame}"
        )

    def _clock_ns(self) -> int:
        """The node's clock (ROS time: /clock under use_sim_time), ns."""
        return self.get_clock().now().nanoseconds

    def _elapsed(self, now: float) -> float:
        """Seconds since activation on the node's clock, as tf2 counts its timeouts (a bag at
        2x: twice the wall's pace); wall seconds without such a clock (sim time before the
        first /clock, which then starts the count) or after it jumped back."""
        clock = self._clock_ns()
        if self._clock_start_ns <= 0 < clock:  # the first /clock since activation: count from it
            self._clock_start_ns = clock
        ran = clock - self._clock_start_ns
        return ran / 1e9 if clock > 0 and ran >= 0 else now - self._start

    def _subscribe_images(self) -> None:
        """The image subscriptions (lazy mode drops them while idle: `_lazy_gate`)."""
        image_type = CompressedImage if self.settings.image_transport == "compressed" else Image
        entities, self._entities = self._entities, []
        try:
            for cam in self.cameras.values():
                cb = lambda m, c=cam.name: self._guarded(self._on_image, c, m)  # noqa: E731
                self._subscribe(image_type, cam.image_topic, cb, self._sensors)
        finally:
            self._image_subs, self._entities = self._entities, entities

    def _unsubscribe_images(self) -> None:
        for _, sub in self._image_subs or ():
            self.destroy_subscription(sub)
        self._image_subs = None

    def _asleep_wanted(self) -> bool:
        return bool(self.settings.lazy) and not self._in_demand()

    def _lazy_gate(self, now: float) -> bool:
        """lazy: image subscriptions only while someone takes the cloud or queried within
        lazy_timeout (image_proc's way: idle streams cross no DDS and are not decoded);
        True while asleep. On waking the cameras' grace starts over, so the first set waits
        for every camera instead of running without those that were quiet while asleep."""
        asleep = self._asleep_wanted()
        if asleep and self._image_subs is not None:
            self._unsubscribe_images()
            with self._sync_lock:
                self.collector.clear()
            self.get_logger().info("lazy: no cloud subscriber and no query: image subscriptions dropped")
        elif not asleep and self._image_subs is None:
            self._health.wake(now)
            with self._sync_lock:
                self.collector.set_required(self.cameras)
            self._subscribe_images()
            self.get_logger().info("lazy: a cloud subscriber or a query: image subscriptions back")
        if self._image_subs is None:
            self._idle_mono = time.monotonic()
        with self._stats_lock:
            self._counters.lazy_asleep = self._image_subs is None
        return self._image_subs is None

    def _deactivate(self) -> None:
        """Undo `_activate`: no inputs, no service, no timers, the worker stopped."""
        if getattr(self, "_image_subs", None) is not None:
            self._unsubscribe_images()
        for kind, handle in reversed(self._entities):
            getattr(self, f"destroy_{kind}")(handle)
        self._entities = []
        self._stop_worker()

    def _cleanup(self) -> None:
        """Drop the model and the publishers (what `_configure` made)."""
        self.pipeline = None
        self.collector = None
        for pub in (self.cloud_pub, self.diag_pub):
            if pub is not None:
                self._destroy_publisher(pub)
        self.cloud_pub = self.diag_pub = None

    def _destroy_publisher(self, pub: Any) -> None:
        self.destroy_publisher(pub)

    # -- inputs -----------------------------------------------------------------------------------
    def _guarded(self, callback: Any, *args: Any) -> None:
        """Run a topic or timer callback; an exception (a bug, never bad input: that is handled
        where it arrives) is logged and counted instead of ending the executor's spin."""
        try:
            callback(*args)
        except Exception as exc:
            if not self.context.ok():
                return
            with self._stats_lock:
                self._counters.callback_errors += 1
            self.get_logger().error(
                f"{callback.__name__} failed: {type(exc).__name__}: {exc}", throttle_duration_sec=LOG_THROTTLE
            )

    def _on_image(self, camera: str, msg: Any) -> None:
        cam = self.cameras[camera]
        try:
            stamp = stamp_to_ns(msg.header.stamp)
        except ValueError as exc:
            self._bad_image(camera, f"bad stamp: {exc}")
            return
        frame, known = norm_frame(msg.header.frame_id), self.extrinsics.frame_of(camera)
        if frame and known and frame != known:
            self._cam_log[camera].warning(
                f"images on {cam.image_topic} have frame_id {frame!r}, its CameraInfo or calibration says "
                f"{known!r}; using the extrinsics of {known!r}",
                throttle_duration_sec=LOG_THROTTLE,
            )
        cam.rate.tick(time.monotonic())
        with self._sync_lock:
            sets = self.collector.add(camera, stamp, msg)
            resets = self.collector.stats.resets
        if resets != self._resets_seen:
            self._resets_seen = resets
            self.get_logger().warning(
                f"stamp {stamp / 1e9:.3f} s of {camera} jumped back: sync buffers reset (bag loop or sim restart?)"
            )
        for s in sets:
            self._slot.put(s)

    def _on_info(self, camera: str, msg: CameraInfo) -> None:
        cam = self.cameras[camera]
        rectified = self.settings.images_rectified
        before = self.pipeline.intrinsics(camera)
        try:
            changed = assembly.intrinsics_from_info(self.pipeline, camera, msg, rectified)
        except ValueError as exc:
            cam.info_error = str(exc)
            self._cam_log[camera].warning(f"{cam.info_topic}: {exc}", throttle_duration_sec=LOG_THROTTLE)
            return
        cam.info_error = ""
        frame = norm_frame(msg.header.frame_id)
        if frame and self.extrinsics.set_camera_frame(camera, frame):
            self.get_logger().debug(f"{camera}: frame {frame!r}")
        if changed and before is not None:  # a zoom, a re-calibration: taken from the next set on
            k, (h, w) = self.pipeline.intrinsics(camera)
            self._cam_log[camera].info(
                f"intrinsics changed at run time: fx {before[0][0, 0]:.2f} -> {k[0, 0]:.2f}, "
                f"{before[1][1]}x{before[1][0]} -> {w}x{h} images",
                throttle_duration_sec=LOG_THROTTLE,
            )
        elif changed:
            how = "undistorted with D" if self.pipeline.undistorts(camera) else ("P" if rectified else "K")
            self.get_logger().debug(f"{camera}: intrinsics ({how}) for {msg.width}x{msg.height} images")

    def _on_tf_static(self, msg: TFMessage) -> None:
        try:
            self.extrinsics.add_tf(msg)
        except CalibrationError as exc:
            self.get_logger().warning(
                f"/tf_static: {exc}; that transform is ignored", throttle_duration_sec=LOG_THROTTLE
            )

    def _on_tf(self, msg: TFMessage) -> None:
        try:
            if self.motion.tf is None:  # no TF ego motion: /tf only serves output_frame and queries
                self.extrinsics.tf.buffer.add(msg, static=False)
            else:
                self.motion.add_tf(msg)
        except ValueError as exc:  # TransformError
            self.get_logger().warning(f"/tf: {exc}; that transform is ignored", throttle_duration_sec=LOG_THROTTLE)

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            self.motion.add_odometry(msg)
        except ValueError as exc:  # TransformError
            self.get_logger().warning(f"{exc}; that message is ignored", throttle_duration_sec=LOG_THROTTLE)

    def _on_path(self, msg: PathMsg) -> None:
        """Keep the newest path (checked now; moved to base_frame per set: `_path_pois`)."""
        with self._path_lock:
            self._path.add(msg, self._clock_ns(), int(self.values["path.max_poses"]))

    def _path_pois(self, anchor_ns: int) -> np.ndarray | None:
        """pois.mode path: the corridor of the newest path at a set's anchor stamp; when that
        path cannot be used, the previous corridor (None before the first), the reason logged
        and kept for diagnostics."""

        def to_base(frame: str, at: int) -> np.ndarray:
            return np.eye(4) if frame == self.base_frame else self._lookup(self.base_frame, frame, at)

        v = self.values
        with self._path_lock:
            corridor, why = self._path.points(
                anchor_ns, to_base, path_defaults(v), float(v["path.max_age"]), int(v["pois.max_points"])
            )
        if why:
            kept = (
                "no corridor yet, set dropped"
                if corridor is None
                else f"keeping the previous corridor ({len(corridor)} points)"
            )
            self.get_logger().warning(
                f"set {anchor_ns / 1e9:.3f} s, pois.mode path: {why}; {kept}", throttle_duration_sec=LOG_THROTTLE
            )
        with self._stats_lock:
            self._counters.pois_problem = why
            self._counters.corridor_points = None if corridor is None else len(corridor)
        return corridor

    def _bad_image(self, camera: str, reason: str) -> None:
        cam = self.cameras[camera]
        with self._stats_lock:
            cam.bad_images += 1
            cam.last_image_error = reason
        self._cam_log[camera].warning(f"{cam.image_topic}: {reason}", throttle_duration_sec=LOG_THROTTLE)

    def _camera_states(self, now: float) -> list[CameraState]:
        return [
            CameraState(
                name=c.name,
                age_s=c.rate.age(now),
                has_info=self.pipeline.has_intrinsics(c.name),
                info_error=c.info_error,
                extrinsics_error=self.extrinsics.reason(c.name) or "",
                image_topic=c.image_topic,
                info_topic=c.info_topic,
            )
            for c in self.cameras.values()
        ]

    def _housekeeping(self) -> None:
        """The extrinsics source (auto), and which cameras a set needs once the grace is over."""
        now = time.monotonic()
        decision = self.extrinsics.decide(self._elapsed(now))
        if decision and decision[0]:  # two call sites: rclpy fixes a call site's severity
            self.get_logger().warning(decision[1])
        elif decision:
            self.get_logger().info(decision[1])
        if self._lazy_gate(now):
            return  # asleep: no images, so no staleness to judge
        update = self._health.update(self._camera_states(now), now)
        if update is None:
            return  # start-up grace: every camera gets its chance to appear
        for name, why in update.unusable.items():
            self._cam_log[name].warning(f"{why}: the camera is not used", throttle_duration_sec=LOG_THROTTLE)
        if not update.changed:
            return
        for name, why in update.left.items():
            self.get_logger().warning(f"running without {name}: {why}")
        for name in update.back:
            self.get_logger().info(f"{name} is back")
        with self._sync_lock:
            sets = self.collector.set_required(c for c in self.cameras if c not in update.excluded)
        for s in sets:
            self._slot.put(s)

    # -- inference ------------------------------------------------------------------------------------
    def _work(self) -> None:
        stop, slot = self._stop, self._slot  # this activation's: a later one makes new ones
        while not stop.is_set():
            frame_set = slot.take(timeout=0.5)
            if frame_set is None:
                continue
            try:
                self._process(frame_set)
            except Exception as exc:  # the worker must outlive any single frame
                if not self.context.ok():
                    return
                with self._stats_lock:
                    self._counters.frames_failed += 1
                    self._counters.last_failure = f"{type(exc).__name__}: {exc}"
                self.get_logger().error(
                    f"frame {frame_set.stamp_ns / 1e9:.3f} s failed: {type(exc).__name__}: {exc}",
                    throttle_duration_sec=LOG_THROTTLE,
                )

    def _in_demand(self) -> bool:
        """lazy: someone takes the cloud, or a query came within lazy_timeout."""
        if self.cloud_pub.get_subscription_count() > 0:
            return True
        return time.monotonic() - self._last_query <= self.settings.lazy_timeout

    def _process(self, frame_set: FrameSet) -> None:
        t0 = time.perf_counter()
        # A set holding a camera without CameraInfo or extrinsics yet would run degraded by
        # accident of discovery order: drop it (housekeeping takes such cameras out later).
        reason = assembly.no_info_reason(self.pipeline, frame_set) or assembly.no_extrinsics_reason(
            self.pipeline, frame_set
        )
        if reason:
            with self._stats_lock:
                self._counters.dropped[reason] += 1
            return
        idle = self.settings.lazy and not self._in_demand()
        with self._stats_lock:
            self._counters.lazy_idle = idle
            self._counters.skipped_lazy += idle
        if idle:
            self._idle_mono = time.monotonic()
            return
        points = None
        if self.values["pois.mode"] == "path":
            points = self._path_pois(frame_set.stamp_ns)
            if points is None:
                with self._stats_lock:
                    self._counters.dropped["pois.mode path: no usable path yet"] += 1
                return
        assembly.motion_wait(self.pipeline, frame_set, self.settings.ego_motion_wait, self._clock_ns)
        try:
            result = self.pipeline.process(frame_set, cancel=self._stop.is_set, points=points)
        except Cancelled:
            return  # shutting down: the frame is abandoned, not failed
        except PipelineError as exc:
            with self._stats_lock:
                self._counters.frames_failed += 1
                self._counters.last_failure = str(exc)
            self.get_logger().error(str(exc), throttle_duration_sec=LOG_THROTTLE)
            return
        self._frame_mono = time.monotonic()  # cached: queries may take this frame
        infer = time.perf_counter() - t0
        for cam, err in result.camera_errors.items():
            if err.startswith("bad image"):
                self._bad_image(cam, err)
        self._motion_note(result)
        cloud = self._output_cloud(result)
        if cloud is None:
            return
        if not self.context.ok() or self._stop.is_set():
            return
        self.cloud_pub.publish(cloud)
        self._frame_done(result, infer, time.perf_counter() - t0)

    def _lookup(self, target: str, source: str, stamp_ns: int) -> Any:
        """4x4 source -> target through /tf_static and /tf at a stamp (the ego motion's
        extrapolation rule, README "The node"); KeyError with the reason."""
        ns = self.motion.extrapolation_ns
        return self.extrinsics.tf.buffer.lookup(target, source, stamp_ns, ns, max_gap(ns))

    def _output_cloud(self, result: Any) -> Any:
        """The cloud in output_frame, or None (the set dropped, the reason counted) when TF
        cannot place base_frame there at the anchor stamp."""
        out = self.settings.output_frame
        if out == self.base_frame:
            return assembly.result_to_cloud(result, self.base_frame)
        try:
            matrix = self._lookup(out, self.base_frame, result.stamp_ns)
        except KeyError as exc:
            why = exc.args[0] if exc.args else exc
            reason = f"output_frame {out!r} unreachable from {self.base_frame!r}"
            with self._stats_lock:
                self._counters.dropped[reason] += 1
            self.get_logger().warning(
                f"set {result.stamp_ns / 1e9:.3f} s dropped: {reason}: {why}", throttle_duration_sec=LOG_THROTTLE
            )
            return None
        return assembly.result_to_cloud(result, self.base_frame, out, matrix)

    def _motion_note(self, result: Any) -> None:
        """Log a change of the motion source (once) and an uncompensated set's reason (WARN)."""
        note = self.motion.transition(result.ego_motion, result.ego_motion_reason)
        if note:
            (self.get_logger().warning if note[0] else self.get_logger().info)(note[1])
        if result.ego_motion_reason:
            self.get_logger().warning(
                f"set {result.stamp_ns / 1e9:.3f} s without ego-motion compensation: {result.ego_motion_reason}",
                throttle_duration_sec=LOG_THROTTLE,
            )
        with self._stats_lock:
            self._counters.ego_motion = result.ego_motion
            self._counters.ego_motion_reason = result.ego_motion_reason

    def _frame_done(self, result: Any, infer: float, processing: float) -> None:
        now_ns = self.get_clock().now().nanoseconds
        budget = self.settings.max_processing_time
        with self._stats_lock:
            c = self._counters
            c.frames_processed += 1
            c.inference_s, c.processing_s = infer, processing
            if budget > 0 and processing > budget:
                c.slow_frames += 1
                c.last_slow_s = processing
            # Under sim time without /clock the clock reads 0: no latency to report then.
            c.end_to_end_s = (now_ns - result.stamp_ns) / 1e9 if now_ns > 0 else None
            c.last_missing = result.missing
            c.points_published = len(result.xyz)

    # -- service ----------------------------------------------------------------------------------------
    async def _on_query(self, request: QueryPoints.Request, response: QueryPoints.Response) -> QueryPoints.Response:
        """~/query_points (`_answer`, on the query thread)."""
        return await self._serve(self._answer, request, response)

    async def _on_query_path(self, request: QueryPath.Request, response: QueryPath.Response) -> QueryPath.Response:
        """~/query_path (`_answer_path`, on the query thread)."""
        return await self._serve(self._answer_path, request, response)

    async def _serve(self, answer: Callable, request: Any, response: Any) -> Any:
        """A service call: the answer runs on the query thread, and the executor, awaiting it,
        keeps taking images (a large query decodes for a second or more on a slow machine)."""
        done: Future = Future()
        executor = self.executor

        def refused() -> Any:
            response.success, response.message = False, "the node is shutting down or deactivating"
            return response

        def finished(job: Any) -> None:
            if job.cancelled():  # still waiting when the node deactivated
                done.set_result(refused())
            elif job.exception() is not None:
                done.set_exception(job.exception())
            else:
                done.set_result(job.result())
            if executor is not None:
                executor.wake()  # resume the awaiting callback now, not at the next message

        queries = self._queries
        if queries is None:  # a request taken after the query thread stopped
            return refused()
        try:
            job = queries.submit(self._query_response, request, response, answer)
        except RuntimeError:  # the pool shut down between the check and the submit
            return refused()
        job.add_done_callback(finished)
        return await done

    def _query_response(self, request: Any, response: Any, answer: Callable | None = None) -> Any:
        """The answer to one request (the query thread; `answer` defaults to ~/query_points'):
        never raises."""
        self._last_query = time.monotonic()  # lazy mode: a query keeps frames coming
        try:
            message, ok = (answer or self._answer)(request, response)
        except Exception as exc:  # a service callback must answer, never raise
            message, ok = f"internal error: {type(exc).__name__}: {exc}", False
        response.success = ok
        response.message = message
        with self._stats_lock:
            self._counters.queries += 1
            self._counters.queries_failed += 0 if ok else 1
        if not ok:
            response.cloud = PointCloud2()
            response.frame_stamp = ns_to_stamp(0)
        return response

    def _lazy_fresh_frame(self, stamp_ns: int) -> str:
        """lazy: '' when a query of `stamp_ns` may take the cached frames; for a zero stamp
        (the newest) after an idle stretch, first wait up to service.lazy_wait for a frame
        newer than it (the query woke inference), and say why not when none came: the newest
        cached frame would be one from before the idle, without a word."""
        if stamp_ns != 0 or not self.settings.lazy or self._frame_mono >= self._idle_mono:
            return ""
        wait = self.settings.service_lazy_wait
        deadline = time.monotonic() + wait
        while self._frame_mono < self._idle_mono and time.monotonic() < deadline:
            self._last_query = time.monotonic()  # a waiting query is in demand: lazy_timeout may be shorter
            if self._stop.wait(0.02):
                break
        if self._frame_mono >= self._idle_mono:
            return ""
        cached = (
            "the newest cached frame is from before the node idled"
            if self._frame_mono > -float("inf")
            else "no frame is cached yet, the node idled since it started"
        )
        return (
            f"lazy: {cached} (no cloud subscriber, no query within lazy_timeout); this query woke inference but "
            f"no new frame came within service.lazy_wait ({wait:g} s): ask again"
        )

    def _answer(self, request: QueryPoints.Request, response: QueryPoints.Response) -> tuple[str, bool]:
        try:  # size cap, empty, malformed cloud or stamp, NaN/Inf (osp_ros/query.py)
            xyz, stamp = query_points_from_request(
                request, self.base_frame, self.settings.service_max_points, any_frame=True
            )
        except QueryError as exc:
            return str(exc), False
        why = self._lazy_fresh_frame(stamp)
        if why:
            return why, False
        frame = request_frame(request, self.base_frame)
        try:  # the points are placed at the stamp of the frame that answers (stamp 0: the newest)
            at = self.pipeline.frame_stamp(stamp, self.settings.service_stamp_tolerance_ns)
            in_base = xyz if frame == self.base_frame else transform_points(xyz, self._to_base(frame, at))
            res = self.pipeline.query(in_base, at, tolerance_ns=0)
        except (QueryError, PipelineError) as exc:
            return str(exc), False
        stamp_msg = ns_to_stamp(res.frame_stamp_ns)
        response.frame_stamp = stamp_msg
        response.cloud = points_to_cloud(  # the points as given, in the request's frame
            xyz, Header(stamp=stamp_msg, frame_id=frame), label=res.labels, confidence=res.confidence
        )
        unseen = int((~res.observed).sum())
        msg = f"{len(xyz)} points from frame {res.frame_stamp_ns / 1e9:.9f} s"
        if unseen:
            msg += f"; {unseen} seen by no camera of that frame (label 255, confidence 0)"
        return msg, True

    def _to_base(self, frame: str, at: int) -> np.ndarray:
        """4x4 `frame` -> base_frame at the answering frame's stamp `at`; QueryError naming the
        frame when TF cannot reach it."""
        if frame in ("", self.base_frame):
            return np.eye(4)
        try:
            return self._lookup(self.base_frame, frame, at)
        except KeyError as exc:
            why = exc.args[0] if exc.args else exc
            raise QueryError(
                f"frame_id {frame!r}: TF cannot reach it from {self.base_frame!r} at {at / 1e9:.9f} s: {why}"
            ) from None

    def _answer_path(self, request: QueryPath.Request, response: QueryPath.Response) -> tuple[str, bool]:
        defaults = path_defaults(self.values)
        try:  # pose count, NaN, frames, the band (osp_ros/path_query.py), then TF and the point budget
            req = path_request(request, defaults)
            why = self._lazy_fresh_frame(req.stamp_ns)
            if why:
                return why, False
            at = self.pipeline.frame_stamp(req.stamp_ns, self.settings.service_stamp_tolerance_ns)
            to_base = self._to_base(req.frame, at)
            ans = answer_path(self.pipeline, replace(req, stamp_ns=at), to_base, defaults, tolerance_ns=0)
        except (QueryError, PipelineError) as exc:
            return str(exc), False
        return fill_path_response(response, ans, np.linalg.inv(to_base), req.frame or self.base_frame), True

    # -- parameters ----------------------------------------------------------------------------------------
    def _on_set_parameters(self, params: list) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        for name, value in changes.items():
            if name not in DEFAULTS:
                continue  # use_sim_time, qos_overrides.* and others rclpy owns
            reason = check_value(name, value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        for name, check in (("path.voxels", voxel_steps), ("path.footprint", footprint_box)):
            if name in changes:
                try:
                    check(changes[name])
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        if any(n in POI_PARAMS for n in changes):
            merged = {n: changes.get(n, self.values[n]) for n in POI_PARAMS}
            spec, reason = validate_poi_params(merged)
            if spec is None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list) -> None:
        changed = {p.name for p in params}
        for p in params:  # also before configure: the next change is checked against these
            if p.name in DEFAULTS:
                self.values[p.name] = self._value(p.value)
        if self.pipeline is None:  # a lifecycle node not configured: configure reads the values
            return
        self.settings = NodeSettings.from_values(self.values)  # one consistent set, never half-updated
        self._health.stale_timeout = self.settings.stale_timeout
        if changed & set(POI_PARAMS):
            spec, reason = validate_poi_params({n: self.values[n] for n in POI_PARAMS})
            if spec is not None:  # validated just before; a race cannot make it fail
                self.pipeline.set_pois(spec)
                if spec.mode != "path":
                    with self._stats_lock:
                        self._counters.pois_problem, self._counters.corridor_points = "", None
                self.get_logger().info(f"PoIs now {spec.mode}: {spec.count} points before selection")
        if changed & set(_PIPELINE_PARAMS):
            self.pipeline.configure(
                confidence_threshold=assembly.confidence_threshold(self.values["confidence_threshold"]),
                publish_free=self.values["publish_free"],
                min_confidence=self.values["min_confidence"],
                cache_frames=self.values["cache_frames"],
            )

    # -- diagnostics ------------------------------------------------------------------------------------------
    def _camera_status(self, c: _Camera, now: float) -> CameraStatus:
        return CameraStatus(
            name=c.name,
            rate_hz=c.rate.rate(now),
            age_s=c.rate.age(now),
            has_info=self.pipeline.has_intrinsics(c.name),
            info_error=c.info_error,
            bad_images=c.bad_images,
            last_image_error=c.last_image_error,
            used=c.name not in self._health.excluded,
            extrinsics_error=self.extrinsics.reason(c.name) or "",
        )

    def _geometry_problems(self) -> list[str]:
        """What diagnostics WARN about the frames for as long as it lasts (extrinsics.py)."""
        ext, out = self.extrinsics, []
        waiting = ext.waiting()
        if waiting and ext.choice != "yaml":
            frames = ", ".join(
                f"{c} (frame {f!r})" if f else f"{c} (no CameraInfo frame_id yet)" for c, f in waiting.items()
            )
            out.append(f"no extrinsics: waiting for /tf_static to reach {frames} from {ext.base_frame!r}")
        diffs = ext.tf_differences(DIFF_M, DIFF_DEG)
        if diffs:
            out.append(
                f"extrinsics in use ({ext.yaml.path}) differ from /tf_static: "
                + ", ".join(f"{c} by {m:.3f} m, {d:.2f} deg" for c, m, d in diffs)
            )
        for cam in self.cameras:
            frame = ext.frame_of(cam)
            if ext.reason(cam) is not None or not frame:
                continue
            problem = optical_frame_problem(frame, ext.get(cam), ext.base_frame)
            if problem:
                out.append(f"{cam}: {problem}")
        return out

    def _log_geometry(self, problems: list[str]) -> None:
        """Each new geometry problem once at WARN (diagnostics repeat it while it lasts)."""
        for p in problems:
            if p not in self._geometry_logged and not p.startswith("no extrinsics: waiting"):
                self.get_logger().warning(p)
        self._geometry_logged = set(problems)

    def node_status(self) -> NodeStatus:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        now = time.monotonic()
        with self._sync_lock:
            sync = self.collector.stats.snapshot()
        s = self.settings
        geometry = self._geometry_problems()
        with self._stats_lock:
            return NodeStatus.from_counters(
                self._counters,
                cameras=[self._camera_status(c, now) for c in self.cameras.values()],
                stale_timeout=s.stale_timeout,
                sets_emitted=sync.emitted,
                dropped=dict(sync.dropped + self._counters.dropped),
                superseded=self._slot.superseded,
                resets=sync.resets,
                max_processing_time=s.max_processing_time,
                extrinsics=self.extrinsics.in_use,
                geometry=geometry,
                runtime=getattr(self, "runtime", ""),
            )

    def _diagnose(self) -> None:
        header = Header(stamp=self.get_clock().now().to_msg())
        status = self.node_status()
        self._log_geometry(list(status.geometry))
        self.diag_pub.publish(self._diag.build(status, header))

    # -- shutdown -------------------------------------------------------------------------------------------------
    def _stop_worker(self, timeout: float = 10.0) -> None:
        queries = getattr(self, "_queries", None)
        if queries is not None:  # a query in progress finishes; none waiting starts
            queries.shutdown(wait=True, cancel_futures=True)
            self._queries = None
        stop = getattr(self, "_stop", None)
        if stop is None:
            return
        stop.set()
        slot = getattr(self, "_slot", None)
        if slot is not None:
            slot.close()
        worker = getattr(self, "_worker", None)
        if worker is not None and worker.is_alive():
            # The frame in progress stops at its next point chunk (`cancel`); the backbone
            # pass cannot be cut short. Exiting with torch still running in the thread can
            # abort the process ("terminate called without an active exception"), so wait.
            worker.join(timeout)
            if worker.is_alive():
                self.get_logger().warning(f"the inference thread is still running after {timeout:g} s; exiting anyway")


class OccupancyNode(_OccupancyCore, Node):
    """The plain node: configured and active from construction until it is destroyed."""

    def __init__(self, **kwargs: Any) -> None:
        Node.__init__(self, NODE_NAME, **kwargs)
        self._init_core()
        try:
            self._setup()
        except BaseException:
            try:
                self.destroy_node()
            except Exception:  # the context may be gone already (a signal during start-up)
                pass
            raise

    def _setup(self) -> None:
        self._configure()
        self._activate()

    def destroy_node(self) -> None:
        self._stop_worker()
        super().destroy_node()


def run(args: list[str] | None = None, node_class: type | None = None) -> int:
    """Start a node (default OccupancyNode), spin until shutdown; returns the exit status."""
    tune_process()
    rclpy.init(args=args)
    node: Any = None
    executor: SingleThreadedExecutor | None = None
    rc = 0
    try:
        node = (node_class or OccupancyNode)()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        if rclpy.ok():  # else a signal during start-up caused it: a requested shutdown
            rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {exc}")
            rc = 1
    except Exception:
        # A SIGINT/SIGTERM during start-up shuts the context down under our feet, and the next
        # rcl call raises (RCLError and friends): that is a requested shutdown, not a failure.
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


def main(args: list[str] | None = None) -> None:
    """Console-script entry point (`occupancy_node`)."""
    sys.exit(run(args))


if __name__ == "__main__":
    main()
