"""Every parameter of the occupancy node, with its descriptor and default, in one place.

`config/osp.params.yaml` mirrors `DEFAULTS` (a test keeps them equal). Read-only parameters
are fixed at start-up (set them in the params file or with `-p`); the others can change at
run time and are validated by the node's on-set-parameters callback, which rejects a bad
value with the reason (`check_value` here, `poi_params` for the `pois.*` group).

Semantics worth knowing:
- `confidence_threshold`: 0.0 = off (full inference, every point through every decoder
  layer); a value in (0, 1] is the paper's gated inference: a point whose max softmax
  reaches it after a layer keeps that layer's prediction (paper: 0.9).
- `min_confidence`: published points below it are dropped (0.0 keeps all).
- `calibration_file` '' = none for auto (it waits for /tf_static), the installed
  config/calibration_nuscenes.yaml for extrinsics_source yaml;
  `model.checkpoint` '' = the shipped model for the rig (osp_model.shipped.shipped_for: the
  nuScenes model for nuScenes' six cameras in their order, the any-rig model otherwise).
- `base_frame` must be the calibration's base frame (yaml) or the TF frame the cameras'
  frames are looked up in (tf); the model predicts in it. The cloud is published in
  `output_frame` ('' = base_frame) and queries are answered in their own frame, both through TF.
- `extrinsics_source`: auto (default) takes /tf_static as soon as it reaches every camera's
  frame (named by its CameraInfo header.frame_id); before that, after `extrinsics_wait`, the
  calibration_file you gave, never the shipped nuScenes one.
- `images_rectified`: true projects with CameraInfo P; false with K, undistorting with D.
- `class_names` is declared read-only beside these (the model's classes, index = label; its
  value cannot be overridden): consumers read it with `ros2 param get`.
- `ego_motion.source`: auto (default) moves each camera to the anchor image's stamp by the
  ego's motion from /tf (`ego_motion.odom_frame` -> base_frame), else from nav_msgs/Odometry
  on ~/input/odometry, else none (calibrated extrinsics); osp_ros/ego_motion.py.
- `sync.min_cameras`: the fewest cameras a frame may run with when cameras are stale or
  lack CameraInfo (degraded mode); set it to the number of cameras to disable degraded mode.
"""

from __future__ import annotations

import array
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from osp_model.backbone_runtime import BACKBONE_RUNTIMES
from osp_model.classes import CLASS_NAMES
from osp_model.onnx_runtime import RUNTIMES as MODEL_RUNTIMES
from osp_model.rig import CAMERA_NAMES

__all__ = [
    "CLASS_NAMES_PARAM",
    "DEFAULTS",
    "PARAMS",
    "REMOVED",
    "ParamSpec",
    "check_value",
    "declare_all",
    "default_calibration_file",
    "default_params_file",
    "descriptor",
    "spec",
]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type is the parameter's type), description, limits."""

    name: str
    default: Any
    description: str
    read_only: bool = False
    range: tuple[float, float] | None = None  # inclusive, for numbers
    choices: tuple[str, ...] | None = None  # for strings


