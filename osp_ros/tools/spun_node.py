"""An rclpy node in its own context, spun by an executor on a daemon thread.

The one way this process runs a node beside the one under measurement or test: `osp load`'s
watcher (load_watcher.py) and the tests' BackgroundNode (tests/helpers/ros_node.py) build on
it. rclpy is imported when one is made, so importing this module needs no ROS.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ["SpunNode"]


class SpunNode:
    """A node `name` on ROS domain `domain`, spun by `executor` (default: single-threaded)
    on a daemon thread from `start()` until `close()`."""

    def __init__(self, name: str, domain: int, executor: Callable[..., Any] | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.executor = (executor or SingleThreadedExecutor)(context=self.ctx)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def start(self) -> SpunNode:
        """Start spinning (call it once the subscriptions and clients exist)."""
        self._thread.start()
        return self

    def _spin(self) -> None:
        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self.ctx.ok():
                    raise

    def add(self, node: Any) -> None:
        """Spin another node (of this context) on the same executor."""
        self.executor.add_node(node)

    def close(self, join_timeout: float = 5.0) -> None:
        """Stop the executor, destroy the node, shut the context down, join the thread."""
        import rclpy

        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        if self._thread.is_alive():
            self._thread.join(timeout=join_timeout)
