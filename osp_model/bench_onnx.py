"""`osp bench --tables onnx`: the exported model under ONNX Runtime and OpenVINO beside torch.

The shipped model (else random tiny weights) is exported once; every runtime then runs the
same six random images of the rig and the same camera-visible PoIs, their repeats taken in
turn (`timed_interleaved`), so the ratios come from one run. Differences are to torch's.
"""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import numpy as np
import torch

from .bench import BenchContext, Table, _shipped_or_random, _visible_points, rig_cameras, timed_interleaved

POINTS = (20_000, 79_000)  # a 40 x 40 m region's visible PoIs, the default grid's (both ~ these)


def _runners(model, export_dir: str, images, cams, pts_sets):
    """runtime -> (backbone fn, {n: decoder fn}) for torch (fused) and the installed runtimes."""
    from .onnx_runtime import OnnxModel

    with torch.inference_mode():
        memory = model.encode(images, cams)
    out = {
        "torch (fused)": (
            lambda: model.encode(images, cams),
            {n: (lambda p=p: model.predict(memory, p)) for n, p in pts_sets.items()},
        )
    }
    for rt in ("onnxruntime", "openvino"):
        if importlib.util.find_spec(rt) is None:
            continue
        om = OnnxModel(export_dir, rt, threads=torch.get_num_threads())
        mem = om.encode(images, cams)
        out[rt] = (
            lambda om=om: om.encode(images, cams),
            {n: (lambda om=om, mem=mem, p=p: om.predict(mem, p)) for n, p in pts_sets.items()},
        )
    return out


def _logits(model, export_dir: str, runtime: str, images, cams, pts) -> np.ndarray:
    """Last-layer logits (P, C) of `runtime` on these inputs."""
    if runtime.startswith("torch"):
        with torch.inference_mode():
            return model.decode(model.encode(images, cams), pts[None])[-1][0].numpy()
    from .onnx_runtime import OnnxModel

    om = OnnxModel(export_dir, runtime, threads=torch.get_num_threads())
    mem = om.encode(images, cams)
    return np.concatenate([om.decode_logits(mem, pts[s : s + 16384].numpy())[0][-1] for s in range(0, len(pts), 16384)])


def table_onnx_runtimes(ctx: BenchContext) -> Table:
    """Backbone and decoder time per set, torch (fused) vs ONNX Runtime vs OpenVINO (CPU)."""
    from .onnx_export import export_onnx

    t = Table(
        "11. The exported model: torch (fused) vs ONNX Runtime vs OpenVINO (six cameras, float32)",
        ["runtime", "backbone (s)", *[f"decoder {n // 1000}k PoIs (s)" for n in POINTS],
         "vs torch (backbone / decoder 79k)", "max |logit diff| (79k)", "PoIs > 1e-4", "labels equal"],
    )  # fmt: skip
    if importlib.util.find_spec("onnx") is None:
        t.notes.append("onnx is not installed, so nothing was measured: pip install '.[onnx]' (or `make onnx`)")
        return t
    model, what = _shipped_or_random(ctx)
    model.set_backbone_runtime("fp32")  # the graphs hold the exact model
    cfg = model.cfg
    torch.manual_seed(0)
    images = torch.randn(1, 6, 3, *cfg.image_size)
    cams = rig_cameras(cfg, torch.device("cpu"))
    pts_sets = {n: _visible_points(cfg, n) for n in POINTS}
    with tempfile.TemporaryDirectory(prefix="osp-bench-onnx-") as tmp:
        export_onnx(model, tmp)
        runners = _runners(model, tmp, images, cams, pts_sets)
        reps = 1 if ctx.quick else ctx.repeats
        bb = timed_interleaved({k: v[0] for k, v in runners.items()}, reps, ctx.device)
        dec = {n: timed_interleaved({k: v[1][n] for k, v in runners.items()}, reps, ctx.device) for n in POINTS}
        big = pts_sets[POINTS[-1]]
        ref = _logits(model, tmp, "torch", images, cams, big)
        base_bb, base_dec = bb["torch (fused)"][0], dec[POINTS[-1]]["torch (fused)"][0]
        for rt in runners:
            got = ref if rt.startswith("torch") else _logits(model, tmp, rt, images, cams, big)
            diff = np.abs(got - ref).max(-1)
            agree = float((got.argmax(-1) == ref.argmax(-1)).mean())
            t.rows.append(
                [rt, f"{bb[rt][0]:.3f}", *[f"{dec[n][rt][0]:.3f}" for n in POINTS],
                 f"{bb[rt][0] / base_bb:.2f}x / {dec[POINTS[-1]][rt][0] / base_dec:.2f}x",
                 f"{diff.max():.1e}", f"{int((diff > 1e-4).sum())} of {len(diff)}", f"{100 * agree:.3f} %"]
            )  # fmt: skip
    t.notes += [
        f"{what}, {cfg.name} at {cfg.image_size[1]}x{cfg.image_size[0]}, random images, the nuScenes rig; "
        f"{torch.get_num_threads()} threads each; medians of {reps} interleaved repeat(s)",
        "torch: fp32 backbone, the fused decoder on the hit pairs; the graphs: the dense masked attention "
        "(every point x every camera), so their decoder does ~6x the sampling of the hit pairs",
        "ratios > 1x: slower than torch. Missing runtimes are left out: pip install '.[onnx]'",
    ]
    return t


