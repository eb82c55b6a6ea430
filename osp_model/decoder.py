"""The point decoder: point cross-attention (PCA) and group point cross-attention (GPCA).

Queries are flat: Q points of any number of frames, each with the index of its frame, so
that a subset of points (chunks, or the points still undecided in gated inference) runs
through the same code. A point attends only to the cameras it projects into: the
(point, camera) hit pairs are built from geometry and sampled by the attention path
`deformable_attention.attention_path` picks: the fused extension by default, or the
grid_sample hit path (`ms_deform_attn_hits`) and the plain reference on the same pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .camera_geometry import CameraGeometryEmbed, camera_geometry_features
from .config import OSPConfig
from .deformable_attention import (
    attention_path,
    ms_deform_attn_fused,
    ms_deform_attn_hits,
    ms_deform_attn_pairs,
    pack_values,
    softmax_last,
)
from .deformable_attention import unpack_values as unpack_levels
from .fused_attention import (
    decoder_block,
    decoder_block_supported,
    hit_pairs,
    hit_pairs_supported,
    hits_attention_mean,
    sum_linear,
)
from .fused_attention import locality_order as fused_locality_order
from .geometry import Cameras, project_points
from .position_encoding import PositionEncoder


@dataclass
class HitPairs:
    """(point, camera) pairs where the point projects into the camera image.

    point (K,) index into the flat point list; camera (K,) flat camera index
    frame * num_cams + cam, sorted ascending; uv (K, 2) normalised image location.
    """

    point: torch.Tensor
    camera: torch.Tensor
    uv: torch.Tensor


def make_hit_pairs(points: torch.Tensor, frame: torch.Tensor, cameras: Cameras, compiled: bool = False) -> HitPairs:
    """Project flat points (Q, 3) of frames `frame` (Q,) into their frame's cameras.

    `compiled`: build them in the CPU extension's one pass where it runs (inference; the
    fused path), else with torch's ops; the pairs are the same, in the same order."""
    if compiled and hit_pairs_supported(points):
        return HitPairs(*hit_pairs(points, frame, cameras))
    h, w = cameras.image_size
    num_cams = cameras.num_cams
    pts_idx, cams_idx, uvs = [], [], []
    first = frame[:1]
    # One frame (inference's usual case): every point, no per-frame selection.
    frames = first.tolist() if bool((frame == first).all()) else torch.unique(frame).tolist()
    for b in frames:
        sel = None if len(frames) == 1 else torch.nonzero(frame == b).squeeze(1)
        proj = project_points(points if sel is None else points[sel], cameras.intrinsics[b], cameras.cam2ego[b], (h, w))
        cam, p = torch.nonzero(proj.hit, as_tuple=True)  # row-major: sorted by camera
        pts_idx.append(p if sel is None else sel[p])
        cams_idx.append(cam + b * num_cams)
        uvs.append(proj.uv[cam, p] / proj.uv.new_tensor([w, h]))
    if not pts_idx:
        z = points.new_zeros(0, dtype=torch.long)
        return HitPairs(z, z, points.new_zeros(0, 2))
    return HitPairs(torch.cat(pts_idx), torch.cat(cams_idx), torch.cat(uvs))


def _query_in(query: torch.Tensor, query_pos: torch.Tensor, group: int) -> torch.Tensor:
    """Each reference point's query (Q * group, E): its query plus its position embedding."""
    return (query.repeat_interleave(group, dim=0) if group > 1 else query) + query_pos


