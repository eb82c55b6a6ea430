"""Multi-scale deformable attention sampling: the reference formulation and the hit-pair path.

Both compute, for each query q and head h,
    out[q, h] = sum_l sum_p A[q, h, l, p] * bilinear(V_l[h], loc[q, h, l, p])
with bilinear sampling at normalised locations in [0, 1] (x right, y down), zero padding
outside the map and align_corners=False (a location 0 is the left edge of pixel 0).

- `ms_deform_attn` is the standard formulation: every query against one value map set.
- `ms_deform_attn_hits` is what the model ran first: the value maps of all cameras stay
  separate and only the (point, camera) pairs where the point projects into that camera
  are sampled, never the full points x cameras product.
- `ms_deform_attn_fused` (osp_model/fused_attention.py, a compiled extension) samples the
  same pairs in one pass without materialising the per-pair samples.

Which one the decoder runs is `attention_path`: OSP_ATTENTION=reference|hits|fused (or a
module's own setting), by default fused where the extension is built, else hits.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from . import fused_attention
from .fused_attention import hits_attention as ms_deform_attn_fused

__all__ = [
    "ATTENTION_PATHS",
    "attention_path",
    "fused_available",
    "fused_status",
    "ms_deform_attn",
    "ms_deform_attn_fused",
    "ms_deform_attn_hits",
    "ms_deform_attn_pairs",
    "pack_values",
    "softmax_last",
    "split_levels",
    "unpack_values",
]

ATTENTION_PATHS = ("reference", "hits", "fused")
ATTENTION_ENV = "OSP_ATTENTION"


def fused_available(device: torch.device | str = "cpu") -> bool:
    """Whether the fused path runs on `device` here (CPU: the built extension is loaded)."""
    dev = torch.device(device)
    if dev.type == "cpu":
        return fused_attention.load()
    if dev.type == "cuda":
        from . import fused_attention_cuda

        return fused_attention_cuda.available()
    return False


def attention_path(device: torch.device | str = "cpu", requested: str | None = None) -> str:
    """The attention path to run: `requested`, else OSP_ATTENTION, else the fastest available.

    "auto" (or nothing) means fused where `fused_available`, else hits. Asking for fused
    where it is not available is an error that says why, never a silent fallback.
    """
    name = (requested or os.environ.get(ATTENTION_ENV) or "auto").strip().lower()
    if name == "auto":
        return "fused" if fused_available(device) else "hits"
    if name not in ATTENTION_PATHS:
        raise ValueError(f"attention path must be one of {ATTENTION_PATHS} or 'auto', got {name!r}")
    if name == "fused" and not fused_available(device):
        raise RuntimeError(f"attention path 'fused' is not available on {device}: {fused_status(device)}")
    return name


def fused_on_cpu(device: torch.device | str, requested: str | None = None) -> bool:
    """True where a module's inference may use the CPU extension's ops: a CPU device whose
    attention path (`attention_path(device, requested)`) is fused."""
    return torch.device(device).type == "cpu" and attention_path(device, requested) == "fused"


def fused_status(device: torch.device | str = "cpu") -> str:
    """Why the fused path is or is not available on `device`, in one line."""
    dev = torch.device(device)
    if dev.type == "cuda":
        from . import fused_attention_cuda

        return fused_attention_cuda.status()
    return fused_attention.status()


def pack_values(levels: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-level value maps (C, H, D, h, w) -> (C, S, H, D), the fused path's layout:
    the levels' keys concatenated, channels innermost so that a tap reads them in a row."""
    return torch.cat([v.flatten(3).permute(0, 3, 1, 2) for v in levels], dim=1).contiguous()


def unpack_values(packed: torch.Tensor, level_shapes: Sequence[Sequence[int]]) -> list[torch.Tensor]:
    """The inverse of `pack_values`: (C, S, H, D) -> per level (C, H, D, h, w) (views)."""
    return split_levels(packed, level_shapes)


