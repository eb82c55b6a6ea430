"""Tensors made from a model's weights for the CPU kernels (transposes, concatenations,
zero-padded class columns), made once and kept while those weights stay the same.

The fused decoder calls its kernels about 70 times per 20k-PoI predict; remaking every
transposed weight in each call was about 1 % of it. A kept tensor is checked against its
sources on every use: the same objects, the same storage and the same version counter, so an
optimizer step, `load_state_dict` or a replaced `.data` makes a fresh one.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Sequence

import torch

# Entries beyond this are dropped all at once (many models loaded one after another).
MAX_ENTRIES = 512

_lock = threading.Lock()
_kept: dict[tuple, tuple[tuple[weakref.ref, ...], tuple[tuple[int, int], ...], torch.Tensor]] = {}


def _stamp(t: torch.Tensor) -> tuple[int, int]:
    return t.data_ptr(), t._version


def derived(name: str, sources: Sequence[torch.Tensor], make: Callable[[], torch.Tensor]) -> torch.Tensor:
    """`make()`, a tensor computed from `sources` only, kept under `name` until a source
    changes. Sources without a version counter (inference tensors) or with autograd history
    are never kept: `make()` runs every call."""
    if any(s.is_inference() or s.grad_fn is not None for s in sources):
        return make()
    key = (name, *(id(s) for s in sources))
    stamps = tuple(_stamp(s) for s in sources)
    hit = _kept.get(key)
    if hit is not None and hit[1] == stamps and all(r() is s for r, s in zip(hit[0], sources, strict=True)):
        return hit[2]
    with torch.no_grad():
        out = make()
    with _lock:
        if len(_kept) >= MAX_ENTRIES:
            _kept.clear()
        # A source that goes away takes its entries with it (its id may be reused).
        refs = tuple(weakref.ref(s, lambda _, key=key: _kept.pop(key, None)) for s in sources)
        _kept[key] = (refs, stamps, out)
    return out


def transposed(weight: torch.Tensor) -> torch.Tensor:
    """weight (N, K) as a contiguous (K, N): the kernels' layout of a linear layer's weight."""
    return derived("t", (weight,), lambda: weight.detach().t().contiguous())


def padded_columns(weight: torch.Tensor, bias: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A linear layer's weight transposed (K, width) and bias (width,), zero beyond its N
    outputs: kernels that run whole blocks of 16 columns (N <= width)."""

    def make_weight() -> torch.Tensor:
        out = weight.new_zeros(weight.shape[1], width)
        out[:, : weight.shape[0]] = weight.detach().t()
        return out

    def make_bias() -> torch.Tensor:
        out = bias.new_zeros(width)
        out[: bias.shape[0]] = bias.detach()
        return out

    return derived(f"pad{width}", (weight,), make_weight), derived(f"pad{width}", (bias,), make_bias)


def stacked_transposed(weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """Weights (N_i, K) stacked along their outputs and transposed: (K, sum N_i)."""
    return derived("cat_t", tuple(weights), lambda: torch.cat([w.detach() for w in weights]).t().contiguous())
