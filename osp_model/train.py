"""`osp train`: train OSP on an Occ3D-format data set (synthetic or real).

AdamW (lr 2e-4, weight decay 0.01, backbone lr x0.1), grad clip 35, linear warmup then
cosine decay (per step, or per epoch as mmcv's by_epoch), K points per sample from the
camera-visible voxels, periodic and final checkpoints, resume. --init-from starts from an
mmdet checkpoint as the official load_from (non-strict). Plugin mode (--plugin PATH, i.e.
--freeze-backbone --backbone-from PATH) trains the decoder and head on a frozen backbone in
eval mode; --volume trains the plugin's volume model (osp_model.volume) instead of OSP. Under
`torchrun --nproc_per_node=N` it trains with DDP (gloo on CPU, nccl on GPU); rank 0 writes
checkpoints and the progress bar.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from .augment import grid_mask
from .checkpoint import CheckpointError, load_backbone_weights, read_checkpoint, save_checkpoint
from .config import OSPConfig, get_preset
from .geometry import Cameras
from .load_from import load_from_file
from .losses import class_weights, occupancy_loss
from .model import OSP
from .volume import VolumeBaseline, logits_at_points


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="data root (holds gts/, samples/ and the info files)")
    p.add_argument("--info", default="infos_train.json", help="info file, relative to --data or absolute")
    p.add_argument("--preset", default="tiny", help="model preset (tiny, paper_r101)")
    p.add_argument("--out", required=True, help="output folder for checkpoints and the training log")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=1, help="samples per step and process")
    p.add_argument("--points", type=int, default=8000, help="training PoIs per sample (K)")
    p.add_argument("--jitter", type=float, default=0.19, help="uniform PoI jitter, metres (paper text: 0.1)")
    _add_draw_arguments(p)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--backbone-lr-mult", type=float, help="ResNet lr factor (default: the preset's backbone_lr_mult)")
    p.add_argument("--neck-lr-mult", type=float, help="FPN lr factor (default: the preset's neck_lr_mult)")
    p.add_argument("--weight-decay", type=float, default=0.01)
    p.add_argument("--grad-clip", type=float, default=35.0)
    p.add_argument("--warmup-steps", type=int, default=500, help="linear warm-up steps (official: 500 iterations)")
    p.add_argument("--warmup-ratio", type=float, default=1.0 / 3)
    p.add_argument("--min-lr-ratio", type=float, default=1e-3)
    p.add_argument("--ckpt-every", type=int, default=500, help="steps between periodic checkpoints")
    p.add_argument("--resume", help="checkpoint to resume from ('auto': <out>/last.pt if present)")
    _add_start_arguments(p)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--workers", type=int, default=1, help="data loader processes")
    p.add_argument("--threads", type=int, default=0, help="torch threads per process (0: leave)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--class-weights",
        default="auto",
        choices=["auto", "data", "nuscenes", "none"],
        help="CE weights from the training split's voxel counts, the nuScenes counts, or none; auto (default): "
        "nuScenes' for Occ3D-nuScenes infos (as the official head), the split's for the synthetic world",
    )
    p.add_argument(
        "--lr-schedule",
        choices=["iter", "epoch"],
        help="cosine steps per iteration or per epoch (mmcv by_epoch=True); default: the preset's lr_schedule",
    )
    p.add_argument(
        "--train-region",
        type=float,
        metavar="METRES",
        help="train only on points with |x|, |y| <= region/2 (paper Table 4: 60), then `osp eval --band 60 80`",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a preset field, e.g. --set embed_dim=32 --set image_size=[64,128] (YAML values)",
    )
    p.add_argument("--no-progress", action="store_true")


def _add_draw_arguments(p: argparse.ArgumentParser) -> None:
    """Where the training points are drawn (all 0: uniformly over the visible voxels, as official)."""
    p.add_argument(
        "--balance",
        type=float,
        default=0.0,
        help="fraction of the training points drawn class by class (0: uniform over visible voxels, as official)",
    )
    p.add_argument(
        "--near",
        type=float,
        default=0.0,
        help="fraction of the training points drawn from the visible voxels within --near-radius of the ego "
        "(0: none, as official), where a planner's corridor asks most",
    )
    p.add_argument("--near-radius", type=float, default=10.0, metavar="METRES", help="radius of --near (ground plane)")
    p.add_argument(
        "--edge",
        type=float,
        default=0.0,
        help="fraction of the training points drawn from the visible free voxels within --edge-width voxels of an "
        "object (0: none, as official): the free space beside a vehicle, which camera models dilate objects into",
    )
    p.add_argument("--edge-width", type=int, default=3, metavar="VOXELS", help="reach of --edge in x and y (voxels)")
    p.add_argument(
        "--edge-sides",
        choices=("free", "both"),
        default="free",
        help="both: half of --edge from the objects' own visible voxels along the same boundary, so that the "
        "class prior stays (free: all of it in the free space)",
    )
    p.add_argument(
        "--ray",
        type=float,
        default=0.0,
        help="fraction of the training points drawn on the camera rays to visible objects, labelled as the truth "
        "there (0: none, as official): mostly the free space in front of an object, which looks like it",
    )
    p.add_argument(
        "--ray-sides",
        choices=("free", "both"),
        default="free",
        help="both: half of --ray the object voxels the rays end at, each beside the free points in front of it "
        "(free: the rays' points only)",
    )


def _add_start_arguments(p: argparse.ArgumentParser) -> None:
    """Where the weights start: --init, --init-from, plugin mode."""
    p.add_argument(
        "--init",
        help="osp checkpoint whose weights start the run (a fresh optimiser); parameters the preset adds "
        "(e.g. camera embeddings) keep their initialisation and are listed",
    )
    p.add_argument(
        "--init-from",
        metavar="PATH",
        help="mmdet checkpoint (e.g. FCOS3D's r101_dcn_fcos3d_pretrain.pth, as the official load_from): copy every "
        "tensor whose name (by the official key map) and shape fit, report what was copied and what not",
    )
    p.add_argument(
        "--plugin",
        metavar="PATH",
        help="plugin mode on a shared backbone: --freeze-backbone --backbone-from PATH, PATH a BEVFormer-style "
        "checkpoint (img_backbone.*, img_neck.*) or osp's volume baseline (osp train --volume)",
    )
    p.add_argument(
        "--volume",
        action="store_true",
        help="train osp's volume baseline (osp_model.volume.VolumeBaseline, the plugin's volume model) instead of "
        "OSP, on the same points and loss; with --plugin PATH its head learns on a frozen backbone from PATH",
    )
    p.add_argument(
        "--freeze-backbone",
        action="store_true",
        help="plugin mode (paper Sec. 5.2): train the decoder and head only; the ResNet + FPN get no gradient and "
        "stay in eval mode",
    )
    p.add_argument(
        "--backbone-from",
        metavar="PATH",
        help="load the ResNet + FPN from this file (an osp checkpoint or any state dict with backbone.* keys, e.g. a "
        "volume model's), for --freeze-backbone on a volume model's backbone",
    )


def lr_factor(step: int, total: int, warmup: int, warmup_ratio: float, min_ratio: float) -> float:
    """Linear warmup from warmup_ratio to 1, then cosine from 1 to min_ratio."""
    if warmup > 0 and step < warmup:
        return warmup_ratio + (1.0 - warmup_ratio) * step / warmup
    t = (step - warmup) / max(1, total - warmup)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))


def lr_factor_by_epoch(
    step: int, total: int, steps_per_epoch: int, warmup: int, warmup_ratio: float, min_ratio: float
) -> float:
    """mmcv 1.4's CosineAnnealing with by_epoch=True and a linear warm-up of `warmup` iterations:
    the cosine of epoch e / max_epochs (constant within an epoch), times the warm-up ramp
    warmup_ratio + (1 - warmup_ratio) * step / warmup while step < warmup."""
    per = max(1, steps_per_epoch)
    epochs = max(1, -(-total // per))
    regular = min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step // per) / epochs)))
    if warmup > 0 and step < warmup:
        return regular * (warmup_ratio + (1.0 - warmup_ratio) * step / warmup)
    return regular


def param_groups(model: OSP, lr: float, backbone_mult: float, neck_mult: float, weight_decay: float) -> list[dict]:
    """AdamW groups: the ResNet at lr * backbone_mult, the FPN at lr * neck_mult, the rest at lr
    (the official paramwise_cfg slows `img_backbone` only). The last group is the decoder's."""
    groups: dict[str, list] = {"backbone.resnet.": [], "backbone.fpn.": [], "": []}
    for name, p in model.named_parameters():
        if p.requires_grad:
            groups[next(k for k in groups if name.startswith(k))].append(p)
    mults = {"backbone.resnet.": backbone_mult, "backbone.fpn.": neck_mult, "": 1.0}
    return [
        {"params": ps, "lr": lr * mults[k], "base_lr": lr * mults[k], "weight_decay": weight_decay, "name": k or "rest"}
        for k, ps in groups.items()
        if ps or not k  # a frozen backbone leaves its groups empty
    ]


