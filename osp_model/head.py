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
        out = self._fused(query, softmax=False)
        return self.mlp(query) if out is None else out

    def probabilities(self, query: torch.Tensor) -> torch.Tensor:
        """The classes' softmax of `forward(query)` (inference on the fused path: one call)."""
        out = self._fused(query, softmax=True)
        return self.mlp(query).softmax(-1) if out is None else out

    def _fused(self, query: torch.Tensor, softmax: bool) -> torch.Tensor | None:
        from .deformable_attention import fused_on_cpu

        if torch.is_grad_enabled() or query.dim() != 2 or not fused_on_cpu(query.device, self.attention):
            return None
        from .fused_attention import point_head

        return point_head(query, self.mlp, softmax)
