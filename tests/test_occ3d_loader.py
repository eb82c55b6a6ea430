"""The Occ3D loader on a generated mini split: shapes, normalisation, calibration, PoIs."""

import json
import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from osp_model.config import get_preset
from osp_model.data.occ3d import Occ3DDataset, collate, load_infos
from osp_model.data.world import generate_split
from osp_model.geometry import rigid_transform
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG

SCALE = 0.1  # written at 90 x 160; the tiny preset reads 160 x 288


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("occ3d")
    info = generate_split(out, "val", num_scenes=1, seed=5, scale=SCALE, frames_per_scene=7, keyframes_only=True)
    return out, info


@pytest.fixture(scope="module")
def cfg():
    """The stretch resize at 288x160 and calibrated extrinsics: what these tests compute by hand
    (fit_pad has its own tests in test_preprocess.py, sensor2lidar below)."""
    return get_preset("tiny").replace(resize="stretch", image_size=(160, 288), extrinsics="sensor2ego")


def test_item_shapes_dtypes_and_ground_truth(split, cfg):
    out, info = split
    ds = Occ3DDataset(out, info.name, cfg, train=False)
    assert len(ds) == 2
    item = ds[1]
    h, w = cfg.image_size
    assert item["images"].shape == (6, 3, h, w) and item["images"].dtype == torch.float32
    assert item["intrinsics"].shape == (6, 3, 3) and item["intrinsics"].dtype == torch.float32
    assert item["cam2ego"].shape == (6, 4, 4) and item["cam2ego"].dtype == torch.float32
    assert item["semantics"].shape == (200, 200, 16) and item["semantics"].dtype == torch.int64
    assert item["mask_camera"].dtype == torch.bool and item["mask_lidar"].dtype == torch.bool
    assert "points" not in item
    s = json.loads(info.read_text())["infos"][1]
    assert item["token"] == s["token"] and item["scene_name"] == s["scene_name"]
    with np.load(out / s["occ_gt_path"]) as z:
        assert np.array_equal(item["semantics"].numpy(), z["semantics"])
        assert np.array_equal(item["mask_camera"].numpy(), z["mask_camera"].astype(bool))
        assert np.array_equal(item["mask_lidar"].numpy(), z["mask_lidar"].astype(bool))
    sem, mask = ds.load_labels(1)
    assert sem.dtype == np.uint8 and mask.dtype == bool and np.array_equal(sem, item["semantics"].numpy())


def test_normalisation_and_intrinsics_scaling(split, cfg):
    out, info = split
    ds = Occ3DDataset(out, info, cfg, train=False)
    item = ds[0]
    s = ds.infos[0]
    h, w = cfg.image_size
    mean, std = np.array(cfg.image_mean, np.float32), np.array(cfg.image_std, np.float32)
    for c, name in enumerate(CAMERA_NAMES):
        with Image.open(out / s["cams"][name]["data_path"]) as im:
            ref = np.asarray(im.convert("RGB").resize((w, h), Image.BILINEAR), np.float32)
        back = item["images"][c].numpy().transpose(1, 2, 0) * std + mean
        assert np.abs(back - ref).max() < 1e-3
        # 1600x900 -> 160x90 written -> 288x160 read: the rig scaled by 0.18 and 0.1778.
        k = NUSCENES_RIG[name].intrinsics.copy()
        k[0] *= w / 1600
        k[1] *= h / 900
        assert np.allclose(item["intrinsics"][c].numpy(), k, rtol=1e-5)
        assert np.allclose(item["cam2ego"][c].numpy(), NUSCENES_RIG[name].cam2ego, atol=1e-6)
    # RGB order: the per-channel means of the normalised images differ (sky is blue).
    back = item["images"].numpy() * std[None, :, None, None] + mean[None, :, None, None]
    assert back[:, 2].mean() > back[:, 0].mean()
    # sensor2lidar: each camera at its exposure (its own ego pose) in the keyframe's ego frame.
    alt = Occ3DDataset(out, info, cfg, train=False, extrinsics="sensor2lidar")[0]
    e2g = rigid_transform(s["ego2global_rotation"], s["ego2global_translation"])
    for c, name in enumerate(CAMERA_NAMES):
        cam = s["cams"][name]
        cam_e2g = rigid_transform(cam["ego2global_rotation"], cam["ego2global_translation"])
        want = np.linalg.inv(e2g) @ cam_e2g @ NUSCENES_RIG[name].cam2ego
        np.testing.assert_allclose(alt["cam2ego"][c].numpy(), want, atol=1e-5)