def freeze_backbone(model: OSP) -> None:
    """Plugin mode: the backbone gets no gradient (and must be kept in eval mode, see
    `set_train_mode`), so the decoder learns on exactly the features it will be given."""
    for p in model.backbone.parameters():
        p.requires_grad_(False)


def plugin_backbone(model: OSP, args: argparse.Namespace, state: dict | None) -> bool | None:
    """--backbone-from and --freeze-backbone (kept on resume); True when frozen, None on a bad file."""
    if args.backbone_from and not state:
        try:
            load_backbone_weights(model, args.backbone_from)
        except CheckpointError as exc:
            print(f"osp train: --backbone-from: {exc}", file=sys.stderr)
            return None
    frozen = bool(args.freeze_backbone or (state and state.get("meta", {}).get("freeze_backbone")))
    if frozen:
        freeze_backbone(model)
    return frozen


def set_train_mode(module: torch.nn.Module, model: OSP, frozen_backbone: bool) -> None:
    """train() on the (DDP) module, then the frozen backbone back to eval (BN statistics fixed)."""
    module.train()
    if frozen_backbone:
        model.backbone.eval()


SLOT_EMBEDS = "decoder.cams_embeds"


def slots_to_geometry(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> str:
    """Warm-start a model without camera slot embeddings from one with them (the shipped model to
    a rig-agnostic one): drop the slot vectors from `state` and start the model's geometry
    embedding at their mean (its last layer zero, its bias the mean), so that on the first step
    every camera gets the vector an average camera of the old rig had, not a random one.
    Returns what was done ('' when nothing was)."""
    decoder = getattr(model, "decoder", None)
    if SLOT_EMBEDS not in state or getattr(decoder, "cams_embeds", True) is not None:
        return ""
    slots = state.pop(SLOT_EMBEDS).float()
    geometry = getattr(decoder, "camera_geometry", None)
    if geometry is None:
        return f"dropped the {slots.shape[0]} camera slot embeddings (the model has none)"
    last = geometry.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(slots.mean(0))
    return (
        f"dropped the {slots.shape[0]} camera slot embeddings; the camera geometry embedding starts at "
        "their mean (last layer zero)"
    )


def init_from(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> tuple[list[str], str]:
    """Load a state dict that may lack parameters the model adds; returns their names and what
    `slots_to_geometry` did ('' when nothing).

    Anything else that does not fit (a key the model lacks, a shape that differs) is an error:
    a warm start from a different network would silently train from noise. The one exception is
    the camera slot embeddings of a model for one rig, which `slots_to_geometry` handles.
    """
    state = dict(state)
    note = slots_to_geometry(model, state)
    own = model.state_dict()
    extra = sorted(set(state) - set(own))
    shapes = sorted(k for k in state if k in own and tuple(state[k].shape) != tuple(own[k].shape))
    if extra or shapes:
        raise SystemExit(
            f"osp train: --init does not fit the preset: unknown keys {extra[:5]}, other shapes {shapes[:5]}"
        )
    result = model.load_state_dict(state, strict=False)
    missing = list(result.missing_keys)
    if note:  # the geometry embedding's start was chosen, not left at its initialisation
        missing = [k for k in missing if not k.startswith("decoder.camera_geometry.")]
    return missing, note


def batch_to_device(batch: dict, device: torch.device, image_size: tuple[int, int]):
    images = batch["images"].to(device, non_blocking=True)
    cams = Cameras(batch["intrinsics"].to(device), batch["cam2ego"].to(device), tuple(image_size))
    return images, cams, batch["points"].to(device), batch["labels"].to(device)


def training_loss(
    outs: list[torch.Tensor], labels: torch.Tensor, weights: torch.Tensor | None, cfg: OSPConfig
) -> torch.Tensor:
    """Final layer's loss plus aux_loss_weight times each intermediate layer's."""
    loss = occupancy_loss(outs[-1], labels, weights, cfg.dice_weight)
    if cfg.aux_loss_weight > 0:
        for o in outs[:-1]:
            loss = loss + cfg.aux_loss_weight * occupancy_loss(o, labels, weights, cfg.dice_weight)
    return loss


def split_class_frequencies(dataset) -> np.ndarray:
    """Voxel counts per class among camera-visible voxels of a split (for CE weights)."""
    counts = np.zeros(18, np.float64)
    for i in range(len(dataset)):
        sem, mask = dataset.load_labels(i)
        counts += np.bincount(sem[mask.astype(bool)].reshape(-1), minlength=18)[:18]
    return counts


def apply_overrides(cfg: OSPConfig, items: list[str]) -> OSPConfig:
    """Preset fields replaced by KEY=VALUE strings (values parsed as YAML)."""
    import yaml

    if not items:
        return cfg
    d = cfg.to_dict()
    d["name"] = cfg.name + "+custom"  # a changed preset is no longer that preset
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in d:
            raise SystemExit(f"osp train: --set {item!r}: expected KEY=VALUE with KEY one of {sorted(d)}")
        d[key] = yaml.safe_load(value)
    return OSPConfig.from_dict(d)


def _dist_setup(device: str) -> tuple[int, int, int]:
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return 0, 1, 0
    backend = "nccl" if device == "cuda" else "gloo"
    dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))


