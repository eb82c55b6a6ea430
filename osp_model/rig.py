"""Camera rigs: the nuScenes six-camera rig, any rig of a calibration file, random rigs.

`NUSCENES_RIG` holds the values of nuScenes v1.0 (calibrated_sensor of the CAM_* channels,
the boston rig used across v1.0-mini), intrinsics at 1600x900, rotations as (w, x, y, z)
quaternions from camera to ego (base_link), translations in metres.

A `Rig` is an ordered tuple of cameras, each with its own name, intrinsics, image size and
camera-to-ego pose; `NUSCENES` is the nuScenes rig in `CAMERA_NAMES` order. `load_rig` reads
one from a calibration file in the format of osp_ros/calibration.py (with `camera_intrinsic`
and `image_size` for every camera; the reader lives here so that osp_model needs nothing of
osp_ros), and `random_rig` draws one from a seed (`osp world --rig random`).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .geometry import matrix_to_quaternion, rigid_transform, scale_intrinsics

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
NUSCENES_IMAGE_SIZE = (900, 1600)  # (height, width)


@dataclass(frozen=True)
class CameraCalibration:
    """One camera: intrinsics at `image_size` and camera-to-ego pose."""

    name: str
    intrinsics: np.ndarray  # (3, 3)
    rotation: np.ndarray  # (4,) wxyz, camera -> ego
    translation: np.ndarray  # (3,), camera -> ego
    image_size: tuple[int, int] = NUSCENES_IMAGE_SIZE

    @property
    def cam2ego(self) -> np.ndarray:
        return rigid_transform(self.rotation, self.translation)

    def scaled(self, scale: float) -> CameraCalibration:
        """The same camera with images resized by `scale` (rounded to whole pixels)."""
        h, w = self.image_size
        nh, nw = int(round(h * scale)), int(round(w * scale))
        k = scale_intrinsics(self.intrinsics, nw / w, nh / h)
        return CameraCalibration(self.name, k, self.rotation, self.translation, (nh, nw))


def _k(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


NUSCENES_RIG: dict[str, CameraCalibration] = {
    "CAM_FRONT": CameraCalibration(
        "CAM_FRONT",
        _k(1266.417203046554, 816.2670197447984, 491.50706579294757),
        np.array([0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755]),
        np.array([1.70079118954, 0.0159456324149, 1.51095763913]),
    ),
    "CAM_FRONT_RIGHT": CameraCalibration(
        "CAM_FRONT_RIGHT",
        _k(1260.8474446004698, 807.968244525554, 495.3344268742088),
        np.array([0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485]),
        np.array([1.5508477543, -0.493404796419, 1.49574800619]),
    ),
    "CAM_FRONT_LEFT": CameraCalibration(
        "CAM_FRONT_LEFT",
        _k(1272.5979470598488, 826.6154927353808, 479.75165386361925),
        np.array([0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068]),
        np.array([1.52387798135, 0.494631336551, 1.50932822144]),
    ),
    "CAM_BACK": CameraCalibration(
        "CAM_BACK",
        _k(809.2209905677063, 829.2196003259838, 481.77842384512485),
        np.array([0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578]),
        np.array([0.0283260309358, 0.00345136761476, 1.57910346144]),
    ),
    "CAM_BACK_LEFT": CameraCalibration(
        "CAM_BACK_LEFT",
        _k(1256.7414812095406, 792.1125740759628, 492.7757465151356),
        np.array([0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753]),
        np.array([1.03569100218, 0.484795032713, 1.59097014818]),
    ),
    "CAM_BACK_RIGHT": CameraCalibration(
        "CAM_BACK_RIGHT",
        _k(1259.5137405846733, 807.2529053838625, 501.19579884916527),
        np.array([0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798]),
        np.array([1.0148780988, -0.480568219723, 1.56239545128]),
    ),
}


def rig_arrays(
    scale: float = 1.0, names: tuple[str, ...] = CAMERA_NAMES
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(intrinsics (N,3,3), cam2ego (N,4,4), image_size) of the rig at an image scale."""
    cams = [NUSCENES_RIG[n].scaled(scale) for n in names]
    return (
        np.stack([c.intrinsics for c in cams]),
        np.stack([c.cam2ego for c in cams]),
        cams[0].image_size,
    )


