"""The node's working parts from parameter values: one recipe for the live node and replay.

`osp replay` builds its SetCollector and OccupancyPipeline here, from the same parameter
values the node declares (a params file read by `load_params_file`, with the node's types
and checks), and turns each result into the same PointCloud2. The live node
(`occupancy_node.py`) builds them the same way; these functions are what it does, taken
out so that both stay one code path.

Nothing here touches rclpy nodes or the clock: the live node adds its threads, staleness
and logging around these pieces.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import yaml

from osp_model.rig import MAX_CAMERAS, rig_mismatch

from .params import CLASS_NAMES_PARAM, DEFAULTS, REMOVED, check_value
from .path_query import footprint_box, voxel_steps
from .poi_params import PARAM_NAMES as POI_PARAMS
from .poi_params import PoiSpec, validate_poi_params
from .sync import FrameSet, SetCollector
from .topics import NODE_NAME
from .transforms import norm_frame

__all__ = [
    "ConfigError",
    "NODE_NAME",
    "build_collector",
    "build_motion",
    "build_pipeline",
    "camera_frames",
    "check_values",
    "confidence_threshold",
    "intrinsics_from_info",
    "load_checkpoint",
    "load_model",
    "load_params_file",
    "motion_wait",
    "no_extrinsics_reason",
    "no_info_reason",
    "override_values",
    "poi_spec",
    "result_to_cloud",
]

_RCLPY_PARAMS = {"use_sim_time", "start_type_description_service", CLASS_NAMES_PARAM}  # not ours to set
_RCLPY_PREFIXES = ("qos_overrides.",)  # rclpy's QoSOverridingOptions parameters


class ConfigError(ValueError):
    """Parameter values, a params file, a calibration or a checkpoint that cannot be used."""


# ------------------------------------------------------------------------------------------
# parameters


def _flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _ros_type(value: Any) -> str | None:
    """The ROS parameter type a YAML value gets (rcl_yaml_param_parser's rules)."""
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)) and value:
        kinds = {_ros_type(v) for v in value}
        if len(kinds) == 1 and next(iter(kinds)) in ("bool", "integer", "double", "string"):
            return next(iter(kinds)) + "_array"
    return None


def load_params_file(path: str | os.PathLike, node_name: str = NODE_NAME) -> tuple[dict[str, Any], list[str]]:
    """(values, ignored names): DEFAULTS overridden by a ROS 2 params file.

    Sections `/**` (or `**`) apply first, then `<node_name>` (or `/<node_name>`), each's
    `ros__parameters` flattened to dotted names, as rcl applies them to the node. A value
    must have its parameter's ROS type (an integer for a double parameter is an error, as
    in rclpy); names the node does not declare are returned as ignored. Raises ConfigError.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read params file {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"params file {path} is not valid YAML: {exc}") from None
    if not isinstance(doc, Mapping):
        raise ConfigError(f"params file {path}: expected a mapping of node names to ros__parameters")
    sections = []
    for key in ("/**", "**", node_name, "/" + node_name):
        sec = doc.get(key)
        if sec is None:
            continue
        if not isinstance(sec, Mapping) or not isinstance(sec.get("ros__parameters"), Mapping):
            raise ConfigError(f"params file {path}: section {key!r} has no ros__parameters mapping")
        sections.append(sec["ros__parameters"])
    if not sections:
        raise ConfigError(
            f"params file {path} has no '{node_name}:' or '/**:' section with ros__parameters (has: "
            f"{', '.join(map(str, doc))})"
        )
    values = {k: (list(v) if isinstance(v, list) else v) for k, v in DEFAULTS.items()}
    ignored: list[str] = []
    for sec in sections:
        ignored += _apply(values, sec, f"params file {path}", f"{path} gives")
    return values, ignored


def override_values(values: dict[str, Any], overrides: Mapping[str, Any]) -> list[str]:
    """Set `overrides` (a `ros__parameters` mapping: nested, or dotted names) over `values`
    by load_params_file's rules; returns the names the node does not declare. ConfigError."""
    return _apply(values, overrides, "params overrides", "the overrides give")


