"""Model configuration: one dataclass and a small registry of named presets.

A preset is a complete, explicit description of a network; checkpoints store the
config they were trained with, so a checkpoint always rebuilds its own model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

SCENE_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)  # Occ3D-nuScenes box, metres


@dataclass(frozen=True)
class OSPConfig:
    """Everything needed to build an OSP network and feed it images."""

    name: str = "custom"
    # Backbone: ResNet depth (18, 34, 50, 101) and which stages (0..3 = C2..C5) feed the FPN.
    depth: int = 18
    fpn_stages: tuple[int, ...] = (1, 2, 3)
    num_levels: int = 3  # FPN outputs; extra levels come from stride-2 convs on the last output
    resnet_style: str = "pytorch"  # "caffe": stride on the first 1x1 conv of a bottleneck
    frozen_bn: bool = True
    frozen_stages: int = 1  # stem + this many residual stages get no gradient (-1: none)
    # Decoder.
    embed_dim: int = 256
    num_heads: int = 8
    num_points: int = 8  # deformable sampling points per head and level
    num_layers: int = 3
    ffn_dim: int = 512
    dropout: float = 0.1
    pos_feats: int = 128  # sine/cosine features per axis
    pos_temperature: float = 10000.0
    gpca_points: int = 1  # M: oversampled group points per PoI (official code: 1)
    gpca_offset_init: float = -1.0  # bias of the offset layer, metres (official code: -1)
    gpca_shared: bool = True  # GPCA reuses the PCA layer's weights, as the official code
    use_gpca: bool = True
    num_classes: int = 18
    scene_range: tuple[float, ...] = SCENE_RANGE
    # Input images: (height, width) fed to the network, and normalisation.
    image_size: tuple[int, int] = (736, 1280)
    image_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # RGB, 0..255
    image_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    # Training.
    aux_loss_weight: float = 0.5  # weight of the intermediate layers' losses
    dice_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.depth not in (18, 34, 50, 101):
            raise ValueError(f"depth must be 18, 34, 50 or 101, got {self.depth}")
        if not self.fpn_stages or any(s not in (0, 1, 2, 3) for s in self.fpn_stages):
            raise ValueError(f"fpn_stages must be a non-empty subset of 0..3, got {self.fpn_stages}")
        if self.num_levels < len(self.fpn_stages):
            raise ValueError("num_levels must be >= len(fpn_stages)")
        if self.embed_dim % self.num_heads:
            raise ValueError("embed_dim must be divisible by num_heads")
        if self.image_size[0] % 32 or self.image_size[1] % 32:
            raise ValueError(f"image_size must be a multiple of 32, got {self.image_size}")
        if self.resnet_style not in ("pytorch", "caffe"):
            raise ValueError("resnet_style must be 'pytorch' or 'caffe'")
        if len(self.scene_range) != 6:
            raise ValueError("scene_range is [xmin, ymin, zmin, xmax, ymax, zmax]")

    @property
    def pos_dim(self) -> int:
        return 3 * self.pos_feats

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of python scalars, lists and strings (safe for weights_only loading)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OSPConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)

    def replace(self, **changes: Any) -> OSPConfig:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, OSPConfig] = {
    # The paper's network: ResNet-101, 4 FPN levels, d=256, 3 layers, 8 points, 8 heads.
    # Caffe-style ResNet and BGR-mean normalisation match the FCOS3D weights it starts from.
    "paper_r101": OSPConfig(
        name="paper_r101",
        depth=101,
        fpn_stages=(1, 2, 3),
        num_levels=4,
        resnet_style="caffe",
        embed_dim=256,
        num_heads=8,
        num_points=8,
        num_layers=3,
        ffn_dim=512,
        pos_feats=128,
        image_size=(736, 1280),
    ),
    # Runs on two CPU cores: ResNet-18, a narrow decoder and small images. Trained from
    # scratch (no ImageNet weights reach these machines), so its BatchNorm learns.
    "tiny": OSPConfig(
        name="tiny",
        depth=18,
        fpn_stages=(1, 2, 3),
        num_levels=3,
        frozen_bn=False,
        frozen_stages=-1,
        embed_dim=64,
        num_heads=4,
        num_points=4,
        num_layers=3,
        ffn_dim=128,
        dropout=0.0,
        pos_feats=32,
        image_size=(160, 288),
    ),
}


def get_preset(name: str) -> OSPConfig:
    """Return a named preset; raises KeyError listing the known names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None


__all__ = ["OSPConfig", "PRESETS", "SCENE_RANGE", "get_preset", "field"]
