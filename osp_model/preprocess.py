"""Image preprocessing as the model wants it: resize to the preset's input, normalise.

One function for every path into the model (data loader, node, replay, demo), so that a
frame gives the same tensor whichever way it arrived. The preset chooses:

- `resize="stretch"`: resize to `image_size` (the aspect may change), PIL bilinear with
  antialiasing (or without, `resize_antialias=False`);
- `resize="fit_pad"`: one scale factor s = min(w / W, h / H) for both axes, the image resized
  to (int(W s), int(H s)), normalised, then zero-padded right and bottom to `image_size`: the
  official pipeline's RandomScaleImageMultiViewImage(0.8) + NormalizeMultiviewImage +
  PadMultiViewImage(size_divisor=32), whose resize is bilinear without antialiasing on float
  images (mmcv.imresize, cv2's INTER_LINEAR: pixel centres at +0.5);
- `image_bgr`: feed BGR instead of RGB, normalised with `image_mean` / `image_std` given in
  the order fed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image

from .config import OSPConfig
from .geometry import scale_intrinsics


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8 with bilinear filtering (PIL, antialiased)."""
    h, w = size
    if rgb.shape[:2] == (h, w):
        return rgb
    return np.asarray(Image.fromarray(np.ascontiguousarray(rgb)).resize((w, h), Image.BILINEAR))


def _axis_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices (i0, i1) and weight of i1 for each output pixel, pixel centres at +0.5."""
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    src = np.clip(src, 0.0, n_in - 1)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0).astype(np.float32)


def resize_bilinear(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, C) -> (h, w, C) float32, bilinear without antialiasing (cv2 INTER_LINEAR on floats)."""
    h, w = size
    img = np.asarray(image, np.float32)
    if img.shape[:2] == (h, w):
        return img
    y0, y1, wy = _axis_taps(img.shape[0], h)
    x0, x1, wx = _axis_taps(img.shape[1], w)
    rows = img[y0] * (1 - wy)[:, None, None] + img[y1] * wy[:, None, None]
    return rows[:, x0] * (1 - wx)[None, :, None] + rows[:, x1] * wx[None, :, None]


def fit_scale(image_hw: tuple[int, int], size: tuple[int, int]) -> float:
    """The one scale factor of `fit_pad` that fits an (H, W) image inside `size` (h, w)."""
    return min(size[1] / image_hw[1], size[0] / image_hw[0])


def content_size(image_hw: tuple[int, int], cfg: OSPConfig) -> tuple[int, int]:
    """(h, w) of the model input that holds an (H, W) image: all of `image_size`, except with
    `fit_pad`, whose padding right and bottom shows nothing of the scene."""
    if cfg.resize == "fit_pad":
        s = fit_scale(image_hw, cfg.image_size)
        return int(image_hw[0] * s), int(image_hw[1] * s)
    return int(cfg.image_size[0]), int(cfg.image_size[1])


def prepare_image(img: np.ndarray, k: np.ndarray, cfg: OSPConfig) -> tuple[np.ndarray, np.ndarray]:
    """One RGB image ((H, W, 3), uint8 or float32 in 0..255) and its intrinsics -> (3, h, w)
    float32 as the preset feeds it and the (3, 3) intrinsics for those pixels; `prepare_images`
    of one image, for callers that prepare their cameras' images in parallel."""
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype not in (np.uint8, np.float32):
        raise ValueError(f"expected (H, W, 3) uint8 (or float32 0..255) RGB, got {img.shape} {img.dtype}")
    h, w = cfg.image_size
    rh, rw = content_size(img.shape[:2], cfg)
    if cfg.resize == "fit_pad":
        sx = sy = fit_scale(img.shape[:2], (h, w))
    else:
        sx, sy = w / img.shape[1], h / img.shape[0]
    if cfg.resize_antialias:  # PIL resamples 8-bit images: a float image is clipped to 0..255 first
        u8 = img if img.dtype == np.uint8 else np.clip(np.rint(img), 0, 255).astype(np.uint8)
        small = resize_rgb(u8, (rh, rw)).astype(np.float32)
    else:
        small = resize_bilinear(img, (rh, rw))
    if cfg.image_bgr:
        small = small[..., ::-1]
    out = np.zeros((3, h, w), np.float32)  # the official pad: zeros after normalisation
    mean = np.asarray(cfg.image_mean, np.float32)
    inv_std = 1.0 / np.asarray(cfg.image_std, np.float32)
    out[:, :rh, :rw] = ((small - mean) * inv_std).transpose(2, 0, 1)
    return out, scale_intrinsics(np.asarray(k, np.float64), sx, sy).astype(np.float32)


def prepare_images(
    images: Sequence[np.ndarray], intrinsics: Sequence[np.ndarray], cfg: OSPConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB images (each (H_i, W_i, 3), uint8 or float32 in 0..255) and their intrinsics -> model input.

    Returns images (N, 3, h, w) float32 as the preset feeds them (channel order, mean/std,
    resize mode) and intrinsics (N, 3, 3) float32 for those (h, w) = cfg.image_size pixels.
    """
    if len(images) != len(intrinsics):
        raise ValueError(f"{len(images)} images but {len(intrinsics)} intrinsics")
    h, w = cfg.image_size
    out = np.empty((len(images), 3, h, w), np.float32)
    ks = np.empty((len(images), 3, 3), np.float32)
    for i, (img, k) in enumerate(zip(images, intrinsics, strict=True)):
        try:
            out[i], ks[i] = prepare_image(img, k, cfg)
        except ValueError as exc:
            raise ValueError(f"image {i}: {exc}") from None
    return torch.from_numpy(out), torch.from_numpy(ks)


def denormalize(images: torch.Tensor, cfg: OSPConfig) -> np.ndarray:
    """Model input (N, 3, h, w) back to RGB uint8 (N, h, w, 3), for pictures."""
    mean = torch.tensor(cfg.image_mean).view(1, 3, 1, 1)
    std = torch.tensor(cfg.image_std).view(1, 3, 1, 1)
    x = (images.cpu() * std + mean).clamp(0, 255).round().to(torch.uint8)
    if cfg.image_bgr:
        x = x.flip(1)
    return x.permute(0, 2, 3, 1).numpy()