def _dataset(args: argparse.Namespace, cfg: OSPConfig, rank: int):
    from .data.occ3d import Occ3DDataset

    info = args.info if os.path.isabs(args.info) else os.path.join(args.data, args.info)
    return Occ3DDataset(
        args.data,
        info,
        cfg,
        train=True,
        num_points=args.points,
        jitter=args.jitter,
        seed=args.seed + 1000 * rank,
        train_region=args.train_region,
        balance=args.balance,
        near=args.near,
        near_radius=args.near_radius,
        edge=args.edge,
        edge_width=args.edge_width,
        edge_sides=args.edge_sides,
        ray=args.ray,
        ray_sides=args.ray_sides,
    )


def class_weight_source(kind: str, metadata: dict) -> tuple[str, str]:
    """--class-weights auto resolved from the info file's metadata: (kind, why).

    Occ3D-nuScenes infos (`osp nuscenes-infos`, or the pickle infos of the BEVFormer/Occ3D
    tooling, whose metadata names a nuScenes version) take the nuScenes counts the official
    head uses; the synthetic world and anything unrecognised take the split's own counts.
    """
    if kind != "auto":
        return kind, "asked for"
    generator, version = str(metadata.get("generator", "")), str(metadata.get("version", ""))
    if generator == "osp_model.data.world":
        return "data", "synthetic world infos"
    if generator == "osp nuscenes-infos" or version.startswith("v1.0"):
        return "nuscenes", f"Occ3D-nuScenes infos ({version or generator})"
    return "data", "infos of no known data set"


