"""`osp play BAG`: publish a bag's messages on their recorded topics at the recorded rate.

    osp play msg_fixtures/drive_small --rate 0.5 --loop
    occupancy_node --ros-args --params-file config/osp.params.yaml -p use_sim_time:=true $(osp remaps nuscenes)

Each message goes out as the raw CDR bytes stored in the bag (rclpy's serialized publish:
exact, and no deserialisation), on a publisher of the recorded type, at bag time scaled by
`--rate`. /clock (rosgraph_msgs/Clock) carries the bag time: before each message and at
`--clock-rate` while waiting, so nodes with use_sim_time:=true run on bag time. With
`--loop` the bag starts over and the clock jumps back (the node's sync resets on that).

QoS: reliable, keep-last (the recorded depth, at least 10); topics whose recorded offered
QoS is transient_local (/tf_static) are published transient_local, so late subscribers
still get them: the node takes its extrinsics from the played /tf_static (tf2_msgs comes
with a ROS install, and scripts/build_interfaces.sh builds it into a PyPI-wheel venv). A
topic whose message type has no Python package here is skipped with one log line.

The node's inputs are private topics (~/input/<camera>/...): remap them to the bag's names,
e.g. `occupancy_node --ros-args $(osp remaps nuscenes)` for osp's fixture and
`osp nuscenes-to-bag` bags.

`--wait-for-subscribers S` waits up to S seconds (wall) until every played topic has a
subscriber before starting; `--delay S` waits S more seconds. SIGINT/SIGTERM stop playback
cleanly (exit 0); a missing bag or nothing to play exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "message_class", "run"]

CLOCK_TOPIC = "/clock"


def message_class(msgtype: str) -> type | None:
    """The rclpy message class of 'pkg/msg/Name', or None when it cannot be imported."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        return None
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        return None


