"""The measuring side's ROS node of `osp load` (osp_ros/tools/load_test.py): it runs in the
load test's own process, on a thread, and collects the node's clouds (with their end-to-end
latency) and its /diagnostics.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from .spun_node import SpunNode

__all__ = ["NODE", "Watcher"]

NODE = "/occupancy_node"


class Watcher(SpunNode):
    """Clouds (with their latency) and the node's diagnostics, on a spinning thread."""

    def __init__(self, domain: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2

        super().__init__("osp_load_watcher", domain)
        self.lock = threading.Lock()
        self.clouds: list[tuple[float, float, int]] = []  # (receive monotonic, latency s, points)
        self.diag: dict[str, str] = {}
        self.diag_time = 0.0
        self.reports: list[tuple[float, str]] = []  # (time, the node's inference_ms of its last frame)
        self.camera_rates: list[tuple[float, str, str]] = []  # (time, camera, rate_hz the node sees)
        self.node.create_subscription(PointCloud2, f"{NODE}/occupancy", self._on_cloud, 5)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.start()

    def _on_cloud(self, msg: Any) -> None:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        with self.lock:
            self.clouds.append((time.monotonic(), (time.time_ns() - stamp) / 1e9, msg.width * msg.height))

    def _on_diag(self, msg: Any) -> None:
        now = time.monotonic()
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            with self.lock:
                if st.name.endswith(": occupancy"):
                    self.diag = dict(values, message=st.message)
                    self.diag_time = now
                    self.reports.append((now, values.get("inference_ms", "n/a")))
                elif ": camera " in st.name:
                    self.camera_rates.append((now, st.name.rsplit(" ", 1)[-1], values.get("rate_hz", "0")))

    def fresh_diag(self, after: float, timeout: float = 10.0) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if self.diag_time > after:
                    return dict(self.diag)
            time.sleep(0.05)
        raise RuntimeError("no /diagnostics from the node")
