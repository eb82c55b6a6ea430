"""Checkpoints: config + weights, loaded with `torch.load(weights_only=True)` only.

A checkpoint is a dict {"format": "osp", "version": 1, "config": {...plain values...},
"model": state_dict, "meta": {...}} (training state such as the optimiser may sit beside
it). Anything else, and any pickle that needs code to load, is refused with a clear error.

Also here: key maps from other codebases' names to ours, for weights a user has:
- torchvision ResNet (`conv1.weight`, `layer1.0.conv1.weight`, ... `fc.*` dropped);
- mmdet ResNet as used by the official hustvl/osp (`img_backbone.*`), its FPN
  (`img_neck.lateral_convs.N.conv.*`, `img_neck.fpn_convs.N.conv.*`), and its head
  (`pts_bbox_head.query_embedding.*`, `pts_bbox_head.transformer.encoder.layers.N.*`,
  `pts_bbox_head.transformer.encoder.sampling_offsets_3d.*`,
  `pts_bbox_head.transformer.point_predicter.*`).
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from .config import OSPConfig, get_preset

FORMAT = "osp"
VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used, with the reason in the message."""


def save_checkpoint(
    path: str | os.PathLike, model: torch.nn.Module, cfg: OSPConfig, meta: Mapping[str, Any] | None = None, **extra: Any
) -> None:
    """Write atomically (temp file + rename) so a crash never leaves half a checkpoint."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": cfg.to_dict(),
        "model": model.state_dict(),
        "meta": dict(meta or {}),
    }
    payload.update(extra)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and validate a checkpoint dict; never executes pickled code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError as exc:  # e.g. no read permission
        raise CheckpointError(f"cannot read {path}: {exc.strerror or exc}") from None
    # torch.save writes a zip; a bare pickle starts with its protocol byte. Anything else
    # is not a checkpoint at all, whatever the unpickler would say about it.
    if not _is_zip(path) and head[:1] != b"\x80":
        raise CheckpointError(f"cannot read {path}: truncated or not a torch checkpoint")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"refused {path}: it needs arbitrary code to load (only weights and plain values are accepted): {exc}"
        ) from None
    except Exception as exc:  # a damaged file fails deep in torch's zip and unpickling code, with any error type
        raise CheckpointError(
            f"cannot read {path}: truncated or not a torch checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    # Type checks before comparisons: a tensor entry would make `==` elementwise.
    if not isinstance(data, dict) or not _is(data.get("format"), str, FORMAT):
        raise CheckpointError(
            f"{path} is not an osp checkpoint (no 'format': 'osp' entry); for other weights use load_external_weights"
        )
    if not _is(data.get("version"), int, VERSION):
        raise CheckpointError(f"{path} has checkpoint version {data.get('version')!r}, this osp reads {VERSION}")
    for key in ("config", "model"):
        if key not in data:
            raise CheckpointError(f"{path} lacks '{key}'")
    if not isinstance(data["config"], Mapping):
        raise CheckpointError(f"{path}: bad config: expected a dict of settings, got {type(data['config']).__name__}")
    model = data["model"]
    if not isinstance(model, Mapping) or not all(isinstance(k, str) for k in model):
        raise CheckpointError(f"{path}: 'model' is not a state dict (a dict of parameter names to tensors)")
    return data


def _is_zip(path: Path) -> bool:
    """zipfile.is_zipfile, which raises BadZipFile for some damaged end records."""
    try:
        return zipfile.is_zipfile(path)
    except zipfile.BadZipFile:
        return False


def _is(value: Any, kind: type, expected: Any) -> bool:
    """value is a `kind` (bool is not an int here) equal to `expected`."""
    return isinstance(value, kind) and not isinstance(value, bool) and value == expected


def load_model(path: str | os.PathLike, expect_preset: str | None = None, map_location: str | torch.device = "cpu"):
    """Build the model a checkpoint describes and load its weights (strict)."""
    from .model import OSP  # model imports config only; keep checkpoint importable alone

    data = read_checkpoint(path, map_location)
    # The config comes from the file: values of the wrong type or out of range fail in the
    # dataclass checks or in building the layers, with whatever error type those raise.
    try:
        cfg = OSPConfig.from_dict(data["config"])
    except Exception as exc:
        raise CheckpointError(f"{path}: bad config: {type(exc).__name__}: {exc}") from None
    if expect_preset is not None and cfg.name != expect_preset:
        raise CheckpointError(f"{path} holds preset {cfg.name!r}, expected {expect_preset!r}")
    try:
        model = OSP(cfg)
    except Exception as exc:
        raise CheckpointError(
            f"{path}: bad config: cannot build preset {cfg.name!r}: {type(exc).__name__}: {exc}"
        ) from None
    try:
        model.load_state_dict(data["model"], strict=True)
    except Exception as exc:  # RuntimeError for shape or key mismatches; others for non-tensor values
        raise CheckpointError(f"{path}: weights do not fit preset {cfg.name!r}: {exc}") from None
    return model, data.get("meta", {})


def export_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, half: bool = True) -> Path:
    """A slim copy for shipping: config, weights (float16 when `half`) and meta only.

    Training state (optimiser, step) is dropped; loading casts float16 weights back to the
    model's float32 parameters.
    """
    data = read_checkpoint(src)
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in data["model"].items()}
    meta = dict(data.get("meta", {}), exported_from=str(src), stored_dtype="float16" if half else "float32")
    payload = {"format": FORMAT, "version": VERSION, "config": data["config"], "model": state, "meta": meta}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, dst)
    return dst


def add_arguments(p) -> None:
    p.add_argument("src", help="osp checkpoint (e.g. a training run's final.pt)")
    p.add_argument("dst", help="slim checkpoint to write")
    p.add_argument("--float32", action="store_true", help="keep float32 weights (default: float16)")


def run(args) -> int:
    import sys

    try:
        out = export_checkpoint(args.src, args.dst, half=not args.float32)
    except CheckpointError as exc:
        print(f"osp export: {exc}", file=sys.stderr)
        return 2
    print(f"osp export: wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")
    return 0


# -- key maps ---------------------------------------------------------------------------


def map_torchvision_resnet(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """torchvision ResNet keys -> ours (the classifier `fc.*` is dropped)."""
    return {"backbone.resnet." + k: v for k, v in state.items() if not k.startswith("fc.")}


_OFFICIAL_RULES: list[tuple[str, str]] = [
    (r"^img_backbone\.(.*)$", r"backbone.resnet.\1"),
    (r"^img_neck\.lateral_convs\.(\d+)\.conv\.(weight|bias)$", r"backbone.fpn.lateral.\1.\2"),
    (r"^img_neck\.fpn_convs\.(\d+)\.conv\.(weight|bias)$", r"backbone.fpn.output.\1.\2"),
    (r"^pts_bbox_head\.query_embedding\.(\d+)\.(weight|bias)$", r"decoder.pos_encoder.mlp.\1.\2"),
    (r"^pts_bbox_head\.transformer\.(cams_embeds|level_embeds)$", r"decoder.\1"),
    (r"^pts_bbox_head\.transformer\.encoder\.sampling_offsets_3d\.(weight|bias)$", r"decoder.group_offsets.\1"),
    (
        r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.attentions\.0\.deformable_attention\.(sampling_offsets|attention_weights|value_proj)\.(weight|bias)$",
        r"decoder.layers.\1.attn.\2.\3",
    ),
    (
        r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.attentions\.0\.output_proj\.(weight|bias)$",
        r"decoder.layers.\1.attn.output_proj.\2",
    ),
    (r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.norms\.0\.(weight|bias)$", r"decoder.layers.\1.norm1.\2"),
    (r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.norms\.1\.(weight|bias)$", r"decoder.layers.\1.norm2.\2"),
    (
        r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.ffns\.0\.layers\.0\.0\.(weight|bias)$",
        r"decoder.layers.\1.ffn.0.\2",
    ),
    (
        r"^pts_bbox_head\.transformer\.encoder\.layers\.(\d+)\.ffns\.0\.layers\.1\.(weight|bias)$",
        r"decoder.layers.\1.ffn.3.\2",
    ),
    (r"^pts_bbox_head\.transformer\.point_predicter\.(\d+)\.(weight|bias)$", r"head.mlp.\1.\2"),
]

# Parts of the official model that OSP's point path does not use (its BEV branch and DCN
# offsets of the ResNet); they are reported, not loaded.
_OFFICIAL_UNUSED = re.compile(
    r"^(pts_bbox_head\.(bev_embedding|positional_encoding|feat_adapt_pos3d|feat_position_encoder|transformer\.(predicter|decoder|can_bus_mlp|reference_points)).*"
    r"|img_backbone\..*conv_offset.*|.*num_batches_tracked)$"
)


def map_official_osp(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Official hustvl/osp (mmdet3d) keys -> ours. Returns (mapped, skipped keys).

    Raises CheckpointError for a key that is neither mappable nor a known unused part, so
    a silent partial load cannot happen.
    """
    out: dict[str, torch.Tensor] = {}
    skipped: list[str] = []
    unknown: list[str] = []
    for key, value in state.items():
        for pat, rep in _OFFICIAL_RULES:
            if re.match(pat, key):
                out[re.sub(pat, rep, key)] = value
                break
        else:
            (skipped if _OFFICIAL_UNUSED.match(key) else unknown).append(key)
    if unknown:
        raise CheckpointError(f"{len(unknown)} official keys have no mapping, e.g. {unknown[:5]}")
    return out, skipped


def load_external_weights(
    model: torch.nn.Module, path: str | os.PathLike, kind: str, strict: bool = False
) -> list[str]:
    """Load torchvision (`kind='torchvision'`) or official OSP (`kind='official'`) weights.

    The file is read with weights_only=True; an mmcv checkpoint's `state_dict` entry is used
    when present. Returns the keys of the model that stayed unset (empty when all loaded).
    """
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"refused {path}: it needs arbitrary code to load: {exc}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, FileNotFoundError) as exc:
        raise CheckpointError(f"cannot read {path}: {exc}") from None
    state = data.get("state_dict", data) if isinstance(data, dict) else data
    if kind == "torchvision":
        mapped = map_torchvision_resnet(state)
    elif kind == "official":
        mapped, _ = map_official_osp(state)
    else:
        raise ValueError("kind must be 'torchvision' or 'official'")
    result = model.load_state_dict(mapped, strict=strict)
    return list(result.missing_keys) if result is not None else []


__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "read_checkpoint",
    "load_model",
    "map_torchvision_resnet",
    "map_official_osp",
    "load_external_weights",
    "get_preset",
]
