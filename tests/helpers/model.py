"""Model helpers for tests: random models whose outputs make assertions meaningful."""

from __future__ import annotations

import numpy as np
import torch

from osp_model.classes import FREE
from osp_model.config import OSPConfig
from osp_model.geometry import Cameras
from osp_model.model import OSP
from osp_model.preprocess import prepare_images

# A narrower, lower-resolution sibling of the `tiny` preset: many encodes stay cheap on two cores.
SMALL = OSPConfig(
    name="test_small",
    depth=18,
    num_levels=3,
    embed_dim=32,
    num_heads=2,
    num_points=2,
    ffn_dim=64,
    pos_feats=8,
    image_size=(64, 128),
    dropout=0.0,
    frozen_stages=-1,
)


def balance_free(model: OSP, rgb: list, intrinsics: list, cam2ego: np.ndarray, points: np.ndarray) -> OSP:
    """Shift the free logit of a random model so that about half of `points` come out free
    on these images: "free points are dropped" then checks something."""
    x, km = prepare_images(rgb, list(intrinsics), model.cfg)
    with torch.inference_mode():
        mem = model.encode(x[None], Cameras.from_numpy(km.numpy(), cam2ego, model.cfg.image_size))
        logits = model.decode(mem, torch.as_tensor(points)[None])[-1][0]
        margin = logits[:, :FREE].max(-1).values - logits[:, FREE]
        model.head.mlp[-1].bias[FREE] += margin.median()
    return model
