"""What the node sets on its process: the GIL switch interval, glibc's malloc arenas, torch's
threads. Why, with the measurements: README, Reliability (`osp load`).
"""

from __future__ import annotations

import os
import sys

__all__ = ["GIL_SWITCH_INTERVAL", "MALLOC_ARENAS", "limit_malloc_arenas", "set_torch_threads", "tune_process"]

# The inference thread runs hundreds of short torch ops per set, giving up the GIL in each;
# with the executor's threads busy on image messages, the default 5 ms interval made it wait
# that long for the GIL every time.
GIL_SWITCH_INTERVAL = 0.0005  # s
# glibc gives each allocating thread its own arena; with the executor's threads and the worker
# taking image messages and JPEG buffers, RSS crept up under load. Two arenas hold it flat.
MALLOC_ARENAS = 2


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> None:
    """Cap glibc's malloc arenas; a MALLOC_ARENA_MAX in the environment wins; elsewhere than
    glibc this does nothing."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, arenas)  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def tune_process() -> None:
    """The process-wide settings, once before rclpy starts."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    limit_malloc_arenas()


def set_torch_threads(threads: int) -> None:
    """Torch's intra-op threads (parameter model.threads)."""
    import torch

    torch.set_num_threads(int(threads))