def _loss_weights(kind: str, dataset) -> torch.Tensor | None:
    """CE class weights: the training split's own voxel counts, nuScenes', or none."""
    if kind == "data":
        return class_weights(split_class_frequencies(dataset) + 1000.0)  # a floor keeps absent classes finite
    if kind == "nuscenes":
        return class_weights()
    return None


class Trainer:
    """One `osp train` run: the model, its optimiser and data, a step and the loop around it."""

    def __init__(self, args: argparse.Namespace, rank: int, world: int, device: torch.device, state: dict | None):
        self.args, self.rank, self.world, self.device, self.state = args, rank, world, device, state
        self.out = Path(args.out)
        self.cfg = OSPConfig.from_dict(state["config"]) if state else apply_overrides(get_preset(args.preset), args.set)
        self.dataset = _dataset(args, self.cfg, rank)
        self.class_weights, why = class_weight_source(args.class_weights, self.dataset.metadata)
        if rank == 0:
            print(f"osp train: class weights: {self.class_weights} ({why})", file=sys.stderr)
        self.weights = _loss_weights(self.class_weights, self.dataset)
        self.lr_schedule = args.lr_schedule or self.cfg.lr_schedule
        if self.weights is not None:
            self.weights = self.weights.to(device)
        self.volume = bool(args.volume or (state and state.get("meta", {}).get("model") == "volume"))
        self.model = (VolumeBaseline(self.cfg) if self.volume else OSP(self.cfg)).to(device)
        self.step = 0
        self.ema: float | None = None
        self.init_from_report: str | None = None

    def build(self) -> bool:
        """Weights (init, backbone, resume), optimiser and DDP; False on a bad --backbone-from."""
        args, model, cfg = self.args, self.model, self.cfg
        if args.init and not self.state:
            added, note = init_from(model, read_checkpoint(args.init)["model"])
            if note and self.rank == 0:
                print(f"osp train: --init: {note}", file=sys.stderr)
            if added and self.rank == 0:
                print(
                    f"osp train: --init has no {', '.join(added)}: they start from their initialisation",
                    file=sys.stderr,
                )
        if args.init_from and not self.state:
            try:
                report = load_from_file(model, args.init_from)
            except CheckpointError as exc:
                print(f"osp train: --init-from: {exc}", file=sys.stderr)
                return False
            self.init_from_report = report.summary()
            if self.rank == 0:
                print(f"osp train: --init-from {args.init_from}: {self.init_from_report}", file=sys.stderr)
        frozen = plugin_backbone(model, args, self.state)
        if frozen is None:
            return False
        self.frozen = frozen
        backbone_mult = cfg.backbone_lr_mult if args.backbone_lr_mult is None else args.backbone_lr_mult
        neck_mult = cfg.neck_lr_mult if args.neck_lr_mult is None else args.neck_lr_mult
        # The fused AdamW: on CPU the default per-tensor loop took 20x longer for the same update.
        groups = param_groups(model, args.lr, backbone_mult, neck_mult, args.weight_decay)
        self.opt = torch.optim.AdamW(groups, fused=True)
        if self.state:
            model.load_state_dict(self.state["model"], strict=True)
            if "optimizer" in self.state:
                self.opt.load_state_dict(self.state["optimizer"])
            self.step = int(self.state.get("step", 0))
        cuda = self.device.type == "cuda"
        self.ddp = (
            DistributedDataParallel(model, device_ids=[self.device.index] if cuda else None)
            if self.world > 1
            else model
        )
        set_train_mode(self.ddp, model, frozen)
        self.cameras = self._rig_cameras()
        if self.cameras is False:
            return False
        self.meta = self._meta()
        return True

    def _rig_cameras(self) -> list[str] | None | bool:
        """The cameras a model with camera embeddings learns, in slot order (its checkpoint's
        meta["cameras"], which the node checks its rig against); None without embeddings;
        False (said on stderr) when the data mixes rigs, which slot embeddings cannot learn."""
        if not self.cfg.camera_embeds or self.volume:
            return None
        rigs = sorted({self.dataset.camera_names(i) for i in range(len(self.dataset))})
        if len(rigs) > 1 or (rigs and len(rigs[0]) != self.cfg.num_cams):
            print(
                f"osp train: preset {self.cfg.name!r} has {self.cfg.num_cams} camera embeddings by slot, "
                f"the data's cameras are {[list(r) for r in rigs[:3]]}{' ...' if len(rigs) > 3 else ''}: "
                "train it on one rig of that many cameras, or with --set camera_embeds=false for any rig "
                "(and --set camera_geometry=true to embed each camera's mounting and field of view instead)",
                file=sys.stderr,
            )
            return False
        return list(rigs[0]) if rigs else None

    def _meta(self) -> dict:
        args, state = self.args, self.state
        backbone_from = os.path.abspath(args.backbone_from) if args.backbone_from else None
        kind = {"model": "volume", "volume": self.model.settings} if self.volume else {}
        return {
            **kind,
            "freeze_backbone": self.frozen,
            "backbone_from": backbone_from or (state or {}).get("meta", {}).get("backbone_from"),
            "preset": self.cfg.name,
            "cameras": self.cameras,
            "seed": args.seed,
            "data": os.path.abspath(args.data),
            "info": os.path.basename(str(self.dataset.info_path)),
            "world_size": self.world,
            "points": args.points,
            "jitter": args.jitter,
            "train_region": args.train_region,
            "balance": args.balance,
            "near": args.near,
            "near_radius": args.near_radius,
            "edge": args.edge,
            "edge_width": args.edge_width,
            "edge_sides": args.edge_sides,
            "ray": args.ray,
            "ray_sides": args.ray_sides,
            "init_from": self.init_from_report,
            "class_weights": self.class_weights,
            "lr_schedule": self.lr_schedule,
            "lr": args.lr,
            "steps_total": args.steps,
            "command": " ".join(sys.argv),
        }

    def epoch_loader(self, epoch: int) -> DataLoader:
        """New training points every epoch: the dataset draws them from (seed, epoch, index),
        and a fresh loader hands the new epoch to its worker processes."""
        from .data.occ3d import collate

        args, dataset = self.args, self.dataset
        dataset.set_epoch(epoch)
        if self.world > 1:
            sampler = DistributedSampler(dataset, self.world, self.rank, shuffle=True, seed=args.seed)
            sampler.set_epoch(epoch)
        else:
            sampler = RandomSampler(dataset, generator=torch.Generator().manual_seed(args.seed * 100003 + epoch))
        return DataLoader(
            dataset,
            batch_size=args.batch_size,
            sampler=sampler,
            num_workers=args.workers,
            collate_fn=collate,
            drop_last=True,
        )

    def train_step(self, batch: dict) -> tuple[float, float]:
        """One optimiser step on a batch; (loss, gradient norm before clipping)."""
        args, cfg = self.args, self.cfg
        if self.lr_schedule == "epoch":
            per_epoch = len(self.dataset) // (args.batch_size * self.world)
            f = lr_factor_by_epoch(
                self.step, args.steps, per_epoch, args.warmup_steps, args.warmup_ratio, args.min_lr_ratio
            )
        else:
            f = lr_factor(self.step, args.steps, args.warmup_steps, args.warmup_ratio, args.min_lr_ratio)
        for g in self.opt.param_groups:
            g["lr"] = g["base_lr"] * f
        images, cams, points, labels = batch_to_device(batch, self.device, cfg.image_size)
        if cfg.grid_mask_prob > 0:  # one mask per batch, drawn from (seed, rank, step)
            rng = np.random.default_rng([args.seed, self.rank, self.step])
            images = grid_mask(images, rng, cfg.grid_mask_prob, style=cfg.grid_mask_style)
        if self.volume:  # the volume's logits at the voxels of the same training points
            outs = [logits_at_points(self.ddp(images, cams), points, self.model.grid)]
        else:
            outs = self.ddp(images, cams, points)
        loss = training_loss(outs, labels, self.weights, cfg)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), args.grad_clip)
        self.opt.step()
        self.step += 1
        lv = float(loss.detach())
        self.ema = lv if self.ema is None else 0.98 * self.ema + 0.02 * lv
        return lv, float(gnorm)

    def save(self, name: str) -> None:
        if self.rank == 0:
            meta = dict(self.meta, step=self.step)
            save_checkpoint(
                self.out / name, self.model, self.cfg, meta=meta, optimizer=self.opt.state_dict(), step=self.step
            )

    def loop(self, t0: float) -> None:
        """Steps until --steps, logging each (rank 0) and checkpointing every --ckpt-every."""
        args = self.args
        log = open(self.out / "train_log.jsonl", "a", buffering=1) if self.rank == 0 else None  # followable
        bar = None
        if self.rank == 0 and not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=args.steps, initial=self.step, unit="step", dynamic_ncols=True)
        epoch = self.step // max(1, len(self.dataset) // (args.batch_size * self.world))
        try:
            while self.step < args.steps:
                for batch in self.epoch_loader(epoch):
                    if self.step >= args.steps:
                        break
                    lv, gnorm = self.train_step(batch)
                    if log is None:
                        continue
                    lr = self.opt.param_groups[-1]["lr"]
                    record = {"step": self.step, "loss": lv, "lr": lr, "grad_norm": gnorm, "time": time.time() - t0}
                    log.write(json.dumps(record) + "\n")
                    if bar is not None:
                        bar.set_postfix(loss=f"{self.ema:.3f}", lr=f"{lr:.2e}")
                        bar.update(1)
                    if args.ckpt_every and self.step % args.ckpt_every == 0:
                        self.save("last.pt")
                epoch += 1
        finally:
            if bar is not None:
                bar.close()
            if log is not None:
                log.close()


