"""The whole model as two ONNX graphs that match the node's split, and their JSON sidecar.

- ``backbone.onnx``: the cameras' normalised images (N, 3, H, W) and each camera's slot in the
  model's camera order (N,) -> the value maps every decoder attention reads, one output per
  attention module and FPN level, each (N, E, h, w) (camera and level embeddings and the
  value projection included, as `PointDecoder.prepare`).
- ``decoder.onnx``: points (P, 3), the cameras' intrinsics (N, 3, 3) for the model's input
  size and cam2ego (N, 4, 4), and the value maps -> every layer's class logits (L, P, C), the
  last layer's labels (P,) and confidence (P,) (max softmax).

P and N are dynamic. The decoder has no data-dependent shape: point cross-attention is the
dense form of the hit-pair path, every point against every camera, each sample weighted by
a validity mask (the point projects into that camera, the test `geometry.project_points`
makes) and the hits averaged, so it computes what the hit pairs do with a fixed size per
point. Every layer's logits come out so that a caller can gate by confidence (a point's
result does not depend on the others).

The graphs are built from the model's own modules (`nn.Linear`, `nn.LayerNorm`, the
backbone) with plain tensor ops: the CPU extension is never traced. ``onnx`` is imported
only to check what was written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .camera_geometry import GEOMETRY_FEATURES
from .classes import CLASS_NAMES
from .geometry import DEPTH_EPS
from .position_encoding import normalize_points, sine_encoding

OPSET = 17
SIDECAR = "osp_onnx.json"
SIDECAR_FORMAT = 1

__all__ = [
    "BackboneGraph",
    "DecoderGraph",
    "OPSET",
    "SIDECAR",
    "TENSORRT10_OPS",
    "export_onnx",
    "read_sidecar",
    "tensorrt_problems",
    "value_names",
]

# ONNX operators (default domain) that TensorRT 10.0 and later import natively, the subset of
# onnx-tensorrt's docs/operators.md support matrix (TensorRT 10.x) a model like this one can
# use. `tensorrt_problems` also checks the restrictions those rows state for the ops used here.
TENSORRT10_OPS = frozenset(
    """Abs Add And ArgMax ArgMin AveragePool BatchNormalization Cast Ceil Clip Concat Constant
    ConstantOfShape Conv ConvTranspose Cos CumSum Div Dropout Einsum Equal Erf Exp Expand Flatten
    Floor Gather GatherElements GatherND Gemm GlobalAveragePool GlobalMaxPool Greater GreaterOrEqual
    GridSample Identity InstanceNormalization LayerNormalization LeakyRelu Less LessOrEqual Log
    LogSoftmax MatMul Max MaxPool Mean Min Mul Neg Not Or Pad Pow Range Reciprocal ReduceMax
    ReduceMean ReduceMin ReduceProd ReduceSum Relu Reshape Resize Shape Sigmoid Sign Sin Size Slice
    Softmax Split Sqrt Squeeze Sub Sum Tanh Tile TopK Transpose Unsqueeze Where Xor""".split()
)


def value_names(model: nn.Module) -> list[str]:
    """The backbone's outputs and the decoder's value inputs, in order: values_m{module}_l{level}."""
    return [f"values_m{m}_l{lvl}" for m in range(_num_modules(model)) for lvl in range(model.cfg.num_levels)]


def _attention_modules(model: nn.Module) -> list[nn.Module]:
    return [layer.attn for layer in model.decoder._attention_modules()]


def _num_modules(model: nn.Module) -> int:
    return len(_attention_modules(model))


class BackboneGraph(nn.Module):
    """Images (N, 3, H, W) and camera slots (N,) -> value maps per module and level (N, E, h, w)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.backbone = model.backbone
        self.decoder = model.decoder
        self.attns = nn.ModuleList(_attention_modules(model))

    def forward(
        self, images: torch.Tensor, camera_slots: torch.Tensor, camera_geometry: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, ...]:
        levels = self.backbone(images)
        dec = self.decoder
        add = None
        if dec.cams_embeds is not None:
            add = dec.cams_embeds[camera_slots]  # (N, E)
        if dec.camera_geometry is not None:  # (N, GEOMETRY_FEATURES) from the runtime: any rig
            geo = dec.camera_geometry(camera_geometry)
            add = geo if add is None else add + geo
        outs = []
        for attn in self.attns:
            for lvl, f in enumerate(levels):
                a = add
                if dec.level_embeds is not None:
                    a = dec.level_embeds[lvl][None] if a is None else a + dec.level_embeds[lvl]
                g = f if a is None else f + a[:, :, None, None]
                n, e, h, w = g.shape
                v = attn.value_proj(g.flatten(2).transpose(1, 2))  # (N, h*w, E), as project_values
                outs.append(v.transpose(1, 2).reshape(n, e, h, w))
        return tuple(outs)


