"""Checkpoints: round trip, refusals with clear errors, and the external key maps."""

import pickle

import pytest
import torch

from osp_model.checkpoint import (
    CheckpointError,
    load_external_weights,
    load_model,
    map_official_osp,
    map_torchvision_resnet,
    read_checkpoint,
    save_checkpoint,
)
from osp_model.config import OSPConfig
from osp_model.model import OSP

CFG = OSPConfig(
    name="ckpt_test",
    depth=18,
    num_levels=4,
    embed_dim=32,
    num_heads=2,
    num_points=2,
    ffn_dim=64,
    pos_feats=8,
    image_size=(64, 96),
)


def test_round_trip(tmp_path):
    torch.manual_seed(0)
    m = OSP(CFG)
    path = tmp_path / "m.pt"
    save_checkpoint(path, m, CFG, meta={"seed": 3, "steps": 10})
    m2, meta = load_model(path)
    assert meta == {"seed": 3, "steps": 10}
    assert m2.cfg == CFG
    for (k, v), (k2, v2) in zip(m.state_dict().items(), m2.state_dict().items(), strict=False):
        assert k == k2 and torch.equal(v, v2)
    with pytest.raises(CheckpointError, match="expected 'tiny'"):
        load_model(path, expect_preset="tiny")


def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "nope.pt")
    good = tmp_path / "good.pt"
    save_checkpoint(good, OSP(CFG), CFG)
    data = good.read_bytes()
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        read_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not an osp checkpoint"):
        read_checkpoint(other)


class _Evil:
    def __reduce__(self):
        return (exec, ("open('/tmp/osp_pwned', 'w').write('x')",))


def test_pickle_with_code_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "osp", "version": 1, "config": CFG.to_dict(), "model": {}, "payload": _Evil()}, path)
    with pytest.raises(CheckpointError, match="arbitrary code"):
        read_checkpoint(path)
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(CheckpointError):
        read_checkpoint(raw)
    import os

    assert not os.path.exists("/tmp/osp_pwned")


def test_wrong_shapes_for_preset_are_refused(tmp_path):
    m = OSP(CFG)
    path = tmp_path / "m.pt"
    torch.save(
        {
            "format": "osp",
            "version": 1,
            "config": CFG.replace(embed_dim=64, ffn_dim=128).to_dict(),
            "model": m.state_dict(),
        },
        path,
    )
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(path)


def _official_state_dict(cfg: OSPConfig) -> dict:
    """A state dict spelled the way the official hustvl/osp (mmdet3d) model names it."""
    ours = OSP(cfg).state_dict()
    sd = {}
    for k, v in ours.items():
        if k.startswith("backbone.resnet."):
            sd["img_backbone." + k[len("backbone.resnet.") :]] = torch.randn_like(v.float()).to(v.dtype)
            if k.endswith("running_var"):
                sd["img_backbone." + k[len("backbone.resnet.") : -len("running_var")] + "num_batches_tracked"] = (
                    torch.tensor(0)
                )
    e, f = cfg.embed_dim, cfg.ffn_dim
    for i, c in enumerate((128, 256, 512)):
        sd[f"img_neck.lateral_convs.{i}.conv.weight"] = torch.randn(e, c, 1, 1)
        sd[f"img_neck.lateral_convs.{i}.conv.bias"] = torch.randn(e)
    for i in range(cfg.num_levels):
        sd[f"img_neck.fpn_convs.{i}.conv.weight"] = torch.randn(e, e, 3, 3)
        sd[f"img_neck.fpn_convs.{i}.conv.bias"] = torch.randn(e)
    head = "pts_bbox_head."
    sd[head + "query_embedding.0.weight"] = torch.randn(e, 3 * cfg.pos_feats)
    sd[head + "query_embedding.0.bias"] = torch.randn(e)
    sd[head + "query_embedding.2.weight"] = torch.randn(e, e)
    sd[head + "query_embedding.2.bias"] = torch.randn(e)
    enc = head + "transformer.encoder."
    sd[enc + "sampling_offsets_3d.weight"] = torch.randn(3, e)
    sd[enc + "sampling_offsets_3d.bias"] = torch.randn(3)
    hlp = cfg.num_heads * cfg.num_levels * cfg.num_points
    for n in range(cfg.num_layers):
        lay = f"{enc}layers.{n}."
        da = lay + "attentions.0.deformable_attention."
        sd[da + "sampling_offsets.weight"] = torch.randn(hlp * 2, e)
        sd[da + "sampling_offsets.bias"] = torch.randn(hlp * 2)
        sd[da + "attention_weights.weight"] = torch.randn(hlp, e)
        sd[da + "attention_weights.bias"] = torch.randn(hlp)
        sd[da + "value_proj.weight"] = torch.randn(e, e)
        sd[da + "value_proj.bias"] = torch.randn(e)
        sd[lay + "attentions.0.output_proj.weight"] = torch.randn(e, e)
        sd[lay + "attentions.0.output_proj.bias"] = torch.randn(e)
        for j in (0, 1):
            sd[lay + f"norms.{j}.weight"] = torch.randn(e)
            sd[lay + f"norms.{j}.bias"] = torch.randn(e)
        sd[lay + "ffns.0.layers.0.0.weight"] = torch.randn(f, e)
        sd[lay + "ffns.0.layers.0.0.bias"] = torch.randn(f)
        sd[lay + "ffns.0.layers.1.weight"] = torch.randn(e, f)
        sd[lay + "ffns.0.layers.1.bias"] = torch.randn(e)
    pp = head + "transformer.point_predicter."
    for i, shape in ((0, (e, e)), (1, (e,)), (3, (e, e)), (4, (e,)), (6, (cfg.num_classes, e))):
        sd[pp + f"{i}.weight"] = torch.randn(*shape)
        sd[pp + f"{i}.bias"] = torch.randn(shape[0])
    # Parts of the official model that the point path does not use.
    sd[head + "bev_embedding.weight"] = torch.randn(4, e)
    sd[head + "transformer.predicter.0.weight"] = torch.randn(4, 4)
    return sd


