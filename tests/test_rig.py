"""Camera rigs: calibration files as rigs, random rigs, and the world and fixtures through them."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from osp_model.checkpoint import load_model
from osp_model.classes import FREE
from osp_model.data import render as R
from osp_model.data.occ3d import Occ3DDataset
from osp_model.data.scene import GROUND_CLASSES, make_scene
from osp_model.data.world import camera_time_offsets, ground_truth, render_frame, rig_seed, scene_seed
from osp_model.geometry import project_points
from osp_model.rig import NUSCENES, RigError, load_rig, random_rig
from osp_ros.calibration import YamlExtrinsics

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "config" / "calibration_robot4.yaml"
ROBOT_SCALE = 0.25  # 640x480 -> 160x120


@pytest.fixture(scope="module")
def robot():
    return load_rig(ROBOT)


@pytest.fixture(scope="module")
def scene():
    return make_scene(scene_seed(0, "train", 3), num_frames=1)


@pytest.fixture(scope="module")
def robot_frame(robot, scene):
    return render_frame(scene, 0, ROBOT_SCALE, exposure=False, rig=robot)


def _fov_deg(rig) -> np.ndarray:
    """Horizontal field of view of each camera."""
    return np.array(
        [
            2 * math.degrees(math.atan(w / 2 / c.intrinsics[0, 0]))
            for c, (_, w) in zip(rig.cameras, rig.image_sizes, strict=True)
        ]
    )


# --------------------------------------------------------------------------- files


def test_a_calibration_file_is_a_rig_read_as_the_node_reads_it(robot):
    # Exact throughout: the files hold every float at full precision (repr), both readers parse
    # them to the same doubles and build the matrices with the same rigid_transform.
    assert load_rig(REPO / "config" / "calibration_nuscenes.yaml") == NUSCENES
    node = YamlExtrinsics(ROBOT)
    assert robot.names == node.cameras == ("CAM_FRONT", "CAM_RIGHT", "CAM_BACK", "CAM_LEFT")
    for i, name in enumerate(robot.names):
        np.testing.assert_array_equal(robot.cam2ego[i], node.get(name))
        k, size = node.intrinsics(name)
        np.testing.assert_array_equal(robot.intrinsics[i], k)
        assert robot.image_sizes[i] == size == (480, 640)
    # The example robot: 0.6 m high, 120 degree lenses, looking ahead / right / back / left.
    np.testing.assert_allclose(robot.cam2ego[:, 2, 3], 0.6)
    np.testing.assert_allclose(_fov_deg(robot), 120.0, atol=0.01)
    np.testing.assert_allclose(np.degrees(robot.yaws()), [0, -90, 180, 90], atol=1e-6)
    # The lidar sweep fires them a quarter turn apart, clockwise from the first.
    assert camera_time_offsets(robot) == {"CAM_FRONT": 0, "CAM_RIGHT": 12500, "CAM_BACK": 25000, "CAM_LEFT": 37500}


def _robot_doc() -> dict:
    return yaml.safe_load(ROBOT.read_text())


def _bad(edit) -> dict:
    doc = _robot_doc()
    edit(doc, doc["cameras"]["CAM_LEFT"])
    return doc


BAD_RIGS = {
    "no intrinsics": (lambda d, c: c.pop("camera_intrinsic"), "camera CAM_LEFT: missing key 'camera_intrinsic'"),
    "no image size": (lambda d, c: c.pop("image_size"), "camera CAM_LEFT: missing key 'image_size'"),
    "size not integers": (lambda d, c: c.update(image_size=[480.5, 640]), "image_size must be two integers"),
    "negative fy": (lambda d, c: c["camera_intrinsic"][1].__setitem__(1, -184.0), "with fx, fy > 0"),
    "K last row": (lambda d, c: c["camera_intrinsic"][2].__setitem__(0, 0.5), "camera_intrinsic must be [[fx,0,cx]"),
    "principal point": (lambda d, c: c["camera_intrinsic"][0].__setitem__(2, 700.0), "principal point (700, 240)"),
    "not unit": (lambda d, c: c.update(rotation=[1.0, 0.1, 0.0, 0.0]), "rotation is not a unit quaternion"),
    "unknown key": (lambda d, c: c.update(distortion=[0.1]), "unknown key(s) ['distortion']"),
    "nan": (lambda d, c: c.update(translation=[0.0, float("nan"), 0.6]), "translation has non-finite values"),
    "frame twice": (lambda d, c: c.update(frame_id="CAM_BACK"), "frame_id 'CAM_BACK' is also used by camera CAM_BACK"),
    "bad name": (lambda d, c: d["cameras"].update({"cam/left": dict(c)}), "camera name 'cam/left' must be letters"),
    "no cameras": (lambda d, c: d.update(cameras={}), "cameras must map 1 to 12 camera names"),
    "13 cameras": (
        lambda d, c: d.update(cameras={f"C{i}": dict(c, frame_id=f"c{i}") for i in range(13)}),
        "cameras must map 1 to 12",
    ),
    "no base frame": (lambda d, c: d.pop("base_frame"), "missing key 'base_frame'"),
}


def test_the_example_rigs_the_any_rig_model_is_scored_on(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_eval_rigs", REPO / "scripts" / "make_eval_rigs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(tmp_path)  # the committed files are the script's output, byte for byte
    for name in ("calibration_car8.yaml", "calibration_car5_pitched.yaml"):
        assert (tmp_path / name).read_text() == (REPO / "config" / name).read_text()
    car8, car5 = (
        load_rig(REPO / "config" / "calibration_car8.yaml"),
        load_rig(REPO / "config" / "calibration_car5_pitched.yaml"),
    )
    assert len(car8) == 8 and len(car5) == 5
    np.testing.assert_allclose(np.degrees(car8.yaws()) % 360, np.arange(8) * 45.0, atol=1e-6)
    np.testing.assert_allclose(_fov_deg(car8), 70.0, atol=0.01)
    np.testing.assert_allclose(_fov_deg(car5), 90.0, atol=0.01)
    # optical axes (camera z in ego): level but one, which looks 20 degrees below the horizon
    down = np.degrees(np.arcsin(-car5.cam2ego[:, 2, 2]))
    np.testing.assert_allclose(down, [0.0, 20.0, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.degrees(np.arcsin(-car8.cam2ego[:, 2, 2])), 0.0, atol=1e-6)


@pytest.mark.parametrize("case", sorted(BAD_RIGS))
def test_bad_rig_files_are_refused_with_the_reason(tmp_path, case):
    edit, reason = BAD_RIGS[case]
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(_bad(edit)))
    with pytest.raises(RigError) as exc:
        load_rig(path)
    assert reason in str(exc.value) and str(path) in str(exc.value), str(exc.value)


def test_the_commands_refuse_a_bad_rig_file_and_say_why(tmp_path, capsys):
    from osp_ros.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(_bad(lambda d, c: c.pop("camera_intrinsic"))))
    assert main(["world", "--out", str(tmp_path / "w"), "--rig", str(bad)]) == 2
    assert "camera CAM_LEFT: missing key 'camera_intrinsic'" in capsys.readouterr().err
    assert main(["fixtures", "--out", str(tmp_path / "f"), "--rig", str(tmp_path / "none.yaml")]) == 2
    assert "cannot read the rig file" in capsys.readouterr().err
    (tmp_path / "broken.yaml").write_text("cameras: [\n")
    assert main(["world", "--out", str(tmp_path / "w"), "--rig", str(tmp_path / "broken.yaml")]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert not (tmp_path / "w").exists() and not (tmp_path / "f").exists()


# --------------------------------------------------------------------------- random rigs


def _covers_all_round(rig) -> bool:
    """Every azimuth lies in some camera's horizontal field of view."""
    az = np.radians(np.arange(0, 360, 1.0))
    half = np.radians(_fov_deg(rig)) / 2
    off = np.abs(np.angle(np.exp(1j * (az[:, None] - rig.yaws()[None]))))
    return bool((off <= half[None]).any(1).all())


