"""`osp bench`: how osp's cost grows with its work, measured side by side in one process.

Every table runs its variants in the same process on the same inputs, reports medians
over repeats after a warm-up, and derives ratios only from figures of the same run. The
markdown goes to stdout and to `docs/benchmarks.md` (with the machine it ran on).
Tables that need other parts of osp (a trained checkpoint, ROS, bags) register
themselves in TABLES from their own modules' functions.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from .config import OSPConfig, get_preset
from .decoder import make_hit_pairs
from .deformable_attention import ms_deform_attn, ms_deform_attn_hits
from .geometry import Cameras
from .model import OSP
from .pois import grid_centers, visible_grid
from .rig import rig_arrays


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        out = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |", "|" + "---|" * len(self.header)]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        if self.notes:
            out += [""] + [f"- {n}" for n in self.notes]
        return "\n".join(out) + "\n"


@dataclass
class BenchContext:
    device: torch.device
    quick: bool
    repeats: int
    checkpoint: str | None = None
    data: str | None = None


def timed(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> float:
    """Median wall time of fn over repeats, after warm-up calls."""
    return timed_result(fn, repeats, device, warmup)[0]


def timed_result(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> tuple[float, object]:
    """(median wall time of fn over repeats after warm-up calls, fn's last result)."""
    for _ in range(warmup):
        fn()
    ts = []
    out = None
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


class PeakMemory:
    """Peak memory above the start of a block: CUDA allocator stats, or sampled RSS on CPU."""

    def __init__(self, device: torch.device):
        self.device = device
        self.peak = 0

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def __enter__(self):
        if self.device.type != "cuda":
            try:  # hand freed heap back to the OS so that RSS growth is this block's own
                import ctypes

                ctypes.CDLL("libc.so.6").malloc_trim(0)
            except OSError:
                pass
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
        else:
            self.base = self._rss()
            self._stop = False
            self._max = self.base

            def poll():
                while not self._stop:
                    self._max = max(self._max, self._rss())
                    time.sleep(0.002)

            self._thread = threading.Thread(target=poll, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated() - self.base
        else:
            self._stop = True
            self._thread.join()
            self.peak = max(self._max, self._rss()) - self.base


def rig_cameras(cfg: OSPConfig, device: torch.device) -> Cameras:
    """The nuScenes rig scaled to a preset's input size."""
    h, w = cfg.image_size
    k, t, (h0, _) = rig_arrays(w / 1600)
    k[:, 1] *= h / h0
    return Cameras.from_numpy(k, t, (h, w)).to(device)


def _model_and_memory(ctx: BenchContext, cfg: OSPConfig):
    torch.manual_seed(0)
    model = OSP(cfg).eval().to(ctx.device)
    cams = rig_cameras(cfg, ctx.device)
    images = torch.randn(1, 6, 3, *cfg.image_size, device=ctx.device)
    with torch.inference_mode():
        memory = model.encode(images, cams)
    return model, cams, images, memory


def _visible_points(cfg: OSPConfig, n: int, seed: int = 0) -> torch.Tensor:
    h, w = cfg.image_size
    k, t, (h0, _) = rig_arrays(w / 1600)
    k[:, 1] *= h / h0
    pool = visible_grid(k, t, (h, w))
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pool), size=n, replace=n > len(pool))
    jitter = rng.uniform(-0.19, 0.19, size=(n, 3)).astype(np.float32)
    return torch.as_tensor(pool[idx] + jitter)


