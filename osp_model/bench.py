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

from .backbone_runtime import native_bf16
from .backbone_runtime import prepare as prepare_backbone
from .backbone_runtime import run as run_backbone
from .config import OSPConfig, get_preset
from .decoder import make_hit_pairs
from .deformable_attention import (
    fused_available,
    fused_status,
    ms_deform_attn_fused,
    ms_deform_attn_hits,
    ms_deform_attn_pairs,
    pack_values,
)
from .geometry import Cameras
from .model import OFFICIAL_EXIT_SHARES, OSP
from .pois import grid_centers, visible_grid
from .rig import rig_arrays
from .shipped import SHIPPED_SCALE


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


def timed_interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, device: torch.device, warmup: int = 1, rewarm: bool = False
) -> dict[str, tuple[float, object]]:
    """Median wall time and last result of each fn, their repeats taken in turn (a b a b ...),
    so that a change of machine load between variants shifts all of them alike. `rewarm`: an
    untimed call of the same fn before each timed one (a a* b b* ...), so that no variant is
    timed in the state the other left (caches, freed memory)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    ts: dict[str, list[float]] = {name: [] for name in fns}
    out: dict[str, object] = {}
    for _ in range(repeats):
        for name, fn in fns.items():
            if rewarm:
                fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            out[name] = fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            ts[name].append(time.perf_counter() - t)
    return {name: (statistics.median(v), out[name]) for name, v in ts.items()}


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


def _paths(ctx: BenchContext) -> list[str]:
    """The decoder paths to compare: today's hit path, and the fused one where it runs."""
    return ["hits"] + (["fused"] if fused_available(ctx.device) else [])


def _shipped_or_random(ctx: BenchContext) -> tuple[OSP, str]:
    """The shipped tiny model (trained sampling offsets and weights), else a random tiny one."""
    from .checkpoint import load_model
    from .shipped import default_checkpoint

    path = ctx.checkpoint or default_checkpoint()
    if Path(path).exists():
        model, _ = load_model(path, map_location=ctx.device)
        return model.eval().to(ctx.device), f"checkpoint {Path(path).name}"
    torch.manual_seed(0)
    return OSP(get_preset("tiny")).eval().to(ctx.device), "random weights"


def _predict_on(model: OSP, path: str, memory, pts):
    """predict on attention path `path`; `pts` may be a PointPlan made on that path."""
    model.set_attention(path)
    return model.predict(memory, pts, chunk_size=16384)


