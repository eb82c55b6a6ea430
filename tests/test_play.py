"""`osp play` against real subscribers: the fixture's messages on their topics with /clock
(looping jumps the clock back) and its /tf_static latched, and the real occupancy node run on
the played bag (its inputs remapped by the `nuscenes` preset, its extrinsics from the played
/tf_static, its ego motion from the played /tf) with use_sim_time giving the same clouds as
`osp replay` for the stamps it published.

Every process gets its own ROS_DOMAIN_ID and localhost-only discovery.
"""

from __future__ import annotations

import io
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout
from functools import partial
from pathlib import Path
from types import SimpleNamespace

import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import QosDurability
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CompressedImage, PointCloud2
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage

from msg_fixtures import DRIVE_SMALL
from osp_model.rig import CAMERA_NAMES
from osp_ros.bag_io import BagWriter, latched_qos, open_reader, reliable_qos
from osp_ros.cli import main as osp_main
from osp_ros.conversions import stamp_to_ns
from osp_ros.tools.play import _qos_of, message_class
from osp_ros.topics import preset_remaps, remap_args

from helpers.bags import clouds_by_stamp, make_checkpoint, read_bag, write_params
from helpers.procs import random_domain, ros_env, stop
from helpers.rig import CAMERA_TOPICS
from helpers.ros_node import RELIABLE, Listener, more_than
from helpers.timing import read_text, scaled, wait_until

pytestmark = [pytest.mark.ros]

REPO = Path(__file__).resolve().parents[1]


def _env(domain: int) -> dict:
    return ros_env(domain)


def _domain() -> int:
    return random_domain(101, 170)


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> int | None:
    return stop(proc, timeout)


def test_message_types_and_latched_qos() -> None:
    assert message_class("sensor_msgs/msg/CompressedImage") is CompressedImage
    assert message_class("tf2_msgs/msg/TFMessage") is TFMessage  # built into the venv (scripts/venv_interfaces)
    assert message_class("osp_missing_msgs/msg/Nothing") is None  # play skips such a topic
    assert message_class("nonsense") is None
    with open_reader(DRIVE_SMALL) as reader:
        by_topic = {c.topic: c for c in reader.connections}
        assert [p.durability for p in by_topic["/tf_static"].ext.offered_qos_profiles] == [
            QosDurability.TRANSIENT_LOCAL
        ]
        assert _qos_of(by_topic["/tf_static"]).durability == DurabilityPolicy.TRANSIENT_LOCAL
        cam = _qos_of(by_topic["/CAM_FRONT/image_rect_compressed"])
        assert cam.durability == DurabilityPolicy.VOLATILE and cam.reliability == ReliabilityPolicy.RELIABLE


def test_play_publishes_the_bag_with_clock_and_loops(tmp_path: Path) -> None:
    domain = _domain()
    topic = "/CAM_FRONT/image_rect_compressed"
    bag = {
        msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec: bytes(msg.data)
        for _, _, msg in read_bag(DRIVE_SMALL, {topic})
    }
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    listener = Listener(
        domain, {topic: (CompressedImage, RELIABLE), "/clock": (Clock, RELIABLE), "/tf_static": (TFMessage, latched)}
    )
    log = tmp_path / "play.log"
    try:
        with open(log, "wb") as f:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "osp_ros.cli",
                    "play",
                    str(DRIVE_SMALL),
                    "--rate",
                    "2",
                    "--loop",
                    "--topics",
                    topic,
                    "/tf_static",
                    "--wait-for-subscribers",
                    str(scaled(20)),
                    "--delay",
                    "0.5",
                ],
                cwd=REPO,
                env=_env(domain),
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        try:
            ok = listener.wait(lambda: len(listener.got[topic]) >= 30, timeout=120)
            assert ok, f"{len(listener.got[topic])} images\n{log.read_text()[-3000:]}"
        finally:
            rc = _stop(proc)
    finally:
        listener.close()
    text = log.read_text()
    assert rc == 0, text[-3000:]
    assert "skipping" not in text
    assert listener.got["/tf_static"], "no /tf_static"  # once per pass of the bag
    tf = listener.got["/tf_static"][0][1]
    assert [t.child_frame_id for t in tf.transforms] == list(CAMERA_NAMES)
    assert {t.header.frame_id for t in tf.transforms} == {"base_link"}
    images = listener.got[topic]
    stamps = [stamp_to_ns(m.header.stamp) for _, m in images]
    assert set(stamps) <= set(bag)
    for s, (_, m) in zip(stamps, images, strict=False):
        assert bytes(m.data) == bag[s]  # the recorded bytes, exactly
    assert stamps[:18] == sorted(bag)  # the first pass complete and in order
    assert any(b < a for a, b in zip(stamps, stamps[1:], strict=False))  # the loop started over
    wall = images[17][0] - images[0][0]
    assert 0.3 < wall / ((max(bag) - min(bag)) / 1e9 / 2)  # paced, not dumped (rate 2)
    clock = [stamp_to_ns(m.clock) for _, m in listener.got["/clock"]]
    assert min(clock) >= min(bag) and max(clock) <= max(bag)
    assert sum(b < a for a, b in zip(clock, clock[1:], strict=False)) >= 1  # the clock jumps back at a loop


