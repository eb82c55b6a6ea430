"""Camera -> base-frame extrinsics behind one small interface.

`ExtrinsicsSource.get(camera)` returns the 4x4 camera-to-base transform (a point in camera
coordinates, x right / y down / z forward, maps to base-frame coordinates) of a camera named
by its image frame_id or its name, or raises KeyError. Two sources implement it:

`YamlExtrinsics(path)` reads a calibration file in nuScenes calibrated_sensor style:

    base_frame: base_link            # the frame the extrinsics (and the occupancy) are in
    cameras:
      CAM_FRONT:                     # the camera's name
        frame_id: CAM_FRONT          # frame_id of its Image/CameraInfo headers (default: the name)
        translation: [x, y, z]       # metres, camera -> base
        rotation: [w, x, y, z]       # unit quaternion, camera -> base
        camera_intrinsic: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]   # optional, for tools only
        image_size: [height, width]                               # optional, with the above

    Quaternions must be unit length to 1e-3 (they are renormalised exactly); any other key,
    a missing key or a non-finite value is an error naming the camera and the key.

`StaticTransformExtrinsics(base_frame)` is fed geometry_msgs/TransformStamped messages as
found on /tf_static (header.frame_id = parent, child_frame_id = child) and looks camera
frames up through chains such as base_link -> camera_link -> camera_optical_frame, in a
`transforms.TransformBuffer` (no tf2 needed).

`write_calibration_yaml(path, rig)` writes the format above, e.g. from osp_model.rig; run
`python -m osp_ros.calibration config/calibration_nuscenes.yaml` to regenerate the shipped file.
"""

from __future__ import annotations

import abc
import math
import os
import sys
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import yaml

from osp_model.geometry import rigid_transform

from .transforms import norm_frame

__all__ = [
    "CalibrationError",
    "ExtrinsicsSource",
    "StaticTransformExtrinsics",
    "YamlExtrinsics",
    "write_calibration_yaml",
]

UNIT_TOLERANCE = 1e-3  # allowed | |q| - 1 | before a quaternion is rejected


class CalibrationError(ValueError):
    """A calibration file or transform that cannot be used."""


