"""Process helpers for tests that run ROS processes: an isolated graph and a clean stop."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

from .timing import scaled

REPO = Path(__file__).resolve().parents[2]


def ros_env(domain: int) -> dict:
    """The environment of a test's ROS processes: its own domain, localhost discovery only."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return env


def random_domain(lo: int, hi: int) -> int:
    """A ROS_DOMAIN_ID in [lo, hi]; test files use disjoint ranges so parallel runs do not meet
    (Fast DDS refuses ids above 232: its port numbers would overflow)."""
    return random.Random(os.getpid() ^ time.time_ns()).randint(lo, hi)


def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGTERM, then SIGKILL after scaled(`timeout`); returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=scaled(timeout))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=scaled(5))
    return proc.returncode
