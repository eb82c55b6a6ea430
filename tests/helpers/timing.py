"""One scaled deadline for every wait of the suite.

Each wait names a base timeout in seconds, generous on the machine the suite was written
on; OSP_TEST_TIMEOUT_SCALE (default 1) multiplies all of them, so that a slower or loaded
machine (CI sets 3) waits proportionally longer before a wait counts as a failure. A wait
returns as soon as its condition holds, so the scale costs time only when a test fails.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def _scale() -> float:
    raw = os.environ.get("OSP_TEST_TIMEOUT_SCALE", "1")
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"OSP_TEST_TIMEOUT_SCALE must be a number, got {raw!r}") from None
    if not value > 0:
        raise ValueError(f"OSP_TEST_TIMEOUT_SCALE must be > 0, got {raw!r}")
    return value


SCALE = _scale()


def scaled(seconds: float) -> float:
    """A base timeout in seconds, times OSP_TEST_TIMEOUT_SCALE."""
    return seconds * SCALE


def wait_until(pred: Callable[[], T], timeout: float, what: str, interval: float = 0.05) -> T:
    """Poll `pred` until it returns something truthy (returned); fail after scaled(timeout)."""
    limit = scaled(timeout)
    deadline = time.monotonic() + limit
    while True:
        value = pred()
        if value:
            return value
        assert time.monotonic() < deadline, f"no {what} within {limit:g} s"
        time.sleep(interval)


def read_text(path: Path) -> str:
    """A log file's text so far ('' while it does not exist)."""
    return path.read_text(errors="replace") if path.exists() else ""


def wait_for_text(path: Path, text: str, timeout: float) -> str:
    """Wait until a (log) file holds `text`, written by another process; returns the file."""
    return wait_until(lambda: text in (t := read_text(path)) and t, timeout, f"{text!r} in {path.name}")