def softmax_last(x: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dimension, the same values as `x.softmax(-1)`.

    The attention weights' last dimension is short (levels x points, 12 in `tiny`), where
    this CPU build's fused softmax is ~6x slower than exp and a sum; without autograd the
    two run in place.
    """
    e = x - x.amax(-1, keepdim=True)
    if torch.is_grad_enabled() and x.requires_grad:
        e = e.exp()
        return e / e.sum(-1, keepdim=True)
    e = e.exp_()
    return e.div_(e.sum(-1, keepdim=True))


def split_levels(value: torch.Tensor, spatial_shapes: Sequence[Sequence[int]]) -> list[torch.Tensor]:
    """(B, S, H, D) flattened multi-level values -> per level (B, H, D, h, w)."""
    b, s, nh, d = value.shape
    sizes = [int(h) * int(w) for h, w in spatial_shapes]
    if sum(sizes) != s:
        raise ValueError(f"value has {s} keys but spatial shapes give {sum(sizes)}")
    out = []
    for v, (h, w) in zip(value.split(sizes, dim=1), spatial_shapes, strict=False):
        out.append(v.permute(0, 2, 3, 1).reshape(b, nh, d, int(h), int(w)))
    return out


def ms_deform_attn(
    value: torch.Tensor,
    spatial_shapes: Sequence[Sequence[int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Reference multi-scale deformable attention.

    value (B, S, H, D); spatial_shapes (L, 2) as (h, w); sampling_locations
    (B, Q, H, L, P, 2) in [0, 1]; attention_weights (B, Q, H, L, P). Returns (B, Q, H*D).
    """
    b, _, nh, d = value.shape
    _, q, _, nl, npnt, _ = sampling_locations.shape
    grids = 2 * sampling_locations - 1
    sampled = []
    for lvl, v in enumerate(split_levels(value, spatial_shapes)):
        g = grids[:, :, :, lvl].permute(0, 2, 1, 3, 4).reshape(b * nh, q, npnt, 2)
        s = F.grid_sample(
            v.reshape(b * nh, d, *v.shape[-2:]), g, mode="bilinear", padding_mode="zeros", align_corners=False
        )
        sampled.append(s)  # (B*H, D, Q, P)
    sampled = torch.stack(sampled, dim=-2).flatten(-2)  # (B*H, D, Q, L*P)
    w = attention_weights.permute(0, 2, 1, 3, 4).reshape(b * nh, 1, q, nl * npnt)
    out = (sampled * w).sum(-1)  # (B*H, D, Q)
    return out.reshape(b, nh * d, q).transpose(1, 2)


def ms_deform_attn_hits(
    values: Sequence[torch.Tensor],
    pair_camera: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    grid_coords: bool = False,
) -> torch.Tensor:
    """Deformable attention for (point, camera) hit pairs only.

    values: per level (C, H, D, h, w), the value maps of all C cameras of a batch;
    pair_camera (K,) camera index of each pair, sorted ascending; sampling_locations
    (K, H, L, P, 2) in [0, 1] on that camera's maps; attention_weights (K, H, L, P).
    Returns (K, H*D), one row per pair, equal to `ms_deform_attn` for that pair.
    With `grid_coords` the locations are already grid_sample's 2 * loc - 1 (the decoder
    folds that map into its offsets, which saves a pass over every pair).
    """
    k, nh, nl, npnt, _ = sampling_locations.shape
    num_cams, _, d = values[0].shape[:3]
    if k == 0:
        return sampling_locations.new_zeros(0, nh * d)
    if pair_camera.numel() > 1 and bool((pair_camera[1:] < pair_camera[:-1]).any()):
        raise ValueError("pair_camera must be sorted")
    counts = torch.bincount(pair_camera, minlength=num_cams).tolist()
    grids = (sampling_locations if grid_coords else 2 * sampling_locations - 1).split(counts, dim=0)
    weights = attention_weights.split(counts, dim=0)
    in_place = not (
        torch.is_grad_enabled()
        and (attention_weights.requires_grad or values[0].requires_grad or sampling_locations.requires_grad)
    )
    outs = []
    for cam, kc in enumerate(counts):
        if kc == 0:
            continue
        # Points along the output height and pairs along its width: grid_sample then gives
        # (H, D, P, Kc), and the weighted sum over P runs over contiguous rows of pairs.
        g_all = grids[cam].permute(1, 2, 3, 0, 4)  # (H, L, P, Kc, 2)
        w_all = weights[cam].permute(1, 2, 3, 0)[:, None]  # (H, 1, L, P, Kc)
        acc = None
        for lvl in range(nl):
            s = F.grid_sample(
                values[lvl][cam], g_all[:, lvl], mode="bilinear", padding_mode="zeros", align_corners=False
            )
            s = (s.mul_(w_all[:, :, lvl]) if in_place else s * w_all[:, :, lvl]).sum(2)  # (H, D, Kc)
            acc = s if acc is None else acc + s
        outs.append(acc.permute(2, 0, 1).reshape(kc, nh * d))
    return torch.cat(outs, dim=0)


def ms_deform_attn_pairs(
    values: Sequence[torch.Tensor],
    pair_camera: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """The plain formulation on hit pairs: `ms_deform_attn` once per camera on its pairs.

    Arguments as `ms_deform_attn_hits` (locations in [0, 1]); the baseline the fused path is
    measured and checked against. Returns (K, H*D).
    """
    k, nh = sampling_locations.shape[:2]
    shapes = [tuple(v.shape[-2:]) for v in values]
    if k == 0:
        return sampling_locations.new_zeros(0, nh * values[0].shape[2])
    if pair_camera.numel() > 1 and bool((pair_camera[1:] < pair_camera[:-1]).any()):
        raise ValueError("pair_camera must be sorted")
    packed = pack_values(values)
    counts = torch.bincount(pair_camera, minlength=packed.shape[0]).tolist()
    locs = sampling_locations.split(counts, dim=0)
    weights = attention_weights.split(counts, dim=0)
    outs = [
        ms_deform_attn(packed[cam : cam + 1], shapes, locs[cam][None], weights[cam][None])[0]
        for cam, kc in enumerate(counts)
        if kc
    ]
    return torch.cat(outs, dim=0)
