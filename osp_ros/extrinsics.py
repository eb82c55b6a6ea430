"""Where the node's camera extrinsics come from: `extrinsics_source` tf, yaml or auto.

Pure Python (no rclpy): the node feeds it /tf_static messages and each camera's CameraInfo
frame_id, and asks it, like any `calibration.ExtrinsicsSource`, for a camera's
camera -> base_frame transform by camera name.

    tf     /tf_static only: the camera's frame is its CameraInfo header.frame_id, looked up in
           base_frame. A camera whose frame the tree does not reach (yet) has no extrinsics.
    yaml   calibration_file only (by camera name), as before TF existed.
    auto   tf as soon as /tf_static reaches every camera's frame; once `wait_s` has passed
           since start with some camera unreached, the YAML (when there is one), else tf.
           Decided once, and `decide` returns the line to log.

Until a source is decided, or while TF lacks a camera, `get` raises KeyError with the
reason; the node and replay then drop the set ("no extrinsics CAM_X", assembly.py), never
running it with a camera placed by a guess.

`resolve_extrinsics` applies the same rule offline to a whole bag (`osp replay`, `osp
render`): tf takes the bag's /tf_static (each camera's frame = the frame_id of its first
CameraInfo, else of its first image); yaml takes an explicit file, else calibration_file,
else the file `<BAG>.calibration.yaml` beside the bag, else the installed
config/calibration_nuscenes.yaml; auto takes /tf_static when it reaches every camera's
frame, else the yaml choice. An explicit file always means yaml.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import CalibrationError, ExtrinsicsSource, StaticTransformExtrinsics, YamlExtrinsics
from .transforms import norm_frame

__all__ = ["MODES", "NodeExtrinsics", "resolve_extrinsics"]

MODES = ("auto", "tf", "yaml")


class NodeExtrinsics(ExtrinsicsSource):
    """The node's extrinsics by `extrinsics_source` (module doc)."""

    def __init__(
        self,
        mode: str,
        base_frame: str,
        cameras: Sequence[str],
        yaml: YamlExtrinsics | None = None,
        wait_s: float = 2.0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"extrinsics_source must be one of {', '.join(MODES)}, got {mode!r}")
        if mode == "yaml" and yaml is None:
            raise ValueError("extrinsics_source yaml needs a calibration file")
        self.mode = mode
        self.cameras = tuple(cameras)
        self.yaml = yaml if mode != "tf" else None
        self.tf = StaticTransformExtrinsics(base_frame)
        self.wait_s = float(wait_s)
        self.choice: str | None = {"tf": "tf", "yaml": "yaml"}.get(mode)

    @property
    def base_frame(self) -> str:
        return self.tf.base_frame

    # -- inputs ------------------------------------------------------------------------------
    def add_tf(self, msg: object) -> int:
        """A TFMessage (or TransformStamped) of /tf_static; CalibrationError for a bad one."""
        return self.tf.add(msg)

    def set_camera_frame(self, camera: str, frame: str) -> bool:
        """A camera's frame_id (from its CameraInfo); True when it changed."""
        return self.tf.set_alias(camera, norm_frame(frame))

    def frame_of(self, camera: str) -> str | None:
        """The camera's frame: the CameraInfo's when known, else the YAML's."""
        frame = self.tf.alias(camera)
        if frame:
            return frame
        if self.yaml is not None:
            try:
                return self.yaml.frame_id(camera)
            except KeyError:
                return None
        return None

    # -- the decision ---------------------------------------------------------------------------
    def tf_lacks(self) -> list[str]:
        """Cameras whose frame /tf_static does not reach (or is not known yet)."""
        return [c for c in self.cameras if not self.tf.alias(c) or c not in self.tf]

    def decide(self, elapsed_s: float) -> str | None:
        """auto: choose a source when the rule allows; returns the line to log, else None."""
        if self.choice is not None:
            return None
        lacking = self.tf_lacks()
        if not lacking:
            self.choice = "tf"
            return f"extrinsics from /tf_static: every camera's frame reaches {self.base_frame}"
        if elapsed_s < self.wait_s:
            return None
        why = "; ".join(self._why(c) for c in lacking)
        if self.yaml is not None:
            self.choice = "yaml"
            return f"extrinsics from {self.yaml.path} (calibration_file): after {self.wait_s:g} s, {why}"
        self.choice = "tf"
        return f"extrinsics from /tf_static (no calibration_file to fall back on): {why}"

    def _why(self, camera: str) -> str:
        frame = self.tf.alias(camera)
        if not frame:
            return f"{camera}: no CameraInfo frame_id yet"
        return f"{camera}: /tf_static does not reach its frame {frame!r} from {self.base_frame!r}"

    # -- ExtrinsicsSource ---------------------------------------------------------------------------
    def get(self, camera: str) -> np.ndarray:
        if self.choice == "yaml":
            return self.yaml.get(camera)
        if self.choice is None:
            raise KeyError(f"{camera}: extrinsics_source auto is still waiting for /tf_static")
        if not self.tf.alias(camera):
            raise KeyError(f"{camera}: no CameraInfo frame_id to look up in /tf_static")
        return self.tf.get(camera)

    def reason(self, camera: str) -> str | None:
        """Why `get(camera)` fails, or None when it works."""
        try:
            self.get(camera)
        except KeyError as exc:
            return str(exc.args[0]) if exc.args else str(exc)
        return None


