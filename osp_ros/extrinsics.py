"""Where the node's camera extrinsics come from: `extrinsics_source` tf, yaml or auto.

Pure Python (no rclpy): the node feeds it /tf_static messages and each camera's CameraInfo
frame_id, and asks it, like any `calibration.ExtrinsicsSource`, for a camera's
camera -> base_frame transform by camera name.

    tf     /tf_static only: the camera's frame is its CameraInfo header.frame_id, looked up in
           base_frame. A camera whose frame the tree does not reach (yet) has no extrinsics.
    yaml   calibration_file only (by camera name), as before TF existed.
    auto   /tf_static as soon as it reaches every camera's frame. A calibration_file the user
           gave is used after `wait_s` with some camera unreached, and left for /tf_static the
           moment TF reaches every camera (however late). Without a calibration_file auto waits
           for /tf_static for good: the shipped nuScenes calibration is never adopted on its
           own (a vehicle whose rig is not nuScenes' would get wrong geometry without a word).
           `decide` returns each change as (warn, line) for the log.

Until a source is known, or while TF lacks a camera, `get` raises KeyError with the reason;
the node and replay then drop the set ("no extrinsics CAM_X: waiting for /tf_static (frame
...)", `drop_reason`), never running it with a camera placed by a guess. While a YAML is in
use and /tf_static reaches some camera, `tf_differences` says by how much the two disagree
(the node's diagnostics WARN above `DIFF_M` / `DIFF_DEG`); `optical_frame_problem` tells a
camera frame whose axes do not look like a REP 103 optical frame's.

`resolve_extrinsics` applies the same rule offline to a whole bag (`osp replay`, `osp
render`): tf takes the bag's /tf_static (each camera's frame = the frame_id of its first
CameraInfo, else of its first image); yaml takes an explicit file, else calibration_file,
else the file `<BAG>.calibration.yaml` beside the bag, else the installed
config/calibration_nuscenes.yaml; auto takes /tf_static when it reaches every camera's
frame, else the yaml choice but never the installed nuScenes file (CalibrationError, saying
what to give). An explicit file always means yaml.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import CalibrationError, ExtrinsicsSource, StaticTransformExtrinsics, YamlExtrinsics
from .transforms import norm_frame

__all__ = [
    "DIFF_DEG",
    "DIFF_M",
    "MODES",
    "NodeExtrinsics",
    "optical_frame_problem",
    "pose_difference",
    "resolve_extrinsics",
]

MODES = ("auto", "tf", "yaml")
DIFF_M = 0.01  # metres between the YAML in use and /tf_static before diagnostics WARN
DIFF_DEG = 0.5  # degrees, likewise
WAITING = "waiting for /tf_static"


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two rigid 4x4 transforms: translation distance, rotation angle."""
    dm = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    cos = (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1.0) / 2.0
    return dm, math.degrees(math.acos(max(-1.0, min(1.0, cos))))


_DIRS = ("forward", "left", "up")  # base_frame's +x, +y, +z (REP 103)


def _direction(v: np.ndarray) -> str:
    i = int(np.argmax(np.abs(v)))
    if i == 0:
        return "forward" if v[i] > 0 else "backward"
    if i == 1:
        return "left" if v[i] > 0 else "right"
    return "up" if v[i] > 0 else "down"


