"""`osp eval`: the Occ3D mIoU (camera mask) of a checkpoint, with trivial baselines.

The metric only counts camera-visible voxels, so the model is run at exactly those voxel
centres (the score is the same as predicting the full 200x200x16 grid, for less work).
Options restrict the scored voxels to a square region around the ego (`--region 20`) or
a distance band (`--band 60 80`: voxels outside the 60x60 m square and inside 80x80 m,
as in the paper's Table 4).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

import numpy as np
import torch

from .backbone_runtime import BACKBONE_RUNTIMES
from .checkpoint import CheckpointError, load_model
from .classes import FREE, IGNORE_INDEX, NUM_CLASSES
from .corridor import CorridorScore, corridor_points, first_blocked, labels_at
from .geometry import Cameras
from .grid import VOXEL_SIZE
from .metrics import OccupancyMetric
from .pois import grid_centers, grid_shape, visible_mask

LANE_BAND = (0.2, 2.2)  # the lane corridor's heights (m, ego frame): above the road, to a van's roof


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="osp checkpoint (default: the shipped model for the data's rig)")
    p.add_argument("--data", required=True, help="data root")
    p.add_argument("--info", default="infos_val.json", help="info file of the split to score")
    p.add_argument("--train-info", help="training split info file: enables the trivial baselines")
    p.add_argument("--region", type=float, help="score only |x|, |y| <= region/2 (metres)")
    p.add_argument(
        "--band", type=float, nargs=2, metavar=("INNER", "OUTER"), help="score only inner/2 < max(|x|,|y|) <= outer/2"
    )
    p.add_argument("--confidence-threshold", type=float, help="gated inference threshold (e.g. 0.9)")
    p.add_argument(
        "--exit-shares",
        type=float,
        nargs="+",
        metavar="SHARE",
        help="gated inference by top-k shares per layer (official adaptive_select: 0.001 0.2)",
    )
    p.add_argument(
        "--corridor",
        type=float,
        nargs=2,
        metavar=("HALF_WIDTH", "START"),
        help="also score the first obstacle along the ego's lane: a corridor of HALF_WIDTH m straight ahead from "
        "x = START m (e.g. the vehicle's front) to the box edge, band 0.2-2.2 m, found / early / late against "
        "the ground truth's (osp_model.corridor.CorridorScore)",
    )
    p.add_argument("--max-frames", type=int, help="score the first N frames only")
    p.add_argument("--chunk-size", type=int, default=16384)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument(
        "--backbone-runtime",
        default="fp32",
        choices=BACKBONE_RUNTIMES,
        help="how the backbone runs (default fp32, the exact model; the node's default is auto)",
    )
    p.add_argument(
        "--runtime",
        default="torch",
        choices=("torch", "onnxruntime", "openvino"),
        help="what runs the model: torch (--checkpoint) or a runtime of the `osp export-onnx` directory --onnx",
    )
    p.add_argument("--onnx", help="`osp export-onnx` directory for --runtime onnxruntime / openvino")
    p.add_argument("--json", help="write the results as JSON to this file ('-': stdout)")
    p.add_argument(
        "--plugin",
        metavar="VOLUME",
        help="score OSP as a plugin of this volume model (osp train --volume), --checkpoint the OSP trained on its "
        "backbone (osp train --plugin VOLUME): the volume alone, OSP alone and the fusion at each of --rules",
    )
    p.add_argument(
        "--rules",
        nargs="+",
        metavar="RULE",
        help="plugin selection rules: volume, osp, threshold:T, fraction:F, region:S, joined by + "
        "(default: volume osp threshold:0.5 threshold:0.9 fraction:0.2 region:20 region:40 region:50 region:80)",
    )
    p.add_argument("--volume-weight", type=float, default=0.5, help="plugin fusion: w in w p_volume + (1-w) p_OSP")


def region_mask(
    shape: tuple[int, int, int],
    scene_range: Sequence[float],
    voxel_size: float,
    region: float | None = None,
    band: Sequence[float] | None = None,
) -> np.ndarray:
    """Voxels to score: a centred square region and/or a square distance band."""
    centres = grid_centers(scene_range, voxel_size).reshape(*shape, 3)
    cheb = np.maximum(np.abs(centres[..., 0]), np.abs(centres[..., 1]))
    keep = np.ones(shape, dtype=bool)
    if region is not None:
        keep &= cheb <= region / 2
    if band is not None:
        keep &= (cheb > band[0] / 2) & (cheb <= band[1] / 2)
    return keep


def trivial_baselines(train_ds, max_frames: int | None = None) -> tuple[int, np.ndarray]:
    """(most frequent visible class, majority class per height layer) of a training split."""
    counts = np.zeros(NUM_CLASSES, np.int64)
    per_z = None
    for i in range(len(train_ds) if max_frames is None else min(max_frames, len(train_ds))):
        sem, mask = train_ds.load_labels(i)
        mask = mask.astype(bool)
        counts += np.bincount(sem[mask], minlength=NUM_CLASSES)[:NUM_CLASSES]
        if per_z is None:
            per_z = np.zeros((sem.shape[2], NUM_CLASSES), np.int64)
        for z in range(sem.shape[2]):
            per_z[z] += np.bincount(sem[..., z][mask[..., z]], minlength=NUM_CLASSES)[:NUM_CLASSES]
    return int(counts.argmax()), per_z.argmax(1)


def scored_voxels(item: dict, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, semantics, flat indices of the scored voxels) of one data set item."""
    mask = np.asarray(item["mask_camera"], dtype=bool) & keep
    return mask, np.asarray(item["semantics"]), np.flatnonzero(mask.reshape(-1))