def test_random_rigs_vary_every_parameter_and_repeat_per_seed():
    rigs = [random_rig(s) for s in range(40)]
    counts = {len(r) for r in rigs}
    assert counts == set(range(3, 9))
    assert random_rig(7) == random_rig(7) and random_rig(7) != random_rig(8)  # exact: same code, same process
    cams = [(r, i) for r in rigs for i in range(len(r))]
    height = np.array([r.cam2ego[i, 2, 3] for r, i in cams])
    fov = np.concatenate([_fov_deg(r) for r in rigs])
    width = np.array([r.image_sizes[i][1] for r, i in cams])
    aspect = np.array([r.image_sizes[i][1] / r.image_sizes[i][0] for r, i in cams])
    axis = np.concatenate([r.cam2ego[:, :3, 2] for r in rigs])
    pitch = np.degrees(np.arcsin(-axis[:, 2]))  # down is positive
    right = np.concatenate([r.cam2ego[:, :3, 0] for r in rigs])
    roll = np.degrees(np.arcsin(right[:, 2]))  # the image's x axis tipped out of the horizontal
    for name, v, lo, hi in (
        ("height", height, 0.2, 2.4),
        ("fov", fov, 49.9, 130.1),
        ("width", width, 256, 960),
        ("aspect", aspect, 0.99, 2.41),
        ("pitch", pitch, -10.1, 25.1),
        ("roll", roll, -8.1, 8.1),
    ):
        assert lo <= v.min() and v.max() <= hi, (name, v.min(), v.max())
        assert v.max() - v.min() > 0.6 * (hi - lo), (name, v.min(), v.max())  # spread over the range
    # The anchor looks ahead; some rigs see all round, others leave gaps.
    assert all(abs(math.degrees(r.yaws()[0])) <= 8.0 for r in rigs)
    round_ = [_covers_all_round(r) for r in rigs]
    assert 5 <= sum(round_) <= 35, sum(round_)
    # Every camera is in front of its own principal point: a renderable pinhole.
    assert all(
        0 < c.intrinsics[0, 2] < c.image_size[1] and 0 < c.intrinsics[1, 2] < c.image_size[0]
        for r in rigs
        for c in r.cameras
    )


