"""`osp train` with the official recipe (DCN, augmentation, frozen stage 1) and in plugin mode
(decoder trained on a volume model's frozen backbone), in-process on a tiny generated world."""

from __future__ import annotations

import json
import math

import pytest
import torch

from osp_model import augment
from osp_model import train as train_mod
from osp_model.checkpoint import read_checkpoint, save_checkpoint
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.volume import VolumeBaseline

pytestmark = [pytest.mark.slow]

SMALL = ["embed_dim=32", "num_heads=2", "num_points=2", "ffn_dim=64", "pos_feats=8", "image_size=[64,128]"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from osp_model.data.world import generate_split

    root = tmp_path_factory.mktemp("world")
    generate_split(root, "train", num_scenes=1, seed=7, scale=0.1, frames_per_scene=12, keyframes_only=True)
    return root


def _train(world, out, *extra: str) -> int:
    return train_mod.main(
        ["--data", str(world), "--out", str(out), "--workers", "0", "--no-progress", "--ckpt-every", "0", *extra]
    )


def _log(out) -> list[dict]:
    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


def test_official_preset_trains_two_steps_with_dcn_and_augmentation(world, tmp_path, monkeypatch, capsys) -> None:
    cfg = train_mod.apply_overrides(get_preset("official_r101"), ["image_size=[64,128]"])
    assert cfg.dcn_stages == (False, False, True, True) and cfg.grid_mask_prob == 0.7 and cfg.photometric_distortion
    torch.manual_seed(0)
    init = OSP(cfg)
    save_checkpoint(tmp_path / "init.pt", init, cfg)
    calls = {"grid_mask": [], "photometric": 0}
    real_mask, real_photo = train_mod.grid_mask, augment.photometric_distortion

    def spy_mask(images, rng, prob, style):
        out = real_mask(images, rng, prob, style=style)
        calls["grid_mask"].append((prob, style))
        return out

    def spy_photo(img, rng):
        calls["photometric"] += 1
        return real_photo(img, rng)

    monkeypatch.setattr(train_mod, "grid_mask", spy_mask)
    monkeypatch.setattr(augment, "photometric_distortion", spy_photo)
    out = tmp_path / "official"
    rc = _train(
        world, out, "--preset", "official_r101", "--set", "image_size=[64,128]", "--steps", "2", "--points", "300",
        "--init", str(tmp_path / "init.pt"), "--seed", "3",
    )  # fmt: skip
    assert rc == 0
    log = _log(out)
    assert [r["step"] for r in log] == [1, 2] and all(math.isfinite(r["loss"]) for r in log)
    assert calls["grid_mask"] == [(0.7, "official")] * 2  # once per batch, the official probability and canvas
    assert calls["photometric"] == 12  # every view of both samples
    ck = read_checkpoint(out / "final.pt")
    assert ck["config"]["dcn_stages"] == [False, False, True, True] and ck["config"]["name"] == "official_r101+custom"
    # The class weights follow the data (a synthetic world: its own counts) and say so; the
    # official preset's cosine steps per epoch (2 samples: one epoch, its lr constant after warm-up
    # would be; here both steps are in the 500-step warm-up, 1/3 then 1/3 + 2/3 / 500).
    assert "class weights: data (synthetic world infos)" in capsys.readouterr().err
    assert (ck["meta"]["class_weights"], ck["meta"]["lr_schedule"]) == ("data", "epoch")
    assert [r["lr"] for r in log] == pytest.approx([2e-4 / 3, 2e-4 * (1 / 3 + 2 / 3 / 500)])
    before, after = init.state_dict(), ck["model"]
    # DCN offsets (zero at init) moved; stage 1, the stem and every frozen BN did not.
    for k in ("backbone.resnet.layer3.0.conv2.conv_offset.weight", "backbone.resnet.layer4.2.conv2.conv_offset.bias"):
        assert not torch.equal(after[k], before[k]) and float(after[k].abs().sum()) > 0, k
    frozen = [k for k in before if k.startswith(("backbone.resnet.conv1", "backbone.resnet.layer1."))]
    frozen += [k for k in before if "running_" in k or (".bn" in k and k.startswith("backbone."))]
    assert len(frozen) > 100
    for k in frozen:
        assert torch.equal(after[k], before[k]), k
    assert not torch.equal(
        after["backbone.resnet.layer2.0.conv1.weight"], before["backbone.resnet.layer2.0.conv1.weight"]
    )


def test_plugin_mode_trains_the_decoder_on_a_frozen_volume_backbone(world, tmp_path) -> None:
    cfg = train_mod.apply_overrides(get_preset("tiny"), SMALL)
    assert not cfg.frozen_bn  # trainable BN: train mode would move its running statistics
    torch.manual_seed(5)
    vol = VolumeBaseline(cfg, coarse=4)
    vol.train()
    with torch.no_grad():  # give the volume backbone's BN statistics values of its own
        vol.backbone(torch.randn(4, 3, 64, 128))
    torch.save(vol.state_dict(), tmp_path / "volume.pt")
    init = OSP(cfg)
    save_checkpoint(tmp_path / "init.pt", init, cfg)
    out = tmp_path / "plugin"
    args = ["--preset", "tiny", *sum((["--set", s] for s in SMALL), []), "--points", "500", "--lr", "1e-3"]
    rc = _train(
        world, out, *args, "--steps", "3", "--freeze-backbone", "--backbone-from", str(tmp_path / "volume.pt"),
        "--init", str(tmp_path / "init.pt"),
    )  # fmt: skip
    assert rc == 0
    ck = read_checkpoint(out / "final.pt")
    assert ck["meta"]["freeze_backbone"] is True
    vb = vol.backbone.state_dict()
    got = {k[len("backbone.") :]: v for k, v in ck["model"].items() if k.startswith("backbone.")}
    assert set(got) == set(vb) and any("running_mean" in k for k in vb)
    for k, v in vb.items():  # the volume model's backbone, bit for bit, BN statistics included
        assert torch.equal(got[k], v), k
    changed = [
        k for k, v in init.state_dict().items() if not k.startswith("backbone.") and not torch.equal(v, ck["model"][k])
    ]
    assert any(k.startswith("decoder.layers.") for k in changed) and any(k.startswith("head.") for k in changed)
    assert [g["name"] for g in ck["optimizer"]["param_groups"]] == ["rest"]  # no backbone group at all
    # Resumed, it stays frozen without the flag (the checkpoint remembers).
    rc = _train(world, out, *args, "--steps", "4", "--resume", "auto")
    assert rc == 0
    ck2 = read_checkpoint(out / "final.pt")
    assert ck2["step"] == 4 and ck2["meta"]["freeze_backbone"] is True
    for k, v in vb.items():
        assert torch.equal(ck2["model"]["backbone." + k], v), k


def test_backbone_from_a_misfit_file_is_refused(world, tmp_path, capsys) -> None:
    other = VolumeBaseline(train_mod.apply_overrides(get_preset("tiny"), [*SMALL, "embed_dim=48"]), coarse=4)
    torch.save(other.state_dict(), tmp_path / "other.pt")
    rc = _train(
        world, tmp_path / "bad", "--preset", "tiny", *sum((["--set", s] for s in SMALL), []), "--steps", "1",
        "--freeze-backbone", "--backbone-from", str(tmp_path / "other.pt"),
    )  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "--backbone-from" in err and "misshapen" in err and "backbone.fpn.lateral.0.weight" in err


def test_init_from_and_plugin_take_mmdet_checkpoints(world, tmp_path, capsys) -> None:
    from osp_model.checkpoint import official_name

    cfg = train_mod.apply_overrides(get_preset("tiny"), SMALL)
    torch.manual_seed(2)
    src = OSP(cfg)
    state = {official_name(k): v for k, v in src.state_dict().items() if k.startswith("backbone.")}
    state["pts_bbox_head.cls_convs.0.conv.weight"] = torch.zeros(3)  # an FCOS3D head: ignored
    torch.save({"meta": {}, "state_dict": state}, tmp_path / "fcos3d.pth")
    small = sum((["--set", s] for s in SMALL), [])
    out = tmp_path / "init_from"
    rc = _train(world, out, "--preset", "tiny", *small, "--points", "200", "--steps", "1", "--lr", "0",
                "--init-from", str(tmp_path / "fcos3d.pth"))  # fmt: skip
    assert rc == 0
    err = capsys.readouterr().err
    n = len(state) - 1
    assert f"copied {n} tensors" in err and "ignored 1 keys that fit nothing here: pts_bbox_head" in err
    ck = read_checkpoint(out / "final.pt")
    assert ck["meta"]["init_from"].startswith(f"copied {n} tensors")
    w = "backbone.resnet.layer1.0.conv1.weight"
    assert torch.equal(ck["model"][w], src.state_dict()[w])  # lr 0: the copied weights as they came
    out = tmp_path / "plugin"
    rc = _train(world, out, "--preset", "tiny", *small, "--points", "200", "--steps", "1",
                "--plugin", str(tmp_path / "fcos3d.pth"))  # fmt: skip
    assert rc == 0
    ck = read_checkpoint(out / "final.pt")
    assert ck["meta"]["freeze_backbone"] is True and ck["meta"]["backbone_from"].endswith("fcos3d.pth")
    assert torch.equal(ck["model"][w], src.state_dict()[w])