def test_official_key_map_loads_strict(tmp_path):
    sd = _official_state_dict(CFG)
    mapped, skipped = map_official_osp(sd)
    # The BN step counters of the frozen backbone are skipped too (tests/test_official_checkpoint.py).
    assert sorted(k for k in skipped if not k.endswith("num_batches_tracked")) == [
        "pts_bbox_head.bev_embedding.weight",
        "pts_bbox_head.transformer.predicter.0.weight",
    ]
    m = OSP(CFG)
    m.load_state_dict(mapped, strict=True)
    key = "pts_bbox_head.transformer.encoder.layers.2.attentions.0.deformable_attention.sampling_offsets.weight"
    assert torch.equal(m.decoder.layers[2].attn.sampling_offsets.weight, sd[key])
    assert torch.equal(m.head.mlp[6].weight, sd["pts_bbox_head.transformer.point_predicter.6.weight"])
    assert torch.equal(m.decoder.group_offsets.bias, sd["pts_bbox_head.transformer.encoder.sampling_offsets_3d.bias"])
    # Through a file, as a user would, wrapped the mmcv way.
    path = tmp_path / "official.pth"
    torch.save({"state_dict": sd, "meta": {"epoch": 24}}, path)
    assert load_external_weights(OSP(CFG), path, "official", strict=True) == []
    sd["pts_bbox_head.something_new.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match="no mapping: pts_bbox_head.something_new.weight"):
        map_official_osp(sd)


def test_torchvision_resnet_keys_map():
    m = OSP(CFG)
    tv = {
        k[len("backbone.resnet.") :]: v.clone() for k, v in m.state_dict().items() if k.startswith("backbone.resnet.")
    }
    tv["fc.weight"] = torch.zeros(1000, 512)
    tv["fc.bias"] = torch.zeros(1000)
    for k in [k for k in tv if k.endswith("running_mean")]:
        tv[k[: -len("running_mean")] + "num_batches_tracked"] = torch.tensor(7)
    mapped = map_torchvision_resnet(tv)
    assert "backbone.resnet.fc.weight" not in mapped
    res = OSP(CFG).load_state_dict(mapped, strict=False)
    assert not res.unexpected_keys
    assert all(not k.startswith("backbone.resnet.") for k in res.missing_keys)


def test_export_slim_half_checkpoint(tmp_path):
    torch.manual_seed(0)
    m = OSP(CFG)
    full = tmp_path / "full.pt"
    save_checkpoint(full, m, CFG, meta={"seed": 1}, optimizer={"state": {}, "param_groups": []}, step=7)
    from osp_model.checkpoint import export_checkpoint

    slim = export_checkpoint(full, tmp_path / "slim.pt")
    data = read_checkpoint(slim)
    assert "optimizer" not in data and "step" not in data
    assert data["meta"]["seed"] == 1 and data["meta"]["stored_dtype"] == "float16"
    assert all(v.dtype == torch.float16 for v in data["model"].values() if v.is_floating_point())
    m2, _ = load_model(slim)
    w, w2 = m.head.mlp[0].weight, m2.head.mlp[0].weight
    assert w2.dtype == torch.float32 and torch.allclose(w, w2, atol=1e-3) and not torch.equal(w, w2)
    assert slim.stat().st_size < 0.6 * full.stat().st_size
