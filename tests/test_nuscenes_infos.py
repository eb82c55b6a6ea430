"""`osp nuscenes-infos` on the tiny nuScenes-layout data set of helpers/nuscenes.py, with a
moving car (each sample_data gets its own ego pose), read back through Occ3DDataset."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from osp_model.config import get_preset
from osp_model.data.nuscenes_infos import GENERATOR, MissingFileError, SplitError, build_infos, split_scenes
from osp_model.data.occ3d import Occ3DDataset
from osp_model.geometry import rigid_transform, scale_intrinsics
from osp_model.preprocess import fit_scale
from osp_model.rig import CAMERA_NAMES
from osp_ros.cli import main as osp_main

from helpers.nuscenes import SCENE, T0, write_dataset
from helpers.timing import scaled

OTHER = "scene-0103"  # the second scene of write_dataset: one sample, no labels


def _moving_pose(t_us: int) -> dict:
    """A car driving and turning: poses 50 ms apart differ by ~0.5 m and ~0.6 degrees."""
    dt = (t_us - T0) / 1e6
    yaw = 0.3 + 0.2 * dt
    return {
        "translation": [400.0 + 9.0 * dt, 1100.0 + 4.0 * dt, 0.05 * dt],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes_infos") / "data"
    info = write_dataset(root)
    poses = json.loads((root / "v1.0-mini" / "ego_pose.json").read_text())
    for row in poses:
        row.update(_moving_pose(row["timestamp"]))
    (root / "v1.0-mini" / "ego_pose.json").write_text(json.dumps(poses))
    (root / "v1.0-trainval").symlink_to("v1.0-mini")  # the same tables under the other version name
    tables = {
        n: {r["token"]: r for r in json.loads((root / "v1.0-mini" / f"{n}.json").read_text())}
        for n in ("sample_data", "calibrated_sensor", "sensor", "ego_pose")
    }
    return root, info, tables


def _key_data(tables: dict, sample_token: str, channel: str) -> tuple[dict, dict, dict]:
    """(sample_data, calibrated_sensor, ego_pose) of a sample's keyframe `channel`, read
    from the raw tables."""
    for sd in tables["sample_data"].values():
        cs = tables["calibrated_sensor"][sd["calibrated_sensor_token"]]
        if (
            sd["sample_token"] == sample_token
            and sd["is_key_frame"]
            and tables["sensor"][cs["sensor_token"]]["channel"] == channel
        ):
            return sd, cs, tables["ego_pose"][sd["ego_pose_token"]]
    raise AssertionError(f"no {channel} keyframe for {sample_token}")


def test_cli_infos_load_through_the_loader(dataset, tmp_path, capsys) -> None:
    root, info, tables = dataset
    out = tmp_path / "infos.json"
    rc = osp_main(
        [
            "nuscenes-infos",
            "--dataroot",
            str(root),
            "--version",
            "v1.0-mini",
            "--split",
            SCENE,
            "--occ3d-root",
            str(root),
            "--out",
            str(out),
            "--skip-missing",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0
    assert "skipped 1 samples" in err and "1 labels.npz, 0 images" in err  # the third sample has no labels
    data = json.loads(out.read_text())
    assert data["metadata"]["version"] == "v1.0-mini" and data["metadata"]["generator"] == GENERATOR
    tokens = [tok for tok, _ in info["samples"]]
    assert [i["token"] for i in data["infos"]] == tokens[:2]
    first = data["infos"][0]
    assert (first["scene_name"], first["frame_idx"], first["timestamp"], first["prev"], first["next"]) == (
        SCENE,
        0,
        T0,
        "",
        tokens[1],
    )
    assert first["occ_gt_path"] == f"gts/{SCENE}/{tokens[0]}/labels.npz"
    assert first["cams"]["CAM_FRONT"]["data_path"].startswith("samples/CAM_FRONT/")

    cfg = get_preset("tiny")
    h, w = cfg.image_size
    # The preset's resize: one factor that fits 1600x900 inside (fit_pad), or one per axis.
    scale = (fit_scale((900, 1600), (h, w)),) * 2 if cfg.resize == "fit_pad" else (w / 1600, h / 900)
    ds = Occ3DDataset(root, out, cfg, train=False, extrinsics="sensor2ego")
    ds_lidar = Occ3DDataset(root, out, cfg, train=False, extrinsics="sensor2lidar")
    item, item_lidar = ds[0], ds_lidar[0]
    assert item["images"].shape == (6, 3, h, w) and item["semantics"].shape == (200, 200, 16)

    _, lidar_cs, lidar_pose = _key_data(tables, tokens[0], "LIDAR_TOP")
    lidar2ego = rigid_transform(lidar_cs["rotation"], lidar_cs["translation"])
    ego2global = rigid_transform(lidar_pose["rotation"], lidar_pose["translation"])
    np.testing.assert_allclose(item["ego2global"].numpy(), ego2global, atol=1e-9)
    moved = 0.0
    for c, cam in enumerate(CAMERA_NAMES):
        _, cs, pose = _key_data(tables, tokens[0], cam)
        cam2ego = rigid_transform(cs["rotation"], cs["translation"])
        k = scale_intrinsics(np.asarray(cs["camera_intrinsic"]), *scale)
        np.testing.assert_allclose(item["intrinsics"][c].numpy(), k, rtol=1e-6)
        np.testing.assert_allclose(item["cam2ego"][c].numpy(), cam2ego, atol=1e-6)
        # A world point seen by the camera at its own exposure must land where the lidar-frame
        # extrinsics put it: global -> keyframe lidar -> camera via sensor2lidar.
        s2l = rigid_transform(
            np.asarray(ds.infos[0]["cams"][cam]["sensor2lidar_rotation"]),
            ds.infos[0]["cams"][cam]["sensor2lidar_translation"],
        )
        x = np.array([412.0, 1093.0, 1.5, 1.0])
        want = np.linalg.inv(rigid_transform(pose["rotation"], pose["translation"]) @ cam2ego) @ x
        got = np.linalg.inv(s2l) @ np.linalg.inv(ego2global @ lidar2ego) @ x
        np.testing.assert_allclose(got, want, atol=1e-9)
        np.testing.assert_allclose(item_lidar["cam2ego"][c].numpy(), lidar2ego @ s2l, atol=1e-5)
        moved = max(moved, float(np.abs(item_lidar["cam2ego"][c].numpy() - cam2ego)[:3, 3].max()))
    assert moved > 0.1  # the ego motion between the exposures is in sensor2lidar, not in sensor2ego

    sem, mask = info["gt"][tokens[0]]
    np.testing.assert_array_equal(item["semantics"].numpy(), sem)
    np.testing.assert_array_equal(item["mask_camera"].numpy(), mask)


def test_missing_labels_error_names_the_file(dataset, tmp_path, capsys) -> None:
    root, info, _ = dataset
    out = tmp_path / "infos.json"
    rc = osp_main(
        ["nuscenes-infos", "--dataroot", str(root), "--version", "v1.0-mini", "--split", "all", "--out", str(out)]
    )
    err = capsys.readouterr().err
    third = info["samples"][2][0]
    assert rc == 2 and str(root / "gts" / SCENE / third / "labels.npz") in err and "--skip-missing" in err
    assert not out.exists()
    data, summary = build_infos(root, "v1.0-mini", "all", skip_missing=True)
    assert {i["scene_name"] for i in data["infos"]} == {SCENE}
    assert (summary.scenes, summary.samples, summary.skipped_samples, summary.missing_gts) == (2, 2, 2, 2)


def test_missing_image_error_and_skip(dataset) -> None:
    root, info, tables = dataset
    first = info["samples"][0][0]
    path = root / _key_data(tables, first, "CAM_BACK")[0]["filename"]
    hidden = path.with_name(path.name + ".hidden")
    path.rename(hidden)
    try:
        with pytest.raises(MissingFileError, match=str(path)):
            build_infos(root, "v1.0-mini", SCENE)
        data, summary = build_infos(root, "v1.0-mini", SCENE, skip_missing=True)
    finally:
        hidden.rename(path)
    assert [i["token"] for i in data["infos"]] == [info["samples"][1][0]]
    assert (summary.missing_images, summary.missing_gts, summary.skipped_samples) == (1, 1, 2)


def test_official_split_without_devkit(dataset, tmp_path, capsys, monkeypatch) -> None:
    root, _, _ = dataset
    monkeypatch.setitem(sys.modules, "nuscenes", None)  # makes `import nuscenes...` fail
    out = tmp_path / "infos.json"
    rc = osp_main(
        ["nuscenes-infos", "--dataroot", str(root), "--version", "v1.0-mini", "--split", "train", "--out", str(out)]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "nuscenes-devkit" in err and "--split all" in err
    assert not out.exists()


def test_official_split_with_devkit(dataset, monkeypatch) -> None:
    root, _, _ = dataset
    splits = types.ModuleType("nuscenes.utils.splits")
    splits.train, splits.val = [OTHER], [SCENE]  # not the real lists: tells the two apart
    splits.mini_train, splits.mini_val = [SCENE], [OTHER]
    for name, mod in (
        ("nuscenes", types.ModuleType("nuscenes")),
        ("nuscenes.utils", types.ModuleType("nuscenes.utils")),
        ("nuscenes.utils.splits", splits),
    ):
        monkeypatch.setitem(sys.modules, name, mod)
    have = [SCENE, OTHER]
    assert split_scenes("train", "v1.0-trainval", have) == [OTHER]
    assert split_scenes("val", "v1.0-trainval", have) == [SCENE]
    assert split_scenes("train", "v1.0-mini", have) == [SCENE]
    data, _ = build_infos(root, "v1.0-mini", "train", skip_missing=True)
    assert {i["scene_name"] for i in data["infos"]} == {SCENE}
    splits.val = [SCENE, "scene-0916"]
    with pytest.raises(SplitError, match="scene-0916"):
        split_scenes("val", "v1.0-trainval", have)


def test_explicit_scene_names(dataset) -> None:
    root, _, _ = dataset
    assert split_scenes(f"{OTHER}, {SCENE}", "v1.0-mini", [SCENE, OTHER]) == [OTHER, SCENE]
    with pytest.raises(SplitError, match="scene-0999"):
        build_infos(root, "v1.0-trainval", f"{SCENE},scene-0999")


def test_no_ros_import(dataset, tmp_path) -> None:
    """The builder lives in osp_model: using it must not pull ROS in."""
    root, _, _ = dataset
    code = (
        "import sys; from osp_model.data.nuscenes_infos import build_infos; "
        f"d, _ = build_infos({str(root)!r}, 'v1.0-mini', {SCENE!r}, skip_missing=True); assert d['infos']; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosbags', 'std_msgs', 'sensor_msgs')]; "
        "assert not bad, bad"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[1],
        env=env,
        capture_output=True,
        text=True,
        timeout=scaled(120),
    )
    assert res.returncode == 0, res.stderr
