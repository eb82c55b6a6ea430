"""The committed fixture bag msg_fixtures/drive_small: what it holds, read by both MCAP
readers (rosbags' AnyReader and mcap-ros2-support), and that its generator reproduces it
message for message."""

from __future__ import annotations

import copy
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from msg_fixtures import DRIVE_SMALL, DRIVE_SMALL_CALIBRATION, ROBOT4_SMALL, ROBOT4_SMALL_CALIBRATION
from msg_fixtures.make_fixtures import DEFAULT_SCALE, MOTION_PERIOD_NS, calibration_path, ego_pose_at, make_fixture
from osp_model.data.scene import make_scene
from osp_model.data.world import camera_time_offsets, frame_timestamp, render_frame
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG, load_rig
from osp_ros.bag_io import GT_MASK_TOPIC, GT_TOPIC, gt_grid, open_reader, topic_counts
from osp_ros.calibration import StaticTransformExtrinsics, YamlExtrinsics
from osp_ros.conversions import cloud_to_points, compressed_to_rgb
from osp_ros.ego_motion import invert

from helpers.bags import assert_same_messages, read_bag

ROBOT4_RIG = Path(__file__).resolve().parents[1] / "config" / "calibration_robot4.yaml"

pytestmark = [pytest.mark.slow]

MCAP = DRIVE_SMALL / "drive_small.mcap"
FRAMES = 18
KEYFRAMES = (0, 6, 12)
SCALE = DEFAULT_SCALE  # the committed drive's image scale of the 1600x900 rig
SIZE = (round(900 * SCALE), round(1600 * SCALE))
# /tf and /odom at 50 Hz on frame 0's clock, from the sample before 20 ms ahead of the first
# image to the one after 60 ms past the last image (stamp("CAM_FRONT_LEFT", 17)).
MOTION = 80


def expected_topics() -> dict[str, tuple[str, int]]:
    out = {
        "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
        "/tf": ("tf2_msgs/msg/TFMessage", MOTION),
        "/odom": ("nav_msgs/msg/Odometry", MOTION),
        GT_TOPIC: ("sensor_msgs/msg/PointCloud2", 3),
        GT_MASK_TOPIC: ("sensor_msgs/msg/PointCloud2", 3),
    }
    for cam in CAMERA_NAMES:
        out[f"/{cam}/image_rect_compressed"] = ("sensor_msgs/msg/CompressedImage", FRAMES)
        out[f"/{cam}/camera_info"] = ("sensor_msgs/msg/CameraInfo", FRAMES)
    return out


def stamp(cam: str, frame: int) -> int:
    return (frame_timestamp(0, frame) + camera_time_offsets()[cam]) * 1000


def motion_span() -> tuple[int, int]:
    t0 = stamp("CAM_FRONT", 0)
    return t0 - 2 * MOTION_PERIOD_NS, t0 + (MOTION - 3) * MOTION_PERIOD_NS


