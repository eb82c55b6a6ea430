"""The plugin as a tool: `osp train --volume` (the volume model), `osp train --plugin VOLUME`
(OSP's decoder on its frozen backbone) and `osp eval --plugin VOLUME` (every selection rule),
in-process on a tiny generated world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osp_model import evaluate as eval_mod
from osp_model import train as train_mod
from osp_model.checkpoint import CheckpointError, load_model, read_checkpoint
from osp_model.config import get_preset
from osp_model.data.occ3d import Occ3DDataset
from osp_model.evaluate import scored_voxels
from osp_model.geometry import Cameras
from osp_model.metrics import OccupancyMetric
from osp_model.plugin_eval import Rule, evaluate_plugin
from osp_model.volume import OSPPlugin, load_volume_model

pytestmark = [pytest.mark.slow]

SMALL = ["embed_dim=32", "num_heads=2", "num_points=2", "ffn_dim=64", "pos_feats=8", "image_size=[64,128]"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from osp_model.data.world import generate_split

    root = tmp_path_factory.mktemp("plugin_world")
    generate_split(root, "train", num_scenes=1, seed=5, scale=0.1, frames_per_scene=12, keyframes_only=True)
    common = ["--data", str(root), "--workers", "0", "--no-progress", "--ckpt-every", "0", "--preset", "tiny"]
    common += sum((["--set", s] for s in SMALL), []) + ["--points", "400", "--lr", "1e-3"]
    assert train_mod.main([*common, "--out", str(root / "vol"), "--volume", "--steps", "3"]) == 0
    vol = root / "vol" / "final.pt"
    assert train_mod.main([*common, "--out", str(root / "osp"), "--plugin", str(vol), "--steps", "2"]) == 0
    return root, vol, root / "osp" / "final.pt"


def test_volume_training_writes_a_volume_model_and_the_plugin_sits_on_its_backbone(trained) -> None:
    root, vol_path, osp_path = trained
    ck = read_checkpoint(vol_path)
    assert ck["meta"]["model"] == "volume" and ck["meta"]["volume"]["coarse"] == 2
    assert [r["step"] for r in _log(root / "vol")] == [1, 2, 3]
    volume = load_volume_model(vol_path)
    first = read_checkpoint(vol_path)["model"]["head.0.weight"]
    assert torch.equal(volume.head[0].weight, first)
    with pytest.raises(CheckpointError, match="volume model"):
        load_model(vol_path)  # not an OSP checkpoint: says where it goes
    osp, meta = load_model(osp_path)
    assert meta["freeze_backbone"] is True
    for k, v in volume.backbone.state_dict().items():
        assert torch.equal(osp.backbone.state_dict()[k], v), k


def _log(out):
    import json

    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


def test_plugin_eval_scores_each_rule_as_the_plugin_refines(trained) -> None:
    root, vol_path, osp_path = trained
    volume, (osp, _) = load_volume_model(vol_path), load_model(osp_path)
    ds = Occ3DDataset(root, root / "infos_train.json", osp.cfg, train=False)
    rules = ["volume", "osp", "threshold:0.9", "fraction:0.2", "region:20", "region:20+fraction:0.5",
             "region:20+threshold:0.9"]  # fmt: skip
    res = evaluate_plugin(volume, osp, ds, torch.device("cpu"), rules, max_frames=1)
    rows = {r["rule"]: r for r in res["rows"]}
    assert list(rows) == rules and res["frames"] == 1
    assert rows["fraction:0.2"]["refined_share"] == pytest.approx(0.2, abs=1e-4)
    assert rows["region:20"]["refined_share"] == pytest.approx(50 * 50 * 16 / (200 * 200 * 16))
    assert rows["region:20+fraction:0.5"]["refined_share"] == pytest.approx(25 * 50 * 16 / (200 * 200 * 16), abs=1e-4)
    # The same numbers from the plugin's own refine on the whole grid and from the volume alone
    # (the region keeps OSP's work small: an untrained volume is unsure of every voxel).
    plugin = OSPPlugin(osp)
    expect = {r: OccupancyMetric() for r in ("volume", "region:20+threshold:0.9", "region:20")}
    for i in range(1):
        item = ds[i]
        mask, sem, _ = scored_voxels(item, np.ones(sem_shape(item), bool))
        cams = Cameras(item["intrinsics"][None], item["cam2ego"][None], tuple(osp.cfg.image_size))
        with torch.inference_mode():
            frame = volume.volume_frame(item["images"][None], cams)
        expect["volume"].update(frame.frame_logits(0).argmax(-1).numpy(), sem, mask)
        box = [-10, -10, -1, 10, 10, 5.4]
        expect["region:20+threshold:0.9"].update(plugin.refine(frame, threshold=0.9, region=box).labels, sem, mask)
        expect["region:20"].update(plugin.refine(frame, threshold=None, region=box).labels, sem, mask)
    for rule, m in expect.items():
        assert rows[rule]["mIoU"] == pytest.approx(m.summary()["mIoU"], abs=1e-6), rule
        assert rows[rule]["geometric_IoU"] == pytest.approx(m.summary()["geometric_IoU"], abs=1e-6), rule


def sem_shape(item) -> tuple[int, ...]:
    return tuple(np.asarray(item["semantics"]).shape)


def _eval(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="osp eval")
    eval_mod.add_arguments(p)
    return eval_mod.run(p.parse_args(argv))


def test_osp_eval_plugin_cli_and_its_refusals(trained, tmp_path, capsys) -> None:
    root, vol_path, osp_path = trained
    base = ["--data", str(root), "--info", "infos_train.json", "--max-frames", "1"]
    rc = _eval([*base, "--checkpoint", str(osp_path), "--plugin", str(vol_path), "--rules", "volume",
                        "region:40", "--json", str(tmp_path / "p.json")])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0 and "| region:40 |" in out and (tmp_path / "p.json").exists()
    # An OSP that did not learn on this volume model's backbone is refused.
    cfg = train_mod.apply_overrides(get_preset("tiny"), SMALL)
    from osp_model.checkpoint import save_checkpoint
    from osp_model.model import OSP

    save_checkpoint(tmp_path / "other.pt", OSP(cfg), cfg)
    rc = _eval([*base, "--checkpoint", str(tmp_path / "other.pt"), "--plugin", str(vol_path)])
    assert rc == 2 and "not the volume model's" in capsys.readouterr().err
    assert _eval([*base, "--plugin", str(vol_path), "--region", "20"]) == 2
    assert "--region do not apply to --plugin" in capsys.readouterr().err
    assert _eval([*base, "--plugin", str(vol_path), "--runtime", "onnxruntime", "--onnx", str(tmp_path)]) == 2
    assert "--onnx, --runtime do not apply to --plugin" in capsys.readouterr().err  # refused, never ignored
    with pytest.raises(ValueError, match="expected volume, osp"):
        Rule.parse("region40")
