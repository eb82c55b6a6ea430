"""`osp nuscenes-to-bag` on the tiny nuScenes-layout data set of helpers/nuscenes.py: two
scenes, six cameras with the real rig calibration, keyframes and sweeps, a lidar that
must be left out (but whose ego poses count), an ego driving and turning, and Occ3D labels
for some samples."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.bag_io import GT_MASK_TOPIC, GT_TOPIC, gt_grid, open_reader, topic_counts
from osp_ros.calibration import StaticTransformExtrinsics, YamlExtrinsics
from osp_ros.cli import main as osp_main
from osp_ros.conversions import cloud_to_points

from helpers.nuscenes import SCENE, ego_pose, write_dataset


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    info = write_dataset(root / "data")
    out = root / "bags" / SCENE
    rc = osp_main(
        [
            "nuscenes-to-bag",
            "--dataroot",
            str(root / "data"),
            "--scene",
            SCENE,
            "--out",
            str(out),
            "--occ3d-gts",
            str(root / "data" / "gts"),
        ]
    )
    return root, info, out, rc


def test_topics_and_counts(converted) -> None:
    _, _, out, rc = converted
    assert rc == 0
    want = {
        "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
        GT_TOPIC: ("sensor_msgs/msg/PointCloud2", 2),
        GT_MASK_TOPIC: ("sensor_msgs/msg/PointCloud2", 2),
    }
    for cam in CAMERA_NAMES:  # 3 keyframes + 2 sweeps of scene-0061 only; no lidar
        want[f"/{cam}/image_rect_compressed"] = ("sensor_msgs/msg/CompressedImage", 5)
        want[f"/{cam}/camera_info"] = ("sensor_msgs/msg/CameraInfo", 5)
    # One ego pose per timestamp of the scene's sample_data: 5 x 6 cameras; the lidar fires
    # with CAM_FRONT here, its pose is one of theirs.
    want["/tf"] = ("tf2_msgs/msg/TFMessage", 30)
    want["/odom"] = ("nav_msgs/msg/Odometry", 30)
    assert topic_counts(out) == want
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out / f"{SCENE}.mcap", "rb") as f:
        counts = Counter(
            ch.topic for _, ch, _, _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
        )
    assert dict(counts) == {t: n for t, (_, n) in want.items()}


def test_jpeg_bytes_stamps_and_camera_info(converted) -> None:
    root, info, out, _ = converted
    seen: Counter = Counter()
    with open_reader(out) as reader:
        last = 0
        for conn, t, raw in reader.messages():
            assert t >= last
            last = t
            msg = reader.deserialize(raw, conn.msgtype)
            cam = conn.topic.split("/")[1]
            if cam not in CAMERA_NAMES or conn.topic.split("/")[2] not in ("image_rect_compressed", "camera_info"):
                continue
            stamp, fname, _ = info["images"][cam][seen[conn.topic]]
            seen[conn.topic] += 1
            assert t == stamp == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert msg.header.frame_id == cam
            if conn.topic.endswith("image_rect_compressed"):
                assert msg.format == "jpeg"
                assert msg.data.tobytes() == (root / "data" / fname).read_bytes()  # unchanged
            else:
                assert (msg.height, msg.width) == (900, 1600) and msg.distortion_model == "plumb_bob"
                np.testing.assert_array_equal(msg.k.reshape(3, 3), NUSCENES_RIG[cam].intrinsics)
                np.testing.assert_array_equal(msg.d, np.zeros(5))
    assert set(seen.values()) == {5}


def test_calibration_in_tf_static_and_yaml(converted) -> None:
    _, _, out, _ = converted
    tf = StaticTransformExtrinsics("base_link")
    with open_reader(out) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/tf_static"]
        (raw,) = [r for _, _, r in reader.messages(connections=[conn])]
        msg = reader.deserialize(raw, conn.msgtype)
    tf.add(msg)
    by_child = {t.child_frame_id: t for t in msg.transforms}
    yml = YamlExtrinsics(out.with_name(out.name + ".calibration.yaml"))
    for cam in CAMERA_NAMES:
        rig = NUSCENES_RIG[cam]
        q = by_child[cam].transform.rotation
        assert [q.w, q.x, q.y, q.z] == rig.rotation.tolist()
        tr = by_child[cam].transform.translation
        assert [tr.x, tr.y, tr.z] == rig.translation.tolist()
        # exact: both are geometry.rigid_transform of the same quaternion and translation
        np.testing.assert_array_equal(tf.get(cam), rig.cam2ego)
        np.testing.assert_array_equal(yml.get(cam), rig.cam2ego)
        k, size = yml.intrinsics(cam)
        np.testing.assert_array_equal(k, rig.intrinsics)
        assert size == (900, 1600)


def test_ego_poses_become_tf_and_odometry_at_each_image_stamp(converted) -> None:
    from osp_model.geometry import rigid_transform
    from osp_ros.ego_motion import EgoMotion, OdometryMotion, TfMotion
    from osp_ros.transforms import TransformBuffer

    _, info, out, _ = converted
    em = EgoMotion("auto", TfMotion(TransformBuffer(), "odom", "base_link"), OdometryMotion("/odom", "base_link"))
    with open_reader(out) as reader:
        conns = [c for c in reader.connections if c.topic in ("/tf", "/odom")]
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf":
                (tr,) = msg.transforms
                assert (tr.header.frame_id, tr.child_frame_id) == ("odom", "base_link")
                translation, rotation = ego_pose(t // 1000)
                q = tr.transform.rotation
                assert [tr.transform.translation.x, tr.transform.translation.y] == translation[:2]
                np.testing.assert_allclose([q.w, q.z], [rotation[0], rotation[3]], rtol=0, atol=1e-15)
                em.add_tf(msg)
            else:
                assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
                em.add_odometry(msg)
    # Every image has a pose at its own stamp: a set's motion is the ego poses' own, exactly.
    anchor, _, _ = info["images"]["CAM_FRONT"][0]
    left, _, _ = info["images"]["CAM_FRONT_LEFT"][0]
    comp = em.compensation(anchor, {"CAM_FRONT": anchor, "CAM_FRONT_LEFT": left})
    assert comp.source == "tf"
    (ta, ra), (tl, rl) = ego_pose(anchor // 1000), ego_pose(left // 1000)
    want = np.linalg.inv(rigid_transform(ra, ta)) @ rigid_transform(rl, tl)
    np.testing.assert_allclose(comp.motions["CAM_FRONT_LEFT"], want, atol=1e-9)
    assert np.linalg.norm(want[:3, 3]) > 0.4  # 42 ms at 10 m/s


def test_occ3d_labels_become_the_ground_truth_clouds(converted) -> None:
    _, info, out, _ = converted
    front_key = {s // 1000: s for s, _, key in info["images"]["CAM_FRONT"] if key}  # sample time (us) -> stamp
    clouds: dict[int, dict] = {}
    with open_reader(out) as reader:
        conns = [c for c in reader.connections if c.topic in (GT_TOPIC, GT_MASK_TOPIC)]
        for conn, t, raw in reader.messages(connections=conns):
            clouds.setdefault(t, {})[conn.topic] = cloud_to_points(reader.deserialize(raw, conn.msgtype))
    samples = info["samples"][:2]
    assert sorted(clouds) == [front_key[ts] for _, ts in samples]  # the sample's CAM_FRONT stamp
    for tok, ts in samples:
        sem, mask = info["gt"][tok]
        c = clouds[front_key[ts]]
        got_sem, got_mask = gt_grid(c[GT_TOPIC]["xyz"], c[GT_TOPIC]["label"], c[GT_MASK_TOPIC]["xyz"])
        np.testing.assert_array_equal(got_mask, mask)
        np.testing.assert_array_equal(got_sem[mask], sem[mask])


def test_keyframes_only_and_errors(tmp_path: Path, capsys) -> None:
    write_dataset(tmp_path / "data", with_occ=False)
    out = tmp_path / "key"
    assert (
        osp_main(
            [
                "nuscenes-to-bag",
                "--dataroot",
                str(tmp_path / "data"),
                "--scene",
                SCENE,
                "--out",
                str(out),
                "--keyframes-only",
            ]
        )
        == 0
    )
    counts = topic_counts(out)
    assert counts["/CAM_BACK/image_rect_compressed"][1] == 3 and GT_TOPIC not in counts
    assert (
        osp_main(
            [
                "nuscenes-to-bag",
                "--dataroot",
                str(tmp_path / "data"),
                "--scene",
                "scene-9999",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 2
    )
    assert "no scene 'scene-9999'; the data set has scene-0061, scene-0103" in capsys.readouterr().err
    assert osp_main(["nuscenes-to-bag", "--dataroot", str(tmp_path / "data"), "--scene", SCENE, "--out", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err
    next((tmp_path / "data" / "sweeps" / "CAM_BACK").iterdir()).unlink()
    assert (
        osp_main(
            ["nuscenes-to-bag", "--dataroot", str(tmp_path / "data"), "--scene", SCENE, "--out", str(tmp_path / "y")]
        )
        == 2
    )
    assert "missing image" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_replay_runs_on_the_converted_scene(converted, capsys) -> None:
    from helpers.bags import make_checkpoint, write_params

    root, info, out, _ = converted
    ckpt = root / "tiny.pt"
    make_checkpoint(ckpt)
    params = write_params(root / "p.yaml", ckpt)
    rc = osp_main(
        ["replay", str(out), str(root / "occ"), "--params", str(params), "--max-sets", "2", "--eval", "--no-progress"]
    )
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "calibration /tf_static of the bag" in cap.err  # extrinsics_source auto: the bag's TF wins
    assert ", 2 published," in cap.out and "eval: mIoU" in cap.out and "over 1 frame(s)" in cap.out
    assert "ego motion: 2 set(s) from tf odom -> base_link" in cap.out
    assert topic_counts(root / "occ")["/occupancy_node/occupancy"] == ("sensor_msgs/msg/PointCloud2", 2)