def test_latched_topics_reach_late_subscribers(tmp_path: Path) -> None:
    # A latched std_msgs/String published before anyone listens: late subscribers still get it.
    bag = tmp_path / "latched"
    t0 = 1_533_000_000_000_000_000
    with BagWriter(bag) as w:
        w.add_topic("/latched", "std_msgs/msg/String", latched_qos())
        w.add_topic("/tick", "std_msgs/msg/String", reliable_qos())
        w.write_msg("/latched", t0, SimpleNamespace(data="static"))
        for i in range(9):
            w.write_msg("/tick", t0 + i * 500_000_000, SimpleNamespace(data=str(i)))
    domain = _domain()
    log = tmp_path / "play.log"
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "osp_ros.cli", "play", str(bag)],
            cwd=REPO,
            env=_env(domain),
            stdout=f,
            stderr=subprocess.STDOUT,
        )
    listener = None
    try:
        time.sleep(2.5)  # the latched message went out before anyone listened
        assert proc.poll() is None, log.read_text()
        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        listener = Listener(domain, {"/latched": (String, latched), "/tick": (String, RELIABLE)})
        assert listener.wait(lambda: listener.got["/latched"] and listener.got["/tick"], timeout=30), log.read_text()
        assert [m.data for _, m in listener.got["/latched"]] == ["static"]
        assert proc.wait(timeout=scaled(60)) == 0, log.read_text()
    finally:
        if listener is not None:
            listener.close()
        _stop(proc)
    assert "published 10 messages on 2 topics" in log.read_text()


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("play")
    ckpt = tmp / "tiny_random.pt"
    make_checkpoint(ckpt)
    # extrinsics_source auto: the bag's /tf_static; ego_motion auto: its /tf. At --rate 0.25 the
    # /tf sample after a set's last image comes up to 80 ms (wall) later: wait for it, as replay
    # has it (a set is never held longer than ego_motion.wait).
    params = write_params(tmp / "osp.params.yaml", ckpt, ego_motion={"wait": 2.0})
    return tmp, ckpt, params


def test_the_node_on_the_played_bag_equals_replay(setup) -> None:
    tmp, _, params = setup
    out = tmp / "replayed"
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()):
        assert osp_main(["replay", str(DRIVE_SMALL), str(out), "--params", str(params), "--no-progress"]) == 0
    replayed = clouds_by_stamp(out)
    assert len(replayed) == 18

    domain = _domain()
    env = _env(domain)
    procs = []
    listener = Listener(domain, {"/occupancy_node/occupancy": (PointCloud2, RELIABLE)})
    node_log, play_log = tmp / "node.log", tmp / "play.log"
    got = listener.got["/occupancy_node/occupancy"]

    def logs() -> str:
        return f"\n--- node ---\n{read_text(node_log)[-3000:]}\n--- play ---\n{read_text(play_log)[-2000:]}"

    try:
        with open(node_log, "wb") as f:
            node = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "osp_ros.occupancy_node",
                    "--ros-args",
                    "--params-file",
                    str(params),
                    "-p",
                    "use_sim_time:=true",
                    *remap_args(preset_remaps("nuscenes", CAMERA_NAMES)),
                ],
                cwd=REPO,
                env=env,
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        procs.append(node)
        wait_until(lambda: "ready:" in read_text(node_log) or node.poll() is not None, timeout=120, what="node ready")
        assert node.poll() is None, logs()
        with open(play_log, "wb") as f:
            play = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "osp_ros.cli",
                    "play",
                    str(DRIVE_SMALL),
                    "--rate",
                    "0.25",
                    "--topics",
                    *CAMERA_TOPICS,
                    "/tf_static",
                    "/tf",  # the ego's motion: each camera moved to its set's anchor stamp, as in replay
                    "--wait-for-subscribers",
                    str(scaled(30)),
                    "--delay",
                    "0.5",
                ],
                cwd=REPO,
                env=env,
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        procs.append(play)
        assert play.wait(timeout=scaled(180)) == 0, logs()
        # The node finishes the set in hand; stop waiting once nothing new comes for a while.
        while len(got) < 18 and listener.wait(partial(more_than, got, len(got)), timeout=8.0):
            pass
    finally:
        for p in reversed(procs):
            _stop(p)
        listener.close()
    assert got, "the node published no cloud" + logs()
    assert "ego-motion compensation from tf odom -> base_link" in read_text(node_log), logs()
    for _, cloud in got:
        stamp = stamp_to_ns(cloud.header.stamp)
        assert stamp in replayed, f"cloud stamp {stamp} is not an anchor stamp of the bag"  # bag time
        ref = replayed[stamp]
        assert cloud.header.frame_id == ref.header.frame_id == "base_link"
        assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
            (f.name, f.offset, f.datatype) for f in ref.fields
        ]
        assert cloud.width == ref.width and bytes(cloud.data) == bytes(ref.data)