# ------------------------------------------------------------------------------------------
# offline: the rule over a whole bag


def _sidecar_calibration(bag: Path) -> Path | None:
    candidates = [bag.with_name(bag.name + ".calibration.yaml")]
    if bag.is_file():
        candidates.append(bag.with_suffix(".calibration.yaml"))
        if bag.parent.name == bag.stem:  # the .mcap inside a rosbag2 folder
            candidates.append(bag.parent.with_name(bag.parent.name + ".calibration.yaml"))
    return next((c for c in candidates if c.is_file()), None)


def _first_frame_ids(reader: Any, topics: Mapping[str, Any]) -> dict[str, str]:
    """{camera: frame_id} of its first CameraInfo, else of its first image (the node's rule)."""
    out: dict[str, str] = {}
    for cam, ct in topics.items():
        for topic in (ct.info, ct.image):
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:  # rosbags would read every topic when given none
                continue
            for _, _, raw in reader.messages(connections=conns):
                frame = norm_frame(reader.deserialize(raw, conns[0].msgtype).header.frame_id)
                if frame:
                    out[cam] = frame
                break
            if cam in out:
                break
    return out


def _bag_tf(reader: Any, values: Mapping[str, Any], frames: dict[str, str]) -> StaticTransformExtrinsics | None:
    """StaticTransformExtrinsics of the bag's /tf_static (None without one)."""
    tf_conns = [c for c in reader.connections if c.topic == "/tf_static" and c.msgcount > 0]
    if not tf_conns:
        return None
    ext = StaticTransformExtrinsics(values["base_frame"], frames)
    try:
        for conn, _, raw in reader.messages(connections=tf_conns):
            ext.add(reader.deserialize(raw, conn.msgtype))
    except CalibrationError as exc:
        raise CalibrationError(f"/tf_static of the bag: {exc}") from None
    return ext


def resolve_extrinsics(
    bag: Path, reader: Any, values: Mapping[str, Any], explicit: str | None, topics: Mapping[str, Any]
) -> tuple[ExtrinsicsSource, str]:
    """(ExtrinsicsSource, where it came from) of a bag, by the rule in the module docstring.

    `values` are the node's parameters (extrinsics_source, base_frame, cameras,
    calibration_file), `explicit` a calibration file that overrides them, `topics`
    ({camera: topics.CameraTopics}) the bag's camera inputs whose frame_ids the TF lookup
    uses. CalibrationError, saying what to fix, when no usable source is found.
    """
    from .params import default_calibration_file

    def yaml_source(path: Any, why: str) -> tuple[ExtrinsicsSource, str]:
        try:
            return YamlExtrinsics(path), f"{path} ({why})"
        except (CalibrationError, OSError) as exc:
            raise CalibrationError(f"calibration {path}: {exc}") from None

    def yaml_choice(note: str = "") -> tuple[ExtrinsicsSource, str]:
        if values["calibration_file"]:
            return yaml_source(values["calibration_file"], "calibration_file of the params file" + note)
        side = _sidecar_calibration(bag)
        if side is not None:
            return yaml_source(side, "beside the bag" + note)
        return yaml_source(default_calibration_file(), "default" + note)

    mode = values["extrinsics_source"]
    if explicit:
        return yaml_source(explicit, "--calibration")
    if mode == "yaml":
        return yaml_choice()
    cams = [str(c) for c in values["cameras"]]
    tf = _bag_tf(reader, values, _first_frame_ids(reader, topics))
    if mode == "tf":
        if tf is None:
            raise CalibrationError("extrinsics_source is tf but the bag has no /tf_static")
        return tf, "/tf_static of the bag"
    lacking = cams if tf is None else [c for c in cams if c not in tf]
    if not lacking:
        return tf, "/tf_static of the bag"
    why = "no /tf_static" if tf is None else "/tf_static does not reach " + ", ".join(lacking)
    return yaml_choice(f"; {why}")
