"""`osp train --init-from`: the official `load_from`, a non-strict load of an mmdet checkpoint.

mmcv's `load_checkpoint(strict=False)` copies every tensor whose name and shape match the
model, warns about the rest and goes on. The official run starts that way from FCOS3D
(`r101_dcn_fcos3d_pretrain.pth`): its `img_backbone.*` fits the ResNet-101-DCN, and of its
`img_neck.*` (an FPN from C3 with five outputs) the tensors whose shapes agree are copied, the
other ones (the lateral convs of `osp.py`'s C4 + C5 FPN) keep their initialisation. Here the
names go through the official key map (`checkpoint.official_to_ours`), so a hustvl/osp or
BEVFormer checkpoint loads the same way, and the report says what was copied and what not.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from .checkpoint import CheckpointError, official_to_ours, read_state_dict

_PARTS = (("backbone.resnet.", "img_backbone"), ("backbone.fpn.", "img_neck"), ("decoder.", "decoder"),
          ("head.", "head"))  # fmt: skip


@dataclass
class LoadReport:
    """What a non-strict load did: our keys copied, file keys of other shapes or of no tensor of
    ours, and our keys the file left at their initialisation."""

    copied: list[str] = field(default_factory=list)
    misshapen: list[str] = field(default_factory=list)  # "file key (its shape) vs (ours)"
    unmatched: list[str] = field(default_factory=list)  # file keys that map onto nothing of ours
    untouched: list[str] = field(default_factory=list)

    def copied_by_part(self) -> dict[str, int]:
        counts = {name: 0 for _, name in _PARTS}
        for k in self.copied:
            part = next((n for p, n in _PARTS if k.startswith(p)), "other")
            counts[part] = counts.get(part, 0) + 1
        return {k: v for k, v in counts.items() if v}

    def summary(self) -> str:
        parts = ", ".join(f"{n} {name}" for name, n in self.copied_by_part().items()) or "nothing"
        lines = [f"copied {len(self.copied)} tensors ({parts})"]
        if self.misshapen:
            lines.append(f"kept {len(self.misshapen)} of other shapes at their init: {_some(self.misshapen)}")
        if self.unmatched:
            lines.append(f"ignored {len(self.unmatched)} keys that fit nothing here: {_some(self.unmatched)}")
        lines.append(f"{len(self.untouched)} of the model's tensors not in the file keep their initialisation")
        return "; ".join(lines)


def _some(keys: list[str], n: int = 4) -> str:
    return ", ".join(keys[:n]) + (f" ... ({len(keys) - n} more)" if len(keys) > n else "")


def load_from(model: torch.nn.Module, state: Mapping[str, torch.Tensor]) -> LoadReport:
    """Copy every tensor of an mmdet-style state dict whose mapped name and shape fit `model`."""
    own = model.state_dict()
    report = LoadReport()
    chosen: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        ours = official_to_ours(key)
        if ours is None or ours not in own or not isinstance(value, torch.Tensor):
            report.unmatched.append(key)
        elif tuple(value.shape) != tuple(own[ours].shape):
            report.misshapen.append(f"{key} {tuple(value.shape)} vs {tuple(own[ours].shape)}")
        else:
            chosen[ours] = value
    if not chosen:
        raise CheckpointError(
            "the file has no tensor this model takes (expected mmdet keys such as img_backbone.*, img_neck.*; "
            "for an osp checkpoint use --init)"
        )
    model.load_state_dict(chosen, strict=False)
    report.copied = sorted(chosen)
    report.untouched = sorted(k for k in own if k not in chosen)
    return report


def load_from_file(model: torch.nn.Module, path: str | os.PathLike) -> LoadReport:
    """`load_from` of a file (weights_only=True; an mmcv checkpoint's `state_dict` entry)."""
    return load_from(model, read_state_dict(path))
