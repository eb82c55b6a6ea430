"""3D position encoder: normalise to the scene box, sine/cosine per axis, 2-layer MLP."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


def normalize_points(points: torch.Tensor, scene_range: Sequence[float]) -> torch.Tensor:
    """Map ego-frame points to [0, 1]^3 over the scene box (points outside go beyond 0..1)."""
    lo = points.new_tensor(scene_range[:3])
    hi = points.new_tensor(scene_range[3:])
    return (points - lo) / (hi - lo)


def sine_encoding(normalized: torch.Tensor, num_feats: int = 128, temperature: float = 10000.0) -> torch.Tensor:
    """Sine/cosine features of normalised coordinates, (..., 3) -> (..., 3 * num_feats).

    Per axis, the coordinate is scaled by 2*pi and divided by temperature^(2*(i//2)/num_feats);
    even features take the sine and odd ones the cosine of the same frequency. The axes are
    concatenated in the order (y, x, z), as in the official code, so that its query-embedding
    weights keep their meaning.
    """
    scaled = normalized * (2 * math.pi)
    i = torch.arange(num_feats, dtype=torch.float32, device=normalized.device)
    dim_t = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / num_feats)
    per_axis = scaled[..., :, None] / dim_t  # (..., 3, F)
    enc = torch.stack((per_axis[..., 0::2].sin(), per_axis[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((enc[..., 1, :], enc[..., 0, :], enc[..., 2, :]), dim=-1)


class PositionEncoder(nn.Module):
    """Points -> learnable query position embeddings (Linear-ReLU-Linear)."""

    def __init__(self, embed_dim: int, num_feats: int, scene_range: Sequence[float], temperature: float = 10000.0):
        super().__init__()
        self.num_feats = num_feats
        self.temperature = temperature
        self.scene_range = tuple(float(v) for v in scene_range)
        self.mlp = nn.Sequential(
            nn.Linear(3 * num_feats, embed_dim), nn.ReLU(inplace=True), nn.Linear(embed_dim, embed_dim)
        )
        # The fused path's constants, as `normalize_points` and `sine_encoding` make them (not
        # in the state dict: they follow from the config).
        i = torch.arange(num_feats, dtype=torch.float32)
        lo, hi = torch.tensor(self.scene_range[:3]), torch.tensor(self.scene_range[3:])
        self.register_buffer("dim_t", temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / num_feats),
                             persistent=False)  # fmt: skip
        self.register_buffer("box_lo", lo, persistent=False)
        self.register_buffer("box_size", hi - lo, persistent=False)
        self.attention: str | None = None  # the decoder's path: "fused" encodes in the extension

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        fused = self._fused(points.device) and points.dtype == torch.float32
        if fused and not torch.is_grad_enabled():  # inference: one call
            from .fused_attention import position_encoding

            flat = points.reshape(-1, 3)
            out = position_encoding(flat, self.box_lo, self.box_size, self.dim_t, self.mlp[0], self.mlp[2])
            if out is not None:
                return out.view(*points.shape[:-1], out.shape[-1])
        norm = normalize_points(points, self.scene_range)
        if fused and not (torch.is_grad_enabled() and points.requires_grad):
            from .fused_attention import sine_encoding as fused_sine_encoding

            return self.mlp(fused_sine_encoding(norm, self.dim_t))
        return self.mlp(sine_encoding(norm, self.num_feats, self.temperature))

    def _fused(self, device: torch.device) -> bool:
        from .deformable_attention import fused_on_cpu

        return fused_on_cpu(device, self.attention)