def table_onnx_paper_backbone(ctx: BenchContext) -> Table:
    """The official 4-level R101 (DCNv2 in C4, C5) backbone graph at 1600x928, random weights."""
    from .config import get_preset
    from .model import OSP
    from .onnx_export import BackboneGraph, export_onnx
    from .onnx_runtime import _Session

    t = Table(
        "12. The exported backbone at paper size: official_r101_full, 1600x928, one camera, random weights",
        ["runtime", "time (s)", "vs torch", "max |value diff|", "max relative"],
    )
    if importlib.util.find_spec("onnx") is None:
        t.notes.append("onnx is not installed, so nothing was measured: pip install '.[onnx]' (or `make onnx`)")
        return t
    torch.manual_seed(0)
    model = OSP(get_preset("official_r101_full")).eval()
    with torch.no_grad():  # deformable convs off the regular grid (a fresh one has zero offsets)
        for m in model.modules():
            if hasattr(m, "conv_offset"):
                m.conv_offset.weight.normal_(0, 0.01)
                m.conv_offset.bias.normal_(0, 0.5)
    x = torch.randn(1, 3, *model.cfg.image_size) * 50
    slots = torch.zeros(1, dtype=torch.long)
    with tempfile.TemporaryDirectory(prefix="osp-bench-onnx-") as tmp, torch.inference_mode():
        export_onnx(model, tmp, parts=("backbone",))
        graph = BackboneGraph(model)
        fns = {"torch (fp32)": lambda: [v.numpy() for v in graph(x, slots)]}
        for rt in ("onnxruntime", "openvino"):
            if importlib.util.find_spec(rt) is not None:
                sess = _Session(Path(tmp) / "backbone.onnx", rt, torch.get_num_threads(), None)
                fns[rt] = lambda s=sess: s.run({"images": x.numpy(), "camera_slots": slots.numpy()})
        res = timed_interleaved(fns, 1, ctx.device, warmup=0)
    base, ref = res["torch (fp32)"]
    for rt, (tm, out) in res.items():
        diff = max(float(np.abs(a - b).max()) for a, b in zip(ref, out, strict=True))
        rel = max(float(np.abs(a - b).max() / np.abs(a).max()) for a, b in zip(ref, out, strict=True))
        t.rows.append([rt, f"{tm:.1f}", f"{tm / base:.2f}x", f"{diff:.1e}", f"{rel:.1e}"])
    t.notes.append(
        f"all {len(ref)} value maps (3 attention modules x 4 levels); one timed call each, no warm-up; "
        f"{torch.get_num_threads()} threads"
    )
    return t
