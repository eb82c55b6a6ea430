"""OSP: images + cameras -> image features -> point decoder at PoIs -> class logits.

The three stages are separate calls so that callers can cache image features:
`encode(images, cameras)` runs the backbone and projects the decoder's value maps once
per frame set; `decode(memory, points)` runs the decoder and head for any points;
`predict` chunks any number of points with bounded memory and can gate by confidence.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from . import backbone_runtime
from .backbone import ImageBackbone
from .config import OSPConfig
from .decoder import DecoderMemory, PointDecoder, PointStart
from .deformable_attention import attention_path
from .fused_attention import class_max
from .geometry import Cameras
from .head import PointHead
from .init import official_init
from .rig import model_cameras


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


@dataclass(frozen=True)
class PointPlan:
    """Points made ready for `OSP.predict` (`OSP.plan_points`): their run order and, per
    chunk, what the decoder computes from the points and cameras alone. `predict` uses it
    only for the chunk size and weights it was made for, and its hit pairs only for the
    frame and cameras it was made for."""

    points: torch.Tensor  # (n, 3) float32, the caller's order
    run: torch.Tensor  # the same points in the order they run (`order`: run[i] = points[order[i]])
    order: torch.Tensor | None
    frame: int
    chunk_size: int
    cameras: tuple[torch.Tensor, torch.Tensor]  # the frame's intrinsics and cam2ego it was made for
    key: tuple  # the model and the weights' versions (OSP._plan_key)
    starts: tuple[PointStart, ...]

    def __len__(self) -> int:
        return self.points.shape[0]

    def made_for(self, cameras: Cameras, frame: int | None = None) -> bool:
        """True when frame `frame` (default the plan's) of `cameras` is the one it was made for,
        so its hit pairs hold."""
        if (frame is not None and frame != self.frame) or self.frame >= cameras.intrinsics.shape[0]:
            return False
        k, t = self.cameras
        return torch.equal(k, cameras.intrinsics[self.frame]) and torch.equal(t, cameras.cam2ego[self.frame])

    def nbytes(self) -> int:
        """Memory the plan holds, in bytes."""
        own = [self.points] + ([] if self.run is self.points else [self.run])
        return sum(t.numel() * t.element_size() for t in own) + sum(s.nbytes() for s in self.starts)


class Cancelled(Exception):
    """`predict` stopped between chunks because its `cancel` callback said so (a shutdown)."""


OFFICIAL_EXIT_SHARES = (0.001, 0.2)  # adaptive_select: x1 = n // 1000 + 1, x2 = n * 20 // 100


def exit_counts(n: int, shares: Sequence[float], num_layers: int) -> list[int]:
    """How many of a chunk's n points leave after each layer but the last under `exit_shares`:
    floor(n * share), plus one after the first layer as the official x1 = n * 1 // 1000 + 1."""
    shares = tuple(float(s) for s in shares)
    if not shares or len(shares) > num_layers - 1:
        raise ValueError(f"exit_shares needs 1 to {num_layers - 1} shares (one per layer but the last), got {shares}")
    if any(s < 0 for s in shares) or sum(shares) > 1:
        raise ValueError(f"exit_shares must be >= 0 and sum to at most 1, got {shares}")
    counts = [math.floor(n * s + 1e-9) for s in shares] + [0] * (num_layers - 1 - len(shares))
    counts[0] += 1
    out, left = [], n
    for c in counts:
        out.append(min(c, left))
        left -= out[-1]
    return out


def _check_gate(threshold: float | None, shares: Sequence[float] | None, chunk_size: int, num_layers: int) -> None:
    if shares is not None and threshold is not None:
        raise ValueError("give a confidence threshold or exit shares, not both")
    if shares is not None:
        exit_counts(chunk_size, shares, num_layers)  # raises on bad shares


def _most_confident(conf: torch.Tensor, k: int) -> torch.Tensor:
    """Mask of the k highest values of conf."""
    leave = torch.zeros_like(conf, dtype=torch.bool)
    if k > 0:
        leave[conf.topk(min(k, conf.numel())).indices] = True
    return leave


class OSP(nn.Module):
    def __init__(self, cfg: OSPConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = ImageBackbone.from_config(cfg)
        self.decoder = PointDecoder(cfg)
        self.head = PointHead(cfg.embed_dim, cfg.num_classes)
        if cfg.init == "official":
            official_init(self.decoder, self.head)
        self.backbone_runtime = "fp32"  # concrete (see set_backbone_runtime); training is always fp32
        # The camera order its camera embeddings are for (None: any rig); a checkpoint's own
        # meta["cameras"] replaces the nuScenes default when loaded (osp_model/rig.py).
        self.trained_cameras: tuple[str, ...] | None = model_cameras(cfg)

    # -- stage 1: image features ------------------------------------------------------
    def image_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(B, N, 3, H, W) normalised images -> FPN levels, each (B*N, E, h, w)."""
        b, n = images.shape[:2]
        if tuple(images.shape[-2:]) != tuple(self.cfg.image_size):
            raise ValueError(f"images are {tuple(images.shape[-2:])}, the model wants {self.cfg.image_size}")
        runtime = "fp32" if self.training else self.backbone_runtime
        return backbone_runtime.run(self._runtime_backbone(runtime), images.flatten(0, 1), runtime)

    def _runtime_backbone(self, runtime: str) -> nn.Module:
        # The runtime's prepared copy (folded norms, bf16 weights), made again whenever a
        # weight changed since (an optimizer step or load_state_dict bumps its version) or
        # moved. Inference tensors have no version: they count as unchanged.
        if runtime != "bf16":
            return self.backbone
        state = [*self.backbone.parameters(), *self.backbone.buffers()]
        key = (runtime, tuple((id(t), t.device, 0 if t.is_inference() else t._version) for t in state))
        cached = self.__dict__.get("_prepared_backbone")  # a plain attribute: not a submodule
        if cached is None or cached[0] != key:
            cached = (key, backbone_runtime.prepare(self.backbone, runtime))
            self.__dict__["_prepared_backbone"] = cached
        return cached[1]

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
    def plan_points(
        self, points: torch.Tensor | np.ndarray, cameras: Cameras, frame: int = 0, chunk_size: int = 16384
    ) -> PointPlan:
        """`points` made ready for `predict`: their run order and every chunk's
        `PointDecoder.start`, computed once (the hit pairs for frame `frame` of `cameras`).

        For points predicted set after set, as the node's PoIs are. The plan holds about
        0.9 kB per point on the fused path (`PointPlan.nbytes`), so callers bound its size.
        """
        if not 0 <= frame < cameras.intrinsics.shape[0]:
            raise ValueError(f"frame {frame}: the cameras hold {cameras.intrinsics.shape[0]} frame(s)")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        pts = torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3).to(cameras.intrinsics.device)
        n = pts.shape[0]
        frame_idx = torch.full((n,), frame, dtype=torch.long, device=pts.device)
        order = self.decoder.locality_order(pts, frame_idx, cameras)
        run = pts if order is None else pts[order]
        starts = tuple(
            self.decoder.start(run[s : s + chunk_size], frame_idx[s : s + chunk_size], cameras)
            for s in range(0, n, chunk_size)
        )
        intr, cam2ego = cameras.intrinsics[frame].clone(), cameras.cam2ego[frame].clone()
        return PointPlan(pts, run, order, frame, chunk_size, (intr, cam2ego), self._plan_key(pts.device), starts)

    def _plan_key(self, device: torch.device) -> tuple:
        # A plan holds numbers of these weights: an optimizer step or load_state_dict bumps
        # their versions, and another attention path computes them its own way.
        dec = self.decoder
        attn = dec.layers[0].attn
        params = [*dec.pos_encoder.parameters(), *attn.parameters()]
        if any(q.is_inference() for q in params):  # no version counter: a key nothing equals
            return (object(),)
        return (id(self), attention_path(device, attn.attention), tuple((id(q), q._version) for q in params))

    @torch.inference_mode()
    def predict(
        self,
        memory: DecoderMemory,
        points: torch.Tensor | np.ndarray | PointPlan,
        frame: int = 0,
        chunk_size: int = 16384,
        confidence_threshold: float | None = None,
        return_probs: bool = False,
        cancel: Callable[[], bool] | None = None,
        exit_shares: Sequence[float] | None = None,
    ) -> Prediction:
        """Labels and confidence for any number of points of one frame of `memory`.

        Points run in chunks of `chunk_size`, so memory stays bounded whatever their number.
        With `confidence_threshold`, a point whose max softmax reaches it after a layer
        leaves with that layer's prediction (the paper's gated inference, 0.9); the rest
        go on. A threshold above 1 is full inference; 0 keeps the first layer for all.
        `exit_shares` is the other rule, the official (commented-out) `adaptive_select`: per
        chunk of n points, after layer i the `exit_counts(n, exit_shares)[i]` most confident
        points still running leave (official: (0.001, 0.2), i.e. n // 1000 + 1 after the first
        layer, n // 5 after the second, the rest at the last). Shares are taken per chunk, in
        the order predict runs the points, as the official takes them per chunk of 8000.
        `cancel`, when given, is asked before each chunk; True raises Cancelled.
        `points` may be a `plan_points` plan: its work is reused for the chunk size and the
        weights it was made for (its hit pairs for its frame of the same cameras only);
        otherwise its points run as plain points would.
        """
        _check_gate(confidence_threshold, exit_shares, chunk_size, self.cfg.num_layers)
        device = memory.values[0][0].device
        plan = points if isinstance(points, PointPlan) else None
        if plan is not None and (
            plan.chunk_size != chunk_size or plan.points.device != device or plan.key != self._plan_key(device)
        ):
            points, plan = plan.points, None
        # Cameras that moved (ego-motion compensation) keep the plan's camera-free work and its
        # order, a hint only: results do not depend on it. Their hit pairs are their own.
        same_cameras = plan is not None and plan.made_for(memory.cameras, frame)
        pts = plan.points if plan is not None else torch.as_tensor(points, dtype=torch.float32).reshape(-1, 3)
        pts = pts.to(device)
        n = pts.shape[0]
        c = self.cfg.num_classes
        labels = torch.empty(n, dtype=torch.long, device=device)
        conf = torch.empty(n, dtype=torch.float32, device=device)
        exit_layer = torch.empty(n, dtype=torch.long, device=device)
        probs_out = torch.empty(n, c, device=device) if return_probs else None
        # Each point's result is independent of the others: the decoder may run them in the
        # order its kernels read memory best, and the results go back to the caller's order.
        if plan is not None:
            order, pts = plan.order, plan.run
        else:
            order = self.decoder.locality_order(pts, torch.full((n,), frame, device=device), memory.cameras)
            if order is not None:
                pts = pts[order]
        work = 0
        for k, start in enumerate(range(0, n, chunk_size)):
            if cancel is not None and cancel():
                raise Cancelled(f"cancelled after {start} of {n} points")
            sl = slice(start, min(n, start + chunk_size))
            first = None if plan is None else plan.starts[k]
            if first is not None and not same_cameras:
                first = replace(first, pairs=None)
            gate = confidence_threshold if exit_shares is None else tuple(exit_shares)
            p, w = self._predict_chunk(memory, pts[sl], frame, gate, first)
            cf, lb = class_max(p[0])
            if order is None:
                labels[sl], conf[sl], exit_layer[sl] = lb, cf, p[1]
                if probs_out is not None:
                    probs_out[sl] = p[0]
            else:  # back to the caller's order
                dst = order[sl]
                for out, rows in ((labels, lb), (conf, cf), (exit_layer, p[1])):
                    out.index_copy_(0, dst, rows)
                if probs_out is not None:
                    probs_out.index_copy_(0, dst, p[0])
            work += w
        total = max(1, n * self.cfg.num_layers)
        return Prediction(labels, conf, exit_layer, work / total if n else 1.0, probs_out)

    def _predict_chunk(
        self,
        memory: DecoderMemory,
        pts: torch.Tensor,
        frame: int,
        gate: float | tuple[float, ...] | None,
        first: PointStart | None,
    ):
        dec = self.decoder
        num_layers = self.cfg.num_layers
        final = torch.empty(pts.shape[0], self.cfg.num_classes, device=pts.device)
        exit_layer = torch.full((pts.shape[0],), num_layers - 1, dtype=torch.long, device=pts.device)
        active = torch.arange(pts.shape[0], device=pts.device)
        frame_idx = torch.full_like(active, frame)
        # Content starts at zero: one row for all (the fused decoder block reads it as such).
        query = pts.new_zeros(1, self.cfg.embed_dim).expand(pts.shape[0], -1)
        if first is None:
            first = dec.start(pts, frame_idx, memory.cameras)
        pos, pairs, rows = first.pos, first.pairs, first.rows
        counts = exit_counts(pts.shape[0], gate, num_layers) if isinstance(gate, tuple) else None
        work = 0
        for i in range(num_layers):
            if pairs is None:  # the PoIs' own hits change only when gating lets points leave
                pairs = dec.hit_pairs(pts, frame_idx, memory.cameras)
            query = dec.layer_step(i, query, pts, frame_idx, pos, pairs, memory, rows if i == 0 else None)
            work += active.numel()
            if i < num_layers - 1 and gate is None:
                continue  # no gating: only the last layer's head is needed
            probs = self.head.probabilities(query)
            if i == num_layers - 1 and active.numel() == final.shape[0]:
                final = probs  # no point left early (no gating): the rows are the chunk's, in order
                break
            if i == num_layers - 1:
                leave = torch.ones_like(active, dtype=torch.bool)
            elif counts is not None:
                leave = _most_confident(class_max(probs)[0], counts[i])
            else:
                leave = class_max(probs)[0] >= gate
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
