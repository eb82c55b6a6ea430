"""The occupancy node: six camera streams in, a semantic occupancy PointCloud2 out.

    occupancy_node --ros-args --params-file config/osp.params.yaml $(osp remaps nuscenes)
    ros2 run osp_ros occupancy_node --ros-args -r __ns:=/perception -p model.checkpoint:=/path/model.pt

Topics and services (node name `occupancy_node`; private names follow its namespace):
    subscribes  ~/input/<camera>/image/compressed   CompressedImage (image_transport compressed)
                ~/input/<camera>/image              Image (image_transport raw)
                ~/input/<camera>/camera_info        CameraInfo (P for rectified images, K + D raw)
                  (remap them; remapping the base .../image moves the other two with it:
                  osp_ros/topics.py)
                /tf_static                          tf2_msgs/TFMessage, transient local (extrinsics)
                /tf                                 tf2_msgs/TFMessage (ego motion: odom -> base_link)
                ~/input/odometry                    nav_msgs/Odometry (ego motion without /tf)
    publishes   ~/occupancy   sensor_msgs/PointCloud2 in base_frame, stamped with the anchor
                              image's stamp; fields x y z confidence rgb label (label uint32,
                              osp_ros.conversions layout, point_step 24)
                /diagnostics  diagnostic_msgs/DiagnosticArray every diagnostics.period
    serves      ~/query_points  osp_interfaces/srv/QueryPoints
    QoS         qos_overrides.<resolved topic>.subscription.{reliability,depth,history} per input
                and qos_overrides.<cloud topic>.publisher.* (rclpy's QoSOverridingOptions);
                the deprecated qos.reliability / qos.depth give the subscriptions' defaults.

Data flow (one module per stage; these classes only wire them):
    image callback -> sync.SetCollector (stamp bookkeeping only: the payload is the message,
    decoded later) -> complete set -> sync.LatestSlot -> worker thread ->
    pipeline.OccupancyPipeline.process -> conversions.points_to_cloud -> publish.
    Extrinsics: /tf_static and each CameraInfo's frame_id -> extrinsics.NodeExtrinsics (tf,
    yaml or auto, decided in housekeeping and logged) -> the pipeline looks them up per frame.
    Ego motion: /tf and ~/input/odometry -> ego_motion.EgoMotion -> the pipeline moves each
    camera to the anchor image's stamp; the worker waits at most ego_motion.wait for the
    source to reach a set's last image stamp, and a stale or missing source only means that
    set runs uncompensated (WARN with the reason, "no ego-motion compensation" in diagnostics).

Two node kinds share this work (`_OccupancyCore`): `OccupancyNode` configures and activates
itself at construction; `lifecycle_node.OccupancyLifecycleNode` is a managed node whose
configure transition declares the parameters and loads the model, and whose activate
transition creates the subscriptions, the service, the timers and the inference thread
(deactivate undoes that; cleanup drops the model).

Threading: a MultiThreadedExecutor runs three callback groups (mutually exclusive each):
camera and TF subscriptions + housekeeping; the query service; diagnostics and parameter
services (the default group). Inference runs in a plain worker thread that takes only the
newest set (older unprocessed sets are counted as superseded), so callbacks never wait for
the model. The service calls the pipeline directly; the pipeline has no model lock (see
pipeline.py), so a query is answered while a frame is being inferred instead of waiting for it.

Sets that cannot run yet are dropped with the reason, never run by accident of discovery
order: "no CameraInfo CAM_X" (its CameraInfo subscription matched later than the image one)
and "no extrinsics CAM_X" (extrinsics_source auto still waiting, or /tf_static does not
reach the camera's frame yet). Degraded mode: after a start-up grace of stale_timeout, a
camera that is stale (no image for stale_timeout), has no valid CameraInfo or no extrinsics
is taken out of the set the collector waits for, as long as at least sync.min_cameras
remain; frames then run with the cameras present and points that none of them sees are not
published (pipeline.py). Diagnostics go WARN naming the camera, and the node logs once when a
camera leaves or returns. A camera whose image cannot be decoded (or has another size than
its CameraInfo says) is left out of that one frame, counted and logged.

`lazy`: while the cloud has no subscriber and no query came within lazy_timeout, complete
sets are skipped before inference (counted, "idle" in diagnostics). A frame that took longer
than diagnostics.max_processing_time (set taken to cloud published) makes the next report
WARN with the time.

Query service rules: points in base_frame only (request header.frame_id, or the points'
own header frame_id when that is empty; '' means base_frame; a leading '/' is ignored).
Empty, NaN/Inf, malformed (missing x/y/z, bad point_step/row_step/data size) or too large
(> service.max_points) requests, and a stamp with no cached frame within
service.stamp_tolerance, get success=false and the reason; the callback never raises. Points
no camera of the chosen frame sees come back with label 255 and confidence 0.

Start-up errors (bad parameters or QoS overrides, calibration, checkpoint) are logged and the
process exits with status 1. SIGINT/SIGTERM shut down cleanly with status 0, also when the
signal arrives during start-up, before spinning (rclpy then fails on the shut-down context).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import InvalidQosOverridesError, QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from tf2_msgs.msg import TFMessage

from osp_interfaces.srv import QueryPoints
from osp_model.model import Cancelled

from . import assembly
from .assembly import NODE_NAME
from .calibration import CalibrationError, YamlExtrinsics
from .conversions import ns_to_stamp, points_to_cloud, stamp_to_ns
from .diagnostics import CameraStatus, DiagnosticsBuilder, NodeStatus, RateMeter
from .extrinsics import NodeExtrinsics
from .params import DEFAULTS, REMOVED, check_value, declare_all, default_calibration_file
from .pipeline import PipelineError
from .poi_params import PARAM_NAMES as POI_PARAMS
from .poi_params import validate_poi_params
from .query import QueryError, query_points_from_request
from .sync import FrameSet, LatestSlot
from .topics import CLOUD_NAME, ODOMETRY_NAME, QUERY_NAME, camera_topics
from .transforms import norm_frame

__all__ = ["NODE_NAME", "OccupancyNode", "StartupError", "main", "run"]

HOUSEKEEPING_PERIOD = 0.1  # s, how often staleness decides which cameras a set needs
LOG_THROTTLE = 10.0  # s between repeats of one warning
GIL_SWITCH_INTERVAL = 0.0005  # s, see run()
MALLOC_ARENAS = 2  # see _limit_malloc_arenas()
TF_STATIC_QOS = QoSProfile(  # what tf2_ros' static listener asks for: latched, reliable
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
TF_QOS = QoSProfile(  # tf2_ros' listener's: reliable, volatile, a deep queue
    history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
)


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
        import torch

        v = self._declare()
        self.values = v
        try:
            assembly.check_values(v)
            self.base_frame = norm_frame(v["base_frame"])
            self.extrinsics = self._build_extrinsics(v)
            self.motion = self._build_motion(v)
            self.cameras = self._resolve_cameras(v)
            spec = assembly.poi_spec(v)
            torch.set_num_threads(int(v["model.threads"]))
            model, path = assembly.load_checkpoint(v["model.checkpoint"], v["model.device"])
            self.pipeline = assembly.build_pipeline(v, model, self.extrinsics, spec, self.motion)
            self.collector = assembly.build_collector(v)
        except assembly.ConfigError as exc:
            raise StartupError(str(exc)) from None
        self.get_logger().info(
            f"model {model.cfg.name} from {path} on {v['model.device']} ({model.num_parameters() / 1e6:.1f} M "
            f"parameters); PoIs {spec.mode} ({spec.count} points before selection)"
        )
        self._reset_stats()
        self._diag = DiagnosticsBuilder(self.get_name())
        try:
            self.cloud_pub = self._create_cloud_publisher(
                PointCloud2,
                CLOUD_NAME,
                QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE),
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )
        except _QOS_ERRORS as exc:
            raise StartupError(f"qos_overrides of {self.resolve_topic_name(CLOUD_NAME)}: {exc}") from None
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _create_cloud_publisher(self, *args: Any, **kwargs: Any) -> Any:
        return self.create_publisher(*args, **kwargs)

    def _build_extrinsics(self, v: dict[str, Any]) -> NodeExtrinsics:
        mode, cams = v["extrinsics_source"], [str(c) for c in v["cameras"]]
        yaml_ext = None
        if mode != "tf":
            path = v["calibration_file"] or str(default_calibration_file())
            try:
                yaml_ext = YamlExtrinsics(path)
                assembly.camera_frames(v, yaml_ext)  # base_frame and every camera in the file
            except (CalibrationError, OSError, assembly.ConfigError) as exc:
                if mode == "yaml":
                    raise assembly.ConfigError(f"calibration_file: {exc}") from None
                self.get_logger().warning(f"extrinsics_source auto: no calibration_file to fall back on ({exc})")
                yaml_ext = None
        ext = NodeExtrinsics(mode, self.base_frame, cams, yaml_ext, float(v["extrinsics_wait"]))
        if mode == "yaml":
            self.get_logger().info(f"extrinsics from {yaml_ext.path} (extrinsics_source yaml)")
        elif mode == "tf":
            self.get_logger().info(f"extrinsics from /tf_static in {self.base_frame} (extrinsics_source tf)")
        return ext

    def _build_motion(self, v: dict[str, Any]) -> Any:
        buffer = self.extrinsics.tf.buffer  # /tf joins /tf_static's tree: frames in between are found
        topic = self.resolve_topic_name(ODOMETRY_NAME)
        motion = assembly.build_motion(v, buffer, topic, lambda target, source: buffer.lookup(target, source))
        mode = v["ego_motion.source"]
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
        for cam in v["cameras"]:
            ct = camera_topics(str(cam), v["image_transport"], resolve, expand)
            out[str(cam)] = _Camera(str(cam), ct.image, ct.info)
        return out

    def _reset_stats(self) -> None:
        self._sync_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._slot: LatestSlot[FrameSet] = LatestSlot()
        self._excluded: set[str] = set()
        self._resets_seen = 0
        self._dropped: Counter = Counter()  # sets the node itself dropped, by reason
        self._frames_processed = 0
        self._frames_failed = 0
        self._last_failure = ""
        self._inference_s: float | None = None
        self._processing_s: float | None = None
        self._slow_frames = 0
        self._last_slow_s: float | None = None
        self._skipped_lazy = 0
        self._lazy_idle = False
        self._last_query = -float("inf")
        self._e2e_s: float | None = None
        self._last_missing: tuple[str, ...] = ()
        self._points_published = 0
        self._queries = 0
        self._queries_failed = 0
        self._callback_errors = 0
        self._ego_motion, self._ego_motion_reason = "", ""  # the last frame's
        self._cam_log = {c: self.get_logger().get_child(c) for c in self.cameras}  # own throttle state each

    # -- activate / deactivate ---------------------------------------------------------------------
    def _camera_qos(self) -> QoSProfile:
        v = self.values
        reliable = v["qos.reliability"] == "reliable"
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=int(v["qos.depth"]),
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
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
        v = self.values
        self._start = time.monotonic()  # the start-up grace counts from here
        self._stop = threading.Event()
        self._slot = LatestSlot()
        sensors, service = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        image_type = CompressedImage if v["image_transport"] == "compressed" else Image
        for cam in self.cameras.values():
            self._subscribe(
                image_type, cam.image_topic, lambda m, c=cam.name: self._guarded(self._on_image, c, m), sensors
            )
            self._subscribe(
                CameraInfo, cam.info_topic, lambda m, c=cam.name: self._guarded(self._on_info, c, m), sensors
            )
        motion = v["ego_motion.source"]
        if v["extrinsics_source"] != "yaml" or motion != "none":  # the motion's frames in between, too
            cb = lambda m: self._guarded(self._on_tf_static, m)  # noqa: E731
            sub = self.create_subscription(TFMessage, "/tf_static", cb, TF_STATIC_QOS, callback_group=sensors)
            self._entities.append(("subscription", sub))
        if motion in ("auto", "tf"):
            cb = lambda m: self._guarded(self._on_tf, m)  # noqa: E731
            sub = self.create_subscription(TFMessage, "/tf", cb, TF_QOS, callback_group=sensors)
            self._entities.append(("subscription", sub))
        if motion in ("auto", "odometry"):
            cb = lambda m: self._guarded(self._on_odometry, m)  # noqa: E731
            self._subscribe(Odometry, self.motion.odometry.topic, cb, sensors, _odometry_qos())
        self._entities += [
            ("service", self.create_service(QueryPoints, QUERY_NAME, self._on_query, callback_group=service)),
            ("timer", self.create_timer(HOUSEKEEPING_PERIOD, lambda: self._guarded(self._housekeeping), sensors)),
            ("timer", self.create_timer(float(v["diagnostics.period"]), lambda: self._guarded(self._diagnose))),
        ]
        self._worker = threading.Thread(target=self._work, name="osp-inference", daemon=True)
        self._worker.start()
        first = self.cameras[next(iter(self.cameras))]
        self.get_logger().info(
            f"ready: {len(self.cameras)} cameras ({v['image_transport']}, e.g. {first.image_topic} and "
            f"{first.info_topic}), anchor {v['anchor_camera']}, cloud on {self.cloud_pub.topic_name} in "
            f"{self.base_frame}"
        )

    def _deactivate(self) -> None:
        """Undo `_activate`: no inputs, no service, no timers, the worker stopped."""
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
                self._callback_errors += 1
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
        rectified = bool(self.values["images_rectified"])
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
        if changed:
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
            self.motion.add_tf(msg)
        except ValueError as exc:  # TransformError
            self.get_logger().warning(f"/tf: {exc}; that transform is ignored", throttle_duration_sec=LOG_THROTTLE)

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            self.motion.add_odometry(msg)
        except ValueError as exc:  # TransformError
            self.get_logger().warning(f"{exc}; that message is ignored", throttle_duration_sec=LOG_THROTTLE)

    def _bad_image(self, camera: str, reason: str) -> None:
        cam = self.cameras[camera]
        with self._stats_lock:
            cam.bad_images += 1
            cam.last_image_error = reason
        self._cam_log[camera].warning(f"{cam.image_topic}: {reason}", throttle_duration_sec=LOG_THROTTLE)

    def _stale(self, cam: _Camera, now: float) -> bool:
        age = cam.rate.age(now)
        timeout = float(self.values["stale_timeout"])
        return (age is None and now - self._start > timeout) or (age is not None and age > timeout)

    def _unusable(self, now: float) -> dict[str, str]:
        """{camera: why} of the cameras a set cannot wait for."""
        bad = {}
        for cam in self.cameras.values():
            why = []
            if not self.pipeline.has_intrinsics(cam.name):
                why.append(
                    f"no valid CameraInfo on {cam.info_topic}" + (f" ({cam.info_error})" if cam.info_error else "")
                )
            elif self.extrinsics.reason(cam.name):
                why.append(f"no extrinsics ({self.extrinsics.reason(cam.name)})")
            if self._stale(cam, now):
                why.append(f"no image on {cam.image_topic} for {float(self.values['stale_timeout']):g} s")
            if why:
                bad[cam.name] = " and ".join(why)
        return bad

    def _housekeeping(self) -> None:
        """The extrinsics source (auto), and which cameras a set needs once the grace is over."""
        now = time.monotonic()
        line = self.extrinsics.decide(now - self._start)
        if line:
            self.get_logger().info(line)
        if now - self._start <= float(self.values["stale_timeout"]):
            return  # start-up grace: every camera gets its chance to appear
        bad = self._unusable(now)
        for name, why in bad.items():
            self._cam_log[name].warning(f"{why}: the camera is not used", throttle_duration_sec=LOG_THROTTLE)
        usable = [c for c in self.cameras if c not in bad]
        if len(usable) < int(self.values["sync.min_cameras"]):
            excluded: set[str] = set()  # too few for degraded mode: wait for them all
        else:
            excluded = set(bad)
        if excluded == self._excluded:
            return
        for name in sorted(excluded - self._excluded):
            self.get_logger().warning(f"running without {name}: {bad[name]}")
        for name in sorted(self._excluded - excluded):
            self.get_logger().info(f"{name} is back")
        self._excluded = excluded
        with self._sync_lock:
            sets = self.collector.set_required(c for c in self.cameras if c not in excluded)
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
                    self._frames_failed += 1
                    self._last_failure = f"{type(exc).__name__}: {exc}"
                self.get_logger().error(
                    f"frame {frame_set.stamp_ns / 1e9:.3f} s failed: {type(exc).__name__}: {exc}",
                    throttle_duration_sec=LOG_THROTTLE,
                )

    def _in_demand(self) -> bool:
        """lazy: someone takes the cloud, or a query came within lazy_timeout."""
        if self.cloud_pub.get_subscription_count() > 0:
            return True
        return time.monotonic() - self._last_query <= float(self.values["lazy_timeout"])

    def _process(self, frame_set: FrameSet) -> None:
        t0 = time.perf_counter()
        # A set holding a camera without CameraInfo or extrinsics yet would run degraded by
        # accident of discovery order: drop it (housekeeping takes such cameras out later).
        reason = assembly.no_info_reason(self.pipeline, frame_set) or assembly.no_extrinsics_reason(
            self.pipeline, frame_set
        )
        if reason:
            with self._stats_lock:
                self._dropped[reason] += 1
            return
        idle = bool(self.values["lazy"]) and not self._in_demand()
        with self._stats_lock:
            self._lazy_idle = idle
            self._skipped_lazy += idle
        if idle:
            return
        assembly.motion_wait(self.pipeline, frame_set, float(self.values["ego_motion.wait"]))
        try:
            result = self.pipeline.process(frame_set, cancel=self._stop.is_set)
        except Cancelled:
            return  # shutting down: the frame is abandoned, not failed
        except PipelineError as exc:
            with self._stats_lock:
                self._frames_failed += 1
                self._last_failure = str(exc)
            self.get_logger().error(str(exc), throttle_duration_sec=LOG_THROTTLE)
            return
        infer = time.perf_counter() - t0
        for cam, err in result.camera_errors.items():
            if err.startswith("bad image"):
                self._bad_image(cam, err)
        self._motion_note(result)
        cloud = assembly.result_to_cloud(result, self.base_frame)
        if not self.context.ok() or self._stop.is_set():
            return
        self.cloud_pub.publish(cloud)
        self._frame_done(result, infer, time.perf_counter() - t0)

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
            self._ego_motion, self._ego_motion_reason = result.ego_motion, result.ego_motion_reason

    def _frame_done(self, result: Any, infer: float, processing: float) -> None:
        now_ns = self.get_clock().now().nanoseconds
        budget = float(self.values["diagnostics.max_processing_time"])
        with self._stats_lock:
            self._frames_processed += 1
            self._inference_s, self._processing_s = infer, processing
            if budget > 0 and processing > budget:
                self._slow_frames += 1
                self._last_slow_s = processing
            # Under sim time without /clock the clock reads 0: no latency to report then.
            self._e2e_s = (now_ns - result.stamp_ns) / 1e9 if now_ns > 0 else None
            self._last_missing = result.missing
            self._points_published = len(result.xyz)

    # -- service ----------------------------------------------------------------------------------------
    def _on_query(self, request: QueryPoints.Request, response: QueryPoints.Response) -> QueryPoints.Response:
        self._last_query = time.monotonic()  # lazy mode: a query keeps frames coming
        try:
            message, ok = self._answer(request, response)
        except Exception as exc:  # a service callback must answer, never raise
            message, ok = f"internal error: {type(exc).__name__}: {exc}", False
        response.success = ok
        response.message = message
        with self._stats_lock:
            self._queries += 1
            self._queries_failed += 0 if ok else 1
        if not ok:
            response.cloud = PointCloud2()
            response.frame_stamp = ns_to_stamp(0)
        return response

    def _answer(self, request: QueryPoints.Request, response: QueryPoints.Response) -> tuple[str, bool]:
        try:  # frame_id, size cap, empty, malformed cloud or stamp, NaN/Inf (osp_ros/query.py)
            xyz, stamp = query_points_from_request(request, self.base_frame, int(self.values["service.max_points"]))
        except QueryError as exc:
            return str(exc), False
        tol = int(round(float(self.values["service.stamp_tolerance"]) * 1e9))
        try:
            res = self.pipeline.query(xyz, stamp, tolerance_ns=tol)
        except PipelineError as exc:
            return str(exc), False
        stamp_msg = ns_to_stamp(res.frame_stamp_ns)
        response.frame_stamp = stamp_msg
        response.cloud = points_to_cloud(
            xyz, Header(stamp=stamp_msg, frame_id=self.base_frame), label=res.labels, confidence=res.confidence
        )
        unseen = int((~res.observed).sum())
        msg = f"{len(xyz)} points from frame {res.frame_stamp_ns / 1e9:.9f} s"
        if unseen:
            msg += f"; {unseen} seen by no camera of that frame (label 255, confidence 0)"
        return msg, True

    # -- parameters ----------------------------------------------------------------------------------------
    def _on_set_parameters(self, params: list) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        for name, value in changes.items():
            if name not in DEFAULTS:
                continue  # use_sim_time, qos_overrides.* and others rclpy owns
            reason = check_value(name, value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        if any(n in POI_PARAMS for n in changes):
            merged = {n: changes.get(n, self.values[n]) for n in POI_PARAMS}
            spec, reason = validate_poi_params(merged)
            if spec is None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list) -> None:
        if self.pipeline is None:  # a lifecycle node not configured: the values are read at configure
            return
        changed = {p.name for p in params}
        for p in params:
            if p.name in DEFAULTS:
                self.values[p.name] = self._value(p.value)
        if changed & set(POI_PARAMS):
            spec, reason = validate_poi_params({n: self.values[n] for n in POI_PARAMS})
            if spec is not None:  # validated just before; a race cannot make it fail
                self.pipeline.set_pois(spec)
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
            used=c.name not in self._excluded,
            # Only once a source is decided: before that every camera waits alike (the summary says so).
            extrinsics_error=(self.extrinsics.reason(c.name) or "") if self.extrinsics.choice else "",
        )

    def node_status(self) -> NodeStatus:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        now = time.monotonic()
        with self._sync_lock:
            sync = self.collector.stats.snapshot()
        with self._stats_lock:
            return NodeStatus(
                cameras=[self._camera_status(c, now) for c in self.cameras.values()],
                stale_timeout=float(self.values["stale_timeout"]),
                sets_emitted=sync.emitted,
                dropped=dict(sync.dropped + self._dropped),
                superseded=self._slot.superseded,
                resets=sync.resets,
                frames_processed=self._frames_processed,
                frames_failed=self._frames_failed,
                last_failure=self._last_failure,
                inference_s=self._inference_s,
                processing_s=self._processing_s,
                max_processing_time=float(self.values["diagnostics.max_processing_time"]),
                slow_frames=self._slow_frames,
                last_slow_s=self._last_slow_s,
                skipped_lazy=self._skipped_lazy,
                lazy_idle=self._lazy_idle,
                extrinsics=self.extrinsics.choice or "waiting for /tf_static",
                end_to_end_s=self._e2e_s,
                last_missing=self._last_missing,
                points_published=self._points_published,
                queries=self._queries,
                queries_failed=self._queries_failed,
                callback_errors=self._callback_errors,
                ego_motion=self._ego_motion,
                ego_motion_reason=self._ego_motion_reason,
            )

    def _diagnose(self) -> None:
        header = Header(stamp=self.get_clock().now().to_msg())
        self.diag_pub.publish(self._diag.build(self.node_status(), header))

    # -- shutdown -------------------------------------------------------------------------------------------------
    def _stop_worker(self, timeout: float = 10.0) -> None:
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


def _limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> None:
    """glibc gives each thread that allocates its own heap arena; with the executor's
    threads and the worker taking image messages and JPEG buffers, RSS then crept up for
    about a minute under load (`osp load`: 490 MiB at the first cloud, 570 -> 597 MiB,
    +4.7 %, in the window after a minute); with two arenas 461 MiB, 526 -> 527 MiB, +0.2 %,
    at the same speed. A MALLOC_ARENA_MAX in the environment wins; elsewhere than glibc
    this does nothing."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, arenas)  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def run(args: list[str] | None = None, node_class: type | None = None) -> int:
    """Start a node (default OccupancyNode), spin until shutdown; returns the exit status."""
    # The inference thread runs hundreds of short torch ops per set, giving up the GIL in each;
    # with the executor's threads busy on image messages it then waited up to the default
    # 5 ms switch interval for it every time: `osp load` measured 4.0 s per set at 0.005 s,
    # 2.6-2.9 s at 0.0005 s (1.6 s without the camera load).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    _limit_malloc_arenas()
    rclpy.init(args=args)
    node: Any = None
    executor: MultiThreadedExecutor | None = None
    rc = 0
    try:
        node = (node_class or OccupancyNode)()
        executor = MultiThreadedExecutor(num_threads=4)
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
