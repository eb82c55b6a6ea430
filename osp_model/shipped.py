"""The model shipped with osp: a `tiny` preset trained on the synthetic world.

It is for plumbing, demos and tests (it has never seen a real road); see the README for
the command and seed that produced it and its scores.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_NAME = "tiny_synthetic.pt"
# The image scale of the 1600x900 rig the shipped model was trained and scored at (384x216,
# fit_pad into its 384x224 input); the fixture drive and the bench's held-out data use it too.
SHIPPED_SCALE = 0.24


def default_checkpoint() -> Path:
    """Path of the shipped checkpoint inside the installed package."""
    return Path(__file__).resolve().parent / "checkpoints" / SHIPPED_NAME