PARAMS: tuple[ParamSpec, ...] = (
    # -- inputs -------------------------------------------------------------------------
    ParamSpec(
        "cameras",
        list(CAMERA_NAMES),
        "Camera names, in the order the model sees them; each has the inputs ~/input/<camera>/image[/compressed] "
        "and ~/input/<camera>/camera_info (remap them, see osp_ros/topics.py).",
        True,
    ),
    ParamSpec(
        "autoware.cameras",
        ["camera0", "camera1", "camera2", "camera3", "camera4", "camera5"],
        "The Autoware cameraN (/sensing/camera/<cameraN>/...) of each of `cameras`, in that order, for the "
        "autoware input preset (launch inputs:=autoware, osp remaps autoware --params): the model's camera "
        "embeddings make the order matter, so the mapping is explicit.",
        True,
    ),
    ParamSpec(
        "anchor_camera",
        "CAM_FRONT",
        "The camera whose frames open a synchronised set; the cloud carries its image stamp.",
        True,
    ),
    ParamSpec(
        "image_transport",
        "compressed",
        "Message type on the image topics: compressed (sensor_msgs/CompressedImage, JPEG/PNG, on "
        "<base>/compressed) or raw (sensor_msgs/Image, on the base topic).",
        True,
        choices=("compressed", "raw"),
    ),
    ParamSpec(
        "images_rectified",
        True,
        "The images are rectified: project with CameraInfo P (image_proc's image_rect). false: raw images, "
        "projected with K and undistorted with D (plumb_bob, rational_polynomial).",
        True,
    ),
    ParamSpec(
        "qos.reliability",
        "best_effort",
        "Deprecated (use qos_overrides.<topic>.subscription.reliability): default reliability of the image and "
        "CameraInfo subscriptions (best_effort = SensorDataQoS; reliable for bags and lossless links).",
        True,
        choices=("best_effort", "reliable"),
    ),
    ParamSpec(
        "qos.depth",
        5,
        "Deprecated (use qos_overrides.<topic>.subscription.depth): default history depth of the image and "
        "CameraInfo subscriptions.",
        True,
        range=(1, 100),
    ),
    # -- synchronisation ------------------------------------------------------------------
    ParamSpec(
        "sync.max_time_diff",
        0.06,
        "Seconds: a camera's frame belongs to an anchor frame when their stamps differ by at most this (the "
        "nearest is chosen).",
        True,
        range=(0.001, 1.0),
    ),
    ParamSpec(
        "sync.max_time_before",
        0.01,
        "Seconds a camera's frame may precede the anchor frame and still join its set (cameras of rolling "
        "rigs fire after the anchor; see osp_ros/sync.py).",
        True,
        range=(0.0, 1.0),
    ),
    ParamSpec(
        "sync.wait",
        0.0,
        "Extra seconds of stream time to wait for a late camera before a set is dropped as incomplete.",
        True,
        range=(0.0, 5.0),
    ),
    ParamSpec(
        "sync.reset_threshold",
        1.0,
        "Seconds: a stamp this much older than the newest seen is a clock jump back (bag loop, sim reset); "
        "buffers and the cache are reset.",
        True,
        range=(0.01, 3600.0),
    ),
    ParamSpec(
        "sync.min_cameras",
        1,
        "Fewest cameras a frame may run with when some are stale or lack CameraInfo (degraded mode); the "
        "number of cameras disables degraded mode.",
        True,
        range=(1, 64),
    ),
    ParamSpec(
        "stale_timeout",
        1.0,
        "Seconds without an image after which a camera is stale: WARN in diagnostics, and frames run "
        "without it (degraded mode).",
        False,
        range=(0.05, 3600.0),
    ),
    # -- calibration and model ---------------------------------------------------------------
    ParamSpec(
        "extrinsics_source",
        "auto",
        "Where camera -> base_frame extrinsics come from: tf (/tf_static, each camera's frame = its CameraInfo "
        "frame_id), yaml (calibration_file), auto (tf as soon as /tf_static reaches every camera's frame; before "
        "that, after extrinsics_wait, the calibration_file you gave, never the shipped one; the log says which).",
        True,
        choices=("auto", "tf", "yaml"),
    ),
    ParamSpec(
        "extrinsics_wait",
        2.0,
        "Seconds extrinsics_source auto waits for /tf_static to reach every camera's frame before it uses the "
        "calibration_file you gave (and leaves it for /tf_static when TF comes later); without a calibration_file "
        "auto waits for /tf_static however long it takes (WARN after this).",
        True,
        range=(0.0, 3600.0),
    ),
    ParamSpec(
        "calibration_file",
        "",
        "Camera-to-base extrinsics YAML (osp_ros/calibration.py format) for extrinsics_source yaml or auto; "
        "'' = none for auto (it waits for /tf_static), the installed config/calibration_nuscenes.yaml for yaml.",
        True,
    ),
    ParamSpec(
        "base_frame",
        "base_link",
        "Frame of the published cloud and of query points; the calibration's base_frame, or the TF frame the "
        "camera frames are looked up in.",
        True,
    ),
    ParamSpec(
        "output_frame",
        "",
        "Frame the cloud is published in ('' = base_frame): the cloud is transformed from base_frame through "
        "TF (/tf_static and /tf) at the anchor image's stamp; a set TF cannot place there is dropped with the "
        "reason.",
        True,
    ),
    # -- ego motion -----------------------------------------------------------------------------
    ParamSpec(
        "ego_motion.source",
        "auto",
        "Ego-motion compensation: each camera's extrinsic moved to the anchor image's stamp by the ego's motion "
        "since its own image stamp. auto: from /tf (ego_motion.odom_frame -> base_frame) when it has it, else "
        "nav_msgs/Odometry on ~/input/odometry, else none; tf or odometry: only that one; none: off.",
        True,
        choices=("auto", "tf", "odometry", "none"),
    ),
    ParamSpec(
        "ego_motion.odom_frame",
        "odom",
        "The fixed frame /tf lookups of base_frame go through (the parent of the odometry's TF, e.g. odom or map).",
        True,
    ),
    ParamSpec(
        "ego_motion.max_extrapolation",
        0.1,
        "Seconds past a motion source's newest (or before its oldest) sample that a stamp is still extrapolated; "
        "further, the source is stale for that set (WARN, next source or no compensation).",
        True,
        range=(0.0, 10.0),
    ),
    ParamSpec(
        "ego_motion.wait",
        0.05,
        "Seconds of the node's clock (sim time under a bag, as tf2's timeouts) the inference thread waits for a "
        "motion source to reach a set's last image stamp before "
        "it runs the set with what there is (never longer).",
        True,
        range=(0.0, 5.0),
    ),
    ParamSpec(
        "model.checkpoint",
        "",
        "osp checkpoint (.pt); '' = the shipped model for the rig: nuScenes' for its six cameras, else the any-rig "
        "one.",
        True,
    ),
    ParamSpec("model.device", "cpu", "Torch device for the model: cpu or cuda.", True, choices=("cpu", "cuda")),
    ParamSpec("model.threads", 2, "Torch intra-op threads (CPU).", True, range=(1, 256)),
    ParamSpec(
        "model.backbone_runtime",
        "auto",
        "How the image backbone runs: auto (bf16 where the device computes bfloat16 natively, else "
        "channels_last), fp32 (the exact model), channels_last, bf16. Measured in `osp bench` table 8.",
        True,
        choices=BACKBONE_RUNTIMES,
    ),
    ParamSpec(
        "model.plan_max_points",
        131072,
        "Observed PoIs up to this many keep the decoder's camera-free work (position encoding, first "
        "attention rows, hit pairs) between sets, about 0.9 kB per point; more, or 0, recompute it every set.",
        True,
        range=(0, 10_000_000),
    ),
    ParamSpec(
        "model.runtime",
        "torch",
        "What runs the model: torch (model.checkpoint), or onnxruntime / openvino (the `osp export-onnx` "
        "directory model.onnx; pip install '.[onnx]'). ONNX Runtime takes TensorRT's or CUDA's execution "
        "provider where installed, else the CPU's.",
        True,
        choices=MODEL_RUNTIMES,
    ),
    ParamSpec(
        "model.onnx",
        "",
        "`osp export-onnx` directory (backbone.onnx, decoder.onnx, osp_onnx.json) for model.runtime "
        "onnxruntime / openvino; its cameras must be `cameras`.",
        True,
    ),
    # -- points of interest (runtime) ----------------------------------------------------------
    ParamSpec(
        "pois.mode",
        "visible_grid",
        "Which points are predicted each frame: grid (pois.range at pois.voxel_size), visible_grid (the "
        "grid voxels some camera sees), boxes (pois.boxes), points (pois.points), path (the corridor along the "
        "newest ~/input/path: path.half_width, path.z_min/z_max, path.max_length, path.voxels).",
        choices=("grid", "visible_grid", "boxes", "points", "path"),
    ),
    # The default 0.8 m grid is shifted by 0.2 m so that its points are every other voxel
    # centre of the Occ3D 0.4 m grid: each PoI then samples one Occ3D voxel exactly, and
    # none sits on a voxel boundary (a plain [-40, 40] grid at 0.8 m puts its points at
    # z = 0.2, the top face of the ground layer).
    ParamSpec(
        "pois.range",
        [-40.2, -40.2, -1.2, 39.8, 39.8, 5.2],
        "Grid box [xmin, ymin, zmin, xmax, ymax, zmax], metres in base_frame; a whole number of voxels per "
        "axis. The default puts the 0.8 m grid's points on every other Occ3D voxel centre.",
    ),
    ParamSpec("pois.voxel_size", 0.8, "Grid pitch in metres (grid, visible_grid and boxes).", range=(0.01, 100.0)),
    ParamSpec(
        "pois.boxes",
        [-10.0, -10.0, -1.0, 10.0, 10.0, 2.2],
        "Boxes for mode boxes: 6 numbers per box [xmin, ymin, zmin, xmax, ymax, zmax], filled at pois.voxel_size.",
    ),
    ParamSpec(
        "pois.points", [10.0, 0.0, 0.0], "Points for mode points: 3 numbers per point (x, y, z), metres in base_frame."
    ),
    ParamSpec(
        "pois.max_points",
        200000,
        "Safety cap: PoI settings giving more points than this are rejected.",
        range=(1, 10_000_000),
    ),
    # -- output (runtime) -------------------------------------------------------------------------
    ParamSpec(
        "confidence_threshold",
        0.0,
        "Gated inference: 0 = off (full inference); in (0, 1] a point leaves the decoder after the first "
        "layer whose max softmax reaches it (paper: 0.9).",
        range=(0.0, 1.0),
    ),
    ParamSpec("publish_free", False, "Publish points predicted free (class 17) too."),
    ParamSpec("min_confidence", 0.0, "Published points with a lower confidence are dropped.", range=(0.0, 1.0)),
    ParamSpec("cache_frames", 3, "Encoded frames kept for ~/query_points.", range=(1, 100)),
    ParamSpec(
        "service.max_points", 100000, "Most points one ~/query_points request may ask for.", range=(1, 10_000_000)
    ),
    ParamSpec(
        "service.lazy_wait",
        2.0,
        "Seconds a zero-stamp query waits, in lazy mode after an idle stretch, for a frame newer than the "
        "idle (none in time: refused, never the old frame).",
        range=(0.0, 60.0),
    ),
    ParamSpec(
        "service.stamp_tolerance",
        0.5,
        "Seconds: a query stamp must be this close to a cached frame (a zero stamp asks the latest frame).",
        range=(0.0, 3600.0),
    ),
    # path.*: the corridor of pois.mode path, and ~/query_path's defaults for a request's zeros.
    ParamSpec(
        "path.half_width",
        1.2,
        "Corridor half-width (m either side of the path): pois.mode path, ~/query_path's default.",
        range=(0.05, 50.0),
    ),
    ParamSpec(
        "path.z_min",
        0.2,
        "Corridor floor (m, base_frame; above a ground at z 0): pois.mode path, ~/query_path's default.",
        range=(-100.0, 100.0),
    ),
    ParamSpec(
        "path.z_max",
        2.2,
        "Corridor top (m, base_frame): pois.mode path, ~/query_path's default.",
        range=(-100.0, 100.0),
    ),
    ParamSpec(
        "path.max_length",
        60.0,
        "Corridor length along the path (m): pois.mode path, ~/query_path's default.",
        range=(0.1, 10_000.0),
    ),
    ParamSpec(
        "path.voxels",
        [0.2, 10.0, 0.4, 30.0, 0.8],
        "Corridor voxel size growing along the path: [voxel, up to m, voxel, up to m, ..., voxel beyond] "
        "(default 0.2 m to 10 m, 0.4 m to 30 m, 0.8 m beyond); pois.mode path and ~/query_path.",
    ),
    ParamSpec(
        "path.footprint",
        [0.0, 0.0, 0.0, 0.0],
        "The vehicle's own outline [x_min, y_min, x_max, y_max] (m, base_frame): corridor points inside it are "
        "left out (no camera sees inside the vehicle; a path from base_link starts there); all zeros: none. "
        "pois.mode path and ~/query_path.",
    ),
    ParamSpec(
        "path.max_age",
        2.0,
        "pois.mode path: seconds a path stays in use after its stamp (its arrival, for stamp 0), measured "
        "against each set's anchor stamp; older, the node keeps its previous corridor (0 = no limit).",
        range=(0.0, 1e6),
    ),
    ParamSpec(
        "path.min_confidence",
        0.5,
        "~/query_path: default confidence at which an occupied corridor point blocks the path.",
        range=(0.0, 1.0),
    ),
    ParamSpec(
        "path.max_points", 200000, "Most corridor points one ~/query_path request may decode.", range=(1, 10_000_000)
    ),
    ParamSpec("path.max_poses", 10000, "Most poses one ~/query_path request's path may hold.", range=(2, 1_000_000)),
    ParamSpec(
        "lazy",
        False,
        "Skip inference while the cloud has no subscriber and no ~/query_points request came within "
        "lazy_timeout (skipped sets are counted in diagnostics); the image subscriptions are dropped meanwhile and "
        "come back with a subscriber or a query.",
    ),
    ParamSpec(
        "lazy_timeout",
        5.0,
        "Seconds after a query during which lazy mode keeps inferring (so the cache has the latest frames).",
        range=(0.0, 3600.0),
    ),
    ParamSpec("diagnostics.period", 1.0, "Seconds between /diagnostics reports.", True, range=(0.05, 60.0)),
    ParamSpec(
        "diagnostics.max_processing_time",
        1.0,
        "Seconds: diagnostics go WARN, naming the time, when a frame took longer from set to published cloud "
        "(0 = no budget).",
        range=(0.0, 3600.0),
    ),
)