def _apply(values: dict[str, Any], section: Mapping[str, Any], where: str, gives: str) -> list[str]:
    """One ros__parameters mapping into `values`; the ignored names. `where` and `gives` name
    the source in errors ("<where>: X was removed", "X is a double parameter, <gives> 1")."""
    ignored: list[str] = []
    for name, value in _flatten(section).items():
        if name in REMOVED:
            raise ConfigError(f"{where}: {name} was removed: {REMOVED[name]}")
        if name not in DEFAULTS:
            if name not in _RCLPY_PARAMS and not name.startswith(_RCLPY_PREFIXES):
                ignored.append(name)
            continue
        want, got = _ros_type(DEFAULTS[name]), _ros_type(value)
        if got != want:
            raise ConfigError(
                f"bad parameter: {name} is a {want} parameter, {gives} {value!r} ({got or 'unusable type'})"
            )
        values[name] = list(value) if isinstance(value, (list, tuple)) else value
    return ignored


def check_values(values: Mapping[str, Any]) -> None:
    """The node's start-up checks of its parameter values; raises ConfigError with the reason."""
    for name, value in values.items():
        reason = check_value(name, value)
        if reason:
            raise ConfigError(reason)
    cams = [str(c) for c in values["cameras"]]
    if not cams or len(set(cams)) != len(cams):
        raise ConfigError(f"cameras must be distinct names, got {cams}")
    if len(cams) > MAX_CAMERAS:
        raise ConfigError(f"cameras: a rig has 1 to {MAX_CAMERAS} cameras, got {len(cams)}")
    if values["anchor_camera"] not in cams:
        raise ConfigError(f"anchor_camera {values['anchor_camera']!r} is not one of cameras {cams}")
    if values["sync.min_cameras"] > len(cams):
        raise ConfigError(f"sync.min_cameras {values['sync.min_cameras']} is more than the {len(cams)} cameras")
    bad = [c for c in cams if not c or not all(ch.isalnum() or ch == "_" for ch in c) or c[0].isdigit()]
    if bad:  # each name is a topic name token (~/input/<camera>/...)
        raise ConfigError(f"camera names must be letters, digits and '_' (not first a digit), got {bad}")
    try:
        voxel_steps(values["path.voxels"])
        footprint_box(values["path.footprint"])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def poi_spec(values: Mapping[str, Any]) -> PoiSpec:
    """The validated PoiSpec of the `pois.*` values; raises ConfigError."""
    spec, reason = validate_poi_params({k: values[k] for k in POI_PARAMS})
    if spec is None:
        raise ConfigError(reason)
    return spec


def confidence_threshold(value: float) -> float | None:
    """The pipeline's threshold of the parameter: 0 (off) -> None."""
    return None if value <= 0.0 else float(value)


def camera_frames(values: Mapping[str, Any], extrinsics: Any) -> dict[str, str]:
    """{camera: image frame_id}, checking base_frame against the calibration's; ConfigError.

    Extrinsics with `frame_id(name)` (YamlExtrinsics) give the frame; others use the name.
    """
    base = norm_frame(values["base_frame"])
    if base != extrinsics.base_frame:
        where = getattr(extrinsics, "path", "the calibration")
        raise ConfigError(
            f"base_frame {base!r} differs from the calibration's base_frame {extrinsics.base_frame!r} ({where})"
        )
    out = {}
    for cam in values["cameras"]:
        cam = str(cam)
        try:
            if hasattr(extrinsics, "frame_id"):
                out[cam] = extrinsics.frame_id(cam)
            else:
                extrinsics.get(cam)  # KeyError when no transform chain reaches the camera
                out[cam] = cam
        except KeyError as exc:
            raise ConfigError(f"camera {cam}: {exc.args[0] if exc.args else exc}") from None
    return out


# ------------------------------------------------------------------------------------------
# parts