def test_training_points_carry_their_voxel_labels(split, cfg):
    out, info = split
    ds = Occ3DDataset(out, info, cfg, train=True, num_points=4000, jitter=0.19, seed=3)
    item = ds[0]
    pts, labels, valid = item["points"], item["labels"], item["valid"]
    assert pts.shape == (4000, 3) and pts.dtype == torch.float32
    assert labels.dtype == torch.int64 and valid.dtype == torch.bool and valid.all()
    idx = torch.floor((pts - torch.tensor([-40.0, -40.0, -1.0])) / 0.4).long()
    assert ((idx >= 0) & (idx < torch.tensor([200, 200, 16]))).all()
    sem = item["semantics"][idx[:, 0], idx[:, 1], idx[:, 2]]
    assert torch.equal(sem, labels)
    assert item["mask_camera"][idx[:, 0], idx[:, 1], idx[:, 2]].all()
    # Jitter moves points off the voxel centres, by at most 0.19 m.
    centre = (idx.float() + 0.5) * 0.4 + torch.tensor([-40.0, -40.0, -1.0])
    off = (pts - centre).abs()
    assert off.max() <= 0.19 + 1e-5 and off.mean() > 0.05
    # Reproducible per item; another epoch draws other points.
    assert torch.equal(ds[0]["points"], pts)
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["points"], pts)
    assert len(np.unique(labels.numpy())) >= 5


def test_collate(split, cfg):
    out, info = split
    ds = Occ3DDataset(out, info, cfg, train=True, num_points=256)
    batch = collate([ds[0], ds[1]])
    h, w = cfg.image_size
    assert batch["images"].shape == (2, 6, 3, h, w)
    assert batch["points"].shape == (2, 256, 3) and batch["labels"].shape == (2, 256)
    assert batch["semantics"].shape == (2, 200, 200, 16)
    assert batch["token"] == [ds.infos[0]["token"], ds.infos[1]["token"]]
    with pytest.raises(ValueError):
        collate([])


def test_pickle_infos_with_nuscenes_style_paths(split, cfg, tmp_path):
    """Real Occ3D infos: a pickled dict, './data/nuscenes/...' paths, no occ_gt_path."""
    out, info = split
    data = load_infos(info)
    for s in data["infos"]:
        del s["occ_gt_path"]
        for c in s["cams"].values():
            c["data_path"] = "./data/nuscenes/" + c["data_path"]
            c["cam_intrinsic"] = np.asarray(c["cam_intrinsic"])
    pkl = tmp_path / "infos.pkl"
    pkl.write_bytes(pickle.dumps({"infos": data["infos"], "metadata": {"version": "v1.0-trainval"}}))
    a = Occ3DDataset(out, pkl, cfg, train=False)[1]
    b = Occ3DDataset(out, info, cfg, train=False)[1]
    for k in ("images", "intrinsics", "cam2ego", "semantics", "mask_camera"):
        assert torch.equal(a[k], b[k]), k


def test_missing_files_name_the_path(split, cfg, tmp_path):
    out, info = split
    data = load_infos(info)
    data["infos"][0]["cams"]["CAM_BACK"]["data_path"] = "samples/CAM_BACK/nope.jpg"
    data["infos"][1]["occ_gt_path"] = "gts/scene-x/missing/labels.npz"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    ds = Occ3DDataset(out, bad, cfg, train=False)
    with pytest.raises(FileNotFoundError, match="nope.jpg"):
        ds[0]
    with pytest.raises(FileNotFoundError, match="missing/labels.npz"):
        ds.load_labels(1)
    with pytest.raises(FileNotFoundError, match="no_such_info.json"):
        Occ3DDataset(out, "no_such_info.json", cfg, train=False)


def test_train_region_keeps_training_points_inside_the_square(tmp_path):
    from osp_model.config import get_preset
    from osp_model.data.occ3d import Occ3DDataset
    from osp_model.data.world import generate_split

    info = generate_split(tmp_path, "train", num_scenes=1, seed=3, scale=0.1, frames_per_scene=1, keyframes_only=True)
    cfg = get_preset("tiny").replace(image_size=(64, 128))
    full = Occ3DDataset(tmp_path, info, cfg, train=True, num_points=4000, jitter=0.0)[0]
    inner = Occ3DDataset(tmp_path, info, cfg, train=True, num_points=4000, jitter=0.0, train_region=20.0)[0]
    p_full, p_in = full["points"][full["valid"]], inner["points"][inner["valid"]]
    assert p_full[:, :2].abs().max() > 20  # without the option points reach far out
    assert p_in[:, :2].abs().max() <= 10.0 and len(p_in) > 1000