def _qos_of(conn: Any):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.interfaces import QosDurability

    profiles = list(getattr(conn.ext, "offered_qos_profiles", []) or [])
    latched = any(p.durability == QosDurability.TRANSIENT_LOCAL for p in profiles)
    depth = max([int(p.depth) for p in profiles if int(p.depth) > 0] + [10])
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp play`."""
    parser.add_argument("bag", help="a rosbag2 folder or a bare .mcap")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    parser.add_argument("--loop", action="store_true", help="start over at the end (the clock jumps back)")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    parser.add_argument("--no-clock", dest="clock", action="store_false", help="do not publish /clock")
    parser.add_argument("--clock-rate", type=float, default=40.0, help="Hz of /clock while waiting between messages")
    parser.add_argument(
        "--wait-for-subscribers",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S wall seconds until every played topic has a subscriber",
    )
    parser.add_argument(
        "--delay", type=float, default=0.0, metavar="S", help="wall seconds to wait before the first message"
    )


def _log(msg: str) -> None:
    print(f"osp play: {msg}", file=sys.stderr, flush=True)


def _classes(reader: Any, args: argparse.Namespace) -> dict[str, type] | None:
    """{topic: message class} of the topics to play; None (with the reason logged) for bad --topics."""
    topics = reader.topics
    chosen = list(topics) if not args.topics else list(dict.fromkeys(args.topics))
    unknown = [t for t in chosen if t not in topics]
    if unknown:
        _log(f"error: not in the bag: {', '.join(unknown)} (it has {', '.join(sorted(topics))})")
        return None
    if args.clock and CLOCK_TOPIC in chosen:
        chosen.remove(CLOCK_TOPIC)
        _log("the bag has /clock: publishing the bag time instead of the recorded clock")
    classes = {}
    for t in chosen:
        cls = message_class(topics[t].msgtype or "")
        if cls is None:
            _log(f"skipping {t}: no Python message package for {topics[t].msgtype} here")
        else:
            classes[t] = cls
    return classes


class _Player:
    """The publishers of one playback and the passes over the bag; `sent` counts messages."""

    def __init__(self, node: Any, reader: Any, classes: dict[str, type], args: argparse.Namespace) -> None:
        from rosgraph_msgs.msg import Clock

        self.reader, self.args, self.ctx = reader, args, node.context
        topics = reader.topics
        self.pubs = {t: node.create_publisher(classes[t], t, _qos_of(topics[t].connections[0])) for t in classes}
        self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10) if args.clock else None
        self.conns = [c for c in reader.connections if c.topic in self.pubs]
        self.period = 1.0 / args.clock_rate if args.clock and args.clock_rate > 0 else None
        self.sent = 0

    def sleep_until(self, deadline: float) -> bool:
        """Sleep in short steps; False when shut down."""
        while self.ctx.ok():
            left = deadline - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(left, 0.02))
        return False

    def wait_for_subscribers(self, wait_s: float) -> None:
        """Up to `wait_s` wall seconds until every played topic has a subscriber."""
        deadline = time.monotonic() + wait_s
        while (
            self.ctx.ok()
            and time.monotonic() < deadline
            and any(p.get_subscription_count() == 0 for p in self.pubs.values())
        ):
            time.sleep(0.05)
        lonely = [t for t, p in self.pubs.items() if p.get_subscription_count() == 0]
        if lonely:
            _log(f"no subscriber after {wait_s:g} s on {', '.join(lonely)}; playing anyway")

    def play_pass(self) -> None:
        """The bag once, at its recorded rate scaled by --rate, /clock before each message."""
        from rosgraph_msgs.msg import Clock

        from ..conversions import ns_to_stamp

        ctx, rate, clock_pub = self.ctx, self.args.rate, self.clock_pub
        w0 = time.monotonic()
        t0 = None
        for conn, stamp, raw in self.reader.messages(connections=self.conns):
            if t0 is None:
                t0 = stamp
            target = w0 + (stamp - t0) / 1e9 / rate
            while ctx.ok() and time.monotonic() < target:
                if self.period is None:
                    self.sleep_until(target)
                    break
                now = time.monotonic()
                clock_pub.publish(Clock(clock=ns_to_stamp(t0 + int((now - w0) * rate * 1e9))))
                self.sleep_until(min(target, now + self.period))
            if not ctx.ok():
                break
            if clock_pub is not None:
                clock_pub.publish(Clock(clock=ns_to_stamp(stamp)))
            self.pubs[conn.topic].publish(bytes(raw))
            self.sent += 1

    def play(self) -> None:
        """--wait-for-subscribers, --delay, then the passes (--loop) and the closing line."""
        args, ctx = self.args, self.ctx
        if args.wait_for_subscribers > 0:
            self.wait_for_subscribers(args.wait_for_subscribers)
        if args.delay > 0 and not self.sleep_until(time.monotonic() + args.delay):
            return
        passes = 0
        t_start = time.monotonic()
        while ctx.ok():
            passes += 1
            self.play_pass()
            if not args.loop:
                break
        if ctx.ok():
            self.sleep_until(time.monotonic() + 0.3)  # let reliable deliveries finish before tearing down
        if ctx.ok():
            _log(
                f"published {self.sent} messages on {len(self.pubs)} topics in {time.monotonic() - t_start:.1f} s "
                f"({passes} pass(es))"
            )
        else:
            _log(f"stopped by a signal after {self.sent} messages")


def run(args: argparse.Namespace) -> int:
    """Play a bag; returns the exit status (0 also after SIGINT/SIGTERM)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..bag_io import BagError, open_reader

    if not args.rate > 0:
        _log("error: --rate must be > 0")
        return 2
    try:
        reader = open_reader(Path(args.bag))
    except BagError as exc:
        _log(f"error: {exc}")
        return 2
    classes = _classes(reader, args)
    if not classes:
        reader.close()
        if classes is not None:
            _log("error: nothing to play")
        return 2

    rclpy.init(args=None)  # its SIGINT/SIGTERM handlers shut the context down: our stop signal
    node = None
    player = None
    try:
        node = rclpy.create_node("osp_play")
        player = _Player(node, reader, classes, args)
        player.play()
    except (KeyboardInterrupt, ExternalShutdownException):
        _log(f"stopped by a signal after {player.sent if player is not None else 0} messages")
    except Exception:
        # A signal shuts the context down under our feet; the next rcl call raises: that is a
        # requested stop, not a failure.
        if rclpy.ok():
            raise
    finally:
        reader.close()
        if node is not None:
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
    return 0
