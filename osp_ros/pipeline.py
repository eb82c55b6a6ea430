"""One frame set in, occupancy points out: decode -> prepare -> encode (cached) -> decode points.

Pure (no rclpy): osp_model, numpy and the message conversions of `osp_ros.conversions`.
The live node, offline replay and the tests drive it the same way.

Frames
    `process(frame_set)` takes a `sync.FrameSet` whose payloads are sensor_msgs Image or
    CompressedImage messages (or rosbags/mcap objects with the same fields, or (H, W, 3)
    uint8 RGB arrays). Each camera needs its intrinsics (`set_intrinsics`, from CameraInfo:
    the projection of its images, and for raw images their distortion, undone before use)
    and extrinsics (the `ExtrinsicsSource`, looked up each frame: a changed transform, e.g.
    a new /tf_static, takes effect at once and invalidates what depends on the geometry).
    An image must have the size its CameraInfo states.

Ego motion
    With an `ego_motion.EgoMotion`, each camera's extrinsic is its calibrated one moved to
    the anchor image's stamp by the ego's motion between its own image stamp and the anchor's
    (the geometry the model is trained with); the PoIs, the observed test and the cloud are in
    base_frame at the anchor stamp. Without one, or when no motion source answers the set,
    the cameras stay at their calibrated extrinsics and the FrameResult says why
    (`ego_motion`, `ego_motion_reason`).

Degraded mode (a camera missing, stale, without CameraInfo, or with an undecodable image)
    The frame runs with the cameras it has: `model.encode` sees N < 6 images (the Cameras
    tensors have N rows). Whatever the camera count, a point that no camera of the frame
    sees (by the decoder's own frustum test, inside the part of the model image its picture
    fills: a fit_pad resize pads the rest) is *unobserved*: the decoder would only have
    its position to go on, so it is neither predicted nor published, and a query answers it
    with label 255 (UNOBSERVED, the Occ3D ignore index) and confidence 0. A frame with fewer
    than `min_cameras` usable cameras fails with PipelineError.

Cache
    Every encoded frame's DecoderMemory is kept under its anchor stamp (the last
    `cache_frames`); `query(points, stamp_ns)` reuses it (decoder only): stamp 0 = the newest
    frame, else the nearest cached one, which must lie within `tolerance_ns` when given. A
    frame older than the newest cached one means time went back (a bag loop, a simulator
    reset): the cache is cleared first, so queries never mix timelines. The observed PoIs'
    decoder work that needs no image (`OSP.plan_points`: position encoding, first attention
    rows, hit pairs) is kept as well, while the PoIs and their observed mask stay the same,
    for up to `plan_max_points` of them.

Threads
    `process` (a worker thread) and `query` (a service callback) may run at the same time.
    The model is not locked: inference-mode forward passes of an eval() model share no
    mutable state, so a query never waits for a running frame (on CPU the two share the
    cores). A short lock guards the cache, the PoIs and the settings.
    Within `process`, the cameras' images are decoded and resized on a small pool of threads
    (as many as torch's intra-op threads), one camera each: Pillow and numpy release the GIL.

Errors
    A model failure (RuntimeError, MemoryError, ValueError from torch) fails that call with
    PipelineError naming the stage; the pipeline stays usable.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from osp_model import fused_attention
from osp_model.classes import FREE
from osp_model.geometry import Cameras, project_points
from osp_model.model import PointPlan
from osp_model.preprocess import content_size, prepare_image
from osp_model.rig import rig_mismatch

from . import undistort
from .calibration import ExtrinsicsSource
from .conversions import compressed_to_rgb, image_to_rgb, label_colors
from .ego_motion import NO_COMPENSATION, Compensation, EgoMotion
from .poi_params import CameraGeometry, PoiError, PoiSpec
from .sync import FrameSet

__all__ = ["FrameResult", "OccupancyPipeline", "PipelineError", "QueryResult", "UNOBSERVED", "payload_to_rgb"]

UNOBSERVED = 255  # label of a query point that no camera of the frame sees

_MODEL_ERRORS = (RuntimeError, MemoryError, ValueError)
_KEEP = object()  # `configure` default: leave the setting as it is


class PipelineError(RuntimeError):
    """A frame or query that could not be answered; the message says why."""


@dataclass
class FrameResult:
    """Published points of one frame set (all arrays share their first dimension M)."""

    stamp_ns: int
    xyz: np.ndarray  # (M, 3) float32, base frame
    label: np.ndarray  # (M,) uint8
    confidence: np.ndarray  # (M,) float32
    rgb: np.ndarray  # (M, 3) uint8, palette colour of the label
    cameras: tuple[str, ...]  # cameras the frame was encoded with
    missing: tuple[str, ...]  # configured cameras that were not used
    camera_errors: dict[str, str]  # camera -> why it was not used (absent from the set: not listed)
    num_pois: int  # PoIs asked for
    num_observed: int  # of them, seen by some camera (and predicted)
    work_fraction: float  # point-layer work done (1.0 without gating)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    ego_motion: str = "none"  # the compensation's source label ("none": calibrated extrinsics)
    ego_motion_reason: str = ""  # why none although a motion source was asked for or has data
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> base at the anchor stamp

    @property
    def degraded(self) -> bool:
        return bool(self.missing)


@dataclass
class QueryResult:
    """Per query point, in order: label (UNOBSERVED when no camera sees it) and confidence."""

    labels: np.ndarray  # (P,) uint8
    confidence: np.ndarray  # (P,) float32, 0 where unobserved
    frame_stamp_ns: int
    observed: np.ndarray  # (P,) bool


@dataclass
class _Cached:
    stamp_ns: int
    memory: Any  # DecoderMemory
    cameras: tuple[str, ...]
    content: tuple[tuple[int, int], ...]  # per camera, the model-image part its picture fills


def payload_to_rgb(payload: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an Image / CompressedImage (any object with their fields) or array."""
    if isinstance(payload, np.ndarray):
        if payload.ndim != 3 or payload.shape[2] != 3 or payload.dtype != np.uint8:
            raise ValueError(f"image array must be (H, W, 3) uint8, got {payload.dtype} {payload.shape}")
        return payload
    if hasattr(payload, "encoding"):
        return image_to_rgb(payload)
    if hasattr(payload, "format") and hasattr(payload, "data"):
        return compressed_to_rgb(payload)
    raise ValueError(f"cannot read an image from a {type(payload).__name__}")


