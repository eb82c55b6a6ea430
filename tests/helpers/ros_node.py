"""This process's side of a ROS graph: an rclpy node in its own context, spun on a thread.

`BackgroundNode` is the one way tests run a node beside the one under test (subscriptions,
service clients, publishers): `store(list)` makes a callback that appends under a condition,
`wait`/`wait_for` block on it, `call` makes a service call, `close` ends it all. `Listener`
is a BackgroundNode that records (arrival time, message) per topic.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from osp_ros.tools.spun_node import SpunNode

from helpers.timing import scaled

__all__ = ["RELIABLE", "BackgroundNode", "Listener", "more_than"]

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)


def more_than(items: list, n: int) -> bool:
    return len(items) > n


class BackgroundNode(SpunNode):
    """A SpunNode with a condition its callbacks notify, waits on it and service calls."""

    def __init__(self, name: str, domain: int, executor: Callable[..., Any] = SingleThreadedExecutor) -> None:
        super().__init__(name, domain, executor)
        self.cond = threading.Condition()

    def store(self, items: list, stamped: bool = False) -> Callable[[Any], None]:
        """A callback that appends each message (with `stamped`, (monotonic time, message))."""

        def cb(msg: Any) -> None:
            with self.cond:
                items.append((time.monotonic(), msg) if stamped else msg)
                self.cond.notify_all()

        return cb

    def wait(self, pred: Callable[[], bool], timeout: float) -> bool:
        """Whether pred came true within scaled(timeout)."""
        deadline = time.monotonic() + scaled(timeout)
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True

    def wait_for(
        self, items: list, pred: Callable[[Any], bool], timeout: float, start: int = 0, what: str = "message"
    ) -> Any:
        """The first message in items[start:] (arrived or arriving) that satisfies pred."""
        limit = scaled(timeout)
        deadline = time.monotonic() + limit
        i = start
        with self.cond:
            while True:
                while i < len(items):
                    if pred(items[i]):
                        return items[i]
                    i += 1
                left = deadline - time.monotonic()
                assert left > 0, f"no {what} within {limit:g} s ({len(items)} received)"
                self.cond.wait(left)

    def call(self, client: Any, request: Any, timeout: float = 30.0) -> Any:
        """The response of a service call, within scaled(timeout) (the wait for the service included)."""
        limit = scaled(timeout)
        deadline = time.monotonic() + limit
        while not client.wait_for_service(timeout_sec=0.2):
            assert time.monotonic() < deadline, f"{client.srv_name} not available"
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _f: done.set())
        assert done.wait(max(0.1, deadline - time.monotonic())), f"{client.srv_name}: no response in {limit:g} s"
        return future.result()

    def close(self) -> None:
        super().close(join_timeout=scaled(5.0))


class Listener(BackgroundNode):
    """Subscriptions {topic: (message type, QoS)}; `got[topic]` holds (arrival time, message)."""

    def __init__(self, domain: int, subs: dict[str, tuple[type, QoSProfile]]) -> None:
        super().__init__("osp_test_listener", domain)
        self.got: dict[str, list] = {t: [] for t in subs}
        for topic, (cls, qos) in subs.items():
            self.node.create_subscription(cls, topic, self.store(self.got[topic], stamped=True), qos)
        self.start()
