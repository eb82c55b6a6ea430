"""How the image backbone runs at inference: number format and memory layout.

- ``fp32``: eager float32 in torch's default (NCHW) layout, what training uses.
- ``channels_last``: float32 in NHWC layout, which oneDNN's convolutions prefer on CPU.
- ``bf16``: NHWC under bfloat16 autocast; the FPN's levels come back as float32. On a CPU
  with native bfloat16 (AMX or AVX512-BF16) this is several times faster than ``fp32``;
  elsewhere it is emulated and slower, so ``auto`` never picks it there.
- ``auto``: ``bf16`` where the hardware computes bfloat16 natively, else ``channels_last``.

Only inference changes: a model in training mode always runs ``fp32``. ``bf16`` runs a
prepared copy of the backbone (`prepare`): its batch norms folded into the convolutions
before them, and the convolutions' weights stored in bfloat16, the cast autocast would make
on every call (together ~9 % of the tiny backbone's time here). Its features stay as close
to ``fp32`` as autocast's alone (about 0.5 % relative either way). In float32 the folding
gains nothing measurable, so ``channels_last`` runs the backbone itself. The speed and the
accuracy of each runtime are measured side by side in `osp bench` (table 8).
"""

from __future__ import annotations

import contextlib
import copy
from functools import cache

import torch

from .backbone import fold_batchnorm

BACKBONE_RUNTIMES = ("auto", "fp32", "channels_last", "bf16")

__all__ = ["BACKBONE_RUNTIMES", "native_bf16", "prepare", "resolve", "run"]


@cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16(device: torch.device | str) -> bool:
    """True where `device` computes bfloat16 convolutions in hardware (not emulated)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    flags = _cpu_flags()
    return bool({"amx_bf16", "avx512_bf16"} & flags) and torch.backends.mkldnn.is_available()


def resolve(name: str, device: torch.device | str) -> str:
    """The concrete runtime for `name` on `device` (``auto`` resolved); ValueError for an unknown name."""
    if name not in BACKBONE_RUNTIMES:
        raise ValueError(f"unknown backbone runtime {name!r}; known: {', '.join(BACKBONE_RUNTIMES)}")
    if name != "auto":
        return name
    if native_bf16(device):
        return "bf16"
    return "channels_last" if torch.device(device).type == "cpu" else "fp32"


def memory_format(runtime: str) -> torch.memory_format:
    """The layout the backbone's weights and input take under a concrete runtime."""
    return torch.contiguous_format if runtime == "fp32" else torch.channels_last


def autocast(runtime: str, device: torch.device | str) -> contextlib.AbstractContextManager:
    """The autocast context of a concrete runtime (a no-op except for ``bf16``)."""
    if runtime != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


@torch.inference_mode(False)  # ordinary tensors, whichever mode it is made in
@torch.no_grad()
def prepare(backbone: torch.nn.Module, runtime: str) -> torch.nn.Module:
    """The module a concrete runtime runs at inference: for ``bf16`` an eval-mode copy of
    `backbone` with its norms folded and bfloat16 conv weights, in channels_last; `backbone`
    itself for the others. The copy does not follow later changes of `backbone`'s weights:
    make a new one (`OSP` does, when their versions change)."""
    if runtime != "bf16":
        return backbone
    out = fold_batchnorm(copy.deepcopy(backbone).eval()).requires_grad_(False)
    for m in out.modules():
        if type(m) is torch.nn.Conv2d:  # a deformable conv's own weight stays float32, as before
            m.weight.data = m.weight.data.to(torch.bfloat16)
            if m.bias is not None:
                m.bias.data = m.bias.data.to(torch.bfloat16)
    return out.to(memory_format=memory_format(runtime))


def run(backbone: torch.nn.Module, images: torch.Tensor, runtime: str) -> list[torch.Tensor]:
    """The backbone's float32 levels for (N, 3, H, W) images under a concrete runtime; its
    weights must be in `memory_format(runtime)` (`OSP.set_backbone_runtime` does that)."""
    if runtime == "fp32":
        return backbone(images)
    with autocast(runtime, images.device):
        levels = backbone(images.contiguous(memory_format=memory_format(runtime)))
    return [f.float() for f in levels]
