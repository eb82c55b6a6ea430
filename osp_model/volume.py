"""Plugin mode (paper Sec. 5.2, Fig. 3): OSP refines a volume model, on that model's features.

The paper trains OSP's point decoder on the frozen image backbone of a volume model
(BEVFormer), then runs the volume decoder on the whole scene and the point decoder on
selected points, and fuses the two by a weighted sum of class probabilities. Here:

- `VolumeFrame` is the interface any volume model hands the plugin for one batch of
  frames: its per-level image features (B*N, E, h, w), the cameras they came from, its
  logits (B, X, Y, Z, C) (or (X, Y, Z, C) for one frame) and the `VoxelGrid` they live on.
  Anything with a `volume_frame(images, cameras) -> VolumeFrame` method is a `VolumeModel`.
- `OSPPlugin` runs an OSP model's decoder and head on those features (its own backbone is
  not run: train it with `osp train --freeze-backbone --backbone-from <volume weights>`, so
  the decoder learns on exactly these features) and refines the selected voxels:
  the least confident ones (`threshold`, `fraction`), those in a region (`region_voxels`,
  the paper's refine scale), or the least confident inside a region.
- `VolumeBaseline` is a small volume model (projection + 3D convs) that implements the
  interface, so that the plugin has a real volume model to refine in tests and demos.

`refine_volume` is the fusion itself, for any logits and any point predictor.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import ImageBackbone
from .config import SCENE_RANGE, OSPConfig
from .decoder import DecoderMemory
from .geometry import Cameras, project_points
from .model import OSP
from .pois import OCC3D_VOXEL_SIZE, grid_centers, grid_shape, select_low_confidence


@dataclass(frozen=True)
class VoxelGrid:
    """The grid a volume model predicts on: voxel centres x-major, row i*Y*Z + j*Z + k = [i, j, k]."""

    scene_range: tuple[float, ...] = SCENE_RANGE
    voxel_size: float = OCC3D_VOXEL_SIZE

    @property
    def shape(self) -> tuple[int, int, int]:
        return grid_shape(self.scene_range, self.voxel_size)

    def centres(self) -> np.ndarray:
        """(X*Y*Z, 3) float32 voxel centres."""
        return grid_centers(self.scene_range, self.voxel_size)


def region_voxels(grid: VoxelGrid, box: Sequence[float]) -> np.ndarray:
    """Flat indices of the voxels whose centres lie in box [xmin, ymin, zmin, xmax, ymax, zmax]
    (the paper's refine scale s x s is [-s/2, -s/2, zmin, s/2, s/2, zmax])."""
    if len(box) != 6:
        raise ValueError(f"box is [xmin, ymin, zmin, xmax, ymax, zmax], got {list(box)}")
    c = grid.centres()
    lo, hi = np.asarray(box[:3], np.float32), np.asarray(box[3:], np.float32)
    return np.flatnonzero(np.all((c >= lo) & (c <= hi), axis=1))


@dataclass
class VolumeFrame:
    """What a volume model hands the plugin: image features, cameras, logits and their grid."""

    features: list[torch.Tensor]  # per level (B*N, E, h, w), as the volume model's neck gives them
    cameras: Cameras
    logits: torch.Tensor  # (B, X, Y, Z, C) or (X, Y, Z, C)
    grid: VoxelGrid

    def frame_logits(self, b: int) -> torch.Tensor:
        """(X, Y, Z, C) of frame b, checked against the grid."""
        lg = self.logits if self.logits.dim() == 5 else self.logits[None]
        if lg.dim() != 5 or not 0 <= b < lg.shape[0]:
            raise ValueError(f"logits {tuple(self.logits.shape)}: no frame {b} of (B, X, Y, Z, C)")
        if tuple(lg.shape[1:4]) != self.grid.shape:
            raise ValueError(f"logits are {tuple(lg.shape[1:4])} voxels, the grid is {self.grid.shape}")
        return lg[b]


@runtime_checkable
class VolumeModel(Protocol):
    """Any volume model the plugin can refine."""

    def volume_frame(self, images: torch.Tensor, cameras: Cameras) -> VolumeFrame: ...


class VolumeBaseline(nn.Module):
    """Voxel features by projection + 3D conv head; output (B, X, Y, Z, C) logits."""

    def __init__(self, cfg: OSPConfig, coarse: int = 2, hidden: int = 32, voxel_size: float = 0.4):
        super().__init__()
        self.cfg = cfg
        self.coarse = coarse
        self.voxel_size = voxel_size
        # The same backbone OSP builds from this config: its weights are the ones an OSP
        # decoder trained in plugin mode (osp train --freeze-backbone) sits on.
        self.backbone = ImageBackbone.from_config(cfg)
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

    @property
    def grid(self) -> VoxelGrid:
        return VoxelGrid(self.cfg.scene_range, self.voxel_size)

    @property
    def settings(self) -> dict:
        """The constructor's arguments besides the config (kept in its checkpoint's meta)."""
        return {"coarse": self.coarse, "hidden": self.head[0].out_channels, "voxel_size": self.voxel_size}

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

    def decode(self, levels: list[torch.Tensor], cameras: Cameras) -> torch.Tensor:
        """Image features per level (B*N, E, h, w) -> logits (B, X, Y, Z, C) on the full grid."""
        logits = self.head(self.voxel_features(levels[0], cameras))  # (B, C, x, y, z)
        logits = F.interpolate(logits, size=self.full_shape, mode="trilinear", align_corners=False)
        return logits.permute(0, 2, 3, 4, 1)

    def forward(self, images: torch.Tensor, cameras: Cameras) -> torch.Tensor:
        return self.decode(self.backbone(images.flatten(0, 1)), cameras)

    def volume_frame(self, images: torch.Tensor, cameras: Cameras) -> VolumeFrame:
        """One backbone pass: the features and logits the plugin takes (images (B, N, 3, H, W))."""
        levels = self.backbone(images.flatten(0, 1))
        return VolumeFrame(levels, cameras, self.decode(levels, cameras), self.grid)


@dataclass
class Refinement:
    """Fused result on the full grid: labels (X,Y,Z), probs (X,Y,Z,C), refined flat indices."""

    labels: np.ndarray
    probs: np.ndarray
    refined: np.ndarray


def choose_voxels(
    confidence: np.ndarray,
    threshold: float | None = None,
    fraction: float | None = None,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """The plugin's selection rules over the volume's flat confidences: the least confident
    (`threshold`, `fraction` of the candidates, or both), among `candidates` (a region's flat
    indices) when given; a region with neither rule is chosen whole. Sorted flat indices."""
    conf = np.asarray(confidence).reshape(-1)
    if candidates is None:
        return select_low_confidence(conf, threshold, fraction)
    candidates = np.unique(np.asarray(candidates, dtype=np.int64))
    if candidates.size and (candidates[0] < 0 or candidates[-1] >= conf.size):
        raise ValueError(f"candidates must be flat voxel indices in [0, {conf.size})")
    if threshold is None and fraction is None:
        return candidates
    return candidates[select_low_confidence(conf[candidates], threshold, fraction)]


def logits_at_points(logits: torch.Tensor, points: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """(B, X, Y, Z, C) logits at the voxels holding points (B, K, 3) -> (B, K, C): how a volume
    model is trained on the same jittered voxel centres as OSP (a point lies in its voxel)."""
    lo = points.new_tensor(grid.scene_range[:3])
    dims = points.new_tensor(grid.shape) - 1
    ijk = ((points - lo) / grid.voxel_size).floor().clamp(min=0).minimum(dims).long()
    b = torch.arange(logits.shape[0], device=logits.device)[:, None]
    return logits[b, ijk[..., 0], ijk[..., 1], ijk[..., 2]]


def refine_volume(
    volume_logits: np.ndarray | torch.Tensor,
    osp_infer: Callable[[np.ndarray], np.ndarray],
    threshold: float | None = 0.9,
    fraction: float | None = None,
    volume_weight: float = 0.5,
    scene_range: Sequence[float] | None = None,
    voxel_size: float = OCC3D_VOXEL_SIZE,
    candidates: np.ndarray | None = None,
) -> Refinement:
    """Refine a volume model's low-confidence voxels with OSP.

    volume_logits (X, Y, Z, C) of one frame; `osp_infer(points (P,3) float32) -> probs (P, C)`
    runs OSP at points (e.g. a closure over `OSP.predict(..., return_probs=True)`). Voxels
    with max softmax < threshold (and/or the `fraction` least confident) are re-inferred;
    `candidates` (flat indices, e.g. a refine region) restricts the choice, and with neither
    threshold nor fraction every candidate is refined. Fusion is
    p = volume_weight * p_volume + (1 - volume_weight) * p_osp on the refined voxels; the
    others keep the volume's probabilities exactly. (With the defaults, a refined voxel takes
    OSP's label wherever OSP's confidence c satisfies 2c - 1 > the volume's confidence.)
    """
    if not 0.0 <= volume_weight <= 1.0:
        raise ValueError(f"volume_weight must be in [0, 1], got {volume_weight}")
    logits = torch.as_tensor(volume_logits, dtype=torch.float32)
    if logits.dim() != 4:
        raise ValueError(f"volume_logits must be (X, Y, Z, C), got {tuple(logits.shape)}")
    probs = logits.softmax(-1).numpy()
    shape = probs.shape[:3]
    grid = VoxelGrid(tuple(scene_range or SCENE_RANGE), voxel_size)
    if grid.shape != shape:
        raise ValueError(f"volume_logits have {shape} voxels, the grid {grid.shape}")
    flat = probs.reshape(-1, probs.shape[-1]).copy()
    chosen = choose_voxels(flat.max(-1), threshold, fraction, candidates)
    if chosen.size:
        centres = grid.centres()[chosen]
        p_osp = np.asarray(osp_infer(centres), dtype=np.float32)
        if p_osp.shape != (chosen.size, flat.shape[1]):
            raise ValueError(f"osp_infer returned {p_osp.shape}, expected {(chosen.size, flat.shape[1])}")
        flat[chosen] = volume_weight * flat[chosen] + (1.0 - volume_weight) * p_osp
    fused = flat.reshape(*shape, -1)
    return Refinement(fused.argmax(-1), fused, chosen)


class OSPPlugin:
    """OSP's point decoder and head on a volume model's image features, to refine its volume."""

    def __init__(self, model: OSP, chunk_size: int = 16384):
        self.model = model
        self.chunk_size = chunk_size

    def memory(self, frame: VolumeFrame) -> DecoderMemory:
        """The decoder's memory from the volume model's features (OSP's backbone is not run)."""
        cfg = self.model.cfg
        feats = frame.features
        if len(feats) != cfg.num_levels:
            raise ValueError(
                f"the volume model gives {len(feats)} feature levels, the OSP model takes {cfg.num_levels}"
            )
        n = frame.cameras.batch * frame.cameras.num_cams
        for i, f in enumerate(feats):
            if f.dim() != 4 or f.shape[0] != n or f.shape[1] != cfg.embed_dim:
                raise ValueError(
                    f"feature level {i} is {tuple(f.shape)}, the plugin needs (B*N={n}, E={cfg.embed_dim}, h, w)"
                )
        if tuple(frame.cameras.image_size) != tuple(cfg.image_size):
            raise ValueError(f"cameras are for {frame.cameras.image_size} images, the OSP model for {cfg.image_size}")
        with torch.inference_mode():
            return self.model.decoder.prepare(feats, frame.cameras)

    def refine(
        self,
        frame: VolumeFrame,
        threshold: float | None = 0.9,
        fraction: float | None = None,
        region: Sequence[float] | None = None,
        volume_weight: float = 0.5,
        batch: int = 0,
        memory: DecoderMemory | None = None,
    ) -> Refinement:
        """Re-infer the selected voxels of frame `batch` with OSP and fuse (see `refine_volume`).

        Selection: the least confident voxels (`threshold` and/or `fraction`), restricted to
        the `region` box when given; a region with neither refines all of it.
        """
        memory = self.memory(frame) if memory is None else memory
        logits = frame.frame_logits(batch)
        candidates = None if region is None else region_voxels(frame.grid, region)

        def infer(points: np.ndarray) -> np.ndarray:
            pred = self.model.predict(memory, points, frame=batch, chunk_size=self.chunk_size, return_probs=True)
            return pred.probs.cpu().numpy()

        return refine_volume(
            logits.detach().cpu(),
            infer,
            threshold,
            fraction,
            volume_weight,
            frame.grid.scene_range,
            frame.grid.voxel_size,
            candidates,
        )


def load_volume_model(path) -> VolumeBaseline:
    """A `VolumeBaseline` from an osp checkpoint `osp train --volume` wrote (weights_only)."""
    from .checkpoint import CheckpointError, read_checkpoint

    data = read_checkpoint(path)
    meta = data.get("meta", {})
    if meta.get("model") != "volume":
        raise CheckpointError(f"{path} is not a volume model (osp train --volume writes one)")
    model = VolumeBaseline(OSPConfig.from_dict(data["config"]), **meta.get("volume", {}))
    try:
        model.load_state_dict(data["model"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit its volume model: {exc}") from None
    return model