def table_decoder_scaling(ctx: BenchContext) -> Table:
    model, source = _shipped_or_random(ctx)
    cfg = model.cfg
    cams = rig_cameras(cfg, ctx.device)
    torch.manual_seed(0)
    images = torch.randn(1, 6, 3, *cfg.image_size, device=ctx.device)
    with torch.inference_mode():
        memory = model.encode(images, cams)
    paths = _paths(ctx)
    new = paths[-1]
    sizes = [2000, 20000, 128000] if ctx.quick else [2000, 8000, 20000, 32000, 128000]
    t = Table(
        f"1. Decoder: today's hit path vs the {new} path ({cfg.name} preset, {source}, cached image features, "
        "visible PoIs)",
        [
            "PoIs",
            "hits (s)",
            f"{new} (s)",
            "speed-up",
            f"{new}, planned PoIs (s)",
            "speed-up planned",
            f"{new} ms per 1k PoIs",
            f"{new} peak memory (MiB)",
        ],
    )
    times: dict[tuple[str, int], float] = {}
    diff = None
    planned = f"{new}, planned"
    for n in sizes:
        pts = _visible_points(cfg, n).to(ctx.device)
        reps = max(1, ctx.repeats if n <= 32000 else ctx.repeats // 2)
        # --quick: today's path only where the target is.
        run = [p for p in paths if not (p == "hits" and ctx.quick and n != 20000)]
        fns = {p: partial(_predict_on, model, p, memory, pts) for p in run}
        model.set_attention(new)
        fns[planned] = partial(_predict_on, model, new, memory, model.plan_points(pts, cams, chunk_size=16384))
        for path, (tm, _) in timed_interleaved(fns, reps, ctx.device, rewarm="hits" in fns).items():
            times[path, n] = tm
        with PeakMemory(ctx.device) as pm:
            model.predict(memory, pts, chunk_size=16384)
        if n == 20000 and len(paths) > 1:
            with torch.inference_mode():
                logits = []
                for path in paths:
                    model.set_attention(path)
                    logits.append(model.decode(memory, pts[None])[-1])
            diff = (logits[0] - logits[1]).abs().max().item()
        old = times.get(("hits", n))
        t.rows.append(
            [
                f"{n:,}",
                f"{old:.3f}" if old is not None else "-",
                f"{times[new, n]:.3f}",
                f"{old / times[new, n]:.2f}x" if old is not None else "-",
                f"{times[planned, n]:.3f}",
                f"{old / times[planned, n]:.2f}x" if old is not None else "-",
                f"{1000 * times[new, n] / n * 1000:.2f}",
                f"{pm.peak / 2**20:.0f}",
            ]
        )
    model.set_attention(None)
    _decoder_scaling_notes(t, times, new, diff, ctx.device)
    return t


def _decoder_scaling_notes(t: Table, times: dict, new: str, diff: float | None, device: torch.device) -> None:
    """Table 1's verdicts (speed-up, agreement, linearity) and how it was measured."""
    if diff is not None:
        r = times["hits", 20000] / times[new, 20000]
        t.notes.append(
            f"20,000 PoIs: {new} {r:.2f}x faster than hits (target >= 4x: {'met' if r >= 4 else 'MISSED'}); "
            f"max |logit difference| {diff:.1e} (target <= 1e-4: {'met' if diff <= 1e-4 else 'MISSED'})"
        )
    else:
        t.notes.append(f"the fused path is not available here ({fused_status(device)}): hits only")
    ratio = times[new, 128000] / (64 * times[new, 2000])
    verdict = "met" if ratio <= 1.3 else "MISSED"
    t.notes.append(f"linearity of {new}: t(128k) / (64 * t(2k)) = {ratio:.2f} (target <= 1.3: {verdict})")
    t.notes.append(
        f"planned PoIs: `OSP.plan_points` made once, as the node keeps its PoIs' work between sets (their "
        f"position encoding, the first attention's rows, the hit pairs); {new} alone recomputes it every call, "
        "as a service query does; the 4x target is judged on that one"
    )
    t.notes.append("points run in chunks of 16,384, so memory is bounded by the chunk, not the request")
    t.notes.append(
        "at 20,000 PoIs both paths are timed in turn, each timed call after an untimed one of the same path "
        "(the hit path's large temporaries otherwise slowed the fused call after them)"
    )


def _attention_case(ctx: BenchContext, cfg: OSPConfig, n_pts: int):
    """Paper-size value maps of six cameras, visible points, their hit pairs, raw offsets and logits."""
    nh, nl, npnt, d = cfg.num_heads, cfg.num_levels, cfg.num_points, cfg.embed_dim // cfg.num_heads
    h, w = cfg.image_size
    shapes = [(-(-h // s), -(-w // s)) for s in (8, 16, 32, 64)[:nl]]
    gen = torch.Generator().manual_seed(0)
    levels = [torch.randn(6, nh, d, a, b, generator=gen).to(ctx.device) for a, b in shapes]
    pts = _visible_points(cfg, n_pts).to(ctx.device)
    pairs = make_hit_pairs(pts, torch.zeros(n_pts, dtype=torch.long, device=ctx.device), rig_cameras(cfg, ctx.device))
    offsets = (torch.randn(n_pts, nh * nl * npnt * 2, generator=gen) * 3).to(ctx.device)  # level pixels
    logits = torch.randn(n_pts, nh * nl * npnt, generator=gen).to(ctx.device)
    return levels, shapes, pairs, offsets, logits


def table_attention_paths(ctx: BenchContext) -> Table:
    cfg = get_preset("paper_r101")
    n_pts = 8000 if ctx.quick else 20000
    levels, shapes, pairs, offsets, logits = _attention_case(ctx, cfg, n_pts)
    nh, nl, npnt = cfg.num_heads, cfg.num_levels, cfg.num_points
    k = pairs.point.numel()
    size = offsets.new_tensor([[w, h] for h, w in shapes])
    weights = logits.view(-1, nh, nl * npnt).softmax(-1).view(-1, nh, nl, npnt)
    packed = pack_values(levels)

    def locations():
        off = offsets.view(-1, nh, nl, npnt, 2)[pairs.point] / size[None, None, :, None, :]
        return pairs.uv[:, None, None, None, :] + off

    def reference():
        return ms_deform_attn_pairs(levels, pairs.camera, locations(), weights[pairs.point])

    def hits():
        return ms_deform_attn_hits(levels, pairs.camera, locations(), weights[pairs.point])

    def fused():
        return ms_deform_attn_fused(packed, shapes, pairs.camera, pairs.point, pairs.uv, offsets, logits, logits=True)

    cases = [("reference (ms_deform_attn, grid_sample per camera)", reference), ("hits (today's path)", hits)]
    if fused_available(ctx.device):
        cases.append(("fused", fused))
    t = Table(
        f"2. Attention alone, paper-size head ({nh} heads, {nl} levels, {npnt} points, {cfg.embed_dim} channels, "
        f"{cfg.image_size[1]}x{cfg.image_size[0]} maps), {n_pts:,} points in six cameras",
        ["path", "time (ms)", "pairs sampled", "us per pair", "speed-up per pair vs reference", "max |difference|"],
    )
    with torch.inference_mode():
        ref_out = reference()
        res = timed_interleaved(dict(cases), ctx.repeats, ctx.device)
        t_ref = res[cases[0][0]][0]
        for name, _ in cases:
            tm, out = res[name]
            t.rows.append(
                [
                    name,
                    f"{1000 * tm:.1f}",
                    f"{k:,}",
                    f"{1e6 * tm / k:.2f}",
                    f"{t_ref / tm:.2f}x",
                    f"{(out - ref_out).abs().max().item():.1e}",
                ]
            )
    if len(cases) == 3:
        r = float(t.rows[2][4][:-1])
        t.notes.append(
            f"fused vs ms_deform_attn on the same pairs: {r:.2f}x per pair "
            f"(target >= 10x: {'met' if r >= 10 else 'MISSED'})"
        )
    t.notes.append(
        "each path gets the same raw offsets (level pixels) and logits; reference and hits include making "
        "their per-pair grids and softmax weights, fused takes the raw rows"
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
        "5. Backbone vs decoder split of one frame (six images, random weights, the node's default backbone "
        "runtime and attention path)",
        ["preset", "input", "backbone runtime", "PoIs", "backbone + value maps (s)", "decoder (s)", "decoder share"],
    )
    # --quick on CPU: tiny only (one paper_r101 backbone pass at 1600x928 takes 30-35 s on two
    # cores, most of it the deformable convolutions in torch's ops, bf16 or not).
    presets = ("tiny",) if ctx.quick and ctx.device.type == "cpu" else ("tiny", "paper_r101")
    for name in presets:
        cfg = get_preset(name)
        torch.manual_seed(0)
        model = OSP(cfg).eval().to(ctx.device)
        runtime = model.set_backbone_runtime("auto")
        cams = rig_cameras(cfg, ctx.device)
        images = torch.randn(1, 6, 3, *cfg.image_size, device=ctx.device)
        n = 20000 if not (ctx.quick and name == "paper_r101") else 8000
        pts = _visible_points(cfg, n).to(ctx.device)
        reps = ctx.repeats if name == "tiny" else (1 if ctx.quick else max(1, ctx.repeats // 2))
        warm = 0 if (ctx.quick and name == "paper_r101") else 1
        with torch.inference_mode():
            t_enc, memory = timed_result(partial(model.encode, images, cams), reps, ctx.device, warmup=warm)
            t_dec = timed(partial(model.predict, memory, pts), reps, ctx.device, warmup=1)
        t.rows.append(
            [
                name,
                f"{cfg.image_size[1]}x{cfg.image_size[0]}",
                runtime,
                f"{n:,}",
                f"{t_enc:.2f}",
                f"{t_dec:.2f}",
                f"{t_dec / (t_enc + t_dec):.0%}",
            ]
        )
        model = memory = None  # free the large preset before the next
    if ctx.quick and "paper_r101" not in presets:
        t.notes.append("--quick on CPU: tiny only (a paper_r101 backbone pass at 1600x928 is 30-35 s on 2 cores)")
    elif ctx.quick:
        t.notes.append("--quick: paper_r101 at 8,000 PoIs and one backbone pass without warm-up")
    return t


def _held_out_split(ctx: BenchContext, frames: int, tmp: str):
    """The held-out data set: `--data` (its infos_val.json), else a few val-split scenes
    generated now with the recipe of the shipped model's held-out split (seed 1, SHIPPED_SCALE)."""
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
        scale=SHIPPED_SCALE,
        frames_per_scene=per_scene * KEYFRAME_INTERVAL,
        keyframes_only=True,
        workers=min(2, os.cpu_count() or 1),
    )
    return (
        tmp,
        "infos_val.json",
        f"{scenes} val-split scenes of the synthetic world (seed 1, scale {SHIPPED_SCALE:g}), generated for this run",
    )


@dataclass
class _GatedRun:
    """Per threshold: the metric, decoder seconds and point-layer work; encoder seconds, points."""

    thresholds: list
    metrics: dict = field(default_factory=dict)
    t_dec: dict = field(default_factory=dict)
    work: dict = field(default_factory=dict)
    t_enc: float = 0.0
    n_points: int = 0

    def __post_init__(self) -> None:
        from .metrics import OccupancyMetric

        for th in self.thresholds:
            self.metrics[th], self.t_dec[th], self.work[th] = OccupancyMetric(), 0.0, 0.0


def _gated_frame(ctx: BenchContext, model, item, run: _GatedRun, centres, keep, stride: int, first: bool) -> None:
    """One held-out frame at every threshold, on the same scored voxels."""
    from .evaluate import encode_item, labels_volume, scored_voxels

    mask, sem, idx = scored_voxels(item, keep)
    if stride > 1:  # every stride-th scored voxel; the same voxels for every threshold
        mask = np.zeros(mask.size, bool)
        idx = idx[::stride]
        mask[idx] = True
        mask = mask.reshape(sem.shape)
    pts = torch.as_tensor(centres[idx]).to(ctx.device)
    warm = 1 if first else 0
    t, memory = timed_result(partial(encode_item, model, item, ctx.device), 1, ctx.device, warmup=warm)
    run.t_enc += t
    run.n_points += len(idx)
    for th in run.thresholds:
        gate = {"exit_shares": th} if isinstance(th, tuple) else {"confidence_threshold": th}
        predict = partial(model.predict, memory, pts, **gate)
        t, pred = timed_result(predict, 1, ctx.device, warmup=warm)
        run.t_dec[th] += t
        run.work[th] += pred.work_fraction * len(idx)
        run.metrics[th].update(labels_volume(pred.labels, idx, sem.shape), sem, mask)


def _gate_label(rule) -> str:
    if rule is None:
        return "full (none)"
    if isinstance(rule, tuple):
        return "top-k shares " + " / ".join(f"{x:g}" for x in rule)
    return f"threshold {rule:g}"


def table_gated_inference(ctx: BenchContext) -> Table:
    """Point-layer work, time and mIoU of confidence-gated inference against full inference."""
    import tempfile

    from .checkpoint import load_model
    from .data.occ3d import Occ3DDataset
    from .pois import grid_shape
    from .shipped import default_checkpoint

    model, _ = load_model(ctx.checkpoint or default_checkpoint(), map_location=ctx.device)
    model.eval().to(ctx.device)
    cfg = model.cfg
    run = _GatedRun([None, 0.8, 0.9, 0.95, OFFICIAL_EXIT_SHARES])
    frames = 4 if ctx.quick else 16
    stride = 4 if ctx.quick else 1
    with tempfile.TemporaryDirectory(prefix="osp-bench-") as tmp:
        root, info, source = _held_out_split(ctx, frames, tmp)
        ds = Occ3DDataset(root, os.path.join(root, info), cfg, train=False)
        picks = np.unique(np.linspace(0, len(ds) - 1, min(frames, len(ds))).round().astype(int))  # spread out
        centres = grid_centers(cfg.scene_range, 0.4)
        keep = np.ones(grid_shape(cfg.scene_range, 0.4), bool)
        for j, i in enumerate(picks):
            _gated_frame(ctx, model, ds[int(i)], run, centres, keep, stride, first=j == 0)
    full_miou = run.metrics[None].summary()["mIoU"]
    t = Table(
        f"4. Confidence-gated inference ({cfg.name} checkpoint, {len(picks)} held-out frames, camera-visible "
        "Occ3D voxels)",
        ["rule", "point-layer work", "decoder time ratio", "frame time ratio", "mIoU", "mIoU change"],
    )
    for th in run.thresholds:
        m = run.metrics[th].summary()["mIoU"]
        frame_ratio = (run.t_enc + run.t_dec[th]) / (run.t_enc + run.t_dec[None])
        t.rows.append(
            [
                _gate_label(th),
                f"{run.work[th] / run.n_points:.3f}",
                f"{run.t_dec[th] / run.t_dec[None]:.2f}",
                f"{frame_ratio:.2f}",
                f"{m:.2f}",
                "-" if th is None else f"{m - full_miou:+.2f}",
            ]
        )
    sub = f", every {stride}th camera-visible voxel (--quick)" if stride > 1 else ""
    t.notes.append(
        f"data: {source}; {run.n_points:,} scored voxels{sub}, about {run.n_points // max(1, len(picks)):,} "
        "PoIs per frame"
    )
    t.notes.append(
        "point-layer work = decoder layers run per point / layers of full inference; a point leaves after "
        "the layer whose max softmax reaches the threshold"
    )
    t.notes.append(
        "top-k shares: the official (commented-out) adaptive_select as a gate: per chunk of n points the "
        "n // 1000 + 1 most confident leave after the first layer, n // 5 more after the second "
        "(`OSP.predict(exit_shares=...)`)"
    )
    t.notes.append(
        "paper (its 'Adaptability of OSP' table): threshold 0.9 gives 0.93x relative computation for -0.33 "
        "mIoU (39.41 -> 39.08) on Occ3D-nuScenes; here most camera-visible voxels are confidently free "
        "after the first layer, so far more points leave early"
    )
    return t


class _TupleOut(torch.nn.Module):
    """The backbone with a tuple output (what ONNX export wants)."""

    def __init__(self, backbone: torch.nn.Module):
        super().__init__()
        self.backbone = backbone

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.backbone(x))


def _backbone_variants(ctx: BenchContext, backbone: torch.nn.Module, x: torch.Tensor, tmp: str, name: str):
    """name -> (callable, note) for every backbone runtime this environment has."""
    import copy
    import importlib.util

    out = {"eager (today)": (partial(backbone, x), "")}
    cl = copy.deepcopy(backbone).to(memory_format=torch.channels_last)
    xc = x.contiguous(memory_format=torch.channels_last)
    out["channels_last"] = (partial(cl, xc), "")
    if native_bf16(ctx.device):
        out["bf16 autocast (channels_last)"] = (partial(run_backbone, cl, x, "bf16"), "")
        prepared = prepare_backbone(backbone, "bf16")
        out["bf16 prepared (+ folded norms, bf16 weights)"] = (
            partial(run_backbone, prepared, x, "bf16"),
            "model.backbone_runtime auto",
        )
    if not ctx.quick:  # minutes of compile on two cores
        comp = torch.compile(copy.deepcopy(backbone))
        out["torch.compile"] = (partial(comp, x), "compile time excluded (first call)")
    if ctx.device.type != "cpu":
        return out
    have_ort = importlib.util.find_spec("onnxruntime") is not None
    have_ov = importlib.util.find_spec("openvino") is not None
    if not (have_ort or have_ov) or importlib.util.find_spec("onnx") is None:
        return out
    path = os.path.join(tmp, f"{name}.onnx")
    t0 = time.perf_counter()
    torch.onnx.export(_TupleOut(backbone).eval(), (x,), path, dynamo=False, opset_version=17)
    export_s = time.perf_counter() - t0
    xn = x.numpy()
    if have_ort:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = torch.get_num_threads()
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        feed = {sess.get_inputs()[0].name: xn}
        out["ONNX Runtime"] = (partial(sess.run, None, feed), f"export {export_s:.0f} s")
    if have_ov:
        import openvino as ov

        compiled = ov.Core().compile_model(path, "CPU")

        def run_ov():
            return list(compiled([xn]).values())

        out["OpenVINO"] = (run_ov, f"export {export_s:.0f} s")
    return out


def table_backbone_options(ctx: BenchContext) -> Table:
    """Backbone runtimes side by side: eager, channels_last, torch.compile, ONNX Runtime, OpenVINO."""
    import importlib.util
    import tempfile

    t = Table(
        "8. Backbone runtimes (six images, random weights; options, none is a dependency of `make setup`)",
        ["preset", "input", "runtime", "time (s)", "speed-up vs eager", "max |difference|", "note"],
    )
    names = ["tiny"] + ([] if ctx.quick else ["paper_r101"])
    with tempfile.TemporaryDirectory(prefix="osp-bench-") as tmp, torch.inference_mode():
        for name in names:
            cfg = get_preset(name)
            torch.manual_seed(0)
            backbone = OSP(cfg).eval().to(ctx.device).backbone
            x = torch.randn(6, 3, *cfg.image_size, device=ctx.device)
            ref = backbone(x)
            variants = _backbone_variants(ctx, backbone, x, tmp, name)
            reps = ctx.repeats if name == "tiny" else 1
            res = timed_interleaved({k: fn for k, (fn, _) in variants.items()}, reps, ctx.device)
            base = res["eager (today)"][0]
            for label, (tm, out) in res.items():
                diff = max(
                    float((torch.as_tensor(o).to(r.device) - r).abs().max()) for o, r in zip(out, ref, strict=True)
                )
                t.rows.append(
                    [name, f"{cfg.image_size[1]}x{cfg.image_size[0]}", label, f"{tm:.3f}", f"{base / tm:.2f}x",
                     f"{diff:.1e}", variants[label][1]]
                )  # fmt: skip
    missing = [m for m in ("onnxruntime", "openvino", "onnx") if importlib.util.find_spec(m) is None]
    if missing:
        t.notes.append(f"not installed here, so not measured: {', '.join(missing)} (pip install them to add rows)")
    if not native_bf16(ctx.device):
        t.notes.append("no native bfloat16 on this device: bf16 not measured (auto picks channels_last)")
    t.notes.append(
        "bf16's effect on accuracy, shipped model on the 30 keyframes of seed 7 (docs/shipped_model.md): "
        "`osp eval --backbone-runtime fp32|bf16`"
    )
    if ctx.quick:
        t.notes.append("--quick: tiny only, no torch.compile")
    return t


def table_gpu_fps(ctx: BenchContext) -> Table:
    """paper_r101 at 1600x900 (padded to 1600x928) on the full camera-visible Occ3D grid: FPS."""
    cfg = get_preset("paper_r101").replace(image_size=(928, 1600))
    t = Table(
        "9. Frames per second, paper_r101 at 1600x900 (padded to 1600x928), full camera-visible Occ3D grid",
        ["path", "PoIs", "backbone + value maps (ms)", "decoder (ms)", "frame (ms)", "FPS"],
    )
    if ctx.device.type != "cuda":
        t.rows.append(["(not run)", "-", "-", "-", "-", "-"])
        t.notes.append("runs with --device cuda only (one r101 frame at this size is ~40 s on two CPU cores)")
        return t
    torch.manual_seed(0)
    model = OSP(cfg).eval().to(ctx.device)
    h, w = cfg.image_size
    k, c2e, (h0, _) = rig_arrays(w / 1600)
    k[:, 1] *= h / h0
    pts = torch.as_tensor(visible_grid(k, c2e, (h, w))).to(ctx.device)
    cams = rig_cameras(cfg, ctx.device)
    images = torch.randn(1, 6, 3, h, w, device=ctx.device)
    fps = {}
    for path, runtime in [(p, r) for p in _paths(ctx) for r in ("fp32", "auto")]:
        model.set_attention(path)
        runtime = model.set_backbone_runtime(runtime)
        with torch.inference_mode():
            t_enc, memory = timed_result(partial(model.encode, images, cams), ctx.repeats, ctx.device)
            t_dec = timed(partial(model.predict, memory, pts, chunk_size=65536), ctx.repeats, ctx.device)
        fps[path, runtime] = 1 / (t_enc + t_dec)
        t.rows.append(
            [
                f"{path}, {runtime} backbone",
                f"{len(pts):,}",
                f"{1000 * t_enc:.1f}",
                f"{1000 * t_dec:.1f}",
                f"{1000 * (t_enc + t_dec):.1f}",
                f"{fps[path, runtime]:.1f}",
            ]
        )
    best = max(fps.values())
    t.notes.append(
        f"best {best:.1f} FPS (goal >= 20: {'met' if best >= 20 else 'MISSED'}); published: SparseOcc 17.3 FPS "
        "(A100), OPUS-T 22.4 FPS, each on its own hardware and input pipeline"
    )
    t.notes.append(
        "random weights, fp32 decoder, batch 1, chunks of 65,536 points; images already on the GPU; backbone fp32 "
        "or auto (bf16 autocast where the GPU has bfloat16)"
    )
    return t


TABLES: dict[str, Callable[[BenchContext], Table]] = {
    "decoder": table_decoder_scaling,
    "attention": table_attention_paths,
    "regions": table_region_queries,
    "gated": table_gated_inference,
    "backbone": table_backbone_split,
    "backbone_options": table_backbone_options,
    "fps": table_gpu_fps,
    "onnx": lambda ctx: _table_onnx(ctx),
    "onnx_r101": lambda ctx: _table_onnx(ctx, paper=True),
}


def _table_onnx(ctx: BenchContext, paper: bool = False) -> Table:
    """Tables 11 and 12, the exported model's runtimes (issue 27): in osp_model/bench_onnx.py."""
    from .bench_onnx import table_onnx_paper_backbone, table_onnx_runtimes

    return table_onnx_paper_backbone(ctx) if paper else table_onnx_runtimes(ctx)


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
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    return (
        f"{cpu}; {os.cpu_count()} cores; torch {torch.__version__}; {torch.get_num_threads()} threads; device {dev}; "
        f"load average at start {load} (other processes share the cores)"
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="fewer repeats and smaller cases (< 2 min on 2 cores)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--tables", default=",".join(TABLES), help=f"comma-separated subset of: {', '.join(TABLES)}")
    p.add_argument("--repeats", type=int, help="timing repeats (default 5, quick 3)")
    p.add_argument("--checkpoint", help="checkpoint for the tables that need a trained model")
    p.add_argument("--data", help="data root for the tables that score mIoU")
    p.add_argument(
        "--out",
        help="markdown output ('' to skip; default docs/benchmarks.md when every table runs, none for a "
        "--tables subset, which would otherwise replace the full file with a part of it)",
    )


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
    out = args.out if args.out is not None else ("docs/benchmarks.md" if set(names) == set(TABLES) else "")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text("# osp benchmarks\n\n" + "\n".join(parts))
    elif args.out is None:
        print("osp bench: a subset of the tables: markdown on stdout only (--out FILE to write it)")
    return 0