def build_collector(values: Mapping[str, Any], drop_log: int | None = 100) -> SetCollector:
    """The node's SetCollector for these values (drop_log: dropped sets remembered, None: all)."""
    return SetCollector(
        [str(c) for c in values["cameras"]],
        values["anchor_camera"],
        max_time_diff=values["sync.max_time_diff"],
        max_time_before=values["sync.max_time_before"],
        wait=values["sync.wait"],
        reset_threshold=values["sync.reset_threshold"],
        drop_log=drop_log,
    )


def build_motion(
    values: Mapping[str, Any],
    buffer: Any,
    odometry_topic: str,
    static_lookup: Any = None,
    offline: bool = False,
) -> Any:
    """The node's EgoMotion for these values: TF lookups in `buffer` (a transforms.TransformBuffer
    that /tf feeds), odometry from `odometry_topic`, in ego_motion.source's order.

    Live, sources keep 10 s of samples and start over when stamps jump back by more than
    sync.reset_threshold; `offline` (replay, which reads a bag's motion first) keeps all."""
    from .ego_motion import EgoMotion, OdometryMotion, TfMotion
    from .transforms import CACHE_S

    base = norm_frame(values["base_frame"])
    cache, jump = (None, None) if offline else (CACHE_S, float(values["sync.reset_threshold"]))
    buffer.cache_s, buffer.jump_s = cache, jump  # for the dynamic edges it makes from now on
    return EgoMotion(
        values["ego_motion.source"],
        TfMotion(buffer, values["ego_motion.odom_frame"], base),
        OdometryMotion(odometry_topic, base, static_lookup, cache, jump),
        float(values["ego_motion.max_extrapolation"]),
    )


def build_pipeline(
    values: Mapping[str, Any], model: Any, extrinsics: Any, spec: PoiSpec | None = None, motion: Any = None
):
    """The node's OccupancyPipeline for these values (spec: from `poi_spec` when None; motion:
    an EgoMotion from `build_motion`, None: no compensation)."""
    from .pipeline import OccupancyPipeline

    return OccupancyPipeline(
        model,
        extrinsics,
        [str(c) for c in values["cameras"]],
        pois=spec if spec is not None else poi_spec(values),
        confidence_threshold=confidence_threshold(values["confidence_threshold"]),
        publish_free=values["publish_free"],
        min_confidence=values["min_confidence"],
        cache_frames=values["cache_frames"],
        min_cameras=values["sync.min_cameras"],
        motion=motion,
        plan_max_points=values["model.plan_max_points"],
    )


def load_checkpoint(
    checkpoint: str,
    device: str = "cpu",
    backbone_runtime: str = "fp32",
    cameras: Sequence[str] | None = None,
) -> tuple[Any, str]:
    """(model in eval mode on `device`, its backbone on `backbone_runtime`, the path used);
    '' = the shipped model for the rig of `cameras` (osp_model.shipped.shipped_for). ConfigError."""
    import torch

    from osp_model.checkpoint import CheckpointError, load_model
    from osp_model.shipped import shipped_for

    path = checkpoint or str(shipped_for(cameras))
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("model.device is cuda but torch sees no CUDA device")
    try:
        model, _ = load_model(path, map_location=device)
    except CheckpointError as exc:
        hint = "" if checkpoint else " (model.checkpoint is '', so the shipped model was used; set model.checkpoint)"
        raise ConfigError(f"cannot load the model: {exc}{hint}") from None
    model = model.to(device).eval()
    model.set_backbone_runtime(backbone_runtime)
    return model, path


