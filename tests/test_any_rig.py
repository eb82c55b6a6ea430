"""Any rig end to end (issue 28): the four-camera robot fixture msg_fixtures/robot4_small through
`osp replay` and through the real node on the played bag (the same clouds), and models whose
camera embeddings fix their rig refusing another one by count, names or order, at configure.

Every process gets its own ROS_DOMAIN_ID and localhost-only discovery.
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
from PIL import Image
from sensor_msgs.msg import PointCloud2

from msg_fixtures import DRIVE_SMALL, ROBOT4_SMALL, ROBOT4_SMALL_CALIBRATION
from osp_model.checkpoint import CheckpointError, load_model, save_checkpoint
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.rig import CAMERA_NAMES, load_rig, model_cameras, random_rig, rig_mismatch
from osp_model.shipped import anyrig_checkpoint, default_checkpoint, shipped_for
from osp_model.viz import BACKGROUND
from osp_ros import assembly
from osp_ros.assembly import ConfigError
from osp_ros.bag_io import open_reader
from osp_ros.cli import main as osp_main
from osp_ros.conversions import cloud_to_points, stamp_to_ns
from osp_ros.params import DEFAULTS
from osp_ros.tools.render import bag_cameras
from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic, preset_remaps, remap_args

from helpers.bags import clouds_by_stamp, write_params
from helpers.procs import random_domain, ros_env, stop
from helpers.ros_node import RELIABLE, Listener, more_than
from helpers.timing import read_text, scaled, wait_until
from helpers.tolerance import near_frustum_edge

REPO = Path(__file__).resolve().parents[1]
ROBOT = tuple(load_rig(ROBOT4_SMALL_CALIBRATION).names)  # CAM_FRONT, CAM_RIGHT, CAM_BACK, CAM_LEFT


def _checkpoint(path: Path, cameras: tuple[str, ...] | None, embeds: bool = True) -> Path:
    """A random tiny model with camera embeddings for `cameras` (meta, as osp train writes it),
    or none (`embeds` False: a model for any rig)."""
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    cfg = type(cfg).from_dict({**cfg.to_dict(), "camera_embeds": embeds, "num_cams": len(cameras or CAMERA_NAMES)})
    model = OSP(cfg).eval()
    save_checkpoint(path, model, cfg, {"note": "random weights for tests", "cameras": list(cameras or [])})
    return path


def _values(checkpoint: Path, cameras) -> dict:
    return {**DEFAULTS, "model.checkpoint": str(checkpoint), "cameras": list(cameras), "sync.min_cameras": 1}


# -- which rig a model runs on ------------------------------------------------------------------


def test_a_rig_is_refused_by_count_names_or_order_and_any_rig_without_embeddings() -> None:
    assert rig_mismatch(CAMERA_NAMES, CAMERA_NAMES) == ""
    assert rig_mismatch(None, ROBOT) == "" and rig_mismatch(None, [f"C{i}" for i in range(12)]) == ""
    assert rig_mismatch(None, [f"C{i}" for i in range(13)]) == "a rig has 1 to 12 cameras, got 13"
    count = rig_mismatch(CAMERA_NAMES, ROBOT)
    assert count.startswith("the model was trained for 6 cameras ['CAM_FRONT', ") and "the rig has 4 " in count
    names = rig_mismatch(ROBOT, ("CAM_FRONT", "CAM_RIGHT", "CAM_BACK", "CAM_REAR"))
    assert names.startswith("the rig's cameras ['CAM_REAR'] are not the model's") and "whose ['CAM_LEFT']" in names
    order = rig_mismatch(ROBOT, ("CAM_FRONT", "CAM_LEFT", "CAM_BACK", "CAM_RIGHT"))
    assert "(CAM_LEFT is slot 3, the rig's 1; CAM_RIGHT is slot 1, the rig's 3)" in order
    for why in (count, names, order):
        assert "camera_embeds off" in why  # each says what to do


def test_a_checkpoint_names_its_cameras_and_older_ones_are_nuscenes(tmp_path: Path) -> None:
    cfg = get_preset("tiny")
    assert model_cameras(cfg) == CAMERA_NAMES  # official weights and older osp checkpoints
    assert model_cameras(cfg, {"cameras": list("ABCDEF")}) == tuple("ABCDEF")
    no_embeds = type(cfg).from_dict({**cfg.to_dict(), "camera_embeds": False})
    assert model_cameras(no_embeds, {"cameras": ["X"]}) is None
    model, _ = load_model(_checkpoint(tmp_path / "robot.pt", ROBOT))
    assert model.trained_cameras == ROBOT
    model, _ = load_model(_checkpoint(tmp_path / "any.pt", None, embeds=False))
    assert model.trained_cameras is None
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "bad.pt", OSP(cfg), cfg, {"cameras": ["A", "B"]})  # 6 embeddings, 2 names
    with pytest.raises(CheckpointError, match="bad meta cameras \\['A', 'B'\\]: a model with 6 camera embeddings"):
        load_model(tmp_path / "bad.pt")


def test_the_node_configuration_refuses_another_rig_and_takes_its_own(tmp_path: Path) -> None:
    # model.checkpoint '': the shipped model for the rig, nuScenes' for its six, else the any-rig one
    assert shipped_for(None) == shipped_for(list(CAMERA_NAMES)) == default_checkpoint()
    assert shipped_for(CAMERA_NAMES[1:] + CAMERA_NAMES[:1]) == shipped_for([]) == anyrig_checkpoint()
    nuscenes, line = assembly.load_model(_values("", CAMERA_NAMES))
    assert nuscenes.trained_cameras == CAMERA_NAMES and str(default_checkpoint()) in line
    for cameras in (ROBOT, CAMERA_NAMES[::-1], CAMERA_NAMES[:5]):
        model, line = assembly.load_model(_values("", cameras))
        assert model.trained_cameras is None and model.cfg.camera_geometry and str(anyrig_checkpoint()) in line
    with pytest.raises(ConfigError, match="tiny_synthetic.pt: the model was trained for 6 cameras"):
        assembly.load_model(_values(default_checkpoint(), ROBOT))  # named, the nuScenes model stays nuScenes'
    robot = _checkpoint(tmp_path / "robot.pt", ROBOT)
    assert assembly.load_model(_values(robot, ROBOT))[0].trained_cameras == ROBOT
    with pytest.raises(ConfigError, match="the model's camera order is"):
        assembly.load_model(_values(robot, ROBOT[::-1]))
    anyrig = _checkpoint(tmp_path / "any.pt", None, embeds=False)
    for n in (1, 4, 8, 12):
        assert assembly.load_model(_values(anyrig, [f"CAM{i}" for i in range(n)]))[0].trained_cameras is None
    with pytest.raises(ConfigError, match="a rig has 1 to 12 cameras, got 13"):
        assembly.check_values({**_values(anyrig, [f"CAM{i}" for i in range(13)]), "anchor_camera": "CAM0"})


def test_the_node_process_exits_with_the_mismatch_before_it_subscribes() -> None:
    cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "-p", f"cameras:={list(ROBOT)}",
           "-p", f"model.checkpoint:={default_checkpoint()}"]  # fmt: skip
    proc = subprocess.run(cmd, env=ros_env(random_domain(171, 200)), cwd=REPO, capture_output=True, text=True,
                          timeout=scaled(120))  # fmt: skip
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "the model was trained for 6 cameras" in proc.stderr and "the rig has 4" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.fixture
def one_torch_thread():
    """As the by-hand call in the test: the two compare labels exactly; put back after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_the_pipeline_runs_a_random_rig_of_mixed_image_sizes_as_the_model_by_hand(
    tmp_path: Path, one_torch_thread
) -> None:
    """Five cameras, each at its own size and intrinsics: the pipeline's prediction is the
    model's own on the same images, camera geometry and points."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame
    from osp_model.geometry import Cameras, project_points
    from osp_model.pois import box_points
    from osp_model.preprocess import content_size, prepare_images
    from osp_ros.calibration import YamlExtrinsics, write_calibration_yaml
    from osp_ros.pipeline import OccupancyPipeline
    from osp_ros.sync import Frame, FrameSet

    rig = next(
        r for r in (random_rig(s).scaled(0.25) for s in range(50)) if len(r) == 5 and len(set(r.image_sizes)) > 2
    )
    names = rig.names
    write_calibration_yaml(tmp_path / "rig.yaml", dict(zip(names, rig.cameras, strict=True)))
    model, _ = load_model(_checkpoint(tmp_path / "any.pt", None, embeds=False))
    frame = render_frame(make_scene(3, 1), 0, 1.0, with_gt=False, rig=rig)
    pts = box_points([-20.0, -20.0, -1.0, 20.0, 20.0, 3.0], 2.0)
    pipe = OccupancyPipeline(model, YamlExtrinsics(tmp_path / "rig.yaml"), names, pois=pts, publish_free=True)
    for i, c in enumerate(names):
        pipe.set_intrinsics(c, rig.intrinsics[i], rig.image_sizes[i])
    res = pipe.process(FrameSet(10**9, {c: Frame(c, 10**9, frame.images[i]) for i, c in enumerate(names)}))

    x, km = prepare_images(list(frame.images), list(rig.intrinsics), model.cfg)
    cams = Cameras.from_numpy(km.numpy(), rig.cam2ego, model.cfg.image_size)
    with torch.inference_mode():
        proj = project_points(torch.as_tensor(pts), cams.intrinsics[0], cams.cam2ego[0], cams.image_size)
        # fit_pad pads each smaller picture: a point is seen inside the part its picture fills
        lim = torch.tensor([content_size(hw, model.cfg) for hw in rig.image_sizes], dtype=torch.float32)
        seen = (proj.hit & (proj.uv[..., 0] < lim[:, 1:2]) & (proj.uv[..., 1] < lim[:, 0:1])).any(0).numpy()
        pred = model.predict(model.encode(x[None], cams), pts[seen])
    assert res.cameras == names and res.num_observed == int(seen.sum()) > 100
    # The pipeline's mask is the compiled frustum test where the extension is; the two agree
    # exactly as no PoI lies within 1e-3 px of an edge of a picture (as in test_pipeline).
    assert not near_frustum_edge(pts, cams.intrinsics[0], cams.cam2ego[0], cams.image_size, lim.numpy()).any()
    np.testing.assert_array_equal(res.xyz, pts[seen])  # exact: the same points, kept in order
    np.testing.assert_array_equal(res.label, pred.labels.numpy().astype(np.uint8))
    np.testing.assert_allclose(res.confidence, pred.confidence.numpy(), rtol=1e-5, atol=1e-6)


# -- the four-camera robot, end to end ------------------------------------------------------------


def test_the_robot_fixture_has_four_cameras_of_its_own_size() -> None:
    with open_reader(ROBOT4_SMALL) as reader:
        topics = {c.topic: c.msgcount for c in reader.connections}
    for cam in ROBOT:
        assert topics[nuscenes_image_topic(cam)] == topics[nuscenes_info_topic(cam)] == 12  # 1 s at 12 Hz
    assert not any("CAM_FRONT_LEFT" in t for t in topics)
    rig = load_rig(ROBOT4_SMALL_CALIBRATION)
    assert [c.image_size for c in rig.cameras] == [(240, 320)] * 4


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("robot")
    ckpt = _checkpoint(tmp / "robot.pt", ROBOT)
    # extrinsics_source auto: the bag's /tf_static; ego_motion from its /tf (wait: see test_play).
    params = write_params(
        tmp / "robot.params.yaml", ckpt, cameras=list(ROBOT), sync={"min_cameras": 4}, publish_free=True,
        ego_motion={"wait": 2.0},
    )  # fmt: skip
    out = tmp / "replayed"
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()) as err:
        rc = osp_main(["replay", str(ROBOT4_SMALL), str(out), "--params", str(params), "--no-progress", "--copy-all"])
    assert rc == 0, err.getvalue()[-3000:]
    return tmp, params, clouds_by_stamp(out)


def test_replay_of_the_robot_bag_publishes_every_set_from_its_four_cameras(robot) -> None:
    _, _, replayed = robot
    assert len(replayed) == 12
    for cloud in replayed.values():
        xyz = cloud_to_points(cloud)["xyz"]
        assert cloud.header.frame_id == "base_link" and len(xyz) > 100
        # publish_free: every observed PoI of the box, seen ahead, right, behind and left
        assert (xyz[:, 0] > 2).any() and (xyz[:, 0] < -2).any() and (xyz[:, 1] > 2).any() and (xyz[:, 1] < -2).any()


@pytest.mark.ros
def test_the_node_on_the_played_robot_bag_equals_replay(robot) -> None:
    tmp, params, replayed = robot
    domain = random_domain(171, 200)
    env = ros_env(domain)
    listener = Listener(domain, {"/occupancy_node/occupancy": (PointCloud2, RELIABLE)})
    got = listener.got["/occupancy_node/occupancy"]
    node_log, play_log = tmp / "node.log", tmp / "play.log"
    topics = [t for c in ROBOT for t in (nuscenes_info_topic(c), nuscenes_image_topic(c))]
    procs = []

    def logs() -> str:
        return f"\n--- node ---\n{read_text(node_log)[-3000:]}\n--- play ---\n{read_text(play_log)[-2000:]}"

    try:
        with open(node_log, "wb") as f:
            cmd = [sys.executable, "-m", "osp_ros.occupancy_node", "--ros-args", "--params-file", str(params),
                   "-p", "use_sim_time:=true", *remap_args(preset_remaps("nuscenes", list(ROBOT)))]  # fmt: skip
            procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT))
        node = procs[0]
        wait_until(lambda: "ready:" in read_text(node_log) or node.poll() is not None, timeout=120, what="node ready")
        assert node.poll() is None, logs()
        assert "ready: 4 cameras" in read_text(node_log), logs()
        with open(play_log, "wb") as f:
            wait = str(scaled(30))
            cmd = [sys.executable, "-m", "osp_ros.cli", "play", str(ROBOT4_SMALL), "--rate", "0.25", "--topics",
                   *topics, "/tf_static", "/tf", "--wait-for-subscribers", wait, "--delay", "0.5"]  # fmt: skip
            procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT))
        assert procs[1].wait(timeout=scaled(180)) == 0, logs()
        while len(got) < 12 and listener.wait(partial(more_than, got, len(got)), timeout=8.0):
            pass
    finally:
        for p in reversed(procs):
            stop(p, 15.0)
        listener.close()
    assert len(got) >= 6, f"the node published {len(got)} of 12 clouds" + logs()
    for _, cloud in got:
        ref = replayed[stamp_to_ns(cloud.header.stamp)]  # bag time: an anchor stamp of the bag
        assert cloud.header.frame_id == "base_link" and cloud.width == ref.width
        assert bytes(cloud.data) == bytes(ref.data)


def test_render_draws_the_robots_four_cameras_by_name(robot, tmp_path) -> None:
    tmp, _, _ = robot
    args = ["render", str(tmp / "replayed"), "--out", str(tmp_path), "--cameras", ",".join(ROBOT)]
    with redirect_stdout(io.StringIO()) as out, redirect_stderr(io.StringIO()) as err:
        assert osp_main(args) == 0, err.getvalue()
    assert "render_cameras.png" in out.getvalue()  # the bag's /tf_static reaches the four cameras
    grid = np.asarray(Image.open(tmp_path / "render_cameras.png").convert("RGB"))
    assert grid.shape == (2 * 240, 3 * 320, 3)  # four 320x240 cameras, in rows of 3
    tiles = [grid[(i // 3) * 240 + 200 : (i // 3) * 240 + 240, (i % 3) * 320 : (i % 3 + 1) * 320] for i in range(4)]
    # the ground near each camera: four views, no camera twice (the old layout drew CAM_FRONT twice)
    assert min(np.abs(a.astype(int) - b).mean() for i, a in enumerate(tiles) for b in tiles[i + 1 :]) > 1.0
    assert (grid[240:, 320:] == BACKGROUND).all()
    # without --cameras: the bag's own CameraInfo topics, in the order the bag lists them, each
    # drawn as it was above (the same tile, moved to that camera's place)
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()) as err:
        assert osp_main(["render", str(tmp / "replayed"), "--out", str(tmp_path / "auto")]) == 0, err.getvalue()
    auto = np.asarray(Image.open(tmp_path / "auto" / "render_cameras.png").convert("RGB"))
    assert auto.shape == grid.shape
    readers = {bag: open_reader(bag) for bag in (tmp / "replayed", DRIVE_SMALL)}
    try:
        order = bag_cameras(readers[tmp / "replayed"])
        assert sorted(order) == sorted(ROBOT) and bag_cameras(readers[DRIVE_SMALL]) == CAMERA_NAMES
    finally:
        for reader in readers.values():
            reader.close()

    def tile(image: np.ndarray, i: int) -> np.ndarray:
        return image[(i // 3) * 240 : (i // 3 + 1) * 240, (i % 3) * 320 : (i % 3 + 1) * 320]

    for i, cam in enumerate(order):
        assert np.array_equal(tile(auto, i), tile(grid, ROBOT.index(cam))), cam
