"""The parameters the node reads itself, typed, read once from the declared values.

osp_ros/params.py declares every parameter (descriptor, default, checks); the node turns the
values into one frozen `NodeSettings` at configure and builds a new one when a parameter
changes, so no value is looked up by name and cast again where it is used. The pipeline's
and the collector's parameters go to osp_ros/assembly.py as the values mapping (the same
recipe serves replay).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .transforms import norm_frame

__all__ = ["NodeSettings"]


@dataclass(frozen=True)
class NodeSettings:
    """One consistent set of the node's own parameters (names: the parameter's, '.' -> '_')."""

    cameras: tuple[str, ...]
    anchor_camera: str
    image_transport: str
    images_rectified: bool
    qos_reliable: bool  # qos.reliability == "reliable"
    qos_depth: int
    min_cameras: int  # sync.min_cameras
    stale_timeout: float
    extrinsics_source: str
    extrinsics_wait: float
    base_frame: str  # normalised (no leading '/')
    output_frame: str  # normalised; base_frame when the parameter is ''
    ego_motion_source: str
    ego_motion_wait: float
    model_device: str
    model_threads: int
    service_max_points: int
    service_stamp_tolerance_ns: int
    service_lazy_wait: float
    lazy: bool
    lazy_timeout: float
    diagnostics_period: float
    max_processing_time: float  # diagnostics.max_processing_time

    @classmethod
    def from_values(cls, v: Mapping[str, Any]) -> NodeSettings:
        """From checked parameter values (params.check_value / assembly.check_values)."""
        return cls(
            cameras=tuple(str(c) for c in v["cameras"]),
            anchor_camera=str(v["anchor_camera"]),
            image_transport=str(v["image_transport"]),
            images_rectified=bool(v["images_rectified"]),
            qos_reliable=v["qos.reliability"] == "reliable",
            qos_depth=int(v["qos.depth"]),
            min_cameras=int(v["sync.min_cameras"]),
            stale_timeout=float(v["stale_timeout"]),
            extrinsics_source=str(v["extrinsics_source"]),
            extrinsics_wait=float(v["extrinsics_wait"]),
            base_frame=norm_frame(v["base_frame"]),
            output_frame=norm_frame(v["output_frame"]) or norm_frame(v["base_frame"]),
            ego_motion_source=str(v["ego_motion.source"]),
            ego_motion_wait=float(v["ego_motion.wait"]),
            model_device=str(v["model.device"]),
            model_threads=int(v["model.threads"]),
            service_max_points=int(v["service.max_points"]),
            service_stamp_tolerance_ns=int(round(float(v["service.stamp_tolerance"]) * 1e9)),
            service_lazy_wait=float(v["service.lazy_wait"]),
            lazy=bool(v["lazy"]),
            lazy_timeout=float(v["lazy_timeout"]),
            diagnostics_period=float(v["diagnostics.period"]),
            max_processing_time=float(v["diagnostics.max_processing_time"]),
        )
