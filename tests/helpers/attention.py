"""Deformable-attention cases shared by the fused-attention tests (CPU and CUDA): random
value maps and hit pairs, the per-pair reference, a tiny model with non-trivial attention."""

from __future__ import annotations

import torch

from osp_model.config import get_preset
from osp_model.deformable_attention import ms_deform_attn
from osp_model.model import OSP


def pairs(num_cams=3, q=6, nh=2, d=3, shapes=((5, 7), (3, 4)), npnt=2, dtype=torch.float64, seed=0):
    """Value maps, pairs sorted by camera, per-row raw offsets (level pixels) and weights."""
    g = torch.Generator().manual_seed(seed)
    nl = len(shapes)
    value = torch.randn(num_cams, sum(h * w for h, w in shapes), nh, d, generator=g, dtype=dtype)
    cam = torch.tensor([0, 0, 1, 2, 2, 2])[: max(q, 6)]
    point = torch.tensor([0, 3, 1, 1, 2, 5])
    uv = torch.rand(len(cam), 2, generator=g, dtype=dtype)
    # Offsets of a few pixels: some samples land outside the maps (zero padding).
    offsets = torch.randn(q, nh * nl * npnt * 2, generator=g, dtype=dtype) * 2.5
    weights = torch.rand(q, nh, nl * npnt, generator=g, dtype=dtype).softmax(-1).reshape(q, -1)
    return value, shapes, cam, point, uv, offsets, weights


def reference(value, shapes, cam, point, uv, offsets, weights):
    """`ms_deform_attn` for each pair alone: locations = uv + offsets / level size."""
    nh = value.shape[2]
    nl = len(shapes)
    size = value.new_tensor([[w, h] for h, w in shapes])
    off = offsets[point].view(len(cam), nh, nl, -1, 2) / size[None, None, :, None, :]
    locs = uv[:, None, None, None, :] + off
    w = weights[point].view(len(cam), nh, nl, -1)
    rows = [
        ms_deform_attn(value[c][None], shapes, locs[k][None, None], w[k][None, None])[0, 0] for k, c in enumerate(cam)
    ]
    return torch.stack(rows)


def perturbed_tiny(seed: int = 0) -> OSP:
    """The tiny preset with non-trivial attention (its initial weights are zero)."""
    torch.manual_seed(seed)
    model = OSP(get_preset("tiny")).eval()
    with torch.no_grad():
        for layer in model.decoder.layers:
            layer.attn.sampling_offsets.weight.normal_(0, 0.3)
            layer.attn.attention_weights.weight.normal_(0, 0.3)
    return model