DEFAULTS: dict[str, Any] = {p.name: p.default for p in PARAMS}
_BY_NAME = {p.name: p for p in PARAMS}


def spec(name: str) -> ParamSpec:
    """The ParamSpec of a parameter name (KeyError for an unknown one)."""
    return _BY_NAME[name]


def descriptor(p: ParamSpec) -> ParameterDescriptor:
    """ParameterDescriptor of a spec: description, read_only, ranges, choices in the constraints."""
    d = ParameterDescriptor(description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.range is not None:
        lo, hi = p.range
        if isinstance(p.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        elif isinstance(p.default, int) and not isinstance(p.default, bool):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def _is_number(value: Any, integer: bool) -> bool:
    """An int (integer=True) or any real number, numpy scalars included; bool is neither."""
    return isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)


def _type_reason(p: ParamSpec, value: Any) -> str:
    """'' when `value` has the type of `p`'s default (an int does for a double), else the reason."""
    d = p.default
    if isinstance(d, bool):
        ok, kind = isinstance(value, bool), "a bool"
    elif isinstance(d, int):
        ok, kind = _is_number(value, True), "an integer"
    elif isinstance(d, float):
        ok, kind = _is_number(value, False), "a number"
    elif isinstance(d, str):
        ok, kind = isinstance(value, str), "a string"
    else:  # a list of strings or of numbers, like its default (rclpy may give array.array or ndarray)
        strings = bool(d) and isinstance(d[0], str)
        kind = "a list of strings" if strings else "a list of numbers"
        ok = isinstance(value, (list, tuple, array.array)) or (
            hasattr(value, "tolist") and getattr(value, "ndim", 0) == 1
        )
        ok = ok and all(isinstance(v, str) if strings else _is_number(v, False) for v in value)
    return "" if ok else f"{p.name} must be {kind}, got {value!r}"


def check_value(name: str, value: Any) -> str:
    """'' when `value` suits parameter `name` (type, choices, range), else the reason."""
    p = _BY_NAME.get(name)
    if p is None:
        return f"unknown parameter {name!r}"
    reason = _type_reason(p, value)
    if reason:
        return reason
    if p.choices is not None and value not in p.choices:
        return f"{name} must be one of {', '.join(p.choices)}, got {value!r}"
    if p.range is not None and _is_number(value, False):
        lo, hi = p.range
        # No float() of an int: a huge one would overflow; ints compare exactly anyway.
        finite = _is_number(value, True) or math.isfinite(value)
        if not (finite and lo <= value <= hi):
            return f"{name} must be in [{lo}, {hi}], got {value}"
    return ""


CLASS_NAMES_PARAM = "class_names"
# Parameters the node used to have; a params file that still sets one fails at start-up.
REMOVED = {
    "image_topic_pattern": "remap ~/input/<camera>/image[/compressed] instead (README: topics and remaps)",
    "info_topic_pattern": "remap ~/input/<camera>/camera_info instead (README: topics and remaps)",
}


def declare_all(node: Any) -> dict[str, Any]:
    """Declare every parameter on an rclpy node, and the read-only `class_names` (the model's
    classes, whatever a params file says); returns the values of PARAMS (after overrides)."""
    out = {}
    for p in PARAMS:
        value = node.declare_parameter(p.name, p.default, descriptor(p)).value
        out[p.name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
    node.declare_parameter(
        CLASS_NAMES_PARAM,
        list(CLASS_NAMES),
        ParameterDescriptor(
            description="The model's class names, index = the cloud's label (Occ3D; 255 = unobserved in queries).",
            read_only=True,
        ),
        ignore_override=True,
    )
    return out


def default_calibration_file() -> Path:
    """The installed config/calibration_nuscenes.yaml (ament share dir, else the source tree)."""
    name = "calibration_nuscenes.yaml"
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            candidate = Path(get_package_share_directory("osp_ros")) / "config" / name
            if candidate.is_file():
                return candidate
        except (PackageNotFoundError, OSError):  # OSError: no AMENT_PREFIX_PATH (pip install)
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parents[1] / "config" / name


def default_params_file() -> Path:
    """The installed config/osp.params.yaml (ament share dir, else the source tree)."""
    return default_calibration_file().with_name("osp.params.yaml")
