"""Real camera input end to end: nuScenes-sized 1600x900 JPEGs and a calibrated_sensor rig.

A bag of exactly that form (the synthetic world rendered at scale 1.0: six 1600x900 JPEG
streams, CameraInfo at 1600x900, the calibration file in nuScenes calibrated_sensor style
beside it) goes through `osp replay` with models whose input is much smaller (tiny,
288x160 stretched; and 256x160 with the official fit-and-pad resize), so the intrinsics
are scaled on the way in. The cloud must land where the cameras look: the published points
are exactly those that some camera sees, by a pinhole projection written here from the
CameraInfo K (1600x900) and the calibration file, and the road ahead projects inside
CAM_FRONT's 1600x900 image. With `publish_free` every observed point is published, so this
holds whatever the (random) weights predict.
"""

from __future__ import annotations

import io
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from sensor_msgs.msg import PointCloud2

from msg_fixtures.make_fixtures import calibration_path, make_fixture
from osp_model.checkpoint import save_checkpoint
from osp_model.classes import CLASS_INDEX
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.rig import CAMERA_NAMES
from osp_ros.bag_io import GT_TOPIC, open_reader
from osp_ros.cli import main as osp_main
from osp_ros.conversions import cloud_to_points, compressed_to_rgb, stamp_to_ns
from osp_ros.tools.replay import DEFAULT_TOPIC
from osp_ros.topics import preset_remaps, remap_args

from helpers.procs import REPO, random_domain, ros_env, stop
from helpers.rig import CAMERA_TOPICS
from helpers.ros_node import RELIABLE, Listener, more_than
from helpers.timing import read_text, scaled, wait_until

pytestmark = [pytest.mark.slow]

W, H = 1600, 900
ROAD = CLASS_INDEX["driveable_surface"]


def _read(bag: Path) -> dict:
    """Camera infos, one decoded image per camera and the first keyframe's ground truth."""
    infos, images, gt = {}, {}, None
    with open_reader(bag) as reader:
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            cam = conn.topic.split("/")[1]
            if conn.topic.endswith("/camera_info"):
                infos.setdefault(cam, msg)
            elif conn.topic.endswith("/image_rect_compressed") and cam not in images:
                images[cam] = (msg.format, compressed_to_rgb(msg))
            elif conn.topic == GT_TOPIC and gt is None:
                gt = cloud_to_points(msg)
    return {"infos": infos, "images": images, "gt": gt}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rig1600")
    bag = make_fixture(tmp / "full_rig", seconds=2 / 12, scale=1.0)
    r = _read(bag)
    r["replayed"] = {}  # replay() results per config, shared by the tests of the module
    return tmp, bag, r


def quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pixels(points: np.ndarray, info, calib: dict) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) at full resolution and depth of ego points in one camera, pinhole, float64."""
    r, t = quat_to_matrix(calib["rotation"]), np.asarray(calib["translation"], np.float64)
    cam = (points.astype(np.float64) - t) @ r  # ego -> camera: R^T (p - t)
    k = np.asarray(info.k, np.float64).reshape(3, 3)
    z = cam[:, 2]
    uv = (cam @ k.T)[:, :2] / np.where(z > 1e-6, z, np.nan)[:, None]
    return uv, z


def pois_of(gt: dict) -> np.ndarray:
    """The ground truth's road ahead (2..40 m) and behind; the road surface just in front of
    the bumper (too close and low for any camera: the ground truth's camera mask leaves it
    out, so it is laid out here at the road's height); points above the ego no camera sees."""
    xyz, lab = gt["xyz"], gt["label"]
    road = xyz[lab == ROAD]
    ahead = road[(road[:, 0] > 2) & (road[:, 0] < 40) & (np.abs(road[:, 1]) < 0.45 * road[:, 0])]
    behind = road[(road[:, 0] < -4) & (np.abs(road[:, 1]) < 3)]
    z_road = float(np.median(road[:, 2]))
    xs, ys = np.arange(2.2, 5.0, 0.4), np.arange(-0.8, 0.81, 0.4)
    bumper = np.stack(np.meshgrid(xs, ys, [z_road], indexing="ij"), -1).reshape(-1, 3)
    g = np.linspace(-0.8, 0.8, 5)
    above = np.stack(np.meshgrid(g + 0.5, g, [4.8, 5.2], indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([ahead[::2], behind[::4], bumper, above]).astype(np.float32)


def test_the_bag_has_the_form_of_real_nuscenes_keyframes(rig) -> None:
    _, bag, r = rig
    assert sorted(r["infos"]) == sorted(CAMERA_NAMES) == sorted(r["images"])
    for cam in CAMERA_NAMES:
        info = r["infos"][cam]
        assert (info.width, info.height) == (W, H)
        fmt, rgb = r["images"][cam]
        assert "jpeg" in fmt and rgb.shape == (H, W, 3)
    calib = yaml.safe_load(calibration_path(bag).read_text())
    front = calib["cameras"]["CAM_FRONT"]
    assert set(front) >= {"translation", "rotation", "camera_intrinsic"}  # calibrated_sensor's fields
    # The calibration's intrinsics are the CameraInfo's, at 1600x900 (nuScenes CAM_FRONT: fx ~ 1266).
    np.testing.assert_allclose(np.asarray(front["camera_intrinsic"]).reshape(-1), r["infos"]["CAM_FRONT"].k, rtol=1e-9)
    assert 1200 < r["infos"]["CAM_FRONT"].k[0] < 1300


CONFIGS = {
    "tiny_stretch": lambda: get_preset("tiny"),  # 288x160: x by 0.18, y by 0.178
    # The official resize at a small size: one factor 0.16 (1600x900 -> 256x144), then
    # 16 rows of padding that no camera sees.
    "fit_pad": lambda: get_preset("tiny").replace(name="tiny_fit_pad", resize="fit_pad", image_size=(160, 256)),
}


def replay(tmp: Path, bag: Path, r: dict, which: str) -> tuple[Path, np.ndarray, dict[int, object]]:
    """A random checkpoint of config `which`, its params file (PoIs, publish_free, reliable
    image QoS for the node test) and `osp replay` of the bag: (params, PoIs, clouds by stamp).
    Run once per config and module."""
    if which in r["replayed"]:
        return r["replayed"][which]
    cfg = CONFIGS[which]()
    assert tuple(cfg.image_size) != (H, W)
    torch.manual_seed(0)
    ckpt = tmp / f"{which}.pt"
    save_checkpoint(ckpt, OSP(cfg).eval(), cfg, {"note": "random weights for tests"})
    pois = pois_of(r["gt"])
    params = {
        "model": {"checkpoint": str(ckpt), "threads": 1},
        "pois": {"mode": "points", "points": pois.reshape(-1).astype(float).tolist(), "max_points": 100000},
        "publish_free": True,  # every observed point is published, whatever the random model says
        "sync": {"min_cameras": 6},
        "qos": {"reliability": "reliable"},
        "calibration_file": str(calibration_path(bag)),
        # Live, the node waits for the /tf sample after each image (played at 0.1x, 200 ms of
        # wall time apart) and interpolates as replay, which has them all, does.
        "ego_motion": {"wait": 5.0},
    }
    pfile = tmp / f"{which}.params.yaml"
    pfile.write_text(yaml.safe_dump({"occupancy_node": {"ros__parameters": params}}))
    out = tmp / f"{which}_out"
    so, se = io.StringIO(), io.StringIO()
    with redirect_stdout(so), redirect_stderr(se):
        rc = osp_main(["replay", str(bag), str(out), "--params", str(pfile), "--no-progress"])
    assert rc == 0, se.getvalue()[-2000:]
    assert "sets: 2 seen, 2 published, 0 dropped" in so.getvalue(), so.getvalue()
    clouds = {}
    with open_reader(out) as reader:
        for c, t, raw in reader.messages():
            if c.topic == DEFAULT_TOPIC:
                clouds[t] = reader.deserialize(raw, c.msgtype)
    assert len(clouds) == 2
    r["replayed"][which] = (pfile, pois, clouds)
    return pfile, pois, clouds


@pytest.mark.parametrize("which", sorted(CONFIGS))
def test_replay_puts_the_cloud_where_the_cameras_look(rig, which) -> None:
    tmp, bag, r = rig
    _, pois, clouds = replay(tmp, bag, r, which)
    published = cloud_to_points(clouds[min(clouds)])["xyz"]

    # Which PoIs some camera sees, from the 1600x900 CameraInfo and the calibration file alone.
    calib = yaml.safe_load(calibration_path(bag).read_text())["cameras"]
    seen = np.zeros(len(pois), bool)
    border = np.zeros(len(pois), bool)  # within half a pixel of an image edge: either answer is fair
    in_front = np.zeros(len(pois), bool)
    for cam in CAMERA_NAMES:
        uv, z = pixels(pois, r["infos"][cam], calib[cam])
        with np.errstate(invalid="ignore"):
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            near = (z > 0) & (np.minimum(np.abs(uv[:, 0]), np.abs(uv[:, 0] - W)) < 0.5) | (
                (z > 0) & (np.minimum(np.abs(uv[:, 1]), np.abs(uv[:, 1] - H)) < 0.5)
            )
        seen |= inside
        border |= near
        if cam == "CAM_FRONT":
            in_front = inside
    got = {tuple(p) for p in np.round(published, 4)}
    keys = [tuple(p) for p in np.round(pois, 4)]
    pub = np.array([k in got for k in keys])
    assert len(got) == pub.sum()  # every published point is one of the PoIs
    firm = ~border
    assert border.sum() < 0.02 * len(pois)
    np.testing.assert_array_equal(pub[firm], seen[firm])
    # The road ahead: far enough, it is in CAM_FRONT's image and published; close in front of
    # the bumper it is below that image (and not in any other), so it is not.
    x = pois[:, 0]
    road_ahead = (x > 8) & (pois[:, 2] < 0.5) & (np.abs(pois[:, 1]) < 0.3 * x)
    assert road_ahead.sum() > 100
    assert in_front[road_ahead].all() and pub[road_ahead].all()
    uv_front, _ = pixels(published, r["infos"]["CAM_FRONT"], calib["CAM_FRONT"])
    ahead_pub = (published[:, 0] > 8) & (np.abs(published[:, 1]) < 0.3 * published[:, 0])
    assert ahead_pub.sum() == road_ahead.sum()
    assert np.all((uv_front[ahead_pub] >= 0) & (uv_front[ahead_pub] < [W, H]))
    close = (x > 2) & (x < 3.5) & (np.abs(pois[:, 1]) < 1.0) & (pois[:, 2] < 0.5)
    assert close.sum() > 5 and not pub[close].any() and not seen[close].any()
    # Between the two, the road leaves the bottom of CAM_FRONT's image (v = 900): seen from
    # about here on, and published exactly where seen (no point below the image edge).
    edge = (x > 3.5) & (x < 8) & (np.abs(pois[:, 1]) < 1.0) & (pois[:, 2] < 0.5) & firm
    assert seen[edge].any() and (~seen[edge]).any()
    assert not pub[pois[:, 2] > 4.5].any()  # above the ego: nobody looks there
    assert pub.sum() > 200 and (~pub).sum() > 50


@pytest.mark.ros
def test_the_node_on_the_played_1600x900_bag_equals_replay(rig) -> None:
    """The live node, fed the bag by `osp play` (sim time), publishes the clouds replay wrote."""
    tmp, bag, r = rig
    pfile, _, replayed = replay(tmp, bag, r, "tiny_stretch")
    domain = random_domain(201, 230)
    env = ros_env(domain)
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_shm.xml")  # 1600x900 JPEGs, no loss
    listener = Listener(domain, {DEFAULT_TOPIC: (PointCloud2, RELIABLE)})
    got = listener.got[DEFAULT_TOPIC]
    node_log, play_log = tmp / "node.log", tmp / "play.log"
    procs = []

    def logs() -> str:
        return f"\n--- node ---\n{read_text(node_log)[-3000:]}\n--- play ---\n{read_text(play_log)[-2000:]}"

    try:
        with open(node_log, "wb") as f:
            node_cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "--params-file", str(pfile)]
            node_cmd += remap_args(preset_remaps("nuscenes", list(CAMERA_NAMES)))  # the bag's topic names
            procs.append(
                subprocess.Popen(
                    [*node_cmd, "-p", "use_sim_time:=true"], cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT
                )
            )
        wait_until(lambda: "ready:" in read_text(node_log) or procs[0].poll() is not None, 120, "node ready")
        assert procs[0].poll() is None, logs()
        # /tf too: the node compensates the ego motion as replay does (each camera at the anchor stamp);
        # /tf_static: the extrinsics, as replay takes them (extrinsics_wait counts the bag's clock, played
        # at 0.1x: without /tf_static the node would wait 20 s of wall time before the calibration_file).
        topics = [*CAMERA_TOPICS, "/tf", "/tf_static"]
        play_cmd = [sys.executable, "-m", "osp_ros.cli", "play", str(bag), "--rate", "0.1", "--topics", *topics]
        with open(play_log, "wb") as f:
            procs.append(
                subprocess.Popen(
                    [*play_cmd, "--wait-for-subscribers", str(scaled(30)), "--delay", "0.5"],
                    cwd=REPO,
                    env=env,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                )
            )
        assert procs[1].wait(timeout=scaled(180)) == 0, logs()
        # The node finishes the set in hand; stop waiting once nothing new comes for a while.
        while len(got) < len(replayed) and listener.wait(partial(more_than, got, len(got)), timeout=20.0):
            pass
    finally:
        for p in reversed(procs):
            stop(p)
        listener.close()
    assert got, "the node published no cloud" + logs()
    for _, cloud in got:
        stamp = stamp_to_ns(cloud.header.stamp)
        assert stamp in replayed, f"cloud stamp {stamp} is not an anchor stamp of the bag"
        assert cloud.width == replayed[stamp].width > 200 and bytes(cloud.data) == bytes(replayed[stamp].data)