# --------------------------------------------------------------------------- rendering


def _surface_points(frame, rig, scale, cam):
    """Ego-frame points of camera `cam`'s pixels that hit something, and their classes."""
    one = rig.select([cam])
    _, dirs, origins, cos = R._pixel_rays(scale, one)
    dist = (frame.depth[cam] / cos[0]).reshape(-1)
    fin = np.isfinite(dist)
    pts = origins[0] + dist[fin, None] * dirs[fin]
    return pts, frame.classes[cam].reshape(-1)[fin]


def test_a_robot_rig_renders_through_its_own_cameras(robot, robot_frame):
    fr = robot_frame
    assert fr.images.shape == (4, 120, 160, 3) and fr.classes.shape == fr.depth.shape == (4, 120, 160)
    np.testing.assert_allclose(fr.intrinsics, robot.scaled(ROBOT_SCALE).intrinsics)
    np.testing.assert_allclose(fr.cam2ego, robot.cam2ego)
    assert fr.rig.names == robot.names and len(fr.camera_times_us()) == 4
    occupied = fr.gt.semantics != FREE
    for cam in range(4):
        pts, cls = _surface_points(fr, robot, ROBOT_SCALE, cam)
        ground = np.isin(cls, list(GROUND_CLASSES))
        assert ground.mean() > 0.2 and np.abs(pts[ground, 2]).max() < 1e-3  # from 0.6 m, on z = 0
        idx, inside = fr.gt.grid.index(pts)
        assert inside.sum() > 3000
        assert np.mean(occupied[tuple(idx[inside].T)]) > 0.99  # surfaces seen are occupied voxels