def test_fixture_is_small_and_rosbag2_v9() -> None:
    assert sorted(p.name for p in DRIVE_SMALL.iterdir()) == ["drive_small.mcap", "metadata.yaml"]
    assert MCAP.stat().st_size < 3_000_000
    meta = yaml.safe_load((DRIVE_SMALL / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["drive_small.mcap"]
    first, last = motion_span()
    assert meta["starting_time"]["nanoseconds_since_epoch"] == first  # the motion brackets the images
    assert meta["duration"]["nanoseconds"] == last - first
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert {n: (t["topic_metadata"]["type"], t["message_count"]) for n, t in topics.items()} == expected_topics()
    for name, t in topics.items():
        (qos,) = t["topic_metadata"]["offered_qos_profiles"]
        assert qos["durability"] == ("transient_local" if name == "/tf_static" else "volatile"), name
        assert qos["reliability"] == "reliable"
        assert t["topic_metadata"]["serialization_format"] == "cdr"
        assert t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")


def test_rosbags_reads_the_expected_messages() -> None:
    assert topic_counts(DRIVE_SMALL) == expected_topics()
    assert topic_counts(MCAP) == expected_topics()  # the bare .mcap too
    offsets = camera_time_offsets()
    with open_reader(DRIVE_SMALL) as reader:
        seen: Counter = Counter()
        last = 0
        for conn, t, raw in reader.messages():
            assert t >= last  # bag order is time order
            last = t
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf_static":
                assert t == stamp("CAM_FRONT", 0)
                continue
            if conn.topic == "/tf":
                (msg,) = msg.transforms
            assert t == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec  # log time = header stamp
            if conn.topic in ("/tf", "/odom"):
                seen[conn.topic] += 1
                continue
            cam = conn.topic.split("/")[1]
            if conn.topic.startswith("/ground_truth/"):
                assert msg.header.frame_id == "base_link"
                assert t == stamp("CAM_FRONT", KEYFRAMES[seen[conn.topic]])
            elif conn.topic.endswith("/camera_info"):
                frame = seen[conn.topic]
                assert t == stamp(cam, frame) and msg.header.frame_id == cam
                assert (msg.height, msg.width) == SIZE and msg.distortion_model == "plumb_bob"
                np.testing.assert_array_equal(msg.d, np.zeros(5))
                np.testing.assert_allclose(
                    msg.k.reshape(3, 3), NUSCENES_RIG[cam].scaled(SCALE).intrinsics, rtol=0, atol=1e-12
                )
            else:
                frame = seen[conn.topic]
                assert t == stamp(cam, frame) and msg.header.frame_id == cam and msg.format == "jpeg"
                assert compressed_to_rgb(msg).shape == SIZE + (3,)
            seen[conn.topic] += 1
    assert offsets["CAM_FRONT"] == 0 and max(offsets.values()) < 60_000  # within sync.max_time_diff


def test_mcap_ros2_reads_the_same_bag() -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(MCAP, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == "ros2"
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts == {t: n for t, (_, n) in expected_topics().items()}
        tf_channel = next(c for c in summary.channels.values() if c.topic == "/tf_static")
        assert yaml.safe_load(tf_channel.metadata["offered_qos_profiles"])[0]["durability"] == "transient_local"
        decoded: Counter = Counter()
        for _schema, channel, _message, ros in reader.iter_decoded_messages():
            decoded[channel.topic] += 1
            if channel.topic == "/tf_static":
                assert sorted(t.child_frame_id for t in ros.transforms) == sorted(CAMERA_NAMES)
                assert {t.header.frame_id for t in ros.transforms} == {"base_link"}
            elif channel.topic.endswith("image_rect_compressed"):
                assert ros.format == "jpeg" and bytes(ros.data[:2]) == b"\xff\xd8"
        assert dict(decoded) == counts


def test_tf_and_odom_carry_the_worlds_ego_poses_around_every_image() -> None:
    scene = make_scene(0, FRAMES)
    first, last = motion_span()
    assert first < stamp("CAM_FRONT", 0) and last - stamp("CAM_FRONT_LEFT", FRAMES - 1) >= 60_000_000
    got: dict[str, list] = {"/tf": [], "/odom": []}
    with open_reader(DRIVE_SMALL) as reader:
        conns = [c for c in reader.connections if c.topic in got]
        for conn, t, raw in reader.messages(connections=conns):
            got[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
    stamps = [t for t, _ in got["/tf"]]
    assert stamps == [t for t, _ in got["/odom"]] == list(range(first, last + 1, MOTION_PERIOD_NS))
    for (t, tf), (_, odom) in zip(got["/tf"], got["/odom"], strict=True):
        (tr,) = tf.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
        want = ego_pose_at(scene, 0, t)
        r = tr.transform.rotation
        np.testing.assert_allclose([tr.transform.translation.x, tr.transform.translation.y], want[:2, 3], atol=1e-9)
        np.testing.assert_allclose(2 * np.arctan2(r.z, r.w), np.arctan2(want[1, 0], want[0, 0]), atol=1e-12)
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        assert (p.x, p.y, p.z, q.x, q.y, q.z, q.w) == (
            tr.transform.translation.x,
            tr.transform.translation.y,
            tr.transform.translation.z,
            r.x,
            r.y,
            r.z,
            r.w,
        )
    # The ego drives: its speed (the odometry's twist, in base_link) is the poses' rate.
    (t0, a), (t1, _) = got["/odom"][10], got["/odom"][11]
    step = invert(ego_pose_at(scene, 0, t0)) @ ego_pose_at(scene, 0, t1)
    speed = np.linalg.norm(step[:3, 3]) / ((t1 - t0) / 1e9)
    assert 3.0 < speed < 20.0
    assert abs(a.twist.twist.linear.x - speed) < 0.01 and abs(a.twist.twist.linear.y) < 0.05


def test_calibration_file_and_tf_static_agree_with_the_rig() -> None:
    assert calibration_path(DRIVE_SMALL) == DRIVE_SMALL_CALIBRATION
    yml = YamlExtrinsics(DRIVE_SMALL_CALIBRATION)
    tf = StaticTransformExtrinsics("base_link")
    with open_reader(DRIVE_SMALL) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/tf_static"]
        for _, _, raw in reader.messages(connections=[conn]):
            tf.add(reader.deserialize(raw, conn.msgtype))
    assert yml.base_frame == "base_link" and yml.cameras == CAMERA_NAMES
    for cam in CAMERA_NAMES:
        ref = NUSCENES_RIG[cam]
        np.testing.assert_array_equal(yml.get(cam), ref.cam2ego)
        np.testing.assert_array_equal(tf.get(cam), ref.cam2ego)
        k, size = yml.intrinsics(cam)
        assert size == SIZE
        np.testing.assert_array_equal(k, ref.scaled(SCALE).intrinsics)


def test_ground_truth_clouds_give_back_the_world_arrays() -> None:
    frame = render_frame(make_scene(0, FRAMES), 0, SCALE)  # keyframe 0's Occ3D arrays
    gt = frame.gt
    with open_reader(DRIVE_SMALL) as reader:
        conns = [c for c in reader.connections if c.topic in (GT_TOPIC, GT_MASK_TOPIC)]
        clouds = {}
        for conn, t, raw in reader.messages(connections=conns):
            if t == stamp("CAM_FRONT", 0):
                clouds[conn.topic] = cloud_to_points(reader.deserialize(raw, conn.msgtype))
    occ, mask = clouds[GT_TOPIC], clouds[GT_MASK_TOPIC]
    assert set(occ) == {"xyz", "label"} and set(mask) == {"xyz"}
    assert len(occ["xyz"]) == int((gt.mask_camera & (gt.semantics != 17)).sum()) > 1000
    assert len(mask["xyz"]) == int(gt.mask_camera.sum())
    assert 17 not in occ["label"]
    sem, m = gt_grid(occ["xyz"], occ["label"], mask["xyz"])
    np.testing.assert_array_equal(m, gt.mask_camera)
    np.testing.assert_array_equal(sem[m], gt.semantics[m])
    assert (sem[~m] == 17).all()


@pytest.mark.portability
@pytest.mark.parametrize("which", ["drive_small", "robot4_small"])
def test_regenerating_gives_the_same_messages(tmp_path: Path, which: str) -> None:
    # msg_fixtures/README.md's commands: the defaults, and the four-camera robot's
    drive = which == "drive_small"
    kwargs = {} if drive else {"seconds": 1.0, "scale": 0.5, "rig": load_rig(ROBOT4_RIG)}
    committed, calibration = (
        (DRIVE_SMALL, DRIVE_SMALL_CALIBRATION) if drive else (ROBOT4_SMALL, ROBOT4_SMALL_CALIBRATION)
    )
    out = make_fixture(tmp_path / which, force=False, **kwargs)
    assert (out / "metadata.yaml").read_bytes() == (committed / "metadata.yaml").read_bytes()
    assert calibration_path(out).read_bytes() == calibration.read_bytes()
    # Message by message rather than the MCAP's bytes: images, stamps, frames and every integer
    # exactly, floats to 1e-9 (m, rad, m/s). The generator avoids BLAS (make_fixtures.
    # _relative_motion), so on the Intel and AMD machines the bytes are identical too; but its
    # poses come from libm's and numpy's sin/cos/atan, which a CPU or library of another kind may
    # round in the last bit, and the odometry's twist (a difference over 1 ms) amplifies that to
    # ~1e-11 m/s. A tolerance that is 1e5 times that still catches any real change.
    new, old = read_bag(out), read_bag(committed)
    assert [(topic, t) for topic, t, _ in new] == [(topic, t) for topic, t, _ in old]
    for (topic, t, a), (_, _, b) in zip(new, old, strict=True):
        assert_same_messages(a, b, atol=1e-9, where=f"{topic} @ {t}")
    with pytest.raises(FileExistsError):
        make_fixture(out)


def test_message_comparison_catches_a_change() -> None:
    (_, _, odom), (_, _, image) = (
        read_bag(DRIVE_SMALL, {"/odom"})[0],
        read_bag(DRIVE_SMALL, {"/CAM_BACK/image_rect_compressed"})[0],
    )
    moved = copy.deepcopy(odom)
    moved.twist.twist.linear.y += 1e-7
    with pytest.raises(AssertionError, match="twist.linear.y"):
        assert_same_messages(moved, odom, atol=1e-9)
    assert_same_messages(copy.deepcopy(odom), odom, atol=1e-9)
    flipped = copy.deepcopy(image)
    flipped.data[500] ^= 1
    with pytest.raises(AssertionError, match="data"):
        assert_same_messages(flipped, image, atol=1e-9)


def test_osp_fixtures_command(tmp_path: Path, capsys) -> None:
    from osp_ros.cli import main

    out = tmp_path / "tiny"
    argv = ["fixtures", "--out", str(out), "--seconds", "0.25", "--scale", "0.05", "--seed", "3", "--quiet"]
    assert main(argv) == 0
    counts = topic_counts(out)
    assert counts["/CAM_BACK/image_rect_compressed"] == ("sensor_msgs/msg/CompressedImage", 3)
    assert counts[GT_TOPIC][1] == 1 and counts[GT_MASK_TOPIC][1] == 1
    assert calibration_path(out).is_file()
    assert main(argv) == 2  # never overwrites without --force
    assert "exists" in capsys.readouterr().err
    assert main(argv + ["--force"]) == 0