def encode_item(model, item: dict, device: torch.device):
    """DecoderMemory of one data set item's six images."""
    cams = Cameras(
        torch.as_tensor(item["intrinsics"])[None].to(device),
        torch.as_tensor(item["cam2ego"])[None].to(device),
        tuple(model.cfg.image_size),
    )
    with torch.inference_mode():
        return model.encode(torch.as_tensor(item["images"])[None].to(device), cams)


def observed_predict(model, memory, points: np.ndarray, chunk_size: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """Labels and confidence (numpy) at points as the node answers a query: a point no camera
    sees is IGNORE_INDEX (unobserved) with confidence 0, never the decoder's guess."""
    cams = memory.cameras
    pts = torch.as_tensor(points, dtype=torch.float32)
    seen = visible_mask(
        np.asarray(points), cams.intrinsics[0].cpu().numpy(), cams.cam2ego[0].cpu().numpy(), cams.image_size
    )
    labels = np.full(len(points), IGNORE_INDEX, np.int64)
    conf = np.zeros(len(points), np.float32)
    if seen.any():
        got = model.predict(memory, pts[seen], chunk_size=chunk_size)
        labels[seen], conf[seen] = got.labels.cpu().numpy(), got.confidence.cpu().numpy()
    return labels, conf


def labels_volume(pred_labels: torch.Tensor, idx: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Predictions at the scored voxels into a full volume (free elsewhere)."""
    full = np.full(int(np.prod(shape)), FREE, np.int64)
    full[idx] = pred_labels.cpu().numpy()
    return full.reshape(shape)


def evaluate(
    model,
    dataset,
    device: torch.device,
    region=None,
    band=None,
    threshold=None,
    max_frames=None,
    chunk_size=16384,
    baselines=None,
    exit_shares=None,
    corridor=None,
) -> dict:
    """Score a model (and optional baselines) on a dataset; returns the results dict. With
    `corridor` (half_width, start_x), also the first obstacle along the lane ahead."""
    cfg = model.cfg
    voxel = VOXEL_SIZE
    shape = grid_shape(cfg.scene_range, voxel)
    keep = region_mask(shape, cfg.scene_range, voxel, region, band)
    centres = grid_centers(cfg.scene_range, voxel)
    metric = OccupancyMetric()
    base_metrics = (
        {"most_frequent_class": OccupancyMetric(), "height_layer_majority": OccupancyMetric()} if baselines else {}
    )
    lane, lane_score = None, None
    if corridor is not None:
        half, start = (float(v) for v in corridor)
        path = np.array([[start, 0.0], [cfg.scene_range[3], 0.0]])
        lane, lane_score = corridor_points(path, half, LANE_BAND, max_points=10**6), CorridorScore(voxel)
    n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
    work, times = [], []
    model.eval().to(device)
    for i in range(n):
        item = dataset[i]
        mask, sem, idx = scored_voxels(item, keep)
        t0 = time.perf_counter()
        memory = encode_item(model, item, device)
        pred = model.predict(
            memory, centres[idx], chunk_size=chunk_size, confidence_threshold=threshold, exit_shares=exit_shares
        )
        times.append(time.perf_counter() - t0)
        work.append(pred.work_fraction)
        metric.update(labels_volume(pred.labels, idx, sem.shape), sem, mask)
        if lane is not None:
            truth = labels_at(lane.points, sem, np.asarray(item["mask_camera"]), cfg.scene_range, voxel)
            lane_score.update(
                lane,
                first_blocked(lane, truth, np.ones(len(truth))),
                first_blocked(lane, *observed_predict(model, memory, lane.points, chunk_size)),
            )
        if baselines:
            top, per_z = baselines
            base_metrics["most_frequent_class"].update(np.full(sem.shape, top), sem, mask)
            base_metrics["height_layer_majority"].update(np.broadcast_to(per_z[None, None, :], sem.shape), sem, mask)
    res = {
        "frames": n,
        "model": metric.summary(),
        "work_fraction": float(np.mean(work)) if work else 1.0,
        "seconds_per_frame": float(np.median(times)) if times else 0.0,
        "region": region,
        "band": band,
        "confidence_threshold": threshold,
        "exit_shares": None if exit_shares is None else list(exit_shares),
    }
    if lane_score is not None:
        res["corridor"] = {"half_width": corridor[0], "start": corridor[1], "band": list(LANE_BAND),
                           **lane_score.summary(), "per_frame": lane_score.rows}  # fmt: skip
    res["table"] = metric.table()
    for name, m in base_metrics.items():
        res[name] = m.summary()
    if baselines:
        res["baseline_tables"] = {
            "most_frequent_class": int(baselines[0]),
            "height_layer_majority": [int(v) for v in baselines[1]],
        }
    return res


def _load(args: argparse.Namespace, ckpt) -> tuple:
    """(model, its backbone runtime) for `osp eval`'s --runtime: a checkpoint in torch, else the
    --onnx export under that runtime (which then names the backbone's runtime too)."""
    if args.runtime == "torch":
        model, _ = load_model(ckpt)
        model.to(args.device)
        return model, model.set_backbone_runtime(args.backbone_runtime)
    from .onnx_runtime import OnnxModel

    if not args.onnx:
        raise ValueError(f"--runtime {args.runtime} needs --onnx DIR (an `osp export-onnx` directory)")
    if args.device != "cpu":
        raise ValueError(f"--runtime {args.runtime} runs on what it finds; leave --device cpu")
    return OnnxModel(args.onnx, args.runtime, torch.get_num_threads()), args.runtime


def run(args: argparse.Namespace) -> int:
    from .data.occ3d import Occ3DDataset, data_rigs
    from .rig import rig_mismatch
    from .shipped import shipped_for

    if args.plugin:
        from .plugin_eval import run as run_plugin

        return run_plugin(args)

    info = args.info if os.path.isabs(args.info) else os.path.join(args.data, args.info)
    try:
        rigs = data_rigs(info)
    except (OSError, ValueError) as exc:
        print(f"osp eval: {exc}", file=sys.stderr)
        return 2
    # Without --checkpoint, the shipped model for the data's rig (nuScenes' six, or any rig).
    ckpt = args.checkpoint or shipped_for(rigs[0] if len(rigs) == 1 else ())
    try:
        model, runtime = _load(args, ckpt)
    except (CheckpointError, ValueError, RuntimeError) as exc:
        print(f"osp eval: {exc}", file=sys.stderr)
        return 2
    trained = getattr(model, "trained_cameras", None)
    for rig in rigs:  # a model for one rig scored on another would be a wrong number, not an error
        mismatch = rig_mismatch(trained, rig)
        if mismatch:
            print(f"osp eval: {ckpt}: {mismatch}", file=sys.stderr)
            return 2
    ds = Occ3DDataset(args.data, info, model.cfg, train=False)
    baselines = None
    if args.train_info:
        tinfo = args.train_info if os.path.isabs(args.train_info) else os.path.join(args.data, args.train_info)
        baselines = trivial_baselines(Occ3DDataset(args.data, tinfo, model.cfg, train=False))
    res = evaluate(
        model,
        ds,
        torch.device(args.device),
        args.region,
        args.band,
        args.confidence_threshold,
        args.max_frames,
        args.chunk_size,
        baselines,
        args.exit_shares,
        args.corridor,
    )
    res["checkpoint"] = str(ckpt) if args.runtime == "torch" else str(args.onnx)
    res["backbone_runtime"] = runtime
    res["runtime"] = args.runtime
    print(res["table"])
    print(
        f"frames {res['frames']}  mIoU {res['model']['mIoU']:.2f}  geometric IoU "
        f"{res['model']['geometric_IoU']:.2f}  work {res['work_fraction']:.3f}  "
        f"{res['seconds_per_frame']:.2f} s/frame"
    )
    if "corridor" in res:
        c = res["corridor"]
        print(
            f"lane corridor (half-width {c['half_width']:g} m from x = {c['start']:g} m): {c['found']} found "
            f"({c['found_right_class']} with the right class), {c['early']} early, {c['late']} late of "
            f"{c['found'] + c['early'] + c['late']} blocked; {c['free']} free, {c['phantom']} phantom of "
            f"{c['free'] + c['phantom']} free; median error {c['median_error_m']} m"
        )
    for name in ("most_frequent_class", "height_layer_majority"):
        if name in res:
            print(f"baseline {name}: mIoU {res[name]['mIoU']:.2f}  geometric IoU {res[name]['geometric_IoU']:.2f}")
    if args.json:
        text = json.dumps({k: v for k, v in res.items() if k != "table"}, indent=2)
        if args.json == "-":
            print(text)
        else:
            with open(args.json, "w") as f:
                f.write(text + "\n")
    return 0