def _frustum_voxels(rig, grid, margin):
    """Voxel centres (X,Y,Z bool) within `margin` m of some full-resolution camera frustum of `rig`."""
    centres = np.stack(
        np.meshgrid(
            *[grid.lo[a] + (np.arange(n) + 0.5) * grid.voxel_size for a, n in enumerate(grid.dims)], indexing="ij"
        ),
        -1,
    ).reshape(-1, 3)
    out = np.zeros(len(centres), bool)
    for i, (h, w) in enumerate(rig.image_sizes):
        k, t = rig.intrinsics[i : i + 1], rig.cam2ego[i : i + 1]
        proj = project_points(centres, k, t, (h, w))
        z, u, v = proj.depth[0], proj.uv[0, :, 0], proj.uv[0, :, 1]
        # Pixels a point `margin` away can move: (f / z) |d| sqrt(1 + x^2) for x = X / Z, which
        # grows towards a wide lens' edge; bounded with z - margin and 1 + |x| + |y|.
        zm = np.maximum(z - margin, 1e-3)
        x, y = (u - k[0, 0, 2]) / k[0, 0, 0], (v - k[0, 1, 2]) / k[0, 1, 1]
        slack = k[0, 0, 0] * margin * (1 + np.abs(x) + np.abs(y) + margin / zm) / zm
        ok = (u > -slack) & (u < w + slack) & (v > -slack) & (v < h + slack) & (z > margin)
        out |= ok | ((z > -margin) & (z <= margin))
    return out.reshape(grid.dims)


def test_a_robot_rig_has_its_own_camera_mask(robot, robot_frame, scene):
    mask = robot_frame.gt.mask_camera
    reference = ground_truth(scene, 0)
    nuscenes = reference.mask_camera
    assert np.array_equal(robot_frame.gt.semantics, reference.semantics)  # same world
    assert np.mean(mask != nuscenes) > 0.05, np.mean(mask != nuscenes)
    grid = robot_frame.gt.grid
    in_view = _frustum_voxels(robot, grid, 0.2 * math.sqrt(3) + 1e-6)
    assert (~in_view).sum() > 200  # above the robot, beyond its lenses' 42 degrees up
    assert not np.any(mask & ~in_view)  # nothing outside the robot's frustums is "seen"
    # Its front and back cameras alone leave 60 degree gaps at the sides, and see nothing there.
    pair = robot.select([0, 2])
    pair_mask = ground_truth(scene, 0, rig=pair).mask_camera
    pair_view = _frustum_voxels(pair, grid, 0.2 * math.sqrt(3) + 1e-6)
    assert (~pair_view).sum() > 50000 and not np.any(pair_mask & ~pair_view)
    # Exact: the pair's rays are the same rays of the same two cameras, each traced on its own.
    assert np.all(mask[pair_mask])  # what two of the cameras see, all four do
    # ...and what its cameras frame near by is seen: the ground layer 2-12 m around, in view of
    # a camera and with nothing occupied above it (no building standing on it).
    lo = np.asarray(grid.lo)
    cx = lo[0] + (np.arange(grid.dims[0]) + 0.5) * grid.voxel_size
    cy = lo[1] + (np.arange(grid.dims[1]) + 0.5) * grid.voxel_size
    dist = np.hypot(cx[:, None], cy[None])
    occupied = robot_frame.gt.semantics != FREE
    ground = occupied[:, :, 2] & ~occupied[:, :, 3:].any(-1) & (dist > 2) & (dist < 12)
    near = ground & _frustum_voxels(robot, grid, -0.2)[:, :, 2]  # well inside some frustum
    assert near.sum() > 500
    assert mask[:, :, 2][near].mean() > 0.9, mask[:, :, 2][near].mean()
    # The robot's cameras see the ground close by all round, nuScenes' (1.5 m up) less so.
    ring = (dist > 2) & (dist < 4) & occupied[:, :, 2]
    assert mask[:, :, 2][ring].mean() > nuscenes[:, :, 2][ring].mean() + 0.05


