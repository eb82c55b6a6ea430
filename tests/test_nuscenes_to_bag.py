"""`osp nuscenes-to-bag` on a tiny data set in the nuScenes table layout written here: two
scenes, six cameras with the real rig calibration, keyframes and sweeps, a lidar that
must be left out (but whose ego poses count), an ego driving and turning, and Occ3D labels
for some samples."""

from __future__ import annotations

import hashlib
import io
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from osp_model.data.world import camera_time_offsets
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.calibration import StaticTransformExtrinsics, YamlExtrinsics
from osp_ros.cli import main as osp_main
from osp_ros.conversions import cloud_to_points
from osp_ros.tools.bag_io import GT_MASK_TOPIC, GT_TOPIC, gt_grid, open_reader, topic_counts

SCENE = "scene-0061"
T0 = 1_532_402_927_647_951  # microseconds, like scene-0061's first sample
SAMPLE_PERIOD = 500_000
SWEEP_PERIOD = 83_333


def ego_pose(t_us: int) -> tuple[list[float], list[float]]:
    """(translation, rotation wxyz) of the fake ego at a time: 10 m/s along x, turning 0.2 rad/s."""
    dt = (t_us - T0) / 1e6
    yaw = 0.2 * dt
    return [400.0 + 10.0 * dt, 1100.0 + dt * dt, 0.0], [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _jpeg(seed: int) -> bytes:
    img = np.full((900, 1600, 3), (40 + seed * 7) % 256, np.uint8)
    img[100 + seed % 50 : 400, 200 : 600 + seed] = (200, seed % 256, 90)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=75)
    return buf.getvalue()


def write_dataset(root: Path, with_occ: bool = True) -> dict:
    """The tiny data set; returns what the checks need."""
    tables: dict[str, list] = {
        n: [] for n in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")
    }
    tables["log"].append(
        {
            "token": _token("log"),
            "logfile": "n015-2018-07-24-11-22-45+0800",
            "vehicle": "n015",
            "date_captured": "2018-07-24",
            "location": "singapore-onenorth",
        }
    )
    sensors = {c: _token("sensor", c) for c in (*CAMERA_NAMES, "LIDAR_TOP")}
    for name, tok in sensors.items():
        tables["sensor"].append(
            {"token": tok, "channel": name, "modality": "lidar" if name == "LIDAR_TOP" else "camera"}
        )
        rig = NUSCENES_RIG.get(name)
        tables["calibrated_sensor"].append(
            {
                "token": _token("cs", name),
                "sensor_token": tok,
                "translation": rig.translation.tolist() if rig else [0.94, 0.0, 1.84],
                "rotation": rig.rotation.tolist() if rig else [0.7071, 0.0, 0.0, 0.7071],
                "camera_intrinsic": rig.intrinsics.tolist() if rig else [],
            }
        )
    offsets = camera_time_offsets()
    files: dict[str, bytes] = {}
    info = {"images": {c: [] for c in CAMERA_NAMES}, "samples": [], "gt": {}}
    for scene, n_samples, t0 in ((SCENE, 3, T0), ("scene-0103", 1, T0 + 3_600_000_000)):
        s_tokens = [_token(scene, "sample", i) for i in range(n_samples)]
        tables["scene"].append(
            {
                "token": _token(scene),
                "log_token": _token("log"),
                "nbr_samples": n_samples,
                "name": scene,
                "description": "test",
                "first_sample_token": s_tokens[0],
                "last_sample_token": s_tokens[-1],
            }
        )
        for i, tok in enumerate(s_tokens):
            ts = t0 + i * SAMPLE_PERIOD
            tables["sample"].append(
                {
                    "token": tok,
                    "timestamp": ts,
                    "scene_token": _token(scene),
                    "prev": s_tokens[i - 1] if i else "",
                    "next": s_tokens[i + 1] if i + 1 < n_samples else "",
                }
            )
            if scene == SCENE:
                info["samples"].append((tok, ts))
            # keyframe + (between keyframes) one sweep per camera; the lidar keyframe has no file
            shots = [(ts, True)] + ([(ts + SWEEP_PERIOD, False)] if i + 1 < n_samples else [])
            for cam in (*CAMERA_NAMES, "LIDAR_TOP"):
                for t, key in shots:
                    t_cam = t + offsets.get(cam, 0)
                    folder = "samples" if key else "sweeps"
                    fmt = "pcd" if cam == "LIDAR_TOP" else "jpg"
                    fname = f"{folder}/{cam}/{scene}__{cam}__{t_cam}.{fmt}"
                    sd_tok = _token("sd", scene, cam, t_cam)
                    translation, rotation = ego_pose(t_cam)
                    tables["ego_pose"].append(
                        {"token": sd_tok, "timestamp": t_cam, "translation": translation, "rotation": rotation}
                    )
                    tables["sample_data"].append(
                        {
                            "token": sd_tok,
                            "sample_token": tok,
                            "ego_pose_token": sd_tok,
                            "calibrated_sensor_token": _token("cs", cam),
                            "timestamp": t_cam,
                            "fileformat": fmt,
                            "is_key_frame": key,
                            "height": 0 if cam == "LIDAR_TOP" else 900,
                            "width": 0 if cam == "LIDAR_TOP" else 1600,
                            "filename": fname,
                            "prev": "",
                            "next": "",
                        }
                    )
                    if cam != "LIDAR_TOP":
                        files[fname] = _jpeg(len(files))
                        if scene == SCENE:
                            info["images"][cam].append((t_cam * 1000, fname, key))
    ver = root / "v1.0-mini"
    ver.mkdir(parents=True)
    for name, rows in tables.items():
        (ver / f"{name}.json").write_text(json.dumps(rows))
    for fname, data in files.items():
        (root / fname).parent.mkdir(parents=True, exist_ok=True)
        (root / fname).write_bytes(data)
    info["files"] = files
    if with_occ:
        rng = np.random.default_rng(0)
        for tok, _ in info["samples"][:2]:  # the last sample has no labels: it gets no GT
            sem = rng.integers(0, 18, (200, 200, 16)).astype(np.uint8)
            mask = rng.random((200, 200, 16)) < 0.3
            d = root / "gts" / SCENE / tok
            d.mkdir(parents=True)
            np.savez_compressed(
                d / "labels.npz", semantics=sem, mask_camera=mask.astype(np.uint8), mask_lidar=mask.astype(np.uint8)
            )
            info["gt"][tok] = (sem, mask)
    return info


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


def test_replay_runs_on_the_converted_scene(converted, capsys) -> None:
    from test_replay import make_checkpoint, write_params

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
