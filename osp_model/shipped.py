"""The models shipped with osp: `tiny` presets trained on the synthetic world.

Two checkpoints: one for nuScenes' six cameras (camera embeddings by slot, as the official
model) and one for any rig (cameras embedded by their geometry, trained on random rigs).
`shipped_for` picks by the rig. They are for plumbing, demos and tests (neither has seen a
real road); docs/shipped_model.md has the commands and seeds that produced them and their scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .rig import CAMERA_NAMES

SHIPPED_NAME = "tiny_synthetic.pt"
ANYRIG_NAME = "tiny_synthetic_anyrig.pt"
# The image scale of the 1600x900 rig the shipped model was trained and scored at (384x216,
# fit_pad into its 384x224 input); the fixture drive and the bench's held-out data use it too.
SHIPPED_SCALE = 0.24


def default_checkpoint() -> Path:
    """Path of the shipped nuScenes-rig checkpoint inside the installed package."""
    return Path(__file__).resolve().parent / "checkpoints" / SHIPPED_NAME


def anyrig_checkpoint() -> Path:
    """Path of the shipped any-rig checkpoint (config camera_geometry, no slot embeddings)."""
    return Path(__file__).resolve().parent / "checkpoints" / ANYRIG_NAME


def shipped_for(cameras: Sequence[str] | None) -> Path:
    """The shipped model for a rig whose cameras are `cameras` (in order; None: nuScenes').

    nuScenes' six cameras in their order get the nuScenes model, whose slot embeddings are
    theirs and which scores best there; any other rig gets the any-rig model.
    """
    if cameras is None or tuple(str(c) for c in cameras) == CAMERA_NAMES:
        return default_checkpoint()
    return anyrig_checkpoint()