MAX_CAMERAS = 12
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")  # camera names become topic names and folders


@dataclass(frozen=True, eq=False)
class Rig:
    """Ordered cameras (the first is the anchor, firing at the frame instant), each at its own
    image size; `frame_ids` are the image frame_ids (default: the names)."""

    cameras: tuple[CameraCalibration, ...]
    frame_ids: tuple[str, ...] | None = None
    base_frame: str = "base_link"

    def __post_init__(self) -> None:
        if not 1 <= len(self.cameras) <= MAX_CAMERAS:
            raise ValueError(f"a rig has 1 to {MAX_CAMERAS} cameras, got {len(self.cameras)}")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        if self.frame_ids is not None and len(self.frame_ids) != len(names):
            raise ValueError(f"{len(self.frame_ids)} frame_ids for {len(names)} cameras")

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def intrinsics(self) -> np.ndarray:
        """(N, 3, 3), each at its camera's image size."""
        return np.stack([c.intrinsics for c in self.cameras])

    @property
    def cam2ego(self) -> np.ndarray:
        """(N, 4, 4) camera -> ego."""
        return np.stack([c.cam2ego for c in self.cameras])

    @property
    def image_sizes(self) -> tuple[tuple[int, int], ...]:
        """(height, width) of each camera."""
        return tuple(tuple(int(v) for v in c.image_size) for c in self.cameras)

    @property
    def uniform(self) -> bool:
        """True when every camera has the same image size."""
        return len(set(self.image_sizes)) == 1

    @property
    def image_size(self) -> tuple[int, int]:
        """The one image size of a uniform rig (ValueError for mixed sizes)."""
        if not self.uniform:
            raise ValueError(f"the rig's cameras have different image sizes: {self.image_sizes}")
        return self.image_sizes[0]

    def frame_id(self, index: int) -> str:
        return self.cameras[index].name if self.frame_ids is None else self.frame_ids[index]

    def scaled(self, scale: float) -> Rig:
        """Every camera's images resized by `scale` (1.0: the rig itself)."""
        if scale == 1.0:
            return self
        return Rig(tuple(c.scaled(scale) for c in self.cameras), self.frame_ids, self.base_frame)

    def select(self, indices: Sequence[int]) -> Rig:
        """The cameras at `indices`, in that order."""
        ids = None if self.frame_ids is None else tuple(self.frame_ids[i] for i in indices)
        return Rig(tuple(self.cameras[i] for i in indices), ids, self.base_frame)

    def yaws(self) -> np.ndarray:
        """(N,) azimuth of each optical axis in the ego frame (radians, 0 = +x, counter-clockwise)."""
        axes = self.cam2ego[:, :3, 2]
        return np.arctan2(axes[:, 1], axes[:, 0])

    def as_mapping(self) -> dict[str, CameraCalibration]:
        """{name: camera} in rig order (what osp_ros.calibration.write_calibration_yaml takes)."""
        return {c.name: c for c in self.cameras}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (the infos and world files record it)."""
        return {
            "base_frame": self.base_frame,
            "cameras": [
                {
                    "name": c.name,
                    "frame_id": self.frame_id(i),
                    "image_size": list(self.image_sizes[i]),
                    "camera_intrinsic": np.asarray(c.intrinsics, np.float64).tolist(),
                    "rotation": [float(v) for v in c.rotation],
                    "translation": [float(v) for v in c.translation],
                }
                for i, c in enumerate(self.cameras)
            ],
        }

    def _key(self) -> tuple:
        return (
            self.base_frame,
            tuple(self.frame_id(i) for i in range(len(self))),
            tuple(
                (c.name, c.image_size, np.asarray(c.intrinsics, np.float64).tobytes(), c.cam2ego.tobytes())
                for c in self.cameras
            ),
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Rig) and self._key() == other._key()

    def __hash__(self) -> int:  # rigs key the renderer's ray caches
        return hash(self._key())


NUSCENES = Rig(tuple(NUSCENES_RIG[n] for n in CAMERA_NAMES))


# --------------------------------------------------------------------------- calibration files


class RigError(ValueError):
    """A rig (calibration) file that cannot be rendered through."""


_TOP_KEYS = {"base_frame", "cameras"}
_CAMERA_KEYS = {"frame_id", "translation", "rotation", "camera_intrinsic", "image_size"}


def _numbers(value: Any, n: int, where: str) -> np.ndarray:
    ok = isinstance(value, (list, tuple)) and len(value) == n and not any(isinstance(v, bool) for v in value)
    try:
        arr = np.array([float(v) for v in value], np.float64) if ok else None
    except (TypeError, ValueError):
        arr = None
    if arr is None:
        raise RigError(f"{where} must be a list of {n} numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where} has non-finite values: {value!r}")
    return arr


def _camera(name: str, cam: Any, where: str) -> tuple[CameraCalibration, str]:
    """One camera entry of a calibration file -> (camera, frame_id)."""
    if not isinstance(cam, Mapping):
        raise RigError(f"{where}: expected a mapping, got {cam!r}")
    unknown = set(cam) - _CAMERA_KEYS
    if unknown:
        raise RigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_CAMERA_KEYS)}")
    for key in ("translation", "rotation", "camera_intrinsic", "image_size"):
        if key not in cam:
            raise RigError(f"{where}: missing key {key!r} (a rig needs intrinsics and image size for every camera)")
    t = _numbers(cam["translation"], 3, f"{where}: translation")
    q = _numbers(cam["rotation"], 4, f"{where}: rotation")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:  # the rule of osp_ros.calibration
        raise RigError(f"{where}: rotation is not a unit quaternion (norm {norm:.6g}): {q.tolist()}")
    q = q if abs(norm - 1.0) < 1e-12 else q / norm
    rows = cam["camera_intrinsic"]
    if not isinstance(rows, (list, tuple)) or len(rows) != 3:
        raise RigError(f"{where}: camera_intrinsic must be 3 rows of 3 numbers, got {rows!r}")
    k = np.stack([_numbers(r, 3, f"{where}: camera_intrinsic") for r in rows])
    if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], (0, 0, 1)):  # osp_ros.calibration's rule
        raise RigError(f"{where}: camera_intrinsic must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    size = _numbers(cam["image_size"], 2, f"{where}: image_size")
    if np.any(size < 8) or np.any(size != np.round(size)):
        raise RigError(f"{where}: image_size must be two integers [height, width] of at least 8, got {size.tolist()}")
    h, w = int(size[0]), int(size[1])
    if not (0 < k[0, 2] < w and 0 < k[1, 2] < h):
        raise RigError(f"{where}: principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies outside the {w}x{h} image")
    frame = cam.get("frame_id", name)
    if not isinstance(frame, str) or not frame.strip("/ "):
        raise RigError(f"{where}: frame_id must be a non-empty string, got {frame!r}")
    return CameraCalibration(name, k, q, t, (h, w)), frame.strip("/ ")


def rig_from_mapping(doc: Any, source: str = "<rig>") -> Rig:
    """A rig from the parsed calibration YAML (format: osp_ros/calibration.py); RigError names
    the file, the camera and the key of anything wrong."""
    if not isinstance(doc, Mapping):
        raise RigError(f"{source}: expected a mapping with base_frame and cameras")
    missing = sorted(_TOP_KEYS - set(doc))
    if missing:
        raise RigError(f"{source}: missing key {missing[0]!r}")
    if set(doc) - _TOP_KEYS:
        raise RigError(f"{source}: unknown top-level key(s) {sorted(set(doc) - _TOP_KEYS)}")
    base, cams = doc["base_frame"], doc["cameras"]
    if not isinstance(base, str) or not base.strip("/ "):
        raise RigError(f"{source}: base_frame must be a non-empty string, got {base!r}")
    if not isinstance(cams, Mapping) or not 1 <= len(cams) <= MAX_CAMERAS:
        raise RigError(f"{source}: cameras must map 1 to {MAX_CAMERAS} camera names to their calibration")
    cameras, frames = [], []
    for name, cam in cams.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise RigError(f"{source}: camera name {name!r} must be letters, digits and _ (a topic name part)")
        c, frame = _camera(name, cam, f"{source}: camera {name}")
        if frame in frames:
            other = cameras[frames.index(frame)].name
            raise RigError(f"{source}: camera {name}: frame_id {frame!r} is also used by camera {other}")
        cameras.append(c)
        frames.append(frame)
    return Rig(tuple(cameras), tuple(frames), base.strip("/ "))


def load_rig(path: str | os.PathLike) -> Rig:
    """The rig of a calibration file (every camera with `camera_intrinsic` and `image_size`)."""
    import yaml

    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise RigError(f"{path}: cannot read the rig file: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise RigError(f"{path}: not valid YAML: {exc}") from None
    return rig_from_mapping(doc, path)


# --------------------------------------------------------------------------- random rigs

# Ranges of `random_rig`: robots to trucks, narrow to fish-eye-free wide lenses.
RANDOM_CAMERAS = (3, 8)
RANDOM_HEIGHT = (0.3, 2.2)  # m, mounting height of the rig
RANDOM_HFOV = (50.0, 130.0)  # degrees, horizontal field of view
RANDOM_PITCH = (-10.0, 25.0)  # degrees, down is positive
RANDOM_ROLL = (-8.0, 8.0)  # degrees
RANDOM_WIDTH = (256, 960)  # pixels at scale 1
RANDOM_ASPECT = (1.0, 2.4)  # width / height

# Camera axes (x right, y down, z forward) in an ego frame (x forward, y left, z up).
_CAM_TO_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_rotation(yaw: float, pitch_down: float, roll: float) -> np.ndarray:
    """(w, x, y, z) camera -> ego of a camera looking along azimuth `yaw`, tilted down by
    `pitch_down` and rolled about its optical axis by `roll` (radians)."""
    cz, sz, cp, sp, cr, sr = (
        math.cos(yaw),
        math.sin(yaw),
        math.cos(pitch_down),
        math.sin(pitch_down),
        math.cos(roll),
        math.sin(roll),
    )
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])  # +x tips down towards -z
    roll_cam = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return matrix_to_quaternion(rz @ ry @ _CAM_TO_EGO @ roll_cam)


def _yaws(rng: np.random.Generator, n: int) -> np.ndarray:
    """Azimuths of n cameras, the first ahead: spread all round, or over a forward sector."""
    sector = 2 * math.pi if rng.random() < 0.7 else math.radians(rng.uniform(120.0, 300.0))
    step = sector / n if sector >= 2 * math.pi else sector / max(n - 1, 1)
    base = np.arange(n) * step - (0.0 if sector >= 2 * math.pi else sector / 2)
    yaws = base + rng.uniform(-0.25, 0.25, n) * step
    first = int(np.argmin(np.abs(np.angle(np.exp(1j * yaws)))))
    yaws = np.roll(yaws, -first)
    yaws[0] = math.radians(rng.uniform(-8.0, 8.0))  # the anchor looks ahead
    return np.angle(np.exp(1j * yaws))


def random_rig(seed: int | np.random.Generator) -> Rig:
    """A rig of 3 to 8 cameras drawn from `seed`: mounting height, yaw, pitch, roll, field of
    view, resolution and aspect varied, so that neighbours overlap or leave gaps."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    n = int(rng.integers(RANDOM_CAMERAS[0], RANDOM_CAMERAS[1] + 1))
    height = rng.uniform(*RANDOM_HEIGHT)
    length, width, ahead = rng.uniform(0.5, 4.5), rng.uniform(0.4, 2.0), rng.uniform(0.0, 1.6)
    cams = []
    for i, yaw in enumerate(_yaws(rng, n)):
        w = int(round(rng.uniform(*RANDOM_WIDTH) / 16) * 16)
        h = int(round(w / rng.uniform(*RANDOM_ASPECT) / 2) * 2)
        f = (w / 2) / math.tan(math.radians(rng.uniform(*RANDOM_HFOV)) / 2)
        k = _k(f, w / 2 + rng.uniform(-0.02, 0.02) * w, h / 2 + rng.uniform(-0.02, 0.02) * h)
        pitch, roll = math.radians(rng.uniform(*RANDOM_PITCH)), math.radians(rng.uniform(*RANDOM_ROLL))
        edge = rng.uniform(0.6, 1.0)  # on the body's outline, or a little inside it
        t = np.array(
            [
                ahead + edge * length / 2 * math.cos(yaw),
                edge * width / 2 * math.sin(yaw),
                max(0.2, height + rng.uniform(-0.15, 0.15)),
            ]
        )
        cams.append(CameraCalibration(f"CAM_{i}", k, camera_rotation(float(yaw), pitch, roll), t, (h, w)))
    return Rig(tuple(cams))


