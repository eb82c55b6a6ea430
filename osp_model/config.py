"""Model configuration: one dataclass and a small registry of named presets.

A preset is a complete, explicit description of a network; checkpoints store the
config they were trained with, so a checkpoint always rebuilds its own model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from .grid import SCENE_RANGE

INITS = ("osp", "official")
LR_SCHEDULES = ("iter", "epoch")
PADS = ("ignore", "official")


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
    # Modulated deformable convolution (DCNv2) in the 3x3 convs of these ResNet stages
    # (official: (False, False, True, True), i.e. C4 and C5).
    dcn_stages: tuple[bool, bool, bool, bool] = (False, False, False, False)
    # ReLU before the first extra FPN level's conv. mmdet's FPN (add_extra_convs="on_output",
    # relu_before_extra_convs=True) applies it only from the second extra level on: False.
    fpn_relu_first_extra: bool = True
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
    # Learned embeddings added to the image features before each attention's value_proj:
    # one per camera slot (the rig's camera order) and one per FPN level. The official model
    # has both and sizes its level table for 4 levels whatever num_levels is (num_level_embeds).
    num_cams: int = 6
    camera_embeds: bool = False
    # Instead of slots: an embedding of each camera's mounting and field of view
    # (osp_model/camera_geometry.py), for a model that runs on any rig.
    camera_geometry: bool = False
    level_embeds: bool = False
    num_level_embeds: int = 0  # rows of the level table; 0 = num_levels
    # Input images: (height, width) fed to the network, normalisation and channel order.
    image_size: tuple[int, int] = (736, 1280)
    image_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # in the channel order fed
    image_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    image_bgr: bool = False  # feed BGR (caffe-style weights such as FCOS3D's)
    # "stretch": resize to image_size (aspect may change); "fit_pad": one scale factor that
    # fits the image inside image_size, then zero padding right and bottom (official: 0.8 and
    # pad to a multiple of 32, 1600x900 -> 1280x720 -> 1280x736).
    resize: str = "stretch"
    resize_antialias: bool = True  # PIL's antialiased bilinear; False: mmcv/cv2 bilinear (official)
    # Extrinsics the loader builds cam2ego from: "sensor2ego" (calibrated_sensor) or
    # "sensor2lidar" (lidar2ego @ sensor2lidar: each camera at its own exposure, expressed in
    # the keyframe's ego frame, as the official infos' lidar2img).
    extrinsics: str = "sensor2ego"
    # Training.
    aux_loss_weight: float = 0.5  # weight of the intermediate layers' losses (official: 0)
    dice_weight: float = 1.0
    backbone_lr_mult: float = 0.1  # ResNet learning rate factor (official: 0.1, img_backbone)
    neck_lr_mult: float = 1.0  # FPN learning rate factor (official: 1, img_neck at the full rate)
    grid_mask_prob: float = 0.0  # GridMask on the training batch (official: 0.7)
    photometric_distortion: bool = False  # per-view brightness/contrast/HSV/channel jitter (official: on)
    # GridMask's stripes: "osp" (periodic over the image itself) or "official" (drawn on a canvas
    # 1.5x the image from a random start, then the centre cropped: a stripe may miss an edge).
    grid_mask_style: str = "osp"
    # Decoder and head initialisation: "osp" (zero sampling-offset and attention weights, PyTorch
    # defaults elsewhere) or "official" (TransformerOcc.init_weights: xavier on every weight of
    # two or more dimensions, see osp_model/init.py).
    init: str = "osp"
    # Cosine learning-rate steps: "iter" (every optimiser step) or "epoch" (mmcv's by_epoch=True:
    # constant within an epoch; the warm-up still counts iterations).
    lr_schedule: str = "iter"
    # A frame with fewer than K camera-visible voxels is padded with invisible ones: "ignore"
    # (random ones, labels ignored) or "official" (the first invisible voxels in grid order,
    # trained on their labels, as the official sample_pts).
    pad_invisible: str = "ignore"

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
        if len(self.dcn_stages) != 4:
            raise ValueError(f"dcn_stages has one flag per ResNet stage (4), got {self.dcn_stages}")
        if self.resize not in ("stretch", "fit_pad"):
            raise ValueError(f"resize must be 'stretch' or 'fit_pad', got {self.resize!r}")
        if self.extrinsics not in ("sensor2ego", "sensor2lidar"):
            raise ValueError(f"extrinsics must be 'sensor2ego' or 'sensor2lidar', got {self.extrinsics!r}")
        if self.num_cams < 1:
            raise ValueError(f"num_cams must be >= 1, got {self.num_cams}")
        if self.camera_embeds and self.camera_geometry:
            raise ValueError("camera_embeds (by slot) and camera_geometry (any rig) exclude each other: choose one")
        if self.num_level_embeds and self.num_level_embeds < self.num_levels:
            raise ValueError(f"num_level_embeds ({self.num_level_embeds}) < num_levels ({self.num_levels})")
        if not 0.0 <= self.grid_mask_prob <= 1.0:
            raise ValueError(f"grid_mask_prob must be in [0, 1], got {self.grid_mask_prob}")
        choices = (("init", INITS), ("lr_schedule", LR_SCHEDULES), ("pad_invisible", PADS), ("grid_mask_style", INITS))
        for key, allowed in choices:
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key} must be one of {allowed}, got {getattr(self, key)!r}")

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


def _official(name: str, fpn_stages: tuple[int, ...], num_levels: int, image_size: tuple[int, int]) -> OSPConfig:
    """The official hustvl/osp recipe (projects/configs/osp/*.py and the modules they build)."""
    return OSPConfig(
        name=name,
        depth=101,  # img_backbone: ResNet-101, caffe style, frozen stage 1, BN frozen and in eval
        fpn_stages=fpn_stages,  # img_backbone.out_indices
        num_levels=num_levels,  # img_neck.num_outs (_num_levels_)
        resnet_style="caffe",
        frozen_bn=True,
        frozen_stages=1,
        dcn_stages=(False, False, True, True),  # dcn=DCNv2, stage_with_dcn
        fpn_relu_first_extra=False,  # mmdet FPN, add_extra_convs="on_output"
        embed_dim=256,  # _dim_
        num_heads=8,
        num_points=8,  # OccMSDeformableAttention3D num_points
        num_layers=3,  # BEVFormerEncoder num_layers
        ffn_dim=512,  # _ffn_dim_
        dropout=0.1,  # ffn_dropout and the cross-attention's output dropout
        pos_feats=128,
        num_cams=6,
        camera_embeds=True,  # TransformerOcc cams_embeds (use_cams_embeds=True)
        level_embeds=True,  # TransformerOcc level_embeds
        num_level_embeds=4,  # its num_feature_levels default, whatever _num_levels_ is
        image_size=image_size,
        image_mean=(103.530, 116.280, 123.675),  # img_norm_cfg: BGR, std 1 (to_rgb=False)
        image_std=(1.0, 1.0, 1.0),
        image_bgr=True,
        resize="fit_pad",  # RandomScaleImageMultiViewImage + PadMultiViewImage(size_divisor=32)
        resize_antialias=False,  # mmcv.imresize: cv2 bilinear on float32 images
        extrinsics="sensor2lidar",  # lidar2img from the infos' sensor2lidar_*
        aux_loss_weight=0.0,  # the head's loss is on the last layer's output only
        dice_weight=1.0,
        backbone_lr_mult=0.1,  # paramwise_cfg custom_keys img_backbone lr_mult 0.1
        neck_lr_mult=1.0,
        grid_mask_prob=0.7,  # GridMask(use_h, use_w, ratio 0.5, mode 1, prob 0.7)
        photometric_distortion=True,  # PhotoMetricDistortionMultiViewImage
        grid_mask_style="official",  # GridMask: stripes on int(1.5 h) x int(1.5 w), centre crop
        init="official",  # TransformerOcc.init_weights (its attentions are not re-initialised)
        lr_schedule="epoch",  # lr_config CosineAnnealing under EpochBasedRunner (by_epoch=True)
        pad_invisible="official",  # bevformer_occ_head.sample_pts with use_mask=False
    )


PRESETS: dict[str, OSPConfig] = {
    # projects/configs/osp/osp.py: C4 + C5 into a 2-level FPN, 1600x900 scaled by 0.8 and
    # padded to 1280x736. The paper's 2-level row of its image-feature ablation: 38.67 mIoU.
    "official_r101": _official("official_r101", (2, 3), 2, (736, 1280)),
    # projects/configs/osp/osp_minibatch.py: C3..C5 into a 4-level FPN at the full 1600x900,
    # padded to 1600x928 (that config pads in training only; here test images are padded too).
    # The nearest official config to the paper's headline (4 levels, 39.41 mIoU), which the
    # ablation varied only in levels, so maybe at osp.py's 0.8 scale: that one is official_r101
    # with fpn_stages=(1, 2, 3), num_levels=4 (README: Which preset is which paper row).
    "official_r101_full": _official("official_r101_full", (1, 2, 3), 4, (928, 1600)),
    # Runs on two CPU cores: ResNet-18, a narrow decoder and small images (1600x900 scaled by
    # 0.24 to 384x216, padded to 384x224). Trained from scratch (no ImageNet weights reach these
    # machines), so its BatchNorm learns and no part is slowed down; otherwise the official
    # recipe (embeddings, sensor2lidar, GridMask, photometric distortion), except that the
    # intermediate layers' losses are kept (0.5): gated inference exits after them.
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
        num_cams=6,
        camera_embeds=True,
        level_embeds=True,
        image_size=(224, 384),
        resize="fit_pad",
        extrinsics="sensor2lidar",
        aux_loss_weight=0.5,
        backbone_lr_mult=1.0,
        neck_lr_mult=1.0,
        grid_mask_prob=0.7,
        photometric_distortion=True,
    ),
}

# Older names kept working: paper_r101 was the 4-level ResNet-101 before the official recipe.
ALIASES: dict[str, str] = {"paper_r101": "official_r101_full"}


def get_preset(name: str) -> OSPConfig:
    """Return a named preset; raises KeyError listing the known names."""
    try:
        return PRESETS[ALIASES.get(name, name)]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None


__all__ = ["ALIASES", "OSPConfig", "PRESETS", "SCENE_RANGE", "get_preset", "field"]