class ExtrinsicsSource(abc.ABC):
    """Where camera -> base-frame extrinsics come from."""

    @property
    @abc.abstractmethod
    def base_frame(self) -> str:
        """The frame every transform of `get` maps into."""

    @abc.abstractmethod
    def get(self, camera: str) -> np.ndarray:
        """4x4 float64 camera-to-base transform of a camera frame_id or name; KeyError if unknown."""

    def __contains__(self, camera: object) -> bool:
        try:
            self.get(camera)  # type: ignore[arg-type]
        except KeyError:
            return False
        return True


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    """n finite floats from a YAML list (numeric strings such as '1e-5' are accepted)."""
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise CalibrationError(f"{where} must be a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool):
            raise CalibrationError(f"{where} must be numbers, got {value!r}")
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            raise CalibrationError(f"{where} must be numbers, got {value!r}") from None
    arr = np.array(out, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where} has non-finite values: {value!r}")
    return arr


def _unit_quaternion(q: np.ndarray, where: str) -> np.ndarray:
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise CalibrationError(f"{where} is not a unit quaternion (norm {norm:.6g}): {q.tolist()}")
    # Leave already-unit values bit for bit, so files round-trip exactly.
    return q if abs(norm - 1.0) < 1e-12 else q / norm


class YamlExtrinsics(ExtrinsicsSource):
    """Extrinsics (and optional intrinsics) of a calibration YAML file; format in the module doc."""

    _CAMERA_KEYS = {"frame_id", "translation", "rotation", "camera_intrinsic", "image_size"}

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        try:
            with open(self.path, encoding="utf-8") as f:
                doc = yaml.safe_load(f)
        except yaml.YAMLError as exc:
            raise CalibrationError(f"{self.path}: not valid YAML: {exc}") from exc
        self._load(doc)

    @classmethod
    def from_string(cls, text: str, source: str = "<string>") -> YamlExtrinsics:
        """Parse calibration YAML text; `source` names it in errors."""
        self = cls.__new__(cls)
        self.path = source
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise CalibrationError(f"{source}: not valid YAML: {exc}") from exc
        self._load(doc)
        return self

    def _load(self, doc: Any) -> None:
        src = self.path
        if not isinstance(doc, Mapping):
            raise CalibrationError(f"{src}: expected a mapping with base_frame and cameras")
        for key in ("base_frame", "cameras"):
            if key not in doc:
                raise CalibrationError(f"{src}: missing key {key!r}")
        unknown = set(doc) - {"base_frame", "cameras"}
        if unknown:
            raise CalibrationError(f"{src}: unknown top-level key(s) {sorted(unknown)}")
        base = doc["base_frame"]
        if not isinstance(base, str) or not base.strip():
            raise CalibrationError(f"{src}: base_frame must be a non-empty string, got {base!r}")
        cams = doc["cameras"]
        if not isinstance(cams, Mapping) or not cams:
            raise CalibrationError(f"{src}: cameras must be a non-empty mapping of camera name -> calibration")
        self._base = norm_frame(base)
        self._names: list[str] = []
        self._by_frame: dict[str, str] = {}
        self._cam2base: dict[str, np.ndarray] = {}
        self._rotation: dict[str, np.ndarray] = {}
        self._translation: dict[str, np.ndarray] = {}
        self._intrinsics: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        for name, cam in cams.items():
            name = str(name)
            where = f"{src}: camera {name}"
            if not isinstance(cam, Mapping):
                raise CalibrationError(f"{where}: expected a mapping, got {cam!r}")
            unknown = set(cam) - self._CAMERA_KEYS
            if unknown:
                raise CalibrationError(
                    f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(self._CAMERA_KEYS)}"
                )
            for key in ("translation", "rotation"):
                if key not in cam:
                    raise CalibrationError(f"{where}: missing key {key!r}")
            frame = cam.get("frame_id", name)
            if not isinstance(frame, str) or not frame.strip():
                raise CalibrationError(f"{where}: frame_id must be a non-empty string, got {frame!r}")
            frame = norm_frame(frame)
            if frame in self._by_frame:
                raise CalibrationError(f"{where}: frame_id {frame!r} is also used by camera {self._by_frame[frame]}")
            t = _vector(cam["translation"], 3, f"{where}: translation")
            q = _unit_quaternion(_vector(cam["rotation"], 4, f"{where}: rotation"), f"{where}: rotation")
            if ("camera_intrinsic" in cam) != ("image_size" in cam):
                raise CalibrationError(f"{where}: camera_intrinsic and image_size go together")
            if "camera_intrinsic" in cam:
                rows = cam["camera_intrinsic"]
                if not isinstance(rows, (list, tuple)) or len(rows) != 3:
                    raise CalibrationError(f"{where}: camera_intrinsic must be 3 rows of 3 numbers, got {rows!r}")
                k = np.stack([_vector(r, 3, f"{where}: camera_intrinsic") for r in rows])
                if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], (0, 0, 1)):
                    raise CalibrationError(
                        f"{where}: camera_intrinsic must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0"
                    )
                size = _vector(cam["image_size"], 2, f"{where}: image_size")
                if np.any(size <= 0) or np.any(size != np.round(size)):
                    raise CalibrationError(f"{where}: image_size must be two positive integers [height, width]")
                self._intrinsics[name] = (k, (int(size[0]), int(size[1])))
            self._names.append(name)
            self._by_frame[frame] = name
            self._rotation[name], self._translation[name] = q, t
            self._cam2base[name] = rigid_transform(q, t)

    @property
    def base_frame(self) -> str:
        return self._base

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names in file order."""
        return tuple(self._names)

    def frame_id(self, name: str) -> str:
        """The image frame_id of a camera name."""
        for frame, n in self._by_frame.items():
            if n == name:
                return frame
        raise KeyError(f"no camera named {name!r} in {self.path}; known: {', '.join(self._names)}")

    def _name(self, camera: str) -> str:
        key = norm_frame(camera)
        if key in self._by_frame:
            return self._by_frame[key]
        if camera in self._cam2base:
            return camera
        raise KeyError(
            f"no camera with frame_id or name {camera!r} in {self.path}; known frame_ids: {', '.join(self._by_frame)}"
        )

    def get(self, camera: str) -> np.ndarray:
        return self._cam2base[self._name(camera)].copy()

    def rotation(self, camera: str) -> np.ndarray:
        """(w, x, y, z) unit quaternion, camera -> base."""
        return self._rotation[self._name(camera)].copy()

    def translation(self, camera: str) -> np.ndarray:
        """(3,) metres, camera -> base."""
        return self._translation[self._name(camera)].copy()

    def intrinsics(self, camera: str) -> tuple[np.ndarray, tuple[int, int]] | None:
        """(K, (height, width)) when the file has them for this camera, else None."""
        entry = self._intrinsics.get(self._name(camera))
        return None if entry is None else (entry[0].copy(), entry[1])


class StaticTransformExtrinsics(ExtrinsicsSource):
    """Extrinsics from static transforms (geometry_msgs/TransformStamped, as on /tf_static).

    A `transforms.TransformBuffer` holds the tree; `get(camera)` looks the camera's frame up
    in `base_frame` (through any chain, e.g. base_link -> camera_link -> camera_optical_frame).
    `aliases` maps camera names to frame ids (the node sets them from each CameraInfo's
    header.frame_id) so that cameras can be asked for by name.
    """

    def __init__(self, base_frame: str, aliases: Mapping[str, str] | None = None) -> None:
        from .transforms import TransformBuffer

        if not str(base_frame).strip():
            raise CalibrationError("base_frame must be a non-empty string")
        self._base = norm_frame(base_frame)
        self._aliases = {str(k): norm_frame(v) for k, v in (aliases or {}).items()}
        self.buffer = TransformBuffer()

    @property
    def base_frame(self) -> str:
        return self._base

    def set_alias(self, camera: str, frame: str) -> bool:
        """Name `frame` as the frame of camera `camera`; True when that changed it."""
        frame = norm_frame(frame)
        changed = self._aliases.get(camera) != frame
        self._aliases[camera] = frame
        return changed

    def alias(self, camera: str) -> str | None:
        """The frame id named for a camera, or None."""
        return self._aliases.get(camera)

    def add(self, msg: Any) -> int:
        """Add one TransformStamped, or every transform of a TFMessage-like (`.transforms`);
        returns how many changed the tree. CalibrationError for a transform that cannot be used."""
        from .transforms import TransformError

        try:
            return self.buffer.add(msg)
        except TransformError as exc:
            raise CalibrationError(str(exc)) from None

    def add_all(self, msgs: Iterable[Any]) -> None:
        """Add several TransformStamped."""
        for m in msgs:
            self.add(m)

    @property
    def frames(self) -> tuple[str, ...]:
        """Every child frame received so far (connected to base_frame or not)."""
        return self.buffer.frames

    def get(self, camera: str) -> np.ndarray:
        frame = self._aliases.get(camera, norm_frame(camera))
        return self.buffer.lookup(self._base, frame)


def _num(v: float) -> str:
    """A float as YAML that PyYAML reads back exactly (it wants a '.' before an exponent)."""
    s = repr(float(v))
    if not math.isfinite(float(v)):
        raise CalibrationError(f"cannot write non-finite value {v}")
    if "e" in s and "." not in s:
        m, e = s.split("e")
        s = f"{m}.0e{e}"
    return s


def _flow(values: Iterable[float]) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def write_calibration_yaml(
    path: str | os.PathLike,
    rig: Mapping[str, Any],
    base_frame: str = "base_link",
    frame_ids: Mapping[str, str] | None = None,
    with_intrinsics: bool = True,
) -> None:
    """Write a calibration file for `rig` (camera name -> osp_model.rig.CameraCalibration-like
    with .rotation (w,x,y,z), .translation, .intrinsics, .image_size); frame_ids default to
    the camera names. Floats are written to full precision, so reading back is exact."""
    lines = [
        "# Camera -> base-frame calibration for osp (format: osp_ros/calibration.py).",
        "# rotation: unit quaternion (w, x, y, z), camera -> base; translation: metres, camera -> base.",
        "# Camera frames: x right, y down, z forward. camera_intrinsic/image_size are for tools only;",
        "# the node takes intrinsics from CameraInfo.",
        f"base_frame: {base_frame}",
        "cameras:",
    ]
    for name, cam in rig.items():
        frame = (frame_ids or {}).get(name, name)
        q = np.asarray(cam.rotation, dtype=np.float64)
        lines += [
            f"  {name}:",
            f"    frame_id: {frame}",
            f"    translation: {_flow(np.asarray(cam.translation, dtype=np.float64))}",
            f"    rotation: {_flow(q)}",
        ]
        if with_intrinsics:
            k = np.asarray(cam.intrinsics, dtype=np.float64)
            lines.append(f"    camera_intrinsic: [{', '.join(_flow(r) for r in k)}]")
            lines.append(f"    image_size: [{int(cam.image_size[0])}, {int(cam.image_size[1])}]")
    text = "\n".join(lines) + "\n"
    # Fail here, not at the reader, if a name or frame needs YAML quoting.
    YamlExtrinsics.from_string(text, os.fspath(path))
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)


def main(argv: list[str] | None = None) -> int:
    """`python -m osp_ros.calibration OUT.yaml`: write the nuScenes rig's calibration."""
    from osp_model.rig import NUSCENES_RIG

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m osp_ros.calibration OUT.yaml", file=sys.stderr)
        return 2
    write_calibration_yaml(args[0], NUSCENES_RIG)
    return 0


if __name__ == "__main__":
    sys.exit(main())