class DecoderGraph(nn.Module):
    """Points (P, 3), intrinsics (N, 3, 3), cam2ego (N, 4, 4), value maps -> (L, P, C) logits,
    (P,) labels, (P,) confidence; the dense, masked form of the decoder's point attention."""

    def __init__(self, model: nn.Module, level_shapes: list[tuple[int, int]]):
        super().__init__()
        cfg = model.cfg
        self.cfg = cfg
        self.level_shapes = [(int(h), int(w)) for h, w in level_shapes]  # constants of the graph
        self.decoder = model.decoder
        self.head = model.head
        self.num_levels = cfg.num_levels
        self.image_size = tuple(cfg.image_size)

    def forward(self, points: torch.Tensor, intrinsics: torch.Tensor, cam2ego: torch.Tensor, *values: torch.Tensor):
        dec, cfg = self.decoder, self.cfg
        maps = [list(values[i : i + self.num_levels]) for i in range(0, len(values), self.num_levels)]
        rot = cam2ego[:, :3, :3].transpose(1, 2)  # ego -> camera rotation (N, 3, 3)
        trans = -(rot @ cam2ego[:, :3, 3:4])[..., 0]  # (N, 3)
        pos = self._encode(points)
        uv, hit = self._project(points, rot, trans, intrinsics)
        query = torch.zeros_like(pos)
        logits = []
        for i, layer in enumerate(dec.layers):
            query = self._layer(layer, query, pos, uv, hit, maps[i], 1)
            if dec.group_offsets is not None:
                m = cfg.gpca_points
                gpts = (points[:, None, :] + dec.group_offsets(query).view(-1, m, 3)).reshape(-1, 3)
                guv, ghit = self._project(gpts, rot, trans, intrinsics)
                group_layer = dec.group_layers[i] if dec.group_layers is not None else layer
                index = len(dec.layers) + i if dec.group_layers is not None else i
                query = self._layer(group_layer, query, self._encode(gpts), guv, ghit, maps[index], m)
            logits.append(self.head.mlp(query))
        out = torch.stack(logits)  # (L, P, C)
        confidence, labels = out[-1].softmax(-1).max(-1)
        return out, labels, confidence

    def _encode(self, points: torch.Tensor) -> torch.Tensor:
        enc = self.decoder.pos_encoder
        return enc.mlp(sine_encoding(normalize_points(points, enc.scene_range), enc.num_feats, enc.temperature))

    def _project(self, points, rot, trans, intrinsics) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised image locations (N, P, 2) and the hit mask (N, P) as project_points makes them;
        a camera a point misses gets the image centre, so no sample strays far outside a map."""
        h, w = self.image_size
        cam = points[None] @ rot.transpose(1, 2) + trans[:, None, :]  # (N, P, 3)
        pix = cam @ intrinsics.transpose(1, 2)
        depth = cam[..., 2]
        uv = pix[..., :2] / torch.clamp(depth, min=DEPTH_EPS)[..., None]
        u, v = uv[..., 0], uv[..., 1]
        hit = (depth > DEPTH_EPS) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        norm = uv / uv.new_tensor([w, h])
        return torch.where(hit[..., None], norm, torch.full_like(norm, 0.5)), hit

    def _layer(self, layer, query, pos, uv, hit, levels, group: int) -> torch.Tensor:
        """One DecoderLayer at inference: the dense attention mean, output projection, norms, FFN."""
        mean = self._attention_mean(layer.attn, query, pos, uv, hit, levels, group)
        q = layer.norm1(layer.attn.output_proj(mean) + query)
        ffn1, ffn2 = layer.ffn[0], layer.ffn[3]
        return layer.norm2(q + ffn2(F.relu(ffn1(q))))

    def _attention_mean(self, attn, query, pos, uv, hit, levels, group: int) -> torch.Tensor:
        nh, nl, npnt = attn.num_heads, attn.num_levels, attn.num_points
        q_in = (query.repeat_interleave(group, dim=0) if group > 1 else query) + pos  # (R, E), R = P * group
        r = q_in.shape[0]
        offsets = attn.sampling_offsets(q_in).view(r, nh, nl, npnt, 2)
        weights = attn.attention_weights(q_in).view(r, nh, nl * npnt).softmax(-1).view(r, nh, nl, npnt)
        base = 2 * uv - 1  # (N, R, 2), grid_sample's coordinates
        n = base.shape[0]
        acc = None
        d = attn.embed_dim // nh
        for lvl, v in enumerate(levels):
            h, w = self.level_shapes[lvl]
            scale = q_in.new_tensor([2.0 / w, 2.0 / h])
            off = (offsets[:, :, lvl] * scale).permute(1, 0, 2, 3)  # (H, R, Pn, 2)
            grid = (base[:, None, :, None, :] + off[None]).reshape(n * nh, r, npnt, 2)
            s = F.grid_sample(v.reshape(n * nh, d, h, w), grid, mode="bilinear", padding_mode="zeros",
                              align_corners=False)  # fmt: skip
            wl = weights[:, :, lvl].permute(1, 0, 2)  # (H, R, Pn)
            s = (s.view(n, nh, d, r, npnt) * wl[None, :, None]).sum(-1)  # (N, H, D, R)
            acc = s if acc is None else acc + s
        mask = hit.to(acc.dtype)  # (N, R)
        total = (acc * mask[:, None, None, :]).sum(0)  # (H, D, R)
        count = mask.sum(0)
        if group > 1:
            total = total.view(nh, -1, r // group, group).sum(-1)
            count = count.view(-1, group).sum(-1)
        mean = total / torch.clamp(count, min=1.0)
        return mean.permute(2, 0, 1).reshape(-1, nh * total.shape[1])


def _dummy_cameras(model: nn.Module, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Plausible cameras for tracing: the nuScenes rig scaled to the model's input width."""
    from .rig import NUSCENES_IMAGE_SIZE, rig_arrays

    k, t, _ = rig_arrays(model.cfg.image_size[1] / NUSCENES_IMAGE_SIZE[1])
    return torch.tensor(k[:n], dtype=torch.float32), torch.tensor(t[:n], dtype=torch.float32)