def table_decoder_scaling(ctx: BenchContext) -> Table:
    cfg = get_preset("tiny")
    model, _, _, memory = _model_and_memory(ctx, cfg)
    sizes = [2000, 8000, 32000, 128000]
    t = Table(
        "1. Decoder scaling (tiny preset, cached image features, visible PoIs)",
        ["PoIs", "time (s)", "ms per 1k PoIs", "peak memory (MiB)"],
    )
    times = {}
    for n in sizes:
        pts = _visible_points(cfg, n).to(ctx.device)
        reps = max(1, ctx.repeats if n <= 32000 else ctx.repeats // 2)
        with PeakMemory(ctx.device) as pm:
            model.predict(memory, pts, chunk_size=16384)
        times[n] = timed(partial(model.predict, memory, pts, chunk_size=16384), reps, ctx.device, warmup=0)
        t.rows.append([f"{n:,}", f"{times[n]:.3f}", f"{1000 * times[n] / n * 1000:.2f}", f"{pm.peak / 2**20:.0f}"])
    ratio = times[128000] / (64 * times[2000])
    verdict = "met" if ratio <= 1.3 else "MISSED"
    t.notes.append(f"linearity t(128k) / (64 * t(2k)) = {ratio:.2f} (target <= 1.3: {verdict})")
    t.notes.append("points run in chunks of 16,384, so memory is bounded by the chunk, not the request")
    return t


def table_attention_paths(ctx: BenchContext) -> Table:
    cfg = get_preset("tiny")
    torch.manual_seed(0)
    cams = rig_cameras(cfg, ctx.device)
    n_pts = 8000
    pts = _visible_points(cfg, n_pts).to(ctx.device)
    nh, nl, npnt, d = cfg.num_heads, cfg.num_levels, cfg.num_points, cfg.embed_dim // cfg.num_heads
    h, w = cfg.image_size
    shapes = [(h // s, w // s) for s in (8, 16, 32, 64)[:nl]]
    num_cams = 6
    value = torch.randn(num_cams, sum(a * b for a, b in shapes), nh, d, device=ctx.device)
    levels = [
        v.permute(0, 2, 3, 1).reshape(num_cams, nh, d, a, b).contiguous()
        for v, (a, b) in zip(value.split([a * b for a, b in shapes], 1), shapes, strict=False)
    ]
    from .geometry import project_points

    proj = project_points(pts, cams.intrinsics[0], cams.cam2ego[0], (h, w))
    uv = proj.uv / proj.uv.new_tensor([w, h])  # (N, Q, 2)
    offsets = torch.randn(n_pts, nh, nl, npnt, 2, device=ctx.device) * 0.02
    weights = torch.rand(n_pts, nh, nl * npnt, device=ctx.device).softmax(-1).view(n_pts, nh, nl, npnt)
    pairs = make_hit_pairs(pts, torch.zeros(n_pts, dtype=torch.long, device=ctx.device), cams)

    def reference():
        locs = uv[:, :, None, None, None, :] + offsets[None]
        out = ms_deform_attn(value, shapes, locs, weights[None].expand(num_cams, -1, -1, -1, -1))  # (N, Q, E)
        hit = proj.hit.to(out.dtype)
        return (out * hit[..., None]).sum(0) / hit.sum(0).clamp(min=1)[:, None]

    def hits():
        locs = pairs.uv[:, None, None, None, :] + offsets[pairs.point]
        out = ms_deform_attn_hits(levels, pairs.camera, locs, weights[pairs.point])
        slots = out.new_zeros(n_pts, out.shape[1]).index_add_(0, pairs.point, out)
        return slots / torch.bincount(pairs.point, minlength=n_pts).clamp(min=1)[:, None]

    with torch.inference_mode():
        diff = (reference() - hits()).abs().max().item()
        t_ref = timed(reference, ctx.repeats, ctx.device)
        t_hit = timed(hits, ctx.repeats, ctx.device)
    t = Table(
        "2. Attention paths (8,000 points, six cameras, tiny preset sizes)", ["path", "time (ms)", "pairs sampled"]
    )
    t.rows.append(["reference, all cameras", f"{1000 * t_ref:.1f}", f"{num_cams * n_pts:,}"])
    t.rows.append(["hit pairs only", f"{1000 * t_hit:.1f}", f"{pairs.point.numel():,}"])
    speedup = t_ref / t_hit
    t.notes.append(
        f"speed-up {speedup:.2f}x (target >= 2x: {'met' if speedup >= 2 else 'MISSED'}); max |difference| {diff:.2e}"
    )
    return t


def table_region_queries(ctx: BenchContext) -> Table:
    cfg = get_preset("tiny")
    model, _, _, memory = _model_and_memory(ctx, cfg)
    voxel = 0.8 if ctx.quick else 0.4  # --quick: every other standard voxel centre per axis
    t = Table(
        f"3. Region queries ({voxel} m grid, tiny preset, cached features)",
        ["region", "PoIs", "decoder time (s)", "time share", "area share", "time share / area share"],
    )
    res = {}
    for side in (20, 40, 80):
        pts = torch.as_tensor(grid_centers((-side / 2, -side / 2, -1.0, side / 2, side / 2, 5.4), voxel)).to(ctx.device)
        reps = ctx.repeats if side < 80 else max(1, ctx.repeats // 2)
        res[side] = (pts.shape[0], timed(partial(model.predict, memory, pts), reps, ctx.device))
    full = res[80][1]
    worst = 0.0
    for side, (n, tm) in res.items():
        share, area = tm / full, (side / 80) ** 2
        worst = max(worst, share / area)
        t.rows.append(
            [f"{side} x {side} m", f"{n:,}", f"{tm:.3f}", f"{share:.3f}", f"{area:.3f}", f"{share / area:.2f}"]
        )
    t.notes.append(f"worst time share / area share {worst:.2f} (target <= 1.5: {'met' if worst <= 1.5 else 'MISSED'})")
    t.notes.append(
        "points no camera sees (above and right beside the ego) cost only the position encoder and the "
        "head, so small regions around the ego are cheaper per point"
    )
    if ctx.quick:
        t.notes.append(
            "--quick uses a 0.8 m grid (1/8 of the points of the standard 0.4 m grid); the full run uses 0.4 m"
        )
    return t


def table_backbone_split(ctx: BenchContext) -> Table:
    t = Table(
        "5. Backbone vs decoder split of one frame (six images, random weights)",
        ["preset", "input", "PoIs", "backbone + value maps (s)", "decoder (s)", "decoder share"],
    )
    for name in ("tiny", "paper_r101"):
        cfg = get_preset(name)
        torch.manual_seed(0)
        model = OSP(cfg).eval().to(ctx.device)
        cams = rig_cameras(cfg, ctx.device)
        images = torch.randn(1, 6, 3, *cfg.image_size, device=ctx.device)
        n = 20000 if not (ctx.quick and name == "paper_r101") else 8000
        pts = _visible_points(cfg, n).to(ctx.device)
        reps = ctx.repeats if name == "tiny" else (1 if ctx.quick else max(1, ctx.repeats // 2))
        warm = 0 if (ctx.quick and name == "paper_r101") else 1  # one r101 pass is ~17 s on 2 cores
        with torch.inference_mode():
            t_enc, memory = timed_result(partial(model.encode, images, cams), reps, ctx.device, warmup=warm)
            t_dec = timed(partial(model.predict, memory, pts), reps, ctx.device, warmup=1)
        t.rows.append(
            [
                name,
                f"{cfg.image_size[1]}x{cfg.image_size[0]}",
                f"{n:,}",
                f"{t_enc:.2f}",
                f"{t_dec:.2f}",
                f"{t_dec / (t_enc + t_dec):.0%}",
            ]
        )
        model = memory = None  # free the large preset before the next
    if ctx.quick:
        t.notes.append(
            "--quick: paper_r101 at 8,000 PoIs and one backbone pass without warm-up (a pass is ~17 s on 2 cores)"
        )
    return t


def _held_out_split(ctx: BenchContext, frames: int, tmp: str):
    """The held-out data set: `--data` (its infos_val.json), else a few val-split scenes
    generated now with the recipe of the shipped model's held-out split (seed 1, scale 0.18)."""
    from .data.scene import KEYFRAME_INTERVAL
    from .data.world import generate_split

    if ctx.data:
        return ctx.data, "infos_val.json", f"{ctx.data} (infos_val.json)"
    scenes = 2
    per_scene = -(-frames // scenes)
    generate_split(
        tmp,
        "val",
        num_scenes=scenes,
        seed=1,
        scale=0.18,
        frames_per_scene=per_scene * KEYFRAME_INTERVAL,
        keyframes_only=True,
        workers=min(2, os.cpu_count() or 1),
    )
    return (
        tmp,
        "infos_val.json",
        f"{scenes} val-split scenes of the synthetic world (seed 1, scale 0.18), generated for this run",
    )


def table_gated_inference(ctx: BenchContext) -> Table:
    """Point-layer work, time and mIoU of confidence-gated inference against full inference."""
    import tempfile

    from .checkpoint import load_model
    from .data.occ3d import Occ3DDataset
    from .evaluate import encode_item, labels_volume, scored_voxels
    from .metrics import OccupancyMetric
    from .pois import grid_shape
    from .shipped import default_checkpoint

    model, _ = load_model(ctx.checkpoint or default_checkpoint(), map_location=ctx.device)
    model.eval().to(ctx.device)
    cfg = model.cfg
    thresholds = [None, 0.8, 0.9, 0.95]
    frames = 4 if ctx.quick else 16
    stride = 4 if ctx.quick else 1
    with tempfile.TemporaryDirectory(prefix="osp-bench-") as tmp:
        root, info, source = _held_out_split(ctx, frames, tmp)
        ds = Occ3DDataset(root, os.path.join(root, info), cfg, train=False)
        picks = np.unique(
            np.linspace(0, len(ds) - 1, min(frames, len(ds))).round().astype(int)
        )  # spread over the split
        centres = grid_centers(cfg.scene_range, 0.4)
        keep = np.ones(grid_shape(cfg.scene_range, 0.4), bool)
        metrics = {th: OccupancyMetric() for th in thresholds}
        t_dec = {th: 0.0 for th in thresholds}
        work = {th: 0.0 for th in thresholds}
        t_enc, n_points = 0.0, 0
        for j, i in enumerate(picks):
            item = ds[int(i)]
            mask, sem, idx = scored_voxels(item, keep)
            if stride > 1:  # every stride-th scored voxel; the same voxels for every threshold
                mask = np.zeros(mask.size, bool)
                idx = idx[::stride]
                mask[idx] = True
                mask = mask.reshape(sem.shape)
            pts = torch.as_tensor(centres[idx]).to(ctx.device)
            t, memory = timed_result(
                partial(encode_item, model, item, ctx.device), 1, ctx.device, warmup=1 if j == 0 else 0
            )
            t_enc += t
            n_points += len(idx)
            for th in thresholds:
                t, pred = timed_result(
                    partial(model.predict, memory, pts, confidence_threshold=th),
                    1,
                    ctx.device,
                    warmup=1 if j == 0 else 0,
                )
                t_dec[th] += t
                work[th] += pred.work_fraction * len(idx)
                metrics[th].update(labels_volume(pred.labels, idx, sem.shape), sem, mask)
    full_miou = metrics[None].summary()["mIoU"]
    t = Table(
        f"4. Confidence-gated inference ({cfg.name} checkpoint, {len(picks)} held-out frames, camera-visible "
        "Occ3D voxels)",
        ["threshold", "point-layer work", "decoder time ratio", "frame time ratio", "mIoU", "mIoU change"],
    )
    for th in thresholds:
        m = metrics[th].summary()["mIoU"]
        frame_ratio = (t_enc + t_dec[th]) / (t_enc + t_dec[None])
        t.rows.append(
            [
                "full (none)" if th is None else f"{th:g}",
                f"{work[th] / n_points:.3f}",
                f"{t_dec[th] / t_dec[None]:.2f}",
                f"{frame_ratio:.2f}",
                f"{m:.2f}",
                "-" if th is None else f"{m - full_miou:+.2f}",
            ]
        )
    sub = f", every {stride}th camera-visible voxel (--quick)" if stride > 1 else ""
    t.notes.append(
        f"data: {source}; {n_points:,} scored voxels{sub}, about {n_points // max(1, len(picks)):,} PoIs per frame"
    )
    t.notes.append(
        "point-layer work = decoder layers run per point / layers of full inference; a point leaves after "
        "the layer whose max softmax reaches the threshold"
    )
    t.notes.append(
        "paper (its 'Adaptability of OSP' table): threshold 0.9 gives 0.93x relative computation for -0.33 "
        "mIoU (39.41 -> 39.08) on Occ3D-nuScenes; here most camera-visible voxels are confidently free "
        "after the first layer, so far more points leave early"
    )
    return t


TABLES: dict[str, Callable[[BenchContext], Table]] = {
    "decoder": table_decoder_scaling,
    "attention": table_attention_paths,
    "regions": table_region_queries,
    "gated": table_gated_inference,
    "backbone": table_backbone_split,
}


def machine_line(device: torch.device) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    return f"{cpu}; {os.cpu_count()} cores; torch {torch.__version__}; {torch.get_num_threads()} threads; device {dev}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="fewer repeats and smaller cases (< 2 min on 2 cores)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--tables", default=",".join(TABLES), help=f"comma-separated subset of: {', '.join(TABLES)}")
    p.add_argument("--repeats", type=int, help="timing repeats (default 5, quick 3)")
    p.add_argument("--checkpoint", help="checkpoint for the tables that need a trained model")
    p.add_argument("--data", help="data root for the tables that score mIoU")
    p.add_argument("--out", default="docs/benchmarks.md", help="markdown output ('' to skip)")


def run(args: argparse.Namespace) -> int:
    if args.device == "cuda" and not torch.cuda.is_available():
        print("osp bench: --device cuda, but torch sees no CUDA device (this torch is " + torch.__version__ + ")")
        return 2
    device = torch.device(args.device)
    ctx = BenchContext(device, args.quick, args.repeats or (3 if args.quick else 5), args.checkpoint, args.data)
    names = [n.strip() for n in args.tables.split(",") if n.strip()]
    unknown = [n for n in names if n not in TABLES]
    if unknown:
        print(f"osp bench: unknown tables {unknown}; known: {list(TABLES)}")
        return 2
    parts = [
        f"Machine: {machine_line(device)}.",
        f"Command: `osp bench {'--quick ' if args.quick else ''}--device {args.device} --tables {','.join(names)}`",
        "",
    ]
    for name in names:
        table = TABLES[name](ctx)
        md = table.markdown()
        print(md, flush=True)
        parts.append(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text("# osp benchmarks\n\n" + "\n".join(parts))
    return 0
