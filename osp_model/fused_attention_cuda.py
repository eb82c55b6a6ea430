"""The fused hit-pair attention on CUDA (not written yet: the hit path runs there)."""

from __future__ import annotations


def available() -> bool:
    """Whether the fused path can run on a CUDA device here."""
    return False


def status() -> str:
    """Why the CUDA fused path is or is not available, in one line."""
    return "no CUDA kernel in this build"
