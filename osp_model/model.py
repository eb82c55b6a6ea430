"""OSP: images + cameras -> image features -> point decoder at PoIs -> class logits.

The three stages are separate calls so that callers can cache image features:
`encode(images, cameras)` runs the backbone and projects the decoder's value maps once
per frame set; `decode(memory, points)` runs the decoder and head for any points;
`predict` chunks any number of points with bounded memory and can gate by confidence.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from . import backbone_runtime
from .backbone import ImageBackbone
from .config import OSPConfig
from .decoder import DecoderMemory, PointDecoder
from .geometry import Cameras
from .head import PointHead


@dataclass
class Prediction:
    """Per-point result: labels (P,) int64, confidence (P,) float32 = max softmax,
    probs (P, C) when asked for, exit_layer (P,) the layer whose output was kept, and the
    fraction of point-layer work done (1.0 without gating)."""

    labels: torch.Tensor
    confidence: torch.Tensor
    exit_layer: torch.Tensor
    work_fraction: float
    probs: torch.Tensor | None = None


class Cancelled(Exception):
    """`predict` stopped between chunks because its `cancel` callback said so (a shutdown)."""


class OSP(nn.Module):
    def __init__(self, cfg: OSPConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = ImageBackbone.from_config(cfg)
        self.decoder = PointDecoder(cfg)
        self.head = PointHead(cfg.embed_dim, cfg.num_classes)
        self.backbone_runtime = "fp32"  # concrete (see set_backbone_runtime); training is always fp32

    # -- stage 1: image features ------------------------------------------------------
    def image_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(B, N, 3, H, W) normalised images -> FPN levels, each (B*N, E, h, w)."""
        b, n = images.shape[:2]
        if tuple(images.shape[-2:]) != tuple(self.cfg.image_size):
            raise ValueError(f"images are {tuple(images.shape[-2:])}, the model wants {self.cfg.image_size}")
        runtime = "fp32" if self.training else self.backbone_runtime
        return backbone_runtime.run(self.backbone, images.flatten(0, 1), runtime)

    def encode(self, images: torch.Tensor, cameras: Cameras) -> DecoderMemory:
        """Everything the decoder needs from one batch of images, computed once."""
        if cameras.image_size != tuple(self.cfg.image_size):
            raise ValueError(f"camera intrinsics are for {cameras.image_size}, images for {self.cfg.image_size}")
        return self.decoder.prepare(self.image_features(images), cameras)

    # -- stage 2: decoder at points ---------------------------------------------------
    def decode(self, memory: DecoderMemory, points: torch.Tensor) -> list[torch.Tensor]:
        """Points (B, P, 3) -> logits after each decoder layer, each (B, P, C)."""
        b, p = points.shape[:2]
        frame = torch.arange(b, device=points.device).repeat_interleave(p)
        outs = self.decoder(points.reshape(-1, 3), frame, memory)
        return [self.head(q).view(b, p, -1) for q in outs]

    def forward(self, images: torch.Tensor, cameras: Cameras, points: torch.Tensor) -> list[torch.Tensor]:
        """Training entry: per-layer logits (B, P, C) for images (B, N, 3, H, W), points (B, P, 3)."""
        return self.decode(self.encode(images, cameras), points)

    # -- inference ----------------------------------------------------------------------
    @torch.inference_mode()
    def predict(
        self,
        memory: DecoderMemory,
        points: torch.Tensor | np.ndarray,
        frame: int = 0,
        chunk_size: int = 16384,
        confidence_threshold: float | None = None,
        return_probs: bool = False,
        cancel: Callable[[], bool] | None = None,
    ) -> Prediction:
        """Labels and confidence for any number of points of one frame of `memory`.

        Points run in chunks of `chunk_size`, so memory stays bounded whatever their number.
        With `confidence_threshold`, a point whose max softmax reaches it after a layer
        leaves with that layer's prediction (the paper's gated inference, 0.9); the rest
        go on. A threshold above 1 is full inference; 0 keeps the first layer for all.
        `cancel`, when given, is asked before each chunk; True raises Cancelled.
        """
        pts = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3)
        device = memory.values[0][0].device
        pts = pts.to(device)
        n = pts.shape[0]
        c = self.cfg.num_classes
        labels = torch.empty(n, dtype=torch.long, device=device)
        conf = torch.empty(n, dtype=torch.float32, device=device)
        exit_layer = torch.empty(n, dtype=torch.long, device=device)
        probs_out = torch.empty(n, c, device=device) if return_probs else None
        # Each point's result is independent of the others: the decoder may run them in the
        # order its kernels read memory best, and the results go back to the caller's order.
        order = self.decoder.locality_order(pts, torch.full((n,), frame, device=device), memory.cameras)
        if order is not None:
            pts = pts[order]
        work = 0
        for start in range(0, n, chunk_size):
            if cancel is not None and cancel():
                raise Cancelled(f"cancelled after {start} of {n} points")
            sl = slice(start, min(n, start + chunk_size))
            p, w = self._predict_chunk(memory, pts[sl], frame, confidence_threshold)
            cf, lb = p[0].max(-1)
            dst = sl if order is None else order[sl]
            labels[dst], conf[dst], exit_layer[dst] = lb, cf, p[1]
            if probs_out is not None:
                probs_out[dst] = p[0]
            work += w
        total = max(1, n * self.cfg.num_layers)
        return Prediction(labels, conf, exit_layer, work / total if n else 1.0, probs_out)

    def _predict_chunk(self, memory: DecoderMemory, pts: torch.Tensor, frame: int, threshold: float | None):
        dec = self.decoder
        num_layers = self.cfg.num_layers
        final = torch.empty(pts.shape[0], self.cfg.num_classes, device=pts.device)
        exit_layer = torch.full((pts.shape[0],), num_layers - 1, dtype=torch.long, device=pts.device)
        active = torch.arange(pts.shape[0], device=pts.device)
        frame_idx = torch.full_like(active, frame)
        query = pts.new_zeros(pts.shape[0], self.cfg.embed_dim)
        pos = dec.pos_encoder(pts)
        work = 0
        pairs = None
        for i in range(num_layers):
            if pairs is None:  # the PoIs' own hits change only when gating lets points leave
                pairs = dec.hit_pairs(pts, frame_idx, memory.cameras)
            query = dec.layer_step(i, query, pts, frame_idx, pos, pairs, memory)
            work += active.numel()
            if i < num_layers - 1 and threshold is None:
                continue  # no gating: only the last layer's head is needed
            probs = self.head(query).softmax(-1)
            if i == num_layers - 1:
                leave = torch.ones_like(active, dtype=torch.bool)
            else:
                leave = probs.max(-1).values >= threshold
            final[active[leave]] = probs[leave]
            exit_layer[active[leave]] = i
            keep = ~leave
            if not bool(keep.all()):
                pairs = None
            active, pts, frame_idx, query, pos = active[keep], pts[keep], frame_idx[keep], query[keep], pos[keep]
            if active.numel() == 0:
                break
        return (final, exit_layer), work

    def set_attention(self, path: str | None) -> None:
        """Run the decoder's attention on one path ("reference", "hits", "fused"; None: the
        OSP_ATTENTION variable, else fused where built); see deformable_attention.attention_path."""
        self.decoder.set_attention(path)
        self.head.attention = path

    def set_backbone_runtime(self, name: str) -> str:
        """Run the backbone at inference as `backbone_runtime.BACKBONE_RUNTIMES` names it
        ("auto": the fastest this device computes natively); returns the concrete runtime."""
        device = next(self.backbone.parameters()).device
        runtime = backbone_runtime.resolve(name, device)
        self.backbone.to(memory_format=backbone_runtime.memory_format(runtime))
        self.backbone_runtime = runtime
        return runtime

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
