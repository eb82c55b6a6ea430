"""Training augmentations of the official recipe: GridMask and multi-view photometric distortion.

- `grid_mask` (BEVFormer's GridMask with use_h, use_w, ratio 0.5, mode 1, no rotation, prob
  0.7): on the normalised batch, one mask for all its images. Stripes of width l = d * ratio
  every d pixels (random d in [2, H), random phase) are kept along both axes; the (d - l)
  square blocks between them are zeroed, about a quarter of the image. The official draws
  them on a 1.5x canvas and crops its centre (`style="official"`).
- `photometric_distortion` (PhotoMetricDistortionMultiViewImage): per view, each step with
  probability 1/2: brightness +-32, contrast x[0.5, 1.5] (before or after the colour steps),
  saturation x[0.5, 1.5], hue +-18 degrees, a random channel permutation. On float images in
  0..255 and, as the official pipeline, without clipping between steps.
"""

from __future__ import annotations

import numpy as np
import torch


def grid_mask(
    images: torch.Tensor, rng: np.random.Generator, prob: float = 0.7, ratio: float = 0.5, style: str = "osp"
) -> torch.Tensor:
    """(..., H, W) normalised images, the same block mask on all of them with probability `prob`.

    `style="osp"`: stripes every d pixels over the image from a random phase. `"official"`:
    the stripes start at a random offset on a canvas of int(1.5 H) x int(1.5 W), as many as
    fit whole periods of it, and the image takes the canvas's centre, so an edge band may
    have no stripe (and be zeroed where no crossing stripe keeps it).
    """
    if style not in ("osp", "official"):
        raise ValueError(f"grid mask style must be 'osp' or 'official', got {style!r}")
    if prob <= 0.0 or rng.random() >= prob:
        return images
    h, w = images.shape[-2:]
    d = int(rng.integers(2, max(3, h)))
    keep = min(max(int(d * ratio + 0.5), 1), d - 1)
    if style == "official":
        rows, cols = (
            _canvas_stripes(h, d, keep, int(rng.integers(d))),
            _canvas_stripes(w, d, keep, int(rng.integers(d))),
        )
    else:
        rows = (np.arange(h) + rng.integers(d)) % d < keep
        cols = (np.arange(w) + rng.integers(d)) % d < keep
    mask = torch.from_numpy(rows[:, None] | cols[None, :]).to(images)
    return images * mask


def _canvas_stripes(n: int, d: int, keep: int, start: int) -> np.ndarray:
    """The kept lines of one axis of the official GridMask: stripes [start + d i, + keep) for
    i < canvas // d on a canvas of int(1.5 n), cut to its centre n."""
    canvas = int(1.5 * n)
    r = np.arange(canvas) - start
    on = (r >= 0) & (r // d < canvas // d) & (r % d < keep)
    lo = (canvas - n) // 2
    return on[lo : lo + n]


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) float RGB -> HSV: hue in degrees [0, 360), saturation (max - min) / max, value max."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    v = rgb.max(-1)
    span = v - rgb.min(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(v != 0, span / v, 0.0)
        safe = np.where(span != 0, span, 1.0)
        h = np.where(v == r, (g - b) / safe, np.where(v == g, 2.0 + (b - r) / safe, 4.0 + (r - g) / safe))
    h = np.where(span != 0, (60.0 * h) % 360.0, 0.0)
    return np.stack([h, s, v], -1).astype(np.float32)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """Inverse of `rgb_to_hsv` (saturation above 1 extrapolates, as a float pipeline does)."""
    h, s, v = hsv[..., 0] % 360.0, hsv[..., 1], hsv[..., 2]
    c = v * s
    hp = h / 60.0
    x = c * (1 - np.abs(hp % 2 - 1))
    z = np.zeros_like(c)
    sector = np.floor(hp).astype(np.int64) % 6
    table = [(c, x, z), (x, c, z), (z, c, x), (z, x, c), (x, z, c), (c, z, x)]
    out = np.zeros(hsv.shape, np.float32)
    for k, (a, b, cc) in enumerate(table):
        sel = sector == k
        out[..., 0][sel], out[..., 1][sel], out[..., 2][sel] = a[sel], b[sel], cc[sel]
    return out + (v - c)[..., None]


def photometric_distortion(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One view (H, W, 3) RGB in 0..255 -> float32, the official photometric distortion."""
    img = np.asarray(image, np.float32)
    if rng.integers(2):
        img = img + np.float32(rng.uniform(-32.0, 32.0))
    contrast_first = bool(rng.integers(2))
    if contrast_first and rng.integers(2):
        img = img * np.float32(rng.uniform(0.5, 1.5))
    hsv = rgb_to_hsv(img)
    if rng.integers(2):
        hsv[..., 1] *= np.float32(rng.uniform(0.5, 1.5))
    if rng.integers(2):
        hsv[..., 0] = (hsv[..., 0] + np.float32(rng.uniform(-18.0, 18.0))) % 360.0
    img = hsv_to_rgb(hsv)
    if not contrast_first and rng.integers(2):
        img = img * np.float32(rng.uniform(0.5, 1.5))
    if rng.integers(2):
        img = img[..., rng.permutation(3)]
    return np.ascontiguousarray(img, np.float32)
