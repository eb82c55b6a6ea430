"""The occupancy node: six camera streams in, a semantic occupancy PointCloud2 out.

    python -m osp_ros.occupancy_node --ros-args --params-file config/osp.params.yaml
    occupancy_node --ros-args -p model.checkpoint:=/path/model.pt

Topics and services (node name `occupancy_node`):
    subscribes  <image_topic_pattern> per camera (CompressedImage or Image, `image_transport`)
                <info_topic_pattern> per camera (CameraInfo)
    publishes   ~/occupancy   sensor_msgs/PointCloud2 in base_frame, stamped with the anchor
                              image's stamp; fields x y z confidence rgb label
                              (osp_ros.conversions layout, point_step 24)
                /diagnostics  diagnostic_msgs/DiagnosticArray every diagnostics.period
    serves      ~/query_points  osp_interfaces/srv/QueryPoints

Data flow (one module per stage; this class only wires them):
    image callback -> sync.SetCollector (stamp bookkeeping only: the payload is the message,
    decoded later) -> complete set -> sync.LatestSlot -> worker thread ->
    pipeline.OccupancyPipeline.process -> conversions.points_to_cloud -> publish.

Threading: a MultiThreadedExecutor runs three callback groups (mutually exclusive each):
camera subscriptions + housekeeping; the query service; diagnostics and parameter services
(the default group). Inference runs in a plain worker thread that takes only the newest set
(older unprocessed sets are counted as superseded), so callbacks never wait for the model.
The service calls the pipeline directly; the pipeline has no model lock (see pipeline.py),
so a query is answered while a frame is being inferred instead of waiting for it.

Degraded mode: after a start-up grace of stale_timeout, a camera that is stale (no image
for stale_timeout) or has no valid CameraInfo is taken out of the set the collector waits
for, as long as at least sync.min_cameras remain; frames then run with the cameras present
and points that none of them sees are not published (pipeline.py). Diagnostics go WARN
naming the camera, and the node logs once when a camera leaves or returns. Before that
decision a set holding a camera whose CameraInfo has not arrived yet is dropped (reason
"no CameraInfo CAM_X"), not run degraded: at start-up the CameraInfo subscriptions may
match later than the image ones. A camera whose image cannot be decoded (or has another
size than its CameraInfo says) is left out of that one frame, counted and logged.

Query service rules: points in base_frame only (request header.frame_id, or the points'
own header frame_id when that is empty; '' means base_frame; a leading '/' is ignored):
there is no tf2 here to transform other frames. Empty, NaN/Inf, malformed (missing
x/y/z, bad point_step/row_step/data size) or too large (> service.max_points) requests,
and a stamp with no cached frame within service.stamp_tolerance, get success=false and
the reason; the callback never raises. Points no camera of the chosen frame sees come back
with label 255 and confidence 0.

Start-up errors (bad parameters, calibration, checkpoint) are logged and the process exits
with status 1. SIGINT/SIGTERM shut down cleanly with status 0, also when the signal arrives
during start-up, before spinning (rclpy then fails on the shut-down context).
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
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header

from osp_interfaces.srv import QueryPoints
from osp_model.model import Cancelled

from . import assembly
from .calibration import CalibrationError, YamlExtrinsics
from .conversions import camera_info_to_intrinsics, norm_frame, ns_to_stamp, points_to_cloud, stamp_to_ns
from .diagnostics import CameraStatus, DiagnosticsBuilder, NodeStatus, RateMeter
from .params import DEFAULTS, check_value, declare_all, default_calibration_file
from .pipeline import PipelineError
from .poi_params import PARAM_NAMES as POI_PARAMS
from .poi_params import validate_poi_params
from .query import QueryError, query_points_from_request
from .sync import FrameSet, LatestSlot

__all__ = ["OccupancyNode", "StartupError", "main", "run"]

NODE_NAME = "occupancy_node"
HOUSEKEEPING_PERIOD = 0.1  # s, how often staleness decides which cameras a set needs
LOG_THROTTLE = 10.0  # s between repeats of one warning
GIL_SWITCH_INTERVAL = 0.0005  # s, see run()
MALLOC_ARENAS = 2  # see _limit_malloc_arenas()

# Runtime parameters the pipeline applies (the rest are read by the node itself).
_PIPELINE_PARAMS = ("confidence_threshold", "publish_free", "min_confidence", "cache_frames")


class StartupError(RuntimeError):
    """The node cannot run with its parameters, calibration or checkpoint."""


@dataclass
class _Camera:
    name: str
    frame_id: str
    image_topic: str
    info_topic: str
    rate: RateMeter = field(default_factory=RateMeter)
    info_error: str = ""
    bad_images: int = 0
    last_image_error: str = ""


class OccupancyNode(Node):
    """Wires sync, pipeline, diagnostics and parameters to ROS topics, a service and timers."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            self._setup()
        except BaseException:
            try:
                self.destroy_node()
            except Exception:  # the context may be gone already (a signal during start-up)
                pass
            raise

    # -- set-up ---------------------------------------------------------------------------------
    def _setup(self) -> None:
        import torch

        self._start = time.monotonic()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        try:
            v = declare_all(self)
        except ParameterException as exc:  # e.g. an override of the wrong type in the params file
            raise StartupError(f"bad parameter: {exc}") from None
        self.values = v
        try:
            assembly.check_values(v)
            calib_path = v["calibration_file"] or str(default_calibration_file())
            try:
                self.extrinsics = YamlExtrinsics(calib_path)
            except (CalibrationError, OSError) as exc:
                raise assembly.ConfigError(f"calibration_file: {exc}") from None
            frames = assembly.camera_frames(v, self.extrinsics)
            self.base_frame = norm_frame(v["base_frame"])
            cams = list(frames)
            self.cameras: dict[str, _Camera] = {
                cam: _Camera(
                    cam,
                    frames[cam],
                    v["image_topic_pattern"].format(camera=cam),
                    v["info_topic_pattern"].format(camera=cam),
                )
                for cam in cams
            }
            spec = assembly.poi_spec(v)
            torch.set_num_threads(int(v["model.threads"]))
            model, path = assembly.load_checkpoint(v["model.checkpoint"], v["model.device"])
            self.get_logger().info(
                f"model {model.cfg.name} from {path} on {v['model.device']} "
                f"({model.num_parameters() / 1e6:.1f} M parameters)"
            )
            self.pipeline = assembly.build_pipeline(v, model, self.extrinsics, spec)
            self.collector = assembly.build_collector(v)
        except assembly.ConfigError as exc:
            raise StartupError(str(exc)) from None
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
        self._e2e_s: float | None = None
        self._last_missing: tuple[str, ...] = ()
        self._points_published = 0
        self._queries = 0
        self._queries_failed = 0
        self._callback_errors = 0
        self._cam_log = {c: self.get_logger().get_child(c) for c in cams}  # own throttle state each
        self._diag = DiagnosticsBuilder(self.get_name())

        sensor_group = MutuallyExclusiveCallbackGroup()
        service_group = MutuallyExclusiveCallbackGroup()
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=int(v["qos.depth"]),
            reliability=ReliabilityPolicy.BEST_EFFORT
            if v["qos.reliability"] == "best_effort"
            else ReliabilityPolicy.RELIABLE,
        )
        image_type = CompressedImage if v["image_transport"] == "compressed" else Image
        for cam in self.cameras.values():
            self.create_subscription(
                image_type,
                cam.image_topic,
                lambda m, c=cam.name: self._guarded(self._on_image, c, m),
                qos,
                callback_group=sensor_group,
            )
            self.create_subscription(
                CameraInfo,
                cam.info_topic,
                lambda m, c=cam.name: self._guarded(self._on_info, c, m),
                qos,
                callback_group=sensor_group,
            )
        self.cloud_pub = self.create_publisher(PointCloud2, "~/occupancy", 5)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(QueryPoints, "~/query_points", self._on_query, callback_group=service_group)
        self.create_timer(HOUSEKEEPING_PERIOD, lambda: self._guarded(self._housekeeping), callback_group=sensor_group)
        self.create_timer(float(v["diagnostics.period"]), lambda: self._guarded(self._publish_diagnostics))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(lambda params: self._guarded(self._after_set_parameters, params))

        self._worker = threading.Thread(target=self._work, name="osp-inference", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"ready: {len(cams)} cameras ({v['image_transport']}, e.g. {self.cameras[cams[0]].image_topic}), "
            f"anchor {v['anchor_camera']}, PoIs {spec.mode} ({spec.count} points before selection), "
            f"cloud on {self.cloud_pub.topic_name} in {self.base_frame}"
        )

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
        frame = norm_frame(msg.header.frame_id)
        if frame and frame != cam.frame_id:
            self._cam_log[camera].warning(
                f"images on {cam.image_topic} have frame_id {frame!r}, the calibration says {cam.frame_id!r}; "
                "using the calibration of camera " + camera,
                throttle_duration_sec=LOG_THROTTLE,
            )
        now = time.monotonic()
        cam.rate.tick(now)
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
        try:
            k, size = camera_info_to_intrinsics(msg)
        except ValueError as exc:
            cam.info_error = str(exc)
            self._cam_log[camera].warning(f"{cam.info_topic}: {exc}", throttle_duration_sec=LOG_THROTTLE)
            return
        cam.info_error = ""
        if self.pipeline.set_intrinsics(camera, k, size):
            self.get_logger().debug(f"{camera}: intrinsics for {size[1]}x{size[0]} images")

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

    def _housekeeping(self) -> None:
        """Which cameras a set needs: the fresh ones with CameraInfo, once the grace is over."""
        now = time.monotonic()
        if now - self._start <= float(self.values["stale_timeout"]):
            return  # start-up grace: every camera gets its chance to appear
        bad = {}
        for cam in self.cameras.values():
            why = []
            if not self.pipeline.has_intrinsics(cam.name):
                why.append(
                    f"no valid CameraInfo on {cam.info_topic}" + (f" ({cam.info_error})" if cam.info_error else "")
                )
            if self._stale(cam, now):
                why.append(f"no image on {cam.image_topic} for {float(self.values['stale_timeout']):g} s")
            if why:
                bad[cam.name] = " and ".join(why)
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
        while not self._stop.is_set():
            frame_set = self._slot.take(timeout=0.5)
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

    def _process(self, frame_set: FrameSet) -> None:
        # A camera without intrinsics yet (its CameraInfo subscription may match later than
        # the image one) would make this frame degraded by accident of discovery order: drop
        # it instead. Cameras that stay without CameraInfo leave the required set (housekeeping).
        reason = assembly.no_info_reason(self.pipeline, frame_set)
        if reason:
            with self._stats_lock:
                self._dropped[reason] += 1
            return
        t0 = time.perf_counter()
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
        cloud = assembly.result_to_cloud(result, self.base_frame)
        if not self.context.ok() or self._stop.is_set():
            return
        self.cloud_pub.publish(cloud)
        now_ns = self.get_clock().now().nanoseconds
        with self._stats_lock:
            self._frames_processed += 1
            self._inference_s = infer
            # Under sim time without /clock the clock reads 0: no latency to report then.
            self._e2e_s = (now_ns - result.stamp_ns) / 1e9 if now_ns > 0 else None
            self._last_missing = result.missing
            self._points_published = len(result.xyz)

    # -- service ----------------------------------------------------------------------------------------
    def _on_query(self, request: QueryPoints.Request, response: QueryPoints.Response) -> QueryPoints.Response:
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
                continue  # use_sim_time and others rclpy owns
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
        changed = {p.name for p in params}
        for p in params:
            if p.name in DEFAULTS:
                value = p.value
                self.values[p.name] = (
                    list(value) if hasattr(value, "tolist") or isinstance(value, (list, tuple)) else value
                )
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
    def node_status(self) -> NodeStatus:
        """A snapshot of the node's counters (what /diagnostics reports)."""
        now = time.monotonic()
        with self._sync_lock:
            sync = self.collector.stats.snapshot()
        with self._stats_lock:
            cams = [
                CameraStatus(
                    name=c.name,
                    rate_hz=c.rate.rate(now),
                    age_s=c.rate.age(now),
                    has_info=self.pipeline.has_intrinsics(c.name),
                    info_error=c.info_error,
                    bad_images=c.bad_images,
                    last_image_error=c.last_image_error,
                    used=c.name not in self._excluded,
                )
                for c in self.cameras.values()
            ]
            return NodeStatus(
                cameras=cams,
                stale_timeout=float(self.values["stale_timeout"]),
                sets_emitted=sync.emitted,
                dropped=dict(sync.dropped + self._dropped),
                superseded=self._slot.superseded,
                resets=sync.resets,
                frames_processed=self._frames_processed,
                frames_failed=self._frames_failed,
                last_failure=self._last_failure,
                inference_s=self._inference_s,
                end_to_end_s=self._e2e_s,
                last_missing=self._last_missing,
                points_published=self._points_published,
                queries=self._queries,
                queries_failed=self._queries_failed,
                callback_errors=self._callback_errors,
            )

    def _publish_diagnostics(self) -> None:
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


def run(args: list[str] | None = None) -> int:
    """Start, spin until shutdown; returns the process exit status."""
    # The inference thread runs hundreds of short torch ops per set, giving up the GIL in each;
    # with the executor's threads busy on image messages it then waited up to the default
    # 5 ms switch interval for it every time: `osp load` measured 4.0 s per set at 0.005 s,
    # 2.6-2.9 s at 0.0005 s (1.6 s without the camera load).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    _limit_malloc_arenas()
    rclpy.init(args=args)
    node: OccupancyNode | None = None
    executor: MultiThreadedExecutor | None = None
    rc = 0
    try:
        node = OccupancyNode()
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
