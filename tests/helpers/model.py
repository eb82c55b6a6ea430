"""Model helpers for tests: random models whose outputs make assertions meaningful."""

from __future__ import annotations

import numpy as np
import torch

from osp_model.classes import FREE
from osp_model.geometry import Cameras
from osp_model.model import OSP
from osp_model.preprocess import prepare_images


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