def model_cameras(cfg: Any, meta: Mapping[str, Any] | None = None) -> tuple[str, ...] | None:
    """The camera order a model's camera embeddings were trained for, or None when it has none
    (its cameras are only their geometry: any rig of 1 to MAX_CAMERAS cameras).

    A checkpoint names them in meta["cameras"] (osp train writes its data's cameras there);
    one that does not (the official weights, older osp checkpoints) was trained on nuScenes,
    whose slots are `CAMERA_NAMES` in that order.
    """
    if not getattr(cfg, "camera_embeds", False):
        return None
    named = (meta or {}).get("cameras")
    if named:
        if isinstance(named, str) or len(named) != int(cfg.num_cams):
            raise ValueError(f"a model with {cfg.num_cams} camera embeddings names its cameras, got {named!r}")
        return tuple(str(c) for c in named)
    return CAMERA_NAMES[: int(cfg.num_cams)]


def rig_mismatch(trained: Sequence[str] | None, cameras: Sequence[str]) -> str:
    """Why a model trained for cameras `trained` (None: any rig) cannot run on `cameras` (the
    node's `cameras`, in order), or '' when it can. Camera embeddings are by slot: another
    count, other names or another order would give each camera another camera's embedding,
    a wrong answer rather than an error, so each is refused by name."""
    cams = [str(c) for c in cameras]
    if not 1 <= len(cams) <= MAX_CAMERAS:
        return f"a rig has 1 to {MAX_CAMERAS} cameras, got {len(cams)}"
    if trained is None:
        return ""
    want = [str(c) for c in trained]
    if cams == want:
        return ""
    hint = (
        "; the model's camera embeddings fix its rig: give `cameras` its names in its order if your rig "
        "has that layout, else use a model for any rig (camera_embeds off; camera_geometry on to embed each "
        "camera by its mounting)"
    )
    if len(cams) != len(want):
        return f"the model was trained for {len(want)} cameras {want}, the rig has {len(cams)} {cams}{hint}"
    missing, extra = [c for c in want if c not in cams], [c for c in cams if c not in want]
    if missing or extra:
        return f"the rig's cameras {extra} are not the model's {want}, whose {missing} the rig lacks{hint}"
    moved = [f"{c} is slot {want.index(c)}, the rig's {i}" for i, c in enumerate(cams) if want[i] != c]
    return f"the model's camera order is {want}, the rig's {cams} ({'; '.join(moved)}){hint}"
