"""Camera geometry: ego-frame points to pixels, for numpy arrays and torch tensors alike.

Conventions (nuScenes / OpenCV): a camera frame has x right, y down, z forward; intrinsics
K map camera coordinates to continuous pixel coordinates (u, v); a point is inside an image
of size (H, W) when 0 <= u < W and 0 <= v < H, and (u / W, v / H) is its normalised location
for sampling feature maps; extrinsics are camera-to-ego 4x4 rigid transforms.

`project_points` is the one projection in the project: the model, PoI visibility, the
world generator and the tests all call it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

Array = np.ndarray | torch.Tensor

DEPTH_EPS = 1e-5


class Projection(NamedTuple):
    """Result of projecting P points into N cameras.

    uv: (..., N, P, 2) pixel coordinates; depth: (..., N, P) metres along the optical
    axis; hit: (..., N, P) bool, depth > eps and 0 <= u < width and 0 <= v < height.
    """

    uv: Array
    depth: Array
    hit: Array


def _inv_rigid(t: Array) -> Array:
    """Inverse of (..., 4, 4) rigid transforms without a general matrix inverse."""
    if isinstance(t, torch.Tensor):
        r = t[..., :3, :3].transpose(-1, -2)
        out = torch.zeros_like(t)
    else:
        r = np.swapaxes(t[..., :3, :3], -1, -2)
        out = np.zeros_like(t)
    out[..., :3, :3] = r
    out[..., :3, 3] = -(r @ t[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


def ego_to_camera(cam2ego: Array) -> Array:
    """Ego-to-camera transforms (..., 4, 4) from camera-to-ego extrinsics."""
    return _inv_rigid(cam2ego)


def project_points(
    points: Array,
    intrinsics: Array,
    cam2ego: Array,
    image_size: tuple[int, int],
    eps: float = DEPTH_EPS,
) -> Projection:
    """Project ego-frame points into each camera.

    points (..., P, 3); intrinsics (..., N, 3, 3); cam2ego (..., N, 4, 4);
    image_size (height, width) of the image the intrinsics belong to.
    Leading dims broadcast (a batch of frames, or none).
    """
    is_torch = isinstance(points, torch.Tensor)
    e2c = ego_to_camera(cam2ego)
    rot = e2c[..., :3, :3]  # (..., N, 3, 3)
    trans = e2c[..., :3, 3]  # (..., N, 3)
    pts = points[..., None, :, :]  # (..., 1, P, 3)
    if is_torch:
        cam = pts @ rot.transpose(-1, -2) + trans[..., None, :]
        pix = cam @ intrinsics.transpose(-1, -2)
    else:
        cam = pts @ np.swapaxes(rot, -1, -2) + trans[..., None, :]
        pix = cam @ np.swapaxes(intrinsics, -1, -2)
    depth = cam[..., 2]
    if is_torch:
        safe = torch.clamp(depth, min=eps)[..., None]
    else:
        safe = np.maximum(depth, eps)[..., None]
    uv = pix[..., :2] / safe
    h, w = image_size
    hit = (depth > eps) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    return Projection(uv, depth, hit)


def scale_intrinsics(intrinsics: Array, sx: float, sy: float) -> Array:
    """Intrinsics after resizing an image by (sx, sy) (new = old * s), pixel-edge convention."""
    out = intrinsics.clone() if isinstance(intrinsics, torch.Tensor) else intrinsics.copy()
    out[..., 0, :] = out[..., 0, :] * sx
    out[..., 1, :] = out[..., 1, :] * sy
    return out


def quaternion_to_matrix(q: Array) -> np.ndarray:
    """Rotation matrix from a (w, x, y, z) unit quaternion (nuScenes order)."""
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64) / np.linalg.norm(q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a rotation matrix, w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    t = np.trace(r)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def rigid_transform(rotation: Array, translation: Array) -> np.ndarray:
    """4x4 transform from a 3x3 rotation (or a wxyz quaternion) and a translation."""
    rot = np.asarray(rotation, dtype=np.float64)
    if rot.shape == (4,):
        rot = quaternion_to_matrix(rot)
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


class Cameras(NamedTuple):
    """The camera set of a batch as the model wants it.

    intrinsics (B, N, 3, 3) for images of `image_size` (height, width) as fed to the
    network; cam2ego (B, N, 4, 4); slots (N,) int64, each camera's index in the model's camera
    order (which camera embedding it gets), or None for 0..N-1 (all cameras, in that order).
    A frame without some cameras (degraded mode) passes the slots of the ones it has.
    """

    intrinsics: torch.Tensor
    cam2ego: torch.Tensor
    image_size: tuple[int, int]
    slots: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return int(self.intrinsics.shape[0])

    @property
    def num_cams(self) -> int:
        return int(self.intrinsics.shape[1])

    def slot_index(self) -> torch.Tensor:
        """(N,) the slots, 0..N-1 when none were given."""
        if self.slots is None:
            return torch.arange(self.num_cams, device=self.intrinsics.device)
        return self.slots

    def to(self, device: torch.device | str) -> Cameras:
        slots = None if self.slots is None else self.slots.to(device)
        return Cameras(self.intrinsics.to(device), self.cam2ego.to(device), self.image_size, slots)

    @staticmethod
    def from_numpy(
        intrinsics: np.ndarray, cam2ego: np.ndarray, image_size: tuple[int, int], slots: Sequence[int] | None = None
    ) -> Cameras:
        """From one frame's (N,3,3) / (N,4,4) arrays or a batch's (B,N,...) arrays."""
        k = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float32)
        t = torch.as_tensor(np.asarray(cam2ego), dtype=torch.float32)
        if k.dim() == 3:
            k, t = k[None], t[None]
        sl = None if slots is None else torch.as_tensor(list(slots), dtype=torch.long)
        if sl is not None and sl.shape != (k.shape[1],):
            raise ValueError(f"{k.shape[1]} cameras but {tuple(sl.shape)} slots")
        return Cameras(k, t, (int(image_size[0]), int(image_size[1])), sl)