def optical_frame_problem(frame: str, cam2base: np.ndarray, base_frame: str) -> str | None:
    """Why `frame` does not look like an optical frame (z forward, x right, y down), else None.

    For a camera mounted roughly level the optical y axis points down in base_frame (REP 103:
    z up); a body frame such as camera_link (x forward, z up) would be projected as if it
    looked at the sky. The verdict names where each axis points."""
    r = np.asarray(cam2base, np.float64)[:3, :3]
    if r[2, 1] < -0.5:  # y within 60 degrees of down
        return None
    axes = ", ".join(f"{a} {_direction(r[:, i])}" for i, a in enumerate("xyz"))
    hint = " (a body frame such as camera_link, x forward and z up?)" if _direction(r[:, 2]) == "up" else ""
    return (
        f"frame {frame!r} does not look like an optical frame (z forward, x right, y down): in {base_frame!r} "
        f"its axes point {axes}{hint}; give CameraInfo the optical frame (e.g. <camera>_optical_frame)"
    )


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
        self.history = ""  # what the source was before a switch (for diagnostics)
        self._waited = False  # auto without a YAML: the wait's WARN was given

    @property
    def base_frame(self) -> str:
        return self.tf.base_frame

    @property
    def in_use(self) -> str:
        """The source in use, for diagnostics: tf, yaml (path), or what it waits for."""
        if self.choice is None:
            return WAITING
        label = "tf" if self.choice == "tf" else f"yaml ({self.yaml.path})"
        return label + (f"; {self.history}" if self.history else "")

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

    def decide(self, elapsed_s: float) -> tuple[bool, str] | None:
        """auto: change the source when the rule says so; (warn, line to log), else None."""
        if self.mode != "auto" or self.choice == "tf":
            return None
        lacking = self.tf_lacks()
        if not lacking:
            line = f"extrinsics from /tf_static: every camera's frame reaches {self.base_frame}"
            if self.choice == "yaml":
                self.history = f"switched from {self.yaml.path} at {elapsed_s:.1f} s"
                worst = self._worst_difference()
                line = f"{line}; switching from {self.yaml.path}" + (f" ({worst})" if worst else "")
            self.choice = "tf"
            return False, line
        if self.choice is not None or elapsed_s < self.wait_s:
            return None
        why = self._why(lacking)
        if self.yaml is not None:
            self.choice = "yaml"
            return True, (
                f"extrinsics from {self.yaml.path} (calibration_file) until /tf_static reaches every camera: "
                f"after {self.wait_s:g} s, {why}"
            )
        if self._waited:
            return None
        self._waited = True
        return True, (
            f"no extrinsics after {self.wait_s:g} s and no calibration_file: sets are dropped until /tf_static "
            f"reaches every camera ({why})"
        )

    def _worst_difference(self) -> str:
        diffs = self.tf_differences()
        if not diffs:
            return ""
        cam, dm, ddeg = max(diffs, key=lambda d: (d[1], d[2]))
        return f"it differed from /tf_static by up to {dm:.3f} m, {ddeg:.2f} deg ({cam})"

    def _why(self, cameras: Sequence[str]) -> str:
        unnamed = [c for c in cameras if not self.tf.alias(c)]
        unreached = [f"{c} (frame {self.tf.alias(c)!r})" for c in cameras if self.tf.alias(c)]
        parts = [f"/tf_static does not reach {', '.join(unreached)} from {self.base_frame!r}"] if unreached else []
        if unnamed:
            parts.append("no CameraInfo frame_id yet: " + ", ".join(unnamed))
        return "; ".join(parts)

    def waiting(self) -> dict[str, str]:
        """{camera: its frame ('' unknown)} of the cameras that wait for /tf_static."""
        if self.choice == "yaml":
            return {}
        return {c: self.tf.alias(c) or "" for c in self.tf_lacks()}

    def tf_differences(self, tol_m: float = 0.0, tol_deg: float = 0.0) -> list[tuple[str, float, float]]:
        """(camera, m, deg) where the YAML in use differs from /tf_static by more than a tolerance."""
        if self.choice != "yaml" or self.yaml is None:
            return []
        out = []
        for cam in self.cameras:
            if not self.tf.alias(cam) or cam not in self.tf:
                continue
            dm, ddeg = pose_difference(self.yaml.get(cam), self.tf.get(cam))
            if dm > tol_m or ddeg > tol_deg:
                out.append((cam, dm, ddeg))
        return out

    # -- ExtrinsicsSource ---------------------------------------------------------------------------
    def get(self, camera: str) -> np.ndarray:
        if self.choice == "yaml":
            return self.yaml.get(camera)
        frame = self.tf.alias(camera)
        if not frame:
            raise KeyError(f"{camera}: {WAITING} (no CameraInfo frame_id to look it up by yet)")
        if self.choice is None and camera in self.tf:
            raise KeyError(f"{camera}: {WAITING} (frame {frame!r} in {self.base_frame!r} reached, other cameras not)")
        try:
            return self.tf.get(camera)
        except KeyError:
            raise KeyError(f"{camera}: {WAITING} (frame {frame!r} in {self.base_frame!r})") from None

    def reason(self, camera: str) -> str | None:
        """Why `get(camera)` fails, or None when it works."""
        try:
            self.get(camera)
        except KeyError as exc:
            return str(exc.args[0]) if exc.args else str(exc)
        return None

    def drop_reason(self, cameras: Sequence[str]) -> str | None:
        """The drop reason of a set holding `cameras`, e.g. "no extrinsics CAM_X: waiting for
        /tf_static (frame 'cam_x_optical' in 'base_link')", else None."""
        why = [r for r in (self.reason(c) for c in cameras) if r]
        if not why:
            return None
        # While auto waits, the cameras TF does reach only wait for the others: name those.
        primary = [r for r in why if "other cameras not" not in r] or why
        return "no extrinsics " + "; ".join(primary)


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

    def yaml_choice(note: str = "", shipped: bool = True) -> tuple[ExtrinsicsSource, str]:
        if values["calibration_file"]:
            return yaml_source(values["calibration_file"], "calibration_file of the params file" + note)
        side = _sidecar_calibration(bag)
        if side is not None:
            return yaml_source(side, "beside the bag" + note)
        if not shipped:  # auto, as the node: the nuScenes rig's file only when asked for
            raise CalibrationError(
                f"extrinsics_source auto: {note.lstrip('; ')} and no calibration (calibration_file, "
                f"{bag.name}.calibration.yaml beside the bag, or --calibration); the shipped nuScenes calibration "
                "is used only with extrinsics_source yaml"
            )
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
    return yaml_choice(f"; {why}", shipped=False)
