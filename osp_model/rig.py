"""The nuScenes six-camera rig: published calibration of the data set's vehicles.

Values are those of nuScenes v1.0 (calibrated_sensor of the CAM_* channels, the boston
rig used across v1.0-mini), intrinsics at 1600x900, rotations as (w, x, y, z) quaternions
from camera to ego (base_link), translations in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import rigid_transform, scale_intrinsics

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
