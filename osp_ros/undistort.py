"""Undistortion of raw camera images (plumb_bob / rational_polynomial), numpy only.

For `images_rectified: false`: a raw image with camera matrix K and distortion D becomes the
pinhole image of the same K and size (what cv2.undistort gives with newCameraMatrix = K), so
the rest of the pipeline projects with K alone. `undistort_map` computes once per camera
where each output pixel samples the raw image; `remap` samples bilinearly (pixels whose
source falls outside the raw image are black).

Models (sensor_msgs/distortion_models): plumb_bob, D = (k1, k2, p1, p2, k3); rational_polynomial,
D = (k1, k2, p1, p2, k3, k4, k5, k6). Shorter D are zero-padded. Other models with non-zero D
(equidistant fisheye, ...) raise ValueError: rectify those upstream (image_proc).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["SUPPORTED_MODELS", "distort_normalized", "needs_undistortion", "remap", "undistort_map"]

SUPPORTED_MODELS = ("plumb_bob", "rational_polynomial")


def needs_undistortion(model: str, d: Sequence[float]) -> bool:
    """Whether D distorts at all (an all-zero or empty D does not, whatever the model)."""
    return bool(np.any(np.asarray(d, np.float64) != 0.0))


def _coefficients(model: str, d: Sequence[float]) -> np.ndarray:
    model = str(model).strip().lower()
    dd = np.asarray(d, np.float64).reshape(-1)
    if not np.all(np.isfinite(dd)):
        raise ValueError(f"distortion D has non-finite values: {dd.tolist()}")
    n = {"plumb_bob": 5, "rational_polynomial": 8}.get(model)
    if n is None:
        raise ValueError(
            f"distortion model {model!r} with non-zero D is not supported (supported: {', '.join(SUPPORTED_MODELS)}); "
            "publish rectified images (image_proc) and set images_rectified: true"
        )
    if dd.size > n:
        raise ValueError(f"{model} takes at most {n} distortion coefficients, got {dd.size}")
    out = np.zeros(8)
    out[: dd.size] = dd
    return out


def distort_normalized(x: np.ndarray, y: np.ndarray, model: str, d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Distorted normalised image coordinates of undistorted ones (the camera model's forward map)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = _coefficients(model, d)
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_map(k: np.ndarray, model: str, d: Sequence[float], size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """(x0, y0, wx, wy, valid) of the bilinear remap: output pixel -> raw image position.

    k: (3, 3) camera matrix of both images; size: (height, width). ValueError for an
    unsupported model.
    """
    k = np.asarray(k, np.float64)
    h, w = int(size[0]), int(size[1])
    fx, s, cx, fy, cy = k[0, 0], k[0, 1], k[0, 2], k[1, 1], k[1, 2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    xd, yd = distort_normalized(x, y, model, d)
    src_u = fx * xd + s * yd + cx
    src_v = fy * yd + cy
    valid = (src_u >= 0) & (src_u <= w - 1) & (src_v >= 0) & (src_v <= h - 1)
    su, sv = np.clip(src_u, 0, w - 1), np.clip(src_v, 0, h - 1)
    x0 = np.minimum(np.floor(su).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(sv).astype(np.int64), h - 2 if h > 1 else 0)
    wx = (su - x0).astype(np.float32)[..., None]
    wy = (sv - y0).astype(np.float32)[..., None]
    return x0, y0, wx, wy, valid


def remap(img: np.ndarray, maps: tuple[np.ndarray, ...]) -> np.ndarray:
    """(H, W, C) uint8 image sampled bilinearly at the positions of `undistort_map`."""
    x0, y0, wx, wy, valid = maps
    if img.shape[:2] != x0.shape:
        raise ValueError(f"image is {img.shape[1]}x{img.shape[0]}, the map is for {x0.shape[1]}x{x0.shape[0]}")
    h, w = img.shape[:2]
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    f = img.astype(np.float32)
    top = f[y0, x0] * (1 - wx) + f[y0, x1] * wx
    bottom = f[y1, x0] * (1 - wx) + f[y1, x1] * wx
    out = top * (1 - wy) + bottom * wy
    out[~valid] = 0
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
