"""The point predictor: an MLP from query features to the 18 Occ3D class logits."""

from __future__ import annotations

import torch
from torch import nn


class PointHead(nn.Module):
    """Linear-LN-ReLU-Linear-LN-ReLU-Linear, as the official `point_predicter`."""

    def __init__(self, embed_dim: int, num_classes: int = 18):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, embed_dim),
            nn.LayerNorm(embed_dim),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dim, embed_dim),
            nn.LayerNorm(embed_dim),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dim, num_classes),
        )
        self.attention: str | None = None  # the decoder's path: on "fused", inference runs in the extension

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        from .deformable_attention import fused_on_cpu

        if not torch.is_grad_enabled() and query.dim() == 2 and fused_on_cpu(query.device, self.attention):
            from .fused_attention import point_head

            out = point_head(query, self.mlp)
            if out is not None:
                return out
        return self.mlp(query)