class OccupancyPipeline:
    """Frame sets -> occupancy points, with a cache of encoded frames for point queries."""

    def __init__(
        self,
        model: torch.nn.Module,
        extrinsics: ExtrinsicsSource,
        camera_names: Sequence[str],
        pois: PoiSpec | np.ndarray | None = None,
        confidence_threshold: float | None = None,
        publish_free: bool = False,
        min_confidence: float = 0.0,
        cache_frames: int = 3,
        min_cameras: int = 1,
        chunk_size: int = 16384,
        motion: EgoMotion | None = None,
        plan_max_points: int = 131072,
        decode_threads: int | None = None,
    ) -> None:
        self.model = model.eval()
        self.motion = motion
        self.cfg = model.cfg
        self.extrinsics = extrinsics
        self.camera_names = tuple(camera_names)
        if not self.camera_names or len(set(self.camera_names)) != len(self.camera_names):
            raise ValueError(f"camera_names must be distinct, got {list(self.camera_names)}")
        mismatch = rig_mismatch(getattr(model, "trained_cameras", None), self.camera_names)
        if mismatch:  # camera embeddings by slot: another rig would be a wrong answer, not an error
            raise ValueError(f"cameras {list(self.camera_names)}: {mismatch}")
        if not 1 <= min_cameras <= len(self.camera_names):
            raise ValueError(f"min_cameras must be in [1, {len(self.camera_names)}], got {min_cameras}")
        self.min_cameras = min_cameras
        self.chunk_size = int(chunk_size)
        # PoIs up to this many keep their image-free decoder work between sets (`_planned`):
        # about 0.9 kB each, so the default holds at most ~110 MB.
        if int(plan_max_points) < 0:
            raise ValueError(f"plan_max_points must be >= 0, got {plan_max_points}")
        self.plan_max_points = int(plan_max_points)
        # None: as many as torch's intra-op threads (the cores the model is given).
        if decode_threads is not None and int(decode_threads) < 1:
            raise ValueError(f"decode_threads must be >= 1 or None, got {decode_threads}")
        self.decode_threads = None if decode_threads is None else int(decode_threads)
        self._plan: tuple | None = None  # (points, observed mask, PointPlan) of the last set
        # An exported model (osp_model.onnx_runtime) names its own device: its inputs stay on the CPU.
        device = getattr(model, "device", None)
        self.device = device if device is not None else next(model.parameters()).device
        self._lock = threading.RLock()  # RLock: _extrinsic runs both with and without it held
        self._intrinsics: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._undistort: dict[str, tuple] = {}  # camera -> undistort.undistort_map of raw images
        self._cam2base: dict[str, np.ndarray] = {}
        self._geometry_version = 0
        self._cache: OrderedDict[int, _Cached] = OrderedDict()
        self._spec: PoiSpec | None = None
        self._points: np.ndarray | None = None
        self._points_version = -1  # geometry version the built points belong to
        self._observed_cache: dict[tuple, np.ndarray] = {}
        self._decode_pool: tuple[int, ThreadPoolExecutor] | None = None  # (threads, pool): `_map`'s
        self.configure(
            confidence_threshold=confidence_threshold,
            publish_free=publish_free,
            min_confidence=min_confidence,
            cache_frames=cache_frames,
        )
        if pois is not None:
            self.set_pois(pois)

    # -- configuration ----------------------------------------------------------------------
    def configure(
        self,
        confidence_threshold: Any = _KEEP,
        publish_free: bool | None = None,
        min_confidence: float | None = None,
        cache_frames: int | None = None,
    ) -> None:
        """Change settings; arguments left out keep their value. confidence_threshold=None: off."""
        with self._lock:
            if confidence_threshold is not _KEEP:
                if confidence_threshold is not None and not 0.0 < float(confidence_threshold) <= 1.0:
                    raise ValueError(f"confidence_threshold must be in (0, 1] or None, got {confidence_threshold}")
                self.confidence_threshold = None if confidence_threshold is None else float(confidence_threshold)
            if publish_free is not None:
                self.publish_free = bool(publish_free)
            if min_confidence is not None:
                if not 0.0 <= float(min_confidence) <= 1.0:
                    raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
                self.min_confidence = float(min_confidence)
            if cache_frames is not None:
                if int(cache_frames) < 1:
                    raise ValueError(f"cache_frames must be >= 1, got {cache_frames}")
                self.cache_frames = int(cache_frames)
                while len(self._cache) > self.cache_frames:
                    self._cache.popitem(last=False)

    def set_intrinsics(
        self,
        camera: str,
        K: np.ndarray,
        image_size: tuple[int, int],
        distortion: tuple[str, np.ndarray] | None = None,
    ) -> bool:
        """Intrinsics of a camera's images (from CameraInfo); returns True when they changed.

        `distortion` (model, D) of raw images: with a non-zero D each image is undistorted to
        the pinhole image of K before it is used (osp_ros/undistort.py). ValueError for a K
        that is not a finite (3, 3) matrix with positive focal lengths, a size that is not
        positive or an unsupported distortion: kept, they would fail or silently skew every
        frame later.
        """
        if camera not in self.camera_names:
            raise ValueError(f"unknown camera {camera!r}; known: {list(self.camera_names)}")
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"{camera}: K must be a finite (3, 3) matrix with focal lengths > 0, got {K.tolist()}")
        size = (int(image_size[0]), int(image_size[1]))
        if size[0] <= 0 or size[1] <= 0:
            raise ValueError(f"{camera}: image size (height, width) must be positive, got {size}")
        key = None
        if distortion is not None and undistort.needs_undistortion(*distortion):
            key = (distortion[0], tuple(np.asarray(distortion[1], np.float64).tolist()))
        with self._lock:
            old = self._intrinsics.get(camera)
            if old is not None and old[1] == size and np.array_equal(old[0], K) and self._dist_key(camera) == key:
                return False
        maps = None if key is None else undistort.undistort_map(K, key[0], key[1], size)  # ValueError: unsupported
        with self._lock:
            if maps is None:
                self._undistort.pop(camera, None)
            else:
                self._undistort[camera] = (key, maps)
            self._intrinsics[camera] = (K.copy(), size)
            self._geometry_version += 1
            self._observed_cache.clear()
            return True

    def _dist_key(self, camera: str) -> tuple | None:
        entry = self._undistort.get(camera)
        return None if entry is None else entry[0]

    def has_intrinsics(self, camera: str) -> bool:
        return camera in self._intrinsics

    def intrinsics(self, camera: str) -> tuple[np.ndarray, tuple[int, int]] | None:
        """(K, (height, width)) the camera's images are projected with, or None."""
        entry = self._intrinsics.get(camera)
        return None if entry is None else (entry[0].copy(), entry[1])

    def undistorts(self, camera: str) -> bool:
        """Whether the camera's images are undistorted before use (raw images, non-zero D)."""
        return camera in self._undistort

    def set_pois(self, pois: PoiSpec | np.ndarray) -> None:
        """New PoIs: a PoiSpec (built now, or lazily once intrinsics are known) or a (P, 3) array."""
        if isinstance(pois, PoiSpec):
            spec, points = pois, None
            if not pois.needs_calibration:
                points = pois.build()
        else:
            arr = np.asarray(pois, np.float32)
            if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
                raise ValueError(f"PoIs must be a finite (P, 3) array, got {arr.shape}")
            spec, points = None, arr
        with self._lock:
            self._spec, self._points = spec, points
            self._points_version = self._geometry_version
            self._observed_cache.clear()

    @property
    def pois(self) -> np.ndarray | None:
        """The current PoIs, or None while a visible_grid waits for intrinsics."""
        try:
            return self._current_points()
        except PipelineError:
            return None

    def cached_stamps(self) -> list[int]:
        """Anchor stamps of the cached frames, oldest first."""
        with self._lock:
            return list(self._cache)

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()
            self._plan = None

    # -- geometry -----------------------------------------------------------------------------
    def _extrinsic(self, camera: str) -> np.ndarray:
        # Looked up every time (a few 4x4 products): /tf_static may replace a transform.
        t = np.asarray(self.extrinsics.get(camera), np.float64)  # KeyError when unknown
        old = self._cam2base.get(camera)
        if old is None or not np.array_equal(old, t):
            with self._lock:
                self._cam2base[camera] = t
                if old is not None:  # PoIs and observed masks depend on the geometry
                    self._geometry_version += 1
                    self._observed_cache.clear()
        return self._cam2base[camera]

    def _current_points(self) -> np.ndarray:
        with self._lock:
            spec, points, version = self._spec, self._points, self._geometry_version
            if spec is None and points is None:
                raise PipelineError("no PoIs set")
            if points is not None and (spec is None or not spec.needs_calibration or self._points_version == version):
                return points
            geoms = []
            for cam in self.camera_names:
                intr = self._intrinsics.get(cam)
                if intr is None:
                    continue
                try:
                    geoms.append(CameraGeometry(intr[0], self._extrinsic(cam), intr[1]))
                except KeyError:
                    continue
        try:
            built = spec.build(geoms)
        except PoiError as exc:
            raise PipelineError(str(exc)) from None
        with self._lock:
            if self._spec is spec and self._geometry_version == version:
                self._points, self._points_version = built, version
                self._observed_cache.clear()
        return built

    @staticmethod
    def _hit_any(points: np.ndarray, cameras: Cameras, content: tuple[tuple[int, int], ...]) -> np.ndarray:
        """The decoder's own frustum test (float32 torch), any camera of frame 0, inside the part
        of each model image its picture fills (`content`: a fit_pad resize pads the rest, and
        no camera sees a point that lands there)."""
        pts = torch.as_tensor(points, dtype=torch.float32)
        k, t = cameras.intrinsics[0].cpu(), cameras.cam2ego[0].cpu()
        lim = torch.tensor(content, dtype=torch.float32)  # (N, 2): (h, w)
        if fused_attention.hit_pairs_supported(pts):  # the same test in one compiled pass
            frame0 = Cameras(k[None], t[None], cameras.image_size)
            return fused_attention.visible_any(pts, torch.zeros(len(pts), dtype=torch.long), frame0, lim).numpy()
        proj = project_points(pts, k, t, cameras.image_size)
        hit = proj.hit & (proj.uv[..., 0] < lim[:, 1:2]) & (proj.uv[..., 1] < lim[:, 0:1])
        return hit.any(0).numpy()

    # -- frames ---------------------------------------------------------------------------------
    def process(
        self, frame_set: FrameSet, cancel: Callable[[], bool] | None = None, points: np.ndarray | None = None
    ) -> FrameResult:
        """Encode a frame set (cached under its stamp) and predict the current PoIs, or `points`
        (P, 3) float32 for this set only (pois.mode path: the corridor at its stamp; hand the
        same array object again while it is unchanged, which keeps its masks and plan).

        `cancel` (e.g. a shutdown flag) is asked between point chunks; True raises
        osp_model.model.Cancelled, which is not a PipelineError: nothing was wrong.
        """
        stamp = int(frame_set.stamp_ns)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        comp = self.compensation(frame_set)
        prepared, ts, used, errors = self._gather(frame_set, comp)
        if len(used) < self.min_cameras:
            why = "; ".join(f"{c}: {e}" for c, e in errors.items()) or "no camera images"
            raise PipelineError(f"frame {stamp}: {len(used)} usable camera(s), need {self.min_cameras} ({why})")
        x = torch.from_numpy(np.stack([p[0] for p in prepared]))
        k_model = np.stack([p[1] for p in prepared])
        content = tuple(p[2] for p in prepared)
        # Camera embeddings follow the configured camera order (the training rig's, by default).
        slots = [self.camera_names.index(c) for c in used]
        cameras = Cameras.from_numpy(k_model, np.stack(ts), self.cfg.image_size, slots)
        t1 = time.perf_counter()
        timings["decode_images"] = t1 - t0
        used_t = tuple(used)
        memory = self._encode(stamp, x, cameras, used_t, content)
        t2 = time.perf_counter()
        timings["encode"] = t2 - t1
        with self._lock:
            threshold, publish_free, min_conf = self.confidence_threshold, self.publish_free, self.min_confidence
        if points is None:
            points = self._current_points()
        elif points.dtype != np.float32 or points.ndim != 2 or points.shape[1] != 3:
            raise PipelineError(f"frame {stamp}: PoIs must be (P, 3) float32, got {points.dtype} {points.shape}")
        # Compensated cameras move every frame: their observed mask is their own.
        geometry = None if comp.source == "none" else np.stack(ts).tobytes()
        observed = self._observed(points, cameras, used_t, content, geometry)
        pts_obs = points[observed]
        try:
            target = self._planned(points, observed, pts_obs, memory.cameras)
            pred = self.model.predict(
                memory, target, chunk_size=self.chunk_size, confidence_threshold=threshold, cancel=cancel
            )
        except _MODEL_ERRORS as exc:
            raise PipelineError(
                f"frame {stamp}: model.predict failed on {len(pts_obs)} points: {type(exc).__name__}: {exc}"
            ) from exc
        t3 = time.perf_counter()
        timings["decode_points"] = t3 - t2

        labels = pred.labels.cpu().numpy()
        conf = pred.confidence.cpu().numpy().astype(np.float32, copy=False)
        keep = conf >= min_conf
        if not publish_free:
            keep &= labels != FREE
        lab = labels[keep].astype(np.uint8)
        result = FrameResult(
            stamp_ns=stamp,
            xyz=np.ascontiguousarray(pts_obs[keep], dtype=np.float32),
            label=lab,
            confidence=conf[keep],
            rgb=label_colors(lab),
            cameras=used_t,
            missing=tuple(c for c in self.camera_names if c not in used_t),
            camera_errors=errors,
            num_pois=len(points),
            num_observed=int(observed.sum()),
            work_fraction=float(pred.work_fraction),
            timings=timings,
            ego_motion=comp.label,
            ego_motion_reason=comp.reason,
            extrinsics=dict(zip(used, ts, strict=True)),
        )
        timings["pack"] = time.perf_counter() - t3
        return result

    def compensation(self, frame_set: FrameSet) -> Compensation:
        """The ego-motion compensation of a set (NO_COMPENSATION without a motion source)."""
        if self.motion is None:
            return NO_COMPENSATION
        return self.motion.compensation(frame_set.stamp_ns, {c: f.stamp_ns for c, f in frame_set.frames.items()})

    def _encode(
        self, stamp: int, x: torch.Tensor, cameras: Cameras, used: tuple[str, ...], content: tuple[tuple[int, int], ...]
    ) -> Any:
        """model.encode of a frame, cached under its stamp (a stamp older than the newest cached
        one starts a new timeline)."""
        try:
            with torch.inference_mode():
                memory = self.model.encode(x[None].to(self.device), cameras.to(self.device))
        except _MODEL_ERRORS as exc:
            raise PipelineError(f"frame {stamp}: model.encode failed: {type(exc).__name__}: {exc}") from exc
        with self._lock:
            if self._cache and stamp < next(reversed(self._cache)):
                self._cache.clear()  # time went back: a new timeline
            self._cache.pop(stamp, None)
            self._cache[stamp] = _Cached(stamp, memory, used, content)
            while len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
        return memory

    def _gather(self, frame_set: FrameSet, comp: Compensation) -> tuple[list, list, list, dict[str, str]]:
        """(model inputs (image (3, h, w), K, content size), cam2base at the anchor stamp,
        cameras, {camera: why left out}) of the set's usable cameras, in camera order."""
        jobs: dict[str, tuple] = {}  # camera -> (payload, intrinsics)
        bases: dict[str, np.ndarray] = {}  # camera -> cam2base
        errors: dict[str, str] = {}
        for cam in self.camera_names:
            frame = frame_set.frames.get(cam)
            if frame is None:
                continue
            intr = self._intrinsics.get(cam)
            if intr is None:
                errors[cam] = "no CameraInfo received"
                continue
            try:
                t = self._extrinsic(cam)
            except KeyError as exc:
                errors[cam] = f"no extrinsics: {exc.args[0] if exc.args else exc}"
                continue
            jobs[cam], bases[cam] = (frame.payload, intr), t
        # Decoding and resizing (Pillow and numpy release the GIL) run a camera per thread:
        # 1600x900 JPEGs take ~100 ms per set of six on one core, ~55-75 ms on two.
        done = self._map(lambda cam: self._prepared(cam, *jobs[cam]), list(jobs))
        prepared, ts, used = [], [], []
        for cam, (out, err) in zip(jobs, done, strict=True):
            if err:
                errors[cam] = err
                continue
            prepared.append(out)
            ts.append(comp.apply(cam, bases[cam]))
            used.append(cam)
        errors = {c: errors[c] for c in self.camera_names if c in errors}  # camera order, as before
        return prepared, ts, used, errors

    def _map(self, fn: Callable[[str], Any], cameras: list[str]) -> list:
        """fn over the cameras, on the decode threads (`decode_threads`, by default as many as
        torch's intra-op threads)."""
        threads = min(self.decode_threads or torch.get_num_threads(), len(cameras))
        if threads <= 1:
            return [fn(c) for c in cameras]
        with self._lock:
            if self._decode_pool is None or self._decode_pool[0] != threads:
                if self._decode_pool is not None:
                    self._decode_pool[1].shutdown(wait=False)
                self._decode_pool = (threads, ThreadPoolExecutor(threads, thread_name_prefix="osp-decode"))
            pool = self._decode_pool[1]
        return list(pool.map(fn, cameras))

    def _prepared(self, camera: str, payload: Any, intr: tuple) -> tuple[tuple | None, str]:
        """((image (3, h, w), K, content size), '') of a camera's payload as the model takes it,
        or (None, reason)."""
        rgb, err = self._image(camera, payload, intr[1])
        if err:
            return None, err
        x, k = prepare_image(rgb, intr[0], self.cfg)
        return (x, k, content_size(rgb.shape[:2], self.cfg)), ""

    def _image(self, camera: str, payload: Any, size: tuple[int, int]) -> tuple[np.ndarray | None, str]:
        """(RGB, '') of a camera's payload, undistorted when its images are raw; (None, reason)."""
        try:
            rgb = payload_to_rgb(payload)
        except ValueError as exc:
            return None, f"bad image: {exc}"
        if rgb.shape[:2] != size:
            return None, f"bad image: it is {rgb.shape[1]}x{rgb.shape[0]} but its CameraInfo says {size[1]}x{size[0]}"
        entry = self._undistort.get(camera)
        if entry is not None:
            rgb = undistort.remap(rgb, entry[1])
        return rgb, ""

    def _observed(
        self,
        points: np.ndarray,
        cameras: Cameras,
        used: tuple[str, ...],
        content: tuple[tuple[int, int], ...],
        geometry: bytes | None = None,
    ) -> np.ndarray:
        # The mask depends on the PoIs and the camera geometry only: cache it per camera subset,
        # picture size (`content`) and compensated geometry (which `geometry` names).
        key = (id(points), used, content, geometry)
        with self._lock:
            entry = self._observed_cache.get(key)
        if entry is not None and entry[0] is points:
            return entry[1]
        hit = self._hit_any(points, cameras, content)
        with self._lock:
            if len(self._observed_cache) > 64:
                self._observed_cache.clear()
            self._observed_cache[key] = (points, hit)
        return hit

    def _planned(
        self, points: np.ndarray, observed: np.ndarray, pts_obs: np.ndarray, cameras: Cameras
    ) -> np.ndarray | PointPlan:
        """The observed PoIs as a `PointPlan`, kept while the PoIs and the mask of those observed
        stay the same (one entry; compensated cameras move a little every set, and the mask
        mostly stays); the bare points above `plan_max_points`. `predict` checks the plan
        against each set's weights and cameras itself."""
        if len(pts_obs) > self.plan_max_points:
            return pts_obs
        with self._lock:
            entry = self._plan
        if entry is not None and entry[0] is points and np.array_equal(entry[1], observed):
            return entry[2]
        plan = self.model.plan_points(pts_obs, cameras, chunk_size=self.chunk_size)
        with self._lock:
            self._plan = (points, observed, plan)
        return plan

    # -- queries --------------------------------------------------------------------------------
    def frame_stamp(self, stamp_ns: int = 0, tolerance_ns: int | None = None) -> int:
        """The stamp of the cached frame `query` would answer from (PipelineError as it would):
        what a caller moves points in another frame to base_frame at, before it asks."""
        with self._lock:
            return self._entry(int(stamp_ns), tolerance_ns).stamp_ns

    def _entry(self, stamp_ns: int, tolerance_ns: int | None) -> _Cached:
        """The cached frame of a stamp (0: the newest), within `tolerance_ns` of it; lock held."""
        if not self._cache:
            raise PipelineError("no frame has been predicted yet")
        if stamp_ns == 0:
            return self._cache[next(reversed(self._cache))]
        entry = min(self._cache.values(), key=lambda c: abs(c.stamp_ns - stamp_ns))
        if tolerance_ns is not None and abs(entry.stamp_ns - stamp_ns) > tolerance_ns:
            stamps = list(self._cache)
            raise PipelineError(
                f"no cached frame within {tolerance_ns / 1e9:g} s of stamp {stamp_ns / 1e9:.9f} s "
                f"(cached: {len(stamps)} frames, {stamps[0] / 1e9:.9f} .. {stamps[-1] / 1e9:.9f} s)"
            )
        return entry

    def query(self, points: np.ndarray, stamp_ns: int = 0, tolerance_ns: int | None = None) -> QueryResult:
        """Labels and confidence at any points (P, 3), from a cached frame (decoder only).

        stamp_ns 0 asks the newest frame; otherwise the cached frame nearest the stamp, which
        must be within `tolerance_ns` of it when that is given.
        """
        pts = np.asarray(points, np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise PipelineError(f"query points must be (P, 3), got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise PipelineError("query points contain NaN or Inf")
        with self._lock:
            entry = self._entry(int(stamp_ns), tolerance_ns)
            threshold = self.confidence_threshold
        observed = self._hit_any(pts, entry.memory.cameras, entry.content)
        labels = np.full(len(pts), UNOBSERVED, np.uint8)
        conf = np.zeros(len(pts), np.float32)
        if observed.any():
            try:
                pred = self.model.predict(
                    entry.memory, pts[observed], chunk_size=self.chunk_size, confidence_threshold=threshold
                )
            except _MODEL_ERRORS as exc:
                raise PipelineError(
                    f"query of {int(observed.sum())} points failed: {type(exc).__name__}: {exc}"
                ) from exc
            labels[observed] = pred.labels.cpu().numpy().astype(np.uint8)
            conf[observed] = pred.confidence.cpu().numpy()
        return QueryResult(labels, conf, entry.stamp_ns, observed)