class PointCrossAttention(nn.Module):
    """Deformable attention on the hit cameras, averaged over hits, projected, residual."""

    def __init__(self, embed_dim: int, num_heads: int, num_levels: int, num_points: int, dropout: float):
        super().__init__()
        self.embed_dim, self.num_heads, self.num_levels, self.num_points = embed_dim, num_heads, num_levels, num_points
        self.sampling_offsets = nn.Linear(embed_dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dim, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dim, embed_dim)
        self.output_proj = nn.Linear(embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)
        self.attention: str | None = None  # None: OSP_ATTENTION or the fastest available path
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        # Initial offsets fan out per head in a direction, farther for later points.
        theta = torch.arange(self.num_heads, dtype=torch.float32) * (2 * math.pi / self.num_heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid[:, None, None, :].repeat(1, self.num_levels, self.num_points, 1)
        grid = grid * torch.arange(1, self.num_points + 1, dtype=torch.float32)[None, None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def project_values(self, levels: list[torch.Tensor]) -> list[torch.Tensor]:
        """Image features per level (C, E, h, w) -> value maps per level (C, H, D, h, w)."""
        out = []
        for f in levels:
            c, e, h, w = f.shape
            v = self.value_proj(f.flatten(2).transpose(1, 2))  # (C, h*w, E)
            out.append(v.transpose(1, 2).reshape(c, self.num_heads, e // self.num_heads, h, w).contiguous())
        return out

    def forward(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        pairs: HitPairs,
        group: int,
        values: list[torch.Tensor] | torch.Tensor,
        level_shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        """query (Q, E); query_pos (Q*group, E), one per reference point; pairs over the
        Q*group reference points (point index p*group + g); values per level (C, H, D, h, w)
        or packed (C, S, H, D) (`pack_values`). Returns the updated (Q, E)."""
        mean = self.inference_mean(query, query_pos, pairs, group, values, level_shapes)
        if mean is not None:
            return self.dropout(self.output_proj(mean)) + query
        q_count = query.shape[0]
        q_in = _query_in(query, query_pos, group)
        path = attention_path(query.device, self.attention)
        if path == "fused":
            packed = values if isinstance(values, torch.Tensor) else pack_values(values)
            sampled = self._sample_fused(q_in, pairs, packed, level_shapes)
        else:
            levels = values if isinstance(values, list) else unpack_levels(values, level_shapes)
            sampled = self._sample_grid(q_in, pairs, levels, level_shapes, path)  # (K, E)
        owner = torch.div(pairs.point, group, rounding_mode="floor")
        slots = query.new_zeros(q_count, self.embed_dim).index_add_(0, owner, sampled)
        count = torch.bincount(owner, minlength=q_count).clamp(min=1).to(query.dtype)
        return self.dropout(self.output_proj(slots / count[:, None])) + query

    def fused_inference(self, x: torch.Tensor) -> bool:
        """True where `inference_mean` runs for inputs like `x`: the fused CPU path, no autograd."""
        return not torch.is_grad_enabled() and not x.is_cuda and attention_path(x.device, self.attention) == "fused"

    def attention_rows(self, query: torch.Tensor | None, query_pos: torch.Tensor, group: int) -> torch.Tensor:
        """Each reference point's sampling offsets and attention logits, before their biases,
        from one matmul (Q * group, H*L*P*3): what `inference_mean` hands the kernel.
        query None: queries of zeros (the first layer's), so the rows are the positions' own."""
        weights = (self.sampling_offsets.weight, self.attention_weights.weight)
        if query is None:
            both = sum_linear(query_pos, None, weights)
            return torch.mm(query_pos, torch.cat(weights).t()) if both is None else both
        both = sum_linear(query, query_pos, weights) if group == 1 else None  # None: no kernel for it
        if both is None:
            both = torch.mm(_query_in(query, query_pos, group), torch.cat(weights).t())
        return both

    def inference_mean(
        self,
        query: torch.Tensor,
        query_pos: torch.Tensor,
        pairs: HitPairs,
        group: int,
        values: list[torch.Tensor] | torch.Tensor,
        level_shapes: list[tuple[int, int]],
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor | None:
        """Inference on the fused CPU path: each query's mean over its pairs (Q, E), before the
        output projection, from one kernel call; None on any other path (or with autograd).
        `rows`: `attention_rows` of these inputs where the caller has them already."""
        if not self.fused_inference(query):
            return None
        packed = values if isinstance(values, torch.Tensor) else pack_values(values)
        both = self.attention_rows(query, query_pos, group) if rows is None else rows
        # The kernel adds the biases (no broadcast copy of them) and averages each row's pairs.
        biases = (self.sampling_offsets.bias, self.attention_weights.bias)
        return hits_attention_mean(*self._fused_args(packed, level_shapes, pairs, both), True, group,
                                   query.shape[0], *biases)  # fmt: skip

    def _sample_fused(
        self,
        q_in: torch.Tensor,
        pairs: HitPairs,
        packed: torch.Tensor,
        level_shapes: list[tuple[int, int]],
    ) -> torch.Tensor:
        weight = torch.cat([self.sampling_offsets.weight, self.attention_weights.weight])
        bias = torch.cat([self.sampling_offsets.bias, self.attention_weights.bias])
        both = F.linear(q_in, weight, bias)
        return ms_deform_attn_fused(*self._fused_args(packed, level_shapes, pairs, both), logits=True)

    def _fused_args(self, packed: torch.Tensor, level_shapes, pairs: HitPairs, both: torch.Tensor) -> tuple:
        # One matmul gives the offsets and the attention logits. The kernel takes both raw
        # (offsets in level pixels, logits before their softmax) and reads each pair's rows
        # itself: no per-pair copies.
        n_off = self.sampling_offsets.out_features
        return packed, level_shapes, pairs.camera, pairs.point, pairs.uv, both[:, :n_off], both[:, n_off:]

    def _sample_grid(
        self,
        q_in: torch.Tensor,
        pairs: HitPairs,
        values: list[torch.Tensor],
        level_shapes: list[tuple[int, int]],
        path: str,
    ) -> torch.Tensor:
        nh, nl, npnt = self.num_heads, self.num_levels, self.num_points
        # Offsets and weights depend on the query only: compute them once per reference
        # point, in units of each level's size, then pick the rows of the hit pairs.
        # Sampling runs in grid_sample's [-1, 1] coordinates: 2 * (uv + offset) - 1.
        scale = q_in.new_tensor([[2.0 / w, 2.0 / h] for h, w in level_shapes])  # (L, 2)
        offsets = self.sampling_offsets(q_in).view(-1, nh, nl, npnt, 2) * scale[None, None, :, None, :]
        weights = softmax_last(self.attention_weights(q_in).view(-1, nh, nl * npnt)).view(-1, nh, nl, npnt)
        grids = (2 * pairs.uv - 1)[:, None, None, None, :] + offsets[pairs.point]
        weights = weights[pairs.point]
        if path == "reference":
            return ms_deform_attn_pairs(values, pairs.camera, (grids + 1) / 2, weights)
        return ms_deform_attn_hits(values, pairs.camera, grids, weights, grid_coords=True)


class DecoderLayer(nn.Module):
    """PCA -> LayerNorm -> FFN (with residual) -> LayerNorm."""

    def __init__(self, cfg: OSPConfig):
        super().__init__()
        e = cfg.embed_dim
        self.attn = PointCrossAttention(e, cfg.num_heads, cfg.num_levels, cfg.num_points, cfg.dropout)
        self.norm1 = nn.LayerNorm(e)
        self.ffn = nn.Sequential(
            nn.Linear(e, cfg.ffn_dim),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.ffn_dim, e),
            nn.Dropout(cfg.dropout),
        )
        self.norm2 = nn.LayerNorm(e)

    def forward(self, query, query_pos, pairs, group, values, level_shapes, rows=None) -> torch.Tensor:
        """`rows`: the attention's `attention_rows` of these inputs where known (fused inference)."""
        return self._run(query, query_pos, pairs, group, values, level_shapes, rows, None)[0]

    def forward_to_group(
        self, query, query_pos, pairs, values, level_shapes, rows, points: torch.Tensor, offsets: nn.Linear
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward` of PoIs (group 1), and the group points of its output: points (Q, 3) plus
        offsets(out) viewed (Q, M, 3), flat (Q * M, 3). Fused inference computes both in one call."""
        out, gpts = self._run(query, query_pos, pairs, 1, values, level_shapes, rows, (points, offsets))
        if gpts is None:
            gpts = (points[:, None, :] + offsets(out).view(points.shape[0], -1, 3)).reshape(-1, 3)
        return out, gpts

    def _run(self, query, query_pos, pairs, group, values, level_shapes, rows, to_group):
        ffn1, ffn2 = self.ffn[0], self.ffn[3]
        if decoder_block_supported(ffn1.in_features, ffn1.out_features, query):
            mean = self.attn.inference_mean(query, query_pos, pairs, group, values, level_shapes, rows)
            if mean is not None:  # inference on the fused CPU path: the rest of the layer in one call
                args = (self.attn.output_proj, self.norm1, ffn1, ffn2, self.norm2)
                return decoder_block(mean, query, *args, group=to_group)
        q = self.norm1(self.attn(query, query_pos, pairs, group, values, level_shapes))
        return self.norm2(q + self.ffn(q)), None


@dataclass
class PointStart:
    """What the decoder computes from a chunk of points and the cameras alone, before any
    image feature: the same for every set of images the same cameras take.

    rows: the first attention's `attention_rows` (its queries start at zero, so they are the
    positions' own), on the fused CPU inference path only; None elsewhere.
    """

    pos: torch.Tensor  # (Q, E) position encoding
    pairs: HitPairs
    rows: torch.Tensor | None = None

    def nbytes(self) -> int:
        """Memory the start holds, in bytes."""
        tensors = [self.pos, self.pairs.point, self.pairs.camera, self.pairs.uv]
        if self.rows is not None:
            tensors.append(self.rows)
        return sum(t.numel() * t.element_size() for t in tensors)


@dataclass
class DecoderMemory:
    """Per-frame state the decoder reads: projected value maps of every attention module.

    Computed once per set of images; any number of point chunks or service queries reuse it.
    """

    values: list[list[torch.Tensor]]  # [module][level] (B*N, H, D, h, w)
    level_shapes: list[tuple[int, int]]
    cameras: Cameras
    packed: dict[int, torch.Tensor] = field(default_factory=dict, repr=False)  # [module] (B*N, S, H, D)

    def packed_values(self, index: int) -> torch.Tensor:
        """Module `index`'s value maps in the fused path's layout, packed once per memory.

        Only packings without autograd history are kept: a training step's graph must not
        outlive the step.
        """
        hit = self.packed.get(index)
        if hit is not None:
            return hit
        out = pack_values(self.values[index])
        if not out.requires_grad:
            self.packed[index] = out
        return out


class PointDecoder(nn.Module):
    """N decoder layers, each PCA on the PoIs then GPCA on adaptively offset group points."""

    def __init__(self, cfg: OSPConfig):
        super().__init__()
        self.cfg = cfg
        self.pos_encoder = PositionEncoder(cfg.embed_dim, cfg.pos_feats, cfg.scene_range, cfg.pos_temperature)
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.num_layers))
        self.group_layers = None
        if cfg.use_gpca and not cfg.gpca_shared:
            self.group_layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.num_layers))
        self.group_offsets = nn.Linear(cfg.embed_dim, cfg.gpca_points * 3) if cfg.use_gpca else None
        # Added to the image features before every attention's value_proj (official: normal init).
        self.cams_embeds = nn.Parameter(torch.randn(cfg.num_cams, cfg.embed_dim)) if cfg.camera_embeds else None
        self.camera_geometry = CameraGeometryEmbed(cfg.embed_dim) if cfg.camera_geometry else None
        num_level_embeds = cfg.num_level_embeds or cfg.num_levels
        self.level_embeds = nn.Parameter(torch.randn(num_level_embeds, cfg.embed_dim)) if cfg.level_embeds else None
        if self.group_offsets is not None:
            nn.init.zeros_(self.group_offsets.weight)
            # The first M offsets of the 3x3x3 neighbourhood, |init| metres apart (M=1: -1 m each).
            r = torch.tensor([-1.0, 0.0, 1.0])
            grid = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
            reps = -(-cfg.gpca_points // 27)
            with torch.no_grad():
                self.group_offsets.bias.copy_(
                    grid.repeat(reps, 1)[: cfg.gpca_points].reshape(-1) * abs(cfg.gpca_offset_init)
                )

    def _attention_modules(self) -> list[DecoderLayer]:
        mods = list(self.layers)
        if self.group_layers is not None:
            mods += list(self.group_layers)
        return mods

    def embed_features(self, levels: list[torch.Tensor], cameras: Cameras) -> list[torch.Tensor]:
        """Image features per level (B*N, E, h, w) plus each camera's and each level's embedding."""
        if self.cams_embeds is None and self.level_embeds is None and self.camera_geometry is None:
            return levels
        add = levels[0].new_zeros(levels[0].shape[0], levels[0].shape[1])
        if self.cams_embeds is not None:
            slots = cameras.slot_index()
            if bool((slots < 0).any()) or bool((slots >= self.cams_embeds.shape[0]).any()):
                raise ValueError(
                    f"camera slots {slots.tolist()}: the model has camera embeddings for {self.cams_embeds.shape[0]}"
                    " cameras (its training rig's order)"
                )
            add = add + self.cams_embeds[slots].repeat(cameras.batch, 1)
        if self.camera_geometry is not None:
            add = add + self.camera_geometry(camera_geometry_features(cameras).to(add))
        out = []
        for lvl, f in enumerate(levels):
            a = add if self.level_embeds is None else add + self.level_embeds[lvl]
            out.append(f + a[:, :, None, None])
        return out

    def prepare(self, levels: list[torch.Tensor], cameras: Cameras) -> DecoderMemory:
        """Value maps of every attention module from image features per level (B*N, E, h, w)."""
        feats = self.embed_features(levels, cameras)
        values = [m.attn.project_values(feats) for m in self._attention_modules()]
        return DecoderMemory(values, [tuple(f.shape[-2:]) for f in levels], cameras)

    def _values_of(self, memory: DecoderMemory, layer: int, group: bool) -> list[torch.Tensor] | torch.Tensor:
        index = len(self.layers) + layer if group and self.group_layers is not None else layer
        attn = self._attention_modules()[index].attn
        if attention_path(memory.values[index][0].device, attn.attention) == "fused":
            return memory.packed_values(index)
        return memory.values[index]

    def set_attention(self, path: str | None) -> None:
        """Pin every attention module to a path of `deformable_attention.ATTENTION_PATHS`
        (None: OSP_ATTENTION or the fastest available); checked now, so a bad name fails here."""
        if path is not None:
            attention_path(next(self.parameters()).device, path)
        for m in self._attention_modules():
            m.attn.attention = path
        self.pos_encoder.attention = path

    def _compiled(self, points: torch.Tensor) -> bool:
        return attention_path(points.device, self.layers[0].attn.attention) == "fused"

    def hit_pairs(self, points: torch.Tensor, frame: torch.Tensor, cameras: Cameras) -> HitPairs:
        """`make_hit_pairs` as this decoder's attention path builds them (compiled on fused)."""
        return make_hit_pairs(points, frame, cameras, compiled=self._compiled(points))

    def locality_order(self, points: torch.Tensor, frame: torch.Tensor, cameras: Cameras) -> torch.Tensor | None:
        """On the fused CPU path at inference, an order of the points (a permutation) in which
        the attention kernel reads its rows in sequence (`fused_attention.locality_order`):
        about a tenth faster at 20k PoIs. None elsewhere: any order is then as good."""
        if not (self._compiled(points) and hit_pairs_supported(points)):
            return None
        return fused_locality_order(points, frame, cameras)

    def start(self, points: torch.Tensor, frame: torch.Tensor, cameras: Cameras) -> PointStart:
        """The position encoding, hit pairs and (fused inference) first attention rows of flat
        points (Q, 3) of frames `frame` (Q,): `layer_step`'s inputs that need no image."""
        pos = self.pos_encoder(points)
        pairs = self.hit_pairs(points, frame, cameras)
        attn = self.layers[0].attn
        rows = attn.attention_rows(None, pos, 1) if attn.fused_inference(pos) else None
        return PointStart(pos, pairs, rows)

    def layer_step(
        self,
        i: int,
        query: torch.Tensor,
        points: torch.Tensor,
        frame: torch.Tensor,
        pos: torch.Tensor,
        pairs: HitPairs,
        memory: DecoderMemory,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One decoder layer (PCA then GPCA) for flat points; returns the new queries.
        `rows`: the PCA's attention rows for these queries where known (`start`)."""
        shapes = memory.level_shapes
        values = self._values_of(memory, i, False)
        if self.group_offsets is None:
            return self.layers[i](query, pos, pairs, 1, values, shapes, rows)
        m = self.cfg.gpca_points
        query, gpts = self.layers[i].forward_to_group(
            query, pos, pairs, values, shapes, rows, points, self.group_offsets
        )
        gframe = frame.repeat_interleave(m) if m > 1 else frame
        # Gradients reach the offset layer through the sampling locations and the encoding.
        gpairs = self.hit_pairs(gpts, gframe, memory.cameras)
        layer = self.group_layers[i] if self.group_layers is not None else self.layers[i]
        return layer(query, self.pos_encoder(gpts), gpairs, m, self._values_of(memory, i, True), shapes)

    def forward(self, points: torch.Tensor, frame: torch.Tensor, memory: DecoderMemory) -> list[torch.Tensor]:
        """Flat points (Q, 3) with frame indices (Q,) -> query features after each layer."""
        pos = self.pos_encoder(points)
        pairs = self.hit_pairs(points, frame, memory.cameras)
        query = points.new_zeros(points.shape[0], self.cfg.embed_dim)  # content starts at zero
        outs = []
        for i in range(len(self.layers)):
            query = self.layer_step(i, query, points, frame, pos, pairs, memory)
            outs.append(query)
        return outs
