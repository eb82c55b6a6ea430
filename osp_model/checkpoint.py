"""Checkpoints: config + weights, loaded with `torch.load(weights_only=True)` only.

A checkpoint is a dict {"format": "osp", "version": 1, "config": {...plain values...},
"model": state_dict, "meta": {...}} (training state such as the optimiser may sit beside
it). Anything else, and any pickle that needs code to load, is refused with a clear error.

Also here: key maps from other codebases' names to ours, for weights a user has:
- torchvision ResNet (`conv1.weight`, `layer1.0.conv1.weight`, ... `fc.*` dropped);
- a complete official hustvl/osp state dict: mmdet ResNet with DCNv2 (`img_backbone.*`,
  `conv2.conv_offset.*`), its FPN (`img_neck.lateral_convs.N.conv.*`,
  `img_neck.fpn_convs.N.conv.*`), and its head (`pts_bbox_head.query_embedding.*`,
  `pts_bbox_head.transformer.{cams,level}_embeds`, `...encoder.layers.N.*`,
  `...encoder.sampling_offsets_3d.*`, `...point_predicter.*`); the parts the point path
  never reads are listed with the reason in `OFFICIAL_SKIPPED`.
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
from .rig import model_cameras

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
    if data.get("meta", {}).get("model") == "volume":
        raise CheckpointError(f"{path} is a volume model: give it to osp eval as --plugin, with an OSP --checkpoint")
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
    meta = data.get("meta", {})
    try:
        model.trained_cameras = model_cameras(cfg, meta)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad meta cameras {meta.get('cameras')!r}: {exc}") from None
    return model, meta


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


# Official hustvl/osp (mmdet3d) names <-> ours. Each rule is a pair of templates whose
# {placeholders} stand for the same text on both sides, so the map also runs backwards (to
# name a missing weight the way the checkpoint would). Legacy rules map one way only.
_ENC = "pts_bbox_head.transformer.encoder."
_LAYER = _ENC + "layers.{layer}."
_OFFICIAL_RULES: list[tuple[str, str]] = [
    # mmcv < 1.3.? named the DCNv2 offset conv `conv2_offset` beside conv2 (its _version 1).
    ("img_backbone.{block}.conv2_offset.{wb}", "backbone.resnet.{block}.conv2.conv_offset.{wb}"),
    ("img_backbone.{rest}", "backbone.resnet.{rest}"),  # mmdet ResNet: torchvision's names
    ("img_neck.lateral_convs.{n}.conv.{wb}", "backbone.fpn.lateral.{n}.{wb}"),
    ("img_neck.fpn_convs.{n}.conv.{wb}", "backbone.fpn.output.{n}.{wb}"),  # n >= inputs: extra levels
    ("pts_bbox_head.query_embedding.{n}.{wb}", "decoder.pos_encoder.mlp.{n}.{wb}"),
    ("pts_bbox_head.transformer.{embeds}", "decoder.{embeds}"),
    (_ENC + "sampling_offsets_3d.{wb}", "decoder.group_offsets.{wb}"),
    (_LAYER + "attentions.0.deformable_attention.{proj}.{wb}", "decoder.layers.{layer}.attn.{proj}.{wb}"),
    (_LAYER + "attentions.0.output_proj.{wb}", "decoder.layers.{layer}.attn.output_proj.{wb}"),
    (_LAYER + "norms.0.{wb}", "decoder.layers.{layer}.norm1.{wb}"),
    (_LAYER + "norms.1.{wb}", "decoder.layers.{layer}.norm2.{wb}"),
    (_LAYER + "ffns.0.layers.0.0.{wb}", "decoder.layers.{layer}.ffn.0.{wb}"),
    (_LAYER + "ffns.0.layers.1.{wb}", "decoder.layers.{layer}.ffn.3.{wb}"),
    ("pts_bbox_head.transformer.point_predicter.{n}.{wb}", "head.mlp.{n}.{wb}"),
]
_ONE_WAY = {0}  # indices of legacy rules: never used to name a key backwards
_PLACEHOLDERS = {
    "rest": r".+",
    "block": r"layer\d\.\d+",
    "n": r"\d+",
    "layer": r"\d+",
    "wb": r"weight|bias",
    "proj": r"sampling_offsets|attention_weights|value_proj",
    "embeds": r"cams_embeds|level_embeds",
}

# The official model's tensors that OSP's point path never reads, with the reason; every
# key of an official checkpoint is either mapped by a rule above or matches one of these.
# (Read from hustvl/osp: TransformerOcc.forward starts the point queries at zero and runs
# only the encoder's point layers and point_predicter; its BEV/volume code is commented out.)
OFFICIAL_SKIPPED: list[tuple[str, str]] = [
    (
        r"pts_bbox_head\.bev_embedding\.weight",
        "BEV queries (50x50): handed to the encoder, which ignores its bev_query argument; point queries start at zero",
    ),
    (
        r"pts_bbox_head\.positional_encoding\.(row|col)_embed\.weight",
        "BEV positional encoding (bev_pos): passed to the encoder, never given to the point layers",
    ),
    (
        r"pts_bbox_head\.feat_adapt_pos3d\..*",
        "image-feature 3D position adapter built in _init_layers; forward never calls it",
    ),
    (
        r"pts_bbox_head\.feat_position_encoder\..*",
        "image-feature position encoder built in _init_layers; forward never calls it",
    ),
    (
        r"pts_bbox_head\.transformer\.can_bus_mlp\..*",
        "ego-motion (CAN bus) MLP: added to the BEV queries only",
    ),
    (
        r"pts_bbox_head\.transformer\.(decoder|predicter)\..*",
        "the volume decoder (two Conv3d+BN3d) and its classifier: the volume path is commented out",
    ),
    (
        r"pts_bbox_head\.transformer\.encoder\.(bev_weight|value_proj\..*|occ_bev_attn\..*)",
        "BEV-volume fusion layers built in BEVFormerEncoder.__init__; forward never runs them",
    ),
    (
        r"img_backbone\..*\.num_batches_tracked",
        "BatchNorm step counter: the backbone's BN is frozen (requires_grad=False, norm_eval), stats are fixed",
    ),
]
_SKIPPED_RE = [(re.compile(pat + "$"), why) for pat, why in OFFICIAL_SKIPPED]


def _compile(template: str) -> re.Pattern:
    parts = re.split(r"\{(\w+)\}", template)
    rx = "".join(re.escape(p) if i % 2 == 0 else f"(?P<{p}>{_PLACEHOLDERS[p]})" for i, p in enumerate(parts))
    return re.compile(rx + "$")


_FORWARD = [(_compile(a), b) for a, b in _OFFICIAL_RULES]
_BACKWARD = [(_compile(b), a) for i, (a, b) in enumerate(_OFFICIAL_RULES) if i not in _ONE_WAY]


def _apply(rules: list[tuple[re.Pattern, str]], key: str) -> str | None:
    for rx, template in rules:
        m = rx.match(key)
        if m:
            return template.format(**m.groupdict())
    return None


def official_skip_reason(key: str) -> str | None:
    """Why an official key is not loaded (None: it is not one of the skipped parts)."""
    for rx, why in _SKIPPED_RE:
        if rx.match(key):
            return why
    return None


def official_name(key: str) -> str | None:
    """The official checkpoint's name for one of our keys (None when it has none)."""
    return _apply(_BACKWARD, key)


