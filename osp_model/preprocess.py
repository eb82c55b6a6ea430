"""Image preprocessing as the model wants it: resize to the preset's input, normalise.

One function for every path into the model (data loader, node, replay, demo), so that a
frame gives the same tensor whichever way it arrived.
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


def prepare_images(
    images: Sequence[np.ndarray], intrinsics: Sequence[np.ndarray], cfg: OSPConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB uint8 images (each (H_i, W_i, 3)) and their intrinsics -> model input.

    Returns images (N, 3, h, w) float32 normalised with the preset's mean/std, and
    intrinsics (N, 3, 3) float32 scaled to (h, w) = cfg.image_size.
    """
    if len(images) != len(intrinsics):
        raise ValueError(f"{len(images)} images but {len(intrinsics)} intrinsics")
    h, w = cfg.image_size
    mean = np.asarray(cfg.image_mean, np.float32)
    inv_std = 1.0 / np.asarray(cfg.image_std, np.float32)
    out = np.empty((len(images), 3, h, w), np.float32)
    ks = np.empty((len(images), 3, 3), np.float32)
    for i, (img, k) in enumerate(zip(images, intrinsics, strict=False)):
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"image {i}: expected (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        small = resize_rgb(img, (h, w))
        out[i] = ((small.astype(np.float32) - mean) * inv_std).transpose(2, 0, 1)
        ks[i] = scale_intrinsics(np.asarray(k, np.float64), w / img.shape[1], h / img.shape[0])
    return torch.from_numpy(out), torch.from_numpy(ks)


def denormalize(images: torch.Tensor, cfg: OSPConfig) -> np.ndarray:
    """Model input (N, 3, h, w) back to RGB uint8 (N, h, w, 3), for pictures."""
    mean = torch.tensor(cfg.image_mean).view(1, 3, 1, 1)
    std = torch.tensor(cfg.image_std).view(1, 3, 1, 1)
    x = (images.cpu() * std + mean).clamp(0, 255).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).numpy()