@pytest.mark.slow
def test_cameras_of_different_sizes_render_each_at_its_own(scene):
    rig = random_rig(2)
    assert not rig.uniform
    fr = render_frame(scene, 0, 0.2, exposure=False, with_gt=False, rig=rig)
    sizes = rig.scaled(0.2).image_sizes
    assert [im.shape[:2] for im in fr.images] == list(sizes) == [c.shape for c in fr.classes]
    for cam in range(len(rig)):
        pts, cls = _surface_points(fr, rig, 0.2, cam)
        ground = np.isin(cls, list(GROUND_CLASSES))
        assert np.abs(pts[ground, 2]).max() < 1e-3
    with pytest.raises(ValueError, match="one image size at a time"):
        R.render(scene.primitives_at(0), scene.road, scene.ego_pose(0), 0.2, rig=rig)


# --------------------------------------------------------------------------- osp world, osp fixtures


@pytest.mark.slow
def test_world_random_rig_is_recorded_and_loads(tmp_path):
    from osp_model.config import get_preset
    from osp_ros.cli import main

    args = ["world", "--out", str(tmp_path), "--split", "r", "--scenes", "2", "--frames-per-scene", "1"]
    assert main(args + ["--scale", "0.15", "--rig", "random", "--rig-seed", "6", "--keyframes-only"]) == 0
    meta = json.loads((tmp_path / "infos_r.json").read_text())["metadata"]
    assert meta["rig"] == {"source": "random", "seed": 6} and meta["image_size"] is None
    assert json.loads((tmp_path / "world_r.json").read_text())["scene_rigs"] == meta["scene_rigs"]
    infos = json.loads((tmp_path / "infos_r.json").read_text())["infos"]
    rigs = [random_rig(rig_seed(6, "r", i)).scaled(0.15) for i in range(2)]
    assert rigs[0] != rigs[1]
    cfg = get_preset("tiny").replace(resize="stretch", image_size=(96, 160), extrinsics="sensor2ego")
    ds = Occ3DDataset(tmp_path, "infos_r.json", cfg, train=False)
    for i, (info, rig) in enumerate(zip(infos, rigs, strict=True)):
        assert meta["scene_rigs"][info["scene_name"]] == rig.to_dict()  # exact: JSON keeps doubles (repr)
        assert tuple(info["cams"]) == rig.names and 3 <= len(rig) <= 8
        for c, name in enumerate(rig.names):
            with Image.open(tmp_path / info["cams"][name]["data_path"]) as im:
                assert im.size[::-1] == rig.image_sizes[c]
            np.testing.assert_allclose(info["cams"][name]["cam_intrinsic"], rig.intrinsics[c])
        item = ds[i]
        n = len(rig)
        assert item["images"].shape == (n, 3, 96, 160) and item["cam2ego"].shape == (n, 4, 4)
        np.testing.assert_allclose(item["cam2ego"].numpy(), rig.cam2ego, atol=1e-6)
        h, w = np.array(rig.image_sizes).T
        np.testing.assert_allclose(item["intrinsics"][:, 0, 0].numpy(), rig.intrinsics[:, 0, 0] * 160 / w, rtol=1e-5)
        np.testing.assert_allclose(item["intrinsics"][:, 1, 1].numpy(), rig.intrinsics[:, 1, 1] * 96 / h, rtol=1e-5)
    # Slot embeddings cannot learn a rig per scene: osp train refuses them and says what to do;
    # without them (rig-agnostic) it trains, and the checkpoint is for any rig. --workers 0: a
    # data loader worker forked after test_onnx's onnxruntime/OpenVINO thread pools, in this one
    # pytest process, took the process down (SIGSEGV); osp train alone never loads either.
    train = ["train", "--data", str(tmp_path), "--info", "infos_r.json", "--steps", "2", "--points", "200",
             "--no-progress", "--workers", "0", "--set", "image_size=[64,96]", "--set", "embed_dim=32",
             "--set", "num_heads=2", "--set", "ffn_dim=64"]  # fmt: skip
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main([*train, "--out", str(tmp_path / "embeds")]) == 2
    assert "has 6 camera embeddings by slot, the data's cameras are [['CAM_0', " in err.getvalue()  # 4 and 8
    assert "--set camera_embeds=false for any rig" in err.getvalue()
    with contextlib.redirect_stderr(io.StringIO()):
        assert main([*train, "--out", str(tmp_path / "any"), "--set", "camera_embeds=false"]) == 0
    model, meta = load_model(tmp_path / "any" / "final.pt")
    assert meta["cameras"] is None and model.trained_cameras is None