def map_official_osp(state: Mapping[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Official hustvl/osp (mmdet3d) keys -> ours. Returns (mapped, skipped keys).

    Skipped keys are those of `OFFICIAL_SKIPPED` (parts the point path never reads). A key
    that is neither mapped nor skipped raises CheckpointError naming it, so a silent partial
    load cannot happen.
    """
    out: dict[str, torch.Tensor] = {}
    skipped: list[str] = []
    unknown: list[str] = []
    for key, value in state.items():
        if official_skip_reason(key) is not None:
            skipped.append(key)
            continue
        ours = _apply(_FORWARD, key)
        if ours is None:
            unknown.append(key)
        elif ours in out:
            raise CheckpointError(f"official keys map twice onto {ours!r} (e.g. both conv2_offset and conv_offset)")
        else:
            out[ours] = value
    if unknown:
        raise CheckpointError(f"{len(unknown)} official key(s) have no mapping: {_some(unknown)}")
    return out, skipped


def _some(keys: list[str], n: int = 8) -> str:
    return ", ".join(keys[:n]) + (f" ... ({len(keys) - n} more)" if len(keys) > n else "")


def load_official_osp(model: torch.nn.Module, state: Mapping[str, torch.Tensor], strict: bool = True) -> list[str]:
    """Map an official state dict and load it; returns the model keys left unset.

    Every problem names the official key: a key that maps onto nothing in this model (e.g.
    a fourth encoder layer, or DCN offsets into a preset without DCN), a shape that does not
    fit, and (with `strict`) every weight of the model the checkpoint lacks.
    """
    mapped, _ = map_official_osp(state)
    source = {_apply(_FORWARD, k): k for k in state if official_skip_reason(k) is None}
    expected = model.state_dict()
    extra = [source[k] for k in mapped if k not in expected]
    bad = [
        f"{source[k]} {tuple(v.shape)} vs {tuple(expected[k].shape)}"
        for k, v in mapped.items()
        if k in expected and tuple(v.shape) != tuple(expected[k].shape)
    ]
    problems = []
    if extra:
        problems.append(f"{len(extra)} official key(s) fit nothing in it: {_some(extra, 24)}")
    if bad:
        problems.append(f"{len(bad)} official weight(s) have the wrong shape: {_some(bad, 24)}")
    if problems:
        raise CheckpointError(f"the checkpoint does not fit this model ({_cfg_name(model)}): " + "; ".join(problems))
    # A trainable BN's step counter is not worth refusing a checkpoint for.
    missing = [k for k in expected if k not in mapped and not k.endswith("num_batches_tracked")]
    if missing and strict:
        names = [official_name(k) or f"(ours) {k}" for k in missing]
        raise CheckpointError(f"{len(missing)} weight(s) missing from the official checkpoint: {_some(names)}")
    model.load_state_dict(mapped, strict=False)
    return missing


def _cfg_name(model: torch.nn.Module) -> str:
    cfg = getattr(model, "cfg", None)
    return f"preset {cfg.name!r}" if cfg is not None else type(model).__name__


def official_to_ours(key: str) -> str | None:
    """Our name for an official (mmdet3d) key by the official key map (None: no rule maps it)."""
    return _apply(_FORWARD, key)


def read_state_dict(path: str | os.PathLike) -> Mapping[str, Any]:
    """The state dict in any torch file (plain, or under "model" / "state_dict" as osp and mmcv
    checkpoints keep it), read with weights_only=True."""
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"refused {path}: it needs arbitrary code to load: {exc}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, FileNotFoundError, IsADirectoryError) as exc:
        raise CheckpointError(f"cannot read {path}: {exc}") from None
    state = data
    if isinstance(data, dict):
        for key in ("model", "state_dict"):
            if isinstance(data.get(key), Mapping):
                state = data[key]
                break
    if not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{path}: no state dict (a dict of parameter names to tensors) in it")
    return state


def _mmdet_backbone(state: Mapping[str, Any]) -> dict[str, Any]:
    """`img_backbone.*` / `img_neck.*` keys (BEVFormer, FCOS3D, hustvl/osp) under our `backbone.*` names."""
    out = {}
    for k, v in state.items():
        if k.startswith(("img_backbone.", "img_neck.")):
            ours = official_to_ours(k)
            out[ours if ours is not None else k] = v
    return out


def load_backbone_weights(model: torch.nn.Module, path: str | os.PathLike) -> int:
    """Load only the ResNet + FPN from a file: an osp checkpoint or any state dict (plain or under
    "state_dict"/"model") with `backbone.*` keys of the same backbone (e.g. a `VolumeBaseline`'s),
    or a BEVFormer-style mmdet checkpoint with `img_backbone.*` / `img_neck.*` keys. Every
    backbone weight must be there with its shape; returns how many tensors were loaded. This is
    how plugin mode puts a volume model's backbone under OSP.
    """
    state = read_state_dict(path)
    prefix = "backbone."
    if not any(k.startswith(prefix) for k in state):
        state = _mmdet_backbone(state)
    sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    backbone = model.backbone
    expected = backbone.state_dict()
    # A BN step counter is not worth refusing a backbone for (a frozen BN keeps none).
    counter = "num_batches_tracked"
    missing = [prefix + k for k in expected if k not in sub and not k.endswith(counter)]
    extra = [prefix + k for k in sub if k not in expected and not k.endswith(counter)]
    bad = [
        f"{prefix}{k} {tuple(v.shape)} vs {tuple(expected[k].shape)}"
        for k, v in sub.items()
        if k in expected and (not isinstance(v, torch.Tensor) or tuple(v.shape) != tuple(expected[k].shape))
    ]
    if not sub:
        raise CheckpointError(f"{path} has no backbone.* (nor img_backbone.* / img_neck.*) weights")
    if missing or extra or bad:
        parts = [
            f"{len(x)} {what}: {_some(x)}"
            for x, what in ((missing, "missing"), (extra, "unknown"), (bad, "misshapen"))
            if x
        ]
        raise CheckpointError(f"{path}: its backbone does not fit this model ({_cfg_name(model)}): " + "; ".join(parts))
    sub = {k: v for k, v in sub.items() if k in expected}
    backbone.load_state_dict(sub, strict=False)  # complete but for BN step counters (checked above)
    return len(sub)


def load_external_weights(
    model: torch.nn.Module, path: str | os.PathLike, kind: str, strict: bool = False
) -> list[str]:
    """Load torchvision (`kind='torchvision'`) or official OSP (`kind='official'`) weights.

    The file is read with weights_only=True; an mmcv checkpoint's `state_dict` entry is used
    when present. Returns the keys of the model that stayed unset (empty when all loaded).
    Official weights go through `load_official_osp`: keys that fit nothing or have the wrong
    shape always fail, missing ones only with `strict`.
    """
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"refused {path}: it needs arbitrary code to load: {exc}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, FileNotFoundError) as exc:
        raise CheckpointError(f"cannot read {path}: {exc}") from None
    state = data.get("state_dict", data) if isinstance(data, dict) else data
    if not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{path}: no state dict (a dict of parameter names to tensors) in it")
    if kind == "torchvision":
        result = model.load_state_dict(map_torchvision_resnet(state), strict=strict)
        return list(result.missing_keys) if result is not None else []
    if kind == "official":
        return load_official_osp(model, state, strict=strict)
    raise ValueError("kind must be 'torchvision' or 'official'")


__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "read_checkpoint",
    "load_model",
    "map_torchvision_resnet",
    "map_official_osp",
    "load_official_osp",
    "official_name",
    "official_skip_reason",
    "OFFICIAL_SKIPPED",
    "load_external_weights",
    "load_backbone_weights",
    "official_to_ours",
    "read_state_dict",
    "get_preset",
]