def _io(name: str, shape: list, dtype: str) -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": dtype}


def _sidecar(model: nn.Module, level_shapes: list[tuple[int, int]], opset: int) -> dict[str, Any]:
    cfg = model.cfg
    h, w = cfg.image_size
    e = cfg.embed_dim
    vals = [
        _io(name, ["N", e, *level_shapes[i % cfg.num_levels]], "float32") for i, name in enumerate(value_names(model))
    ]
    return {
        "format": SIDECAR_FORMAT,
        "preset": cfg.name,
        "config": cfg.to_dict(),
        "input_size": [h, w],
        "normalisation": {
            "mean": list(cfg.image_mean),
            "std": list(cfg.image_std),
            "bgr": cfg.image_bgr,
            "resize": cfg.resize,
            "pixel_range": "0-255, (x - mean) / std per channel",
        },  # fmt: skip
        # the camera embeddings' slots by name (null: a model for any rig)
        "cameras": None if model.trained_cameras is None else list(model.trained_cameras),
        "class_names": list(CLASS_NAMES),
        "opset": opset,
        "level_shapes": [list(s) for s in level_shapes],
        "backbone": {
            "file": "backbone.onnx",
            "inputs": [_io("images", ["N", 3, h, w], "float32")]  # the graph keeps the inputs it uses
            + ([_io("camera_slots", ["N"], "int64")] if cfg.camera_embeds else [])
            + ([_io("camera_geometry", ["N", GEOMETRY_FEATURES], "float32")] if cfg.camera_geometry else []),
            "outputs": vals,
        },
        "decoder": {
            "file": "decoder.onnx",
            "inputs": [
                _io("points", ["P", 3], "float32"),
                _io("intrinsics", ["N", 3, 3], "float32"),
                _io("cam2ego", ["N", 4, 4], "float32"),
                *vals,
            ],
            "outputs": [
                _io("logits", [cfg.num_layers, "P", cfg.num_classes], "float32"),
                _io("labels", ["P"], "int64"),
                _io("confidence", ["P"], "float32"),
            ],
        },
    }


