"""Camera embeddings from geometry (config camera_geometry, osp_model/camera_geometry.py): a
model that gives each camera what it is, not its slot, so that it runs on any rig, in any
order, through torch and ONNX, and trains on random rigs."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from osp_model.camera_geometry import GEOMETRY_FEATURES, MOUNT_SCALE_M, camera_geometry_features
from osp_model.checkpoint import load_model, save_checkpoint
from osp_model.config import get_preset
from osp_model.geometry import Cameras, scale_intrinsics
from osp_model.model import OSP
from osp_model.pois import box_points
from osp_model.rig import load_rig

REPO = Path(__file__).resolve().parents[1]


def tiny(**changes):
    cfg = get_preset("tiny")
    return type(cfg).from_dict({**cfg.to_dict(), "camera_embeds": False, **changes})


def rig_cameras(cfg, path: Path, order=None) -> Cameras:
    """A rig file's cameras at the model's input size (stretched), in `order` (indices)."""
    rig = load_rig(path)
    h, w = cfg.image_size
    ks = np.stack([scale_intrinsics(c.intrinsics, w / c.image_size[1], h / c.image_size[0]) for c in rig.cameras])
    order = list(range(len(rig))) if order is None else list(order)
    return Cameras.from_numpy(ks[order], rig.cam2ego[order], (h, w))


def test_features_are_each_cameras_own_mounting_and_field_of_view() -> None:
    cfg = tiny()
    cams = rig_cameras(cfg, REPO / "config" / "calibration_robot4.yaml")
    f = camera_geometry_features(cams)
    assert f.shape == (4, GEOMETRY_FEATURES) and f.dtype == torch.float32
    t = cams.cam2ego[0]
    np.testing.assert_allclose(f[:, :3], t[:, :3, 3] / MOUNT_SCALE_M, rtol=1e-6)
    np.testing.assert_allclose(f[:, 3:12].reshape(4, 3, 3), t[:, :3, :3].transpose(1, 2), rtol=1e-6)
    forward = f[:, 9:12].numpy()  # each optical axis (z) in ego: ahead, right, back, left, pitched down
    flat = forward[:, :2] / np.linalg.norm(forward[:, :2], axis=1, keepdims=True)
    np.testing.assert_allclose(flat, [[1, 0], [0, -1], [-1, 0], [0, 1]], atol=1e-6)
    assert (forward[:, 2] < 0).all()
    h, w = cfg.image_size
    np.testing.assert_allclose(f[:, 12], cams.intrinsics[0, :, 0, 0] / w, rtol=1e-6)
    # the same camera gives the same row whatever its place in the list
    swapped = camera_geometry_features(rig_cameras(cfg, REPO / "config" / "calibration_robot4.yaml", [2, 0, 3, 1]))
    torch.testing.assert_close(swapped, f[[2, 0, 3, 1]], rtol=0, atol=0)  # exact: a row per camera, no mixing


def test_a_geometry_model_is_equivariant_to_the_camera_order_and_a_slot_model_is_not() -> None:
    nuscenes = REPO / "config" / "calibration_nuscenes.yaml"
    pts = torch.as_tensor(box_points([-20.0, -20.0, -1.0, 20.0, 20.0, 3.0], 2.0))
    order = [3, 0, 5, 1, 4, 2]
    diffs = {}
    for name, cfg in (("geometry", tiny(camera_geometry=True)), ("slots", tiny(camera_embeds=True))):
        torch.manual_seed(0)
        model = OSP(cfg).eval()
        x = torch.rand(1, 6, 3, *cfg.image_size) * 2 - 1
        with torch.inference_mode():
            a = model.predict(model.encode(x, rig_cameras(cfg, nuscenes)), pts)
            b = model.predict(model.encode(x[:, order], rig_cameras(cfg, nuscenes, order)), pts)
        diffs[name] = (a.confidence - b.confidence).abs().max().item(), (a.labels != b.labels).float().mean().item()
    # float sums over the cameras in another order: equal to a few ulps, labels equal but for ties
    assert diffs["geometry"][0] < 1e-5 and diffs["geometry"][1] < 0.002, diffs
    assert diffs["slots"][0] > 1e-3, diffs  # slot embeddings follow the list: another order, another answer


def test_the_embedding_changes_the_features_by_geometry(tmp_path) -> None:
    cfg = tiny(camera_geometry=True)
    torch.manual_seed(0)
    model = OSP(cfg).eval()
    cams = rig_cameras(cfg, REPO / "config" / "calibration_robot4.yaml")
    feats = [torch.zeros(4, cfg.embed_dim, 2, 2)]
    with torch.no_grad():
        base = model.decoder.embed_features(feats, cams)[0][:, :, 0, 0]
        moved = cams.cam2ego.clone()
        moved[0, 1, :3, 3] += torch.tensor([0.0, 0.0, 1.0])  # the right camera one metre higher
        other = model.decoder.embed_features(feats, Cameras(cams.intrinsics, moved, cams.image_size))[0][:, :, 0, 0]
    assert (other[1] - base[1]).abs().max() > 1e-4
    # the other cameras keep theirs: a row per camera, but through a matmul whose kernel may
    # block rows together, so to float32 noise rather than bit for bit
    torch.testing.assert_close(other[[0, 2, 3]], base[[0, 2, 3]], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="camera_embeds .* and camera_geometry .* exclude each other"):
        tiny(camera_embeds=True, camera_geometry=True)
    # a checkpoint of it is for any rig: the node takes four cameras or eight
    from osp_ros import assembly
    from osp_ros.params import DEFAULTS

    save_checkpoint(tmp_path / "g.pt", model, cfg, {"cameras": None})
    for n in (4, 8):
        values = {**DEFAULTS, "model.checkpoint": str(tmp_path / "g.pt"), "cameras": [f"C{i}" for i in range(n)]}
        assert assembly.load_model(values)[0].trained_cameras is None


def test_onnx_export_of_a_geometry_model_equals_torch_on_a_robot(tmp_path) -> None:
    from osp_model.onnx_export import export_onnx
    from osp_model.onnx_runtime import OnnxModel

    cfg = tiny(camera_geometry=True)
    torch.manual_seed(0)
    model = OSP(cfg).eval()
    export_onnx(model, tmp_path / "onnx")
    side = json.loads((tmp_path / "onnx" / "osp_onnx.json").read_text())
    assert [i["name"] for i in side["backbone"]["inputs"]][-1] == "camera_geometry" and side["cameras"] is None
    cams = rig_cameras(cfg, REPO / "config" / "calibration_robot4.yaml")
    x = torch.rand(1, 4, 3, *cfg.image_size) * 2 - 1
    pts = torch.as_tensor(box_points([-20.0, -20.0, -1.0, 20.0, 20.0, 3.0], 2.0))
    with torch.inference_mode():
        ref = model.predict(model.encode(x, cams), pts)
    om = OnnxModel(tmp_path / "onnx", "onnxruntime", threads=1)
    om.check_cameras(["CAM_FRONT", "CAM_RIGHT", "CAM_BACK", "CAM_LEFT"])  # any names: no error
    got = om.predict(om.encode(x, cams), pts)
    # ONNX Runtime's kernels against torch's: float32 sums in another order
    np.testing.assert_allclose(np.asarray(got.confidence), ref.confidence.numpy(), atol=2e-4)
    assert (np.asarray(got.labels) == ref.labels.numpy()).mean() > 0.99


@pytest.mark.slow
def test_osp_train_on_random_rigs_with_geometry_embeddings(tmp_path) -> None:
    from osp_ros.cli import main

    world = ["world", "--out", str(tmp_path), "--split", "r", "--scenes", "2", "--frames-per-scene", "1"]
    assert main([*world, "--scale", "0.15", "--rig", "random", "--rig-seed", "6", "--keyframes-only"]) == 0
    train = ["train", "--data", str(tmp_path), "--info", "infos_r.json", "--steps", "3", "--points", "200",
             "--no-progress", "--workers", "0", "--set", "image_size=[64,96]", "--set", "embed_dim=32",
             "--set", "num_heads=2", "--set", "ffn_dim=64", "--set", "camera_embeds=false",
             "--set", "camera_geometry=true", "--out", str(tmp_path / "geo")]  # fmt: skip
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        assert main(train) == 0
    model, meta = load_model(tmp_path / "geo" / "final.pt")
    assert meta["cameras"] is None and model.trained_cameras is None and model.cfg.camera_geometry
    untrained = OSP(model.cfg).decoder.camera_geometry.state_dict()
    learned = model.decoder.camera_geometry.state_dict()
    assert any(not torch.equal(learned[k], untrained[k]) for k in learned)  # it trained


def test_a_warm_start_from_slot_embeddings_gives_every_camera_their_mean(tmp_path) -> None:
    from osp_model.train import init_from

    torch.manual_seed(0)
    slot_model = OSP(tiny(camera_embeds=True))
    state = slot_model.state_dict()
    model = OSP(tiny(camera_geometry=True))
    missing, note = init_from(model, state)
    assert missing == [] and "dropped the 6 camera slot embeddings" in note
    assert "decoder.cams_embeds" in state  # the caller's dict is left whole
    cams = rig_cameras(model.cfg, REPO / "config" / "calibration_robot4.yaml")
    with torch.no_grad():
        per_camera = model.decoder.camera_geometry(camera_geometry_features(cams))
    mean = slot_model.decoder.cams_embeds.detach().mean(0)
    torch.testing.assert_close(per_camera, mean.expand(4, -1), rtol=0, atol=1e-6)
    for key, value in model.state_dict().items():  # everything else is the slot model's
        if not key.startswith("decoder.camera_geometry."):
            assert torch.equal(value, state[key]), key
    # a model with neither embedding drops them and says so; a key of another network is refused
    _, note = init_from(OSP(tiny()), state)
    assert note == "dropped the 6 camera slot embeddings (the model has none)"
    with pytest.raises(SystemExit, match="unknown keys \\['decoder.extra'\\]"):
        init_from(OSP(tiny(camera_geometry=True)), {**state, "decoder.extra": torch.zeros(1)})
    # a slot model warm-started from a slot model keeps its slots: nothing is dropped
    same = OSP(tiny(camera_embeds=True))
    assert init_from(same, state) == ([], "")
    assert torch.equal(same.decoder.cams_embeds, slot_model.decoder.cams_embeds)
