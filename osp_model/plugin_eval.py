"""`osp eval --plugin VOLUME`: OSP as a plugin of a volume model, scored rule by rule.

The paper's plugin (Sec. 5.2, Tables 5 and 8) runs the volume model on the whole grid and the
point decoder, on the volume model's own image features, at the voxels a rule selects, and
fuses p = w p_volume + (1 - w) p_OSP there. The rules (`--rules`):

- `volume`: the volume model alone; `osp`: OSP alone (its decoder on the shared features,
  at every scored voxel);
- `threshold:T`: the voxels whose volume confidence (max softmax) is below T;
- `fraction:F`: the F least confident voxels of the grid (the paper's ~20 %);
- `region:S`: every voxel of the S x S m square around the ego (the paper's refine scale,
  20 to 80 m); `region:S+threshold:T` (or `+fraction:F`): the rule inside the square.

Selection is over the whole grid, as the plugin does it; only camera-visible voxels are scored,
and a refined voxel changes only itself, so OSP is run once per frame at the scored voxels
and each rule fuses where it selected them: the same score as refining the full grid.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

import numpy as np
import torch

from .checkpoint import CheckpointError, load_model
from .evaluate import labels_volume, region_mask, scored_voxels
from .geometry import Cameras
from .metrics import OccupancyMetric
from .volume import OSPPlugin, VolumeBaseline, choose_voxels, load_volume_model, region_voxels

DEFAULT_RULES = (
    "volume",
    "osp",
    "threshold:0.5",
    "threshold:0.9",
    "fraction:0.2",
    "region:20",
    "region:40",
    "region:50",
    "region:80",
)


@dataclass(frozen=True)
class Rule:
    """One selection rule (see the module doc); `kind` is volume, osp or refine."""

    text: str
    kind: str
    threshold: float | None = None
    fraction: float | None = None
    region: float | None = None

    @classmethod
    def parse(cls, text: str) -> Rule:
        if text in ("volume", "osp"):
            return cls(text, text)
        fields: dict[str, float] = {}
        for part in text.split("+"):
            key, sep, value = part.partition(":")
            if not sep or key not in ("threshold", "fraction", "region") or key in fields:
                raise ValueError(
                    f"rule {text!r}: expected volume, osp or threshold:T / fraction:F / region:S joined by +"
                )
            try:
                fields[key] = float(value)
            except ValueError:
                raise ValueError(f"rule {text!r}: {value!r} is not a number") from None
        if "fraction" in fields and not 0.0 <= fields["fraction"] <= 1.0:
            raise ValueError(f"rule {text!r}: a fraction is in [0, 1]")
        if "region" in fields and fields["region"] <= 0:
            raise ValueError(f"rule {text!r}: a region is a side length in metres, > 0")
        return cls(text, "refine", fields.get("threshold"), fields.get("fraction"), fields.get("region"))


def shared_backbone_check(volume: VolumeBaseline, osp: torch.nn.Module) -> None:
    """The plugin's premise: OSP's decoder learned on the volume model's backbone, bit for bit
    (`osp train --plugin VOLUME`, or a volume model trained with --plugin on OSP's backbone)."""
    theirs, ours = volume.backbone.state_dict(), osp.backbone.state_dict()
    same = theirs.keys() == ours.keys() and all(torch.equal(theirs[k], ours[k]) for k in theirs)
    if not same:
        raise CheckpointError(
            "the OSP checkpoint's backbone is not the volume model's: its decoder learned on other features "
            "(train it with osp train --plugin VOLUME)"
        )


class _Scores:
    """Per rule: the metric and the share of grid voxels refined."""

    def __init__(self, rules: list[Rule]):
        self.rules = rules
        self.metrics = {r.text: OccupancyMetric() for r in rules}
        self.refined = {r.text: 0.0 for r in rules}
        self.frames = 0


def _frame(volume: VolumeBaseline, plugin: OSPPlugin, item: dict, keep, device, weight: float, scores: _Scores):
    """One frame: the volume model once, OSP once at the scored voxels, every rule's fusion."""
    cfg = plugin.model.cfg
    mask, sem, idx = scored_voxels(item, keep)
    cams = Cameras(
        torch.as_tensor(item["intrinsics"])[None].to(device),
        torch.as_tensor(item["cam2ego"])[None].to(device),
        tuple(cfg.image_size),
    )
    with torch.inference_mode():
        frame = volume.volume_frame(torch.as_tensor(item["images"])[None].to(device), cams)
    memory = plugin.memory(frame)
    vol = frame.frame_logits(0).softmax(-1).reshape(-1, cfg.num_classes).cpu().numpy()
    centres = frame.grid.centres()
    p_osp = plugin.model.predict(memory, centres[idx], chunk_size=plugin.chunk_size, return_probs=True)
    p_osp = p_osp.probs.cpu().numpy()
    conf = vol.max(-1)
    for rule in scores.rules:
        if rule.kind == "volume":
            probs, share = vol[idx], 0.0
        elif rule.kind == "osp":
            probs, share = p_osp, 1.0
        else:
            box = None
            if rule.region is not None:
                half, lo, hi = rule.region / 2, cfg.scene_range[2], cfg.scene_range[5]
                box = region_voxels(frame.grid, [-half, -half, lo, half, half, hi])
            chosen = choose_voxels(conf, rule.threshold, rule.fraction, box)
            probs, sel = vol[idx].copy(), np.isin(idx, chosen)
            probs[sel] = weight * probs[sel] + (1.0 - weight) * p_osp[sel]
            share = chosen.size / conf.size
        labels = labels_volume(torch.as_tensor(probs.argmax(-1)), idx, sem.shape)
        scores.metrics[rule.text].update(labels, sem, mask)
        scores.refined[rule.text] += share
    scores.frames += 1


def evaluate_plugin(
    volume: VolumeBaseline,
    osp: torch.nn.Module,
    dataset,
    device: torch.device,
    rules: list[str] | tuple[str, ...] = DEFAULT_RULES,
    volume_weight: float = 0.5,
    max_frames: int | None = None,
    chunk_size: int = 16384,
) -> dict:
    """Score the volume model, OSP and the plugin at each rule on a data set (camera mask)."""
    if not 0.0 <= volume_weight <= 1.0:
        raise ValueError(f"volume_weight must be in [0, 1], got {volume_weight}")
    parsed = [Rule.parse(r) for r in rules]
    shared_backbone_check(volume, osp)
    cfg = osp.cfg
    if volume.grid.shape != (shape := tuple(np.asarray(dataset[0]["semantics"]).shape)):
        raise ValueError(f"the volume model predicts {volume.grid.shape} voxels, the data set has {shape}")
    keep = region_mask(shape, cfg.scene_range, volume.voxel_size, None, None)
    volume.eval().to(device)
    osp.eval().to(device)
    plugin = OSPPlugin(osp, chunk_size)
    scores = _Scores(parsed)
    n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
    for i in range(n):
        _frame(volume, plugin, dataset[i], keep, device, volume_weight, scores)
    rows = [
        {"rule": r.text, "refined_share": scores.refined[r.text] / max(1, n), **scores.metrics[r.text].summary()}
        for r in parsed
    ]
    return {"frames": n, "volume_weight": volume_weight, "rows": rows}


def markdown(res: dict) -> str:
    """The rows as a markdown table."""
    lines = ["| rule | voxels refined | mIoU | geometric IoU |", "|---|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['rule']} | {100 * r['refined_share']:.1f} % | {r['mIoU']:.2f} | {r['geometric_IoU']:.2f} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """`osp eval --plugin VOLUME --checkpoint OSP ...`."""
    import os

    from .data.occ3d import Occ3DDataset
    from .shipped import default_checkpoint

    other = [f for f in ("region", "band", "confidence_threshold", "exit_shares", "train_info") if getattr(args, f)]
    # The plugin runs both models in torch on the shared backbone: other runtimes are refused, not ignored.
    other += ["onnx"] if getattr(args, "onnx", None) else []
    other += ["runtime"] if getattr(args, "runtime", "torch") not in (None, "torch") else []
    other += ["backbone_runtime"] if getattr(args, "backbone_runtime", "fp32") not in (None, "fp32") else []
    if other:
        names = ", ".join("--" + f.replace("_", "-") for f in other)
        print(f"osp eval: {names} do not apply to --plugin (its --rules select the voxels)", file=sys.stderr)
        return 2
    try:
        volume = load_volume_model(args.plugin)
        osp, _ = load_model(args.checkpoint or default_checkpoint())
        rules = [Rule.parse(r).text for r in (args.rules or DEFAULT_RULES)]
    except (CheckpointError, ValueError) as exc:
        print(f"osp eval: {exc}", file=sys.stderr)
        return 2
    info = args.info if os.path.isabs(args.info) else os.path.join(args.data, args.info)
    ds = Occ3DDataset(args.data, info, osp.cfg, train=False)
    try:
        res = evaluate_plugin(
            volume, osp, ds, torch.device(args.device), rules, args.volume_weight, args.max_frames, args.chunk_size
        )
    except (CheckpointError, ValueError) as exc:
        print(f"osp eval: {exc}", file=sys.stderr)
        return 2
    print(markdown(res))
    print(f"frames {res['frames']}, fusion weight of the volume {res['volume_weight']:g}")
    if args.json:
        res.update(volume=str(args.plugin), checkpoint=str(args.checkpoint or default_checkpoint()))
        with open(args.json, "w") as f:
            f.write(json.dumps(res, indent=2) + "\n")
    return 0
