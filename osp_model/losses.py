"""Class-weighted cross-entropy plus multi-class dice, summed (the paper's loss)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .classes import IGNORE_INDEX, NUSCENES_CLASS_FREQUENCIES


def class_weights(frequencies: Sequence[float] | np.ndarray = NUSCENES_CLASS_FREQUENCIES) -> torch.Tensor:
    """w_c = 1 / log(freq_c + 0.001): rarer classes weigh more (freq are voxel counts)."""
    f = np.asarray(frequencies, dtype=np.float64)
    if np.any(f + 0.001 <= 1.0):
        raise ValueError("class frequencies are voxel counts and must be > 1 for 1/log(f) weights")
    return torch.as_tensor(1.0 / np.log(f + 0.001), dtype=torch.float32)


def weighted_ce(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Cross-entropy averaged with class weights over non-ignored points (labels 255 ignored)."""
    if not bool((labels != IGNORE_INDEX).any()):
        return logits.sum() * 0.0  # keeps the graph, as a batch of padding has no loss
    w = None if weights is None else weights.to(logits)
    return F.cross_entropy(logits, labels, weight=w, ignore_index=IGNORE_INDEX)


def dice_loss(logits: torch.Tensor, labels: torch.Tensor, squared: bool = False, eps: float = 1e-8) -> torch.Tensor:
    """1 - mean over classes of 2 sum(p g) / (sum p + sum g), ignored points dropped.

    `squared=True` uses sum p^2 + sum g^2 in the denominator, as the paper writes it; the
    official code uses the plain sums (the default here).
    """
    keep = labels != IGNORE_INDEX
    probs = logits[keep].softmax(-1)
    onehot = F.one_hot(labels[keep], logits.shape[-1]).to(probs)
    inter = (probs * onehot).sum(0)
    denom = (probs.square().sum(0) + onehot.sum(0)) if squared else (probs.sum(0) + onehot.sum(0))
    return 1.0 - (2.0 * inter / (denom + eps)).mean()


def occupancy_loss(
    logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None, dice_weight: float = 1.0
) -> torch.Tensor:
    """L = L_ce + dice_weight * L_dice for logits (P, C) and labels (P,)."""
    logits = logits.reshape(-1, logits.shape[-1])
    labels = labels.reshape(-1)
    loss = weighted_ce(logits, labels, weights)
    if dice_weight and bool((labels != IGNORE_INDEX).any()):
        loss = loss + dice_weight * dice_loss(logits, labels)
    return loss