def load_model(values: Mapping[str, Any], device: str = "cpu") -> tuple[Any, str]:
    """(model, one line saying what runs it) for the values' model.runtime: torch loads
    model.checkpoint (`load_checkpoint`), onnxruntime / openvino run the export in model.onnx,
    which must be for the values' cameras. ConfigError naming what is wrong."""
    runtime = str(values["model.runtime"])
    if runtime == "torch":
        cameras = [str(c) for c in values["cameras"]]
        model, path = load_checkpoint(values["model.checkpoint"], device, values["model.backbone_runtime"], cameras)
        mismatch = rig_mismatch(model.trained_cameras, cameras)
        if mismatch:  # at configure, naming count, names or order: never a wrong answer later
            raise ConfigError(f"model.checkpoint {path}: {mismatch}")
        return model, f"torch on {device}, model {model.cfg.name} from {path}, backbone {model.backbone_runtime}"
    from osp_model.onnx_runtime import OnnxModel

    if not values["model.onnx"]:
        raise ConfigError(
            f"model.runtime is {runtime} but model.onnx is '': run `osp export-onnx CHECKPOINT --out DIR`"
        )
    if device != "cpu":
        raise ConfigError(f"model.device {device}: model.runtime {runtime} picks its own device (leave it cpu)")
    try:
        model = OnnxModel(values["model.onnx"], runtime, int(values["model.threads"]))
        model.check_cameras([str(c) for c in values["cameras"]])
    except (ValueError, RuntimeError) as exc:
        raise ConfigError(f"model.onnx: {exc}") from None
    return model, model.describe()


def no_info_reason(pipeline: Any, frame_set: FrameSet) -> str | None:
    """The node's drop reason for a set holding a camera without intrinsics yet, else None.

    Such a set would run degraded by accident of discovery (or bag) order, so it is dropped.
    """
    no_info = [c for c in frame_set.cameras if not pipeline.has_intrinsics(c)]
    return "no CameraInfo " + ", ".join(no_info) if no_info else None


def intrinsics_from_info(pipeline: Any, camera: str, msg: Any, rectified: bool) -> bool:
    """Give the pipeline a camera's CameraInfo as the node uses it: P for rectified images, K
    and D (undistorted in the pipeline) for raw ones. True when that changed its intrinsics;
    ValueError (the reason) when the message cannot be used."""
    from .conversions import camera_info_distortion, camera_info_to_intrinsics

    k, size = camera_info_to_intrinsics(msg, rectified)
    return pipeline.set_intrinsics(camera, k, size, None if rectified else camera_info_distortion(msg))


def motion_wait(pipeline: Any, frame_set: FrameSet, wait_s: float, clock_ns: Any = None) -> None:
    """Wait (at most wait_s seconds of `clock_ns`, the node's clock; None: wall) until the
    pipeline's motion source reaches the set's last image stamp; a set never waits longer,
    and runs with what there is then."""
    if pipeline.motion is not None and wait_s > 0:
        pipeline.motion.wait_for(max(f.stamp_ns for f in frame_set.frames.values()), wait_s, clock_ns)


def no_extrinsics_reason(pipeline: Any, frame_set: FrameSet) -> str | None:
    """The drop reason for a set holding a camera whose extrinsics are not known yet, else None.

    (extrinsics_source auto still deciding, or /tf_static not reaching the camera's frame.)
    """
    drop_reason = getattr(pipeline.extrinsics, "drop_reason", None)
    if drop_reason is not None:  # the node's NodeExtrinsics: the reason names frames and what it waits for
        return drop_reason(list(frame_set.cameras))
    missing = [c for c in frame_set.cameras if c not in pipeline.extrinsics]
    return "no extrinsics " + ", ".join(missing) if missing else None


def result_to_cloud(result: Any, base_frame: str, frame: str | None = None, transform: Any = None):
    """The PointCloud2 the node publishes for a FrameResult (anchor stamp, base_frame); with
    `frame` and `transform` (4x4, base_frame -> frame) the points moved into `frame`."""
    from std_msgs.msg import Header

    from .conversions import ns_to_stamp, points_to_cloud
    from .transforms import transform_points

    xyz = result.xyz if transform is None else transform_points(result.xyz, transform)
    header = Header(stamp=ns_to_stamp(result.stamp_ns), frame_id=norm_frame(frame or base_frame))
    return points_to_cloud(xyz, header, label=result.label, confidence=result.confidence, rgb=result.rgb)