def run(args: argparse.Namespace) -> int:
    if args.plugin:
        if args.backbone_from and args.backbone_from != args.plugin:
            print("osp train: --plugin PATH already names the backbone: drop --backbone-from", file=sys.stderr)
            return 2
        args.freeze_backbone, args.backbone_from = True, args.plugin
    rank, world, local_rank = _dist_setup(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("osp train: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    device = torch.device("cuda", local_rank) if args.device == "cuda" else torch.device("cpu")
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    out = Path(args.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    resume = args.resume
    if resume == "auto":
        resume = str(out / "last.pt") if (out / "last.pt").exists() else None
    trainer = Trainer(args, rank, world, device, read_checkpoint(resume) if resume else None)
    if not trainer.build():
        return 2
    t0 = time.time()
    try:
        trainer.loop(t0)
    except KeyboardInterrupt:
        if rank == 0:
            print(f"\ninterrupted at step {trainer.step}: writing {out / 'last.pt'}", file=sys.stderr)
            trainer.save("last.pt")
        return 130
    trainer.save("last.pt")
    trainer.save("final.pt")
    if rank == 0:
        rate = trainer.step / max(1e-9, time.time() - t0)
        ema = float("nan") if trainer.ema is None else trainer.ema  # nan: resumed with no step left
        print(
            f"trained {trainer.step} steps ({rate:.2f} steps/s, world size {world}); final loss (EMA) "
            f"{ema:.4f}; wrote {out / 'final.pt'}"
        )
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="osp train")
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