@pytest.mark.slow
def test_world_through_a_rig_file(tmp_path, robot):
    from osp_ros.cli import main

    args = ["world", "--out", str(tmp_path), "--split", "f", "--scenes", "1", "--frames-per-scene", "1"]
    assert main(args + ["--rig", str(ROBOT), "--scale", "0.1", "--keyframes-only"]) == 0
    data = json.loads((tmp_path / "infos_f.json").read_text())
    meta, (info,) = data["metadata"], data["infos"]
    scaled = robot.scaled(0.1)
    assert meta["rig"] == {"source": str(ROBOT), **scaled.to_dict()} and meta["image_size"] == [48, 64]
    assert "scene_rigs" not in meta and tuple(info["cams"]) == robot.names
    for name, cam in info["cams"].items():
        with Image.open(tmp_path / cam["data_path"]) as im:
            assert im.size == (64, 48) and cam["data_path"].startswith(f"samples/{name}/")
    with np.load(tmp_path / info["occ_gt_path"]) as z:
        written = z["mask_camera"].astype(bool)
    scene = make_scene(scene_seed(0, "f", 0), 1)
    assert np.array_equal(written, ground_truth(scene, 0, rig=robot).mask_camera)  # exact: same code, same process
    # osp eval scores it with the shipped model for any rig, and refuses the nuScenes one by name
    from osp_model.shipped import anyrig_checkpoint, default_checkpoint

    ev = ["eval", "--data", str(tmp_path), "--info", "infos_f.json", "--json", str(tmp_path / "ev.json")]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        assert main(ev) == 0, err.getvalue()
    scored = json.loads((tmp_path / "ev.json").read_text())
    assert scored["checkpoint"] == str(anyrig_checkpoint()) and scored["frames"] == 1
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        assert main([*ev, "--checkpoint", str(default_checkpoint())]) == 2
    assert "the model was trained for 6 cameras" in err.getvalue() and "the rig has 4" in err.getvalue()


@pytest.mark.slow
def test_fixtures_for_a_rig_file(tmp_path, robot):
    from osp_ros.bag_io import GT_TOPIC, topic_counts
    from osp_ros.cli import main

    from helpers.bags import read_bag

    out = tmp_path / "robot"
    assert (
        main(["fixtures", "--out", str(out), "--rig", str(ROBOT), "--seconds", "0.25", "--scale", "0.25", "--quiet"])
        == 0
    )
    scaled = robot.scaled(0.25)
    calib = out.with_name("robot.calibration.yaml")
    assert load_rig(calib) == scaled  # exact: written at full precision, read back as written
    node = YamlExtrinsics(calib)
    for i, name in enumerate(robot.names):
        np.testing.assert_array_equal(node.get(name), robot.cam2ego[i])
    counts = {t: n for t, (_, n) in topic_counts(out).items()}
    images = sorted(t for t in counts if t.endswith("/image_rect_compressed"))
    assert images == sorted(f"/{c}/image_rect_compressed" for c in robot.names)
    assert all(counts[f"/{c}/camera_info"] == 3 for c in robot.names) and counts[GT_TOPIC] == 1
    msgs = read_bag(out)
    for name in robot.names:
        info = next(m for t, _, m in msgs if t == f"/{name}/camera_info")
        assert (info.height, info.width) == (120, 160) and info.header.frame_id == name
        np.testing.assert_allclose(np.asarray(info.k).reshape(3, 3), scaled.intrinsics[robot.names.index(name)])
    tf = next(m for t, _, m in msgs if t == "/tf_static")
    assert sorted(t.child_frame_id for t in tf.transforms) == sorted(robot.names)