@torch.no_grad()
def export_onnx(
    model: nn.Module,
    out_dir: str | os.PathLike,
    opset: int = OPSET,
    check: bool = True,
    parts: tuple[str, ...] = ("backbone", "decoder"),
) -> Path:
    """Write backbone.onnx, decoder.onnx and the sidecar (osp_onnx.json) of `model` into
    `out_dir`; returns the sidecar's path. `check`: run onnx.checker on the files. `parts`: the
    graphs to write (the sidecar describes both; a partial export is for tests and timings)."""
    if opset < 17:
        raise ValueError(f"opset must be >= 17 (LayerNormalization, GridSample), got {opset}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    cfg = model.cfg
    n = min(2, cfg.num_cams)  # traced with two cameras (N is dynamic): an R101 at 1600x928 traces in seconds
    h, w = cfg.image_size
    images = torch.zeros(n, 3, h, w)
    slots = torch.arange(n, dtype=torch.long)
    bb = BackboneGraph(model).eval()
    names = value_names(model)
    bb_args, bb_in = (images, slots), ["images", "camera_slots"]
    if cfg.camera_geometry:
        bb_args, bb_in = (*bb_args, torch.rand(n, GEOMETRY_FEATURES)), [*bb_in, "camera_geometry"]
    values = bb(*bb_args)
    level_shapes = [tuple(v.shape[-2:]) for v in values[: cfg.num_levels]]
    if "backbone" in parts:
        _export(bb, bb_args, out / "backbone.onnx", bb_in, names,
                {**{i: {0: "N"} for i in bb_in}, **{v: {0: "N"} for v in names}}, opset)  # fmt: skip
    if "decoder" in parts:
        k, t = _dummy_cameras(model, n)
        points = torch.rand(64, 3) * 40 - 20
        dec_in = ["points", "intrinsics", "cam2ego", *names]
        axes = {"points": {0: "P"}, "intrinsics": {0: "N"}, "cam2ego": {0: "N"}, **{v: {0: "N"} for v in names}}
        axes.update({"logits": {1: "P"}, "labels": {0: "P"}, "confidence": {0: "P"}})
        _export(DecoderGraph(model, level_shapes).eval(), (points, k, t, *values), out / "decoder.onnx", dec_in,
                ["logits", "labels", "confidence"], axes, opset)  # fmt: skip
    if check:
        import onnx

        for f in parts:
            onnx.checker.check_model(str(out / f"{f}.onnx"), full_check=True)
    path = out / SIDECAR
    path.write_text(json.dumps(_sidecar(model, level_shapes, opset), indent=2) + "\n")
    return path


def _export(module, args, path: Path, inputs, outputs, axes, opset: int) -> None:
    # The TorchScript exporter: its graphs keep the model's ops as they are (one GridSample per
    # level), with named dynamic axes.
    torch.onnx.export(
        module, args, str(path), input_names=list(inputs), output_names=list(outputs), dynamic_axes=axes,
        opset_version=opset, dynamo=False, do_constant_folding=True,
    )  # fmt: skip


def tensorrt_problems(path: str | os.PathLike) -> list[str]:
    """What in an ONNX file TensorRT 10's ONNX parser would refuse (empty: nothing): an op outside
    `TENSORRT10_OPS` or another domain, and the stated restrictions of the ops used here
    (GridSample on 4D input, reductions with constant axes, Resize's modes, LayerNormalization's
    first output only, MaxPool without indices)."""
    import onnx

    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    g = model.graph
    consts = {i.name for i in g.initializer} | {o for n in g.node if n.op_type == "Constant" for o in n.output}
    ranks = {v.name: len(v.type.tensor_type.shape.dim) for v in [*g.value_info, *g.input, *g.output]}
    out = []
    for n in g.node:
        where = f"{n.op_type} {n.name!r}"
        if n.domain not in ("", "ai.onnx") or n.op_type not in TENSORRT10_OPS:
            out.append(f"{where}: not in TensorRT 10's ONNX operator table")
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        if n.op_type == "GridSample" and ranks.get(n.input[0]) != 4:
            out.append(f"{where}: input of rank {ranks.get(n.input[0])}, TensorRT takes 4D only")
        if n.op_type.startswith("Reduce") and len(n.input) > 1 and n.input[1] not in consts:
            out.append(f"{where}: axes are not a constant")
        if n.op_type == "Resize":
            mode, ctm = attrs.get("mode", b"nearest"), attrs.get("coordinate_transformation_mode", b"half_pixel")
            if mode not in (b"nearest", b"linear") or ctm not in (
                b"half_pixel",
                b"pytorch_half_pixel",
                b"tf_half_pixel_for_nn",
                b"asymmetric",
                b"align_corners",
            ):
                out.append(f"{where}: mode {mode!r} / {ctm!r} unsupported")
            if attrs.get("antialias", 0):
                out.append(f"{where}: antialiasing is unsupported")
        if n.op_type == "LayerNormalization" and len([o for o in n.output if o]) > 1:
            out.append(f"{where}: only the first output is supported")
        if n.op_type == "MaxPool" and len([o for o in n.output if o]) > 1:
            out.append(f"{where}: the indices output is unsupported")
    return out


def read_sidecar(out_dir: str | os.PathLike) -> dict[str, Any]:
    """The sidecar of an export directory; ValueError naming what is missing or wrong."""
    path = Path(out_dir) / SIDECAR
    if not path.is_file():
        raise ValueError(f"{out_dir}: no {SIDECAR} (not an `osp export-onnx` directory)")
    try:
        side = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON: {exc}") from None
    if side.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{path}: sidecar format {side.get('format')!r}, this osp reads {SIDECAR_FORMAT}")
    for part in ("backbone", "decoder"):
        f = Path(out_dir) / side[part]["file"]
        if not f.is_file():
            raise ValueError(f"{out_dir}: {side[part]['file']} is missing")
    return side


def add_arguments(p) -> None:
    """`osp export-onnx`'s arguments."""
    p.add_argument(
        "checkpoint",
        help="osp checkpoint (.pt); 'shipped' = the shipped nuScenes-rig model, 'shipped-anyrig' = the any-rig one",
    )
    p.add_argument("--out", required=True, help="directory for backbone.onnx, decoder.onnx and osp_onnx.json")
    p.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (>= 17; default {OPSET})")


def run(args) -> int:
    """`osp export-onnx`: export a checkpoint and print what was written."""
    import importlib.util
    import sys

    from .checkpoint import CheckpointError, load_model
    from .shipped import anyrig_checkpoint, default_checkpoint

    if importlib.util.find_spec("onnx") is None:
        print("osp export-onnx: needs the onnx package: pip install '.[onnx]' (or `make onnx`)", file=sys.stderr)
        return 2
    shipped = {"shipped": default_checkpoint, "shipped-anyrig": anyrig_checkpoint}
    path = shipped[args.checkpoint]() if args.checkpoint in shipped else args.checkpoint
    try:
        model, _ = load_model(path)
        side = export_onnx(model, args.out, args.opset)
    except (CheckpointError, ValueError) as exc:
        print(f"osp export-onnx: {exc}", file=sys.stderr)
        return 2
    for f in ("backbone.onnx", "decoder.onnx", SIDECAR):
        p = Path(args.out) / f
        problems = tensorrt_problems(p) if f.endswith(".onnx") else []
        trt = "" if not f.endswith(".onnx") else "  TensorRT 10 ops: " + ("; ".join(problems) or "all supported")
        print(f"{p}  {p.stat().st_size / 2**20:.1f} MiB{trt}")
    print(f"preset {model.cfg.name}, opset {args.opset}, input {model.cfg.image_size}, sidecar {side}")
    return 0
