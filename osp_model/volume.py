"""A small volume baseline and the OSP plugin that refines its low-confidence voxels.

The baseline is the dense counterpart of OSP: every voxel centre of a (coarser) grid is
projected into the image features of the cameras it hits, features are averaged over
hits, and a 3D conv head predicts the classes, upsampled to the full grid. It exists so
the plugin (paper Sec. 5.2, Fig. 3) has a real volume model to refine.

`refine_volume` re-infers the voxels the volume model is least sure of with OSP and fuses
the two by a weighted sum of class probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import ImageBackbone
from .config import OSPConfig
from .geometry import Cameras, project_points
from .pois import grid_centers, grid_shape, select_low_confidence


class VolumeBaseline(nn.Module):
    """Voxel features by projection + 3D conv head; output (B, X, Y, Z, C) logits."""

    def __init__(self, cfg: OSPConfig, coarse: int = 2, hidden: int = 32, voxel_size: float = 0.4):
        super().__init__()
        self.cfg = cfg
        self.coarse = coarse
        self.voxel_size = voxel_size
        self.backbone = ImageBackbone(
            cfg.depth, cfg.fpn_stages, cfg.num_levels, cfg.embed_dim, cfg.frozen_bn, cfg.frozen_stages, cfg.resnet_style
        )
        self.head = nn.Sequential(
            nn.Conv3d(cfg.embed_dim, hidden, 3, padding=1),
            nn.BatchNorm3d(hidden),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, hidden, 3, padding=1),
            nn.BatchNorm3d(hidden),
            nn.ReLU(inplace=True),
            nn.Conv3d(hidden, cfg.num_classes, 1),
        )
        centres = grid_centers(cfg.scene_range, voxel_size * coarse)
        self.coarse_shape = grid_shape(cfg.scene_range, voxel_size * coarse)
        self.full_shape = grid_shape(cfg.scene_range, voxel_size)
        self.register_buffer("centres", torch.as_tensor(centres), persistent=False)

    def voxel_features(self, level: torch.Tensor, cameras: Cameras) -> torch.Tensor:
        """Average the stride-8 features of the hit cameras at every coarse voxel centre."""
        b, n = cameras.batch, cameras.num_cams
        h, w = cameras.image_size
        feats = []
        for i in range(b):
            proj = project_points(self.centres, cameras.intrinsics[i], cameras.cam2ego[i], (h, w))
            grid = (proj.uv / proj.uv.new_tensor([w, h])) * 2 - 1  # (N, V, 2)
            s = F.grid_sample(level[i * n : (i + 1) * n], grid[:, None], align_corners=False)[:, :, 0]  # (N, E, V)
            hit = proj.hit.to(s.dtype)[:, None]
            feats.append((s * hit).sum(0) / hit.sum(0).clamp(min=1))
        v = torch.stack(feats)  # (B, E, V)
        return v.view(b, -1, *self.coarse_shape)

    def forward(self, images: torch.Tensor, cameras: Cameras) -> torch.Tensor:
        levels = self.backbone(images.flatten(0, 1))
        logits = self.head(self.voxel_features(levels[0], cameras))  # (B, C, x, y, z)
        logits = F.interpolate(logits, size=self.full_shape, mode="trilinear", align_corners=False)
        return logits.permute(0, 2, 3, 4, 1)


@dataclass
class Refinement:
    """Fused result on the full grid: labels (X,Y,Z), probs (X,Y,Z,C), refined flat indices."""

    labels: np.ndarray
    probs: np.ndarray
    refined: np.ndarray


def refine_volume(
    volume_logits: np.ndarray | torch.Tensor,
    osp_infer,
    threshold: float | None = 0.9,
    fraction: float | None = None,
    volume_weight: float = 0.5,
    scene_range=None,
    voxel_size: float = 0.4,
    candidates: np.ndarray | None = None,
) -> Refinement:
    """Refine a volume model's low-confidence voxels with OSP.

    volume_logits (X, Y, Z, C) of one frame; `osp_infer(points (P,3) float32) -> probs (P, C)`
    runs OSP at points (e.g. a closure over `OSP.predict(..., return_probs=True)`). Voxels
    with max softmax < threshold (and/or the `fraction` least confident) are re-inferred;
    `candidates` (flat indices, e.g. a refine region) restricts the choice. Fusion is
    p = volume_weight * p_volume + (1 - volume_weight) * p_osp on the refined voxels.
    """
    logits = torch.as_tensor(volume_logits, dtype=torch.float32)
    probs = logits.softmax(-1).numpy()
    shape = probs.shape[:3]
    flat = probs.reshape(-1, probs.shape[-1]).copy()
    conf = flat.max(-1)
    if candidates is None:
        chosen = select_low_confidence(conf, threshold, fraction)
    else:
        candidates = np.asarray(candidates, dtype=np.int64)
        chosen = candidates[select_low_confidence(conf[candidates], threshold, fraction)]
    if chosen.size:
        from .config import SCENE_RANGE

        centres = grid_centers(scene_range or SCENE_RANGE, voxel_size)[chosen]
        p_osp = np.asarray(osp_infer(centres), dtype=np.float32)
        if p_osp.shape != (chosen.size, flat.shape[1]):
            raise ValueError(f"osp_infer returned {p_osp.shape}, expected {(chosen.size, flat.shape[1])}")
        flat[chosen] = volume_weight * flat[chosen] + (1.0 - volume_weight) * p_osp
    fused = flat.reshape(*shape, -1)
    return Refinement(fused.argmax(-1), fused, chosen)
