"""The official recipe's small details: class weights that follow the data, the official
initialisation, the per-epoch cosine, the padding of frames with few visible voxels and the
GridMask canvas (hustvl/osp and mmcv 1.4 as the reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from osp_model.augment import grid_mask
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.pois import sample_training_points
from osp_model.train import class_weight_source, lr_factor_by_epoch

SMALL = dict(embed_dim=32, num_heads=2, num_points=2, ffn_dim=64, pos_feats=8, image_size=(64, 128))


@pytest.mark.parametrize(
    ("metadata", "expected"),
    [
        ({"generator": "osp_model.data.world", "version": "synthetic"}, "data"),
        ({"generator": "osp nuscenes-infos", "version": "v1.0-trainval"}, "nuscenes"),
        ({"version": "v1.0-mini"}, "nuscenes"),  # the BEVFormer / Occ3D tooling's pickle infos
        ({}, "data"),
    ],
)
def test_class_weights_auto_follow_the_data(metadata, expected) -> None:
    kind, why = class_weight_source("auto", metadata)
    assert kind == expected and why
    assert class_weight_source("none", {"version": "v1.0-trainval"}) == ("none", "asked for")


def test_official_presets_take_the_official_details_and_tiny_keeps_its_own() -> None:
    for name in ("official_r101", "official_r101_full"):
        cfg = get_preset(name)
        assert (cfg.init, cfg.lr_schedule, cfg.pad_invisible, cfg.grid_mask_style) == (
            "official",
            "epoch",
            "official",
            "official",
        )
    tiny = get_preset("tiny")
    assert (tiny.init, tiny.lr_schedule, tiny.pad_invisible, tiny.grid_mask_style) == ("osp", "iter", "ignore", "osp")
    with pytest.raises(ValueError, match="lr_schedule"):
        tiny.replace(lr_schedule="step")


def _xavier_bound(p: torch.Tensor) -> float:
    fan_out, fan_in = p.shape[0], p.shape[1] * (p[0][0].numel() if p.dim() > 2 else 1)
    return math.sqrt(6.0 / (fan_in + fan_out))


def test_official_init_is_xavier_on_every_matrix_of_the_decoder_and_head() -> None:
    torch.manual_seed(0)
    ours = OSP(get_preset("tiny").replace(**SMALL))
    torch.manual_seed(0)
    off = OSP(get_preset("tiny").replace(init="official", **SMALL))
    a_ours, a_off = ours.decoder.layers[0].attn, off.decoder.layers[0].attn
    assert float(a_ours.sampling_offsets.weight.detach().abs().max()) == 0.0  # osp: zero offsets at start
    matrices = {
        "sampling_offsets": a_off.sampling_offsets.weight,
        "attention_weights": a_off.attention_weights.weight,
        "ffn": off.decoder.layers[1].ffn[0].weight,
        "group_offsets": off.decoder.group_offsets.weight,
        "head": off.head.mlp[6].weight,
    }
    for name, w in matrices.items():
        bound = _xavier_bound(w)
        assert float(w.detach().abs().max()) <= bound + 1e-7, name
        assert float(w.detach().abs().max()) > 0.8 * bound, name  # a uniform draw of >= 96 values fills its range
    # Biases keep what the constructors give: the offsets' fan, zero attention logits, -1 m.
    assert torch.equal(a_off.sampling_offsets.bias, a_ours.sampling_offsets.bias)
    assert float(a_off.attention_weights.bias.detach().abs().max()) == 0.0
    assert torch.equal(off.decoder.group_offsets.bias, torch.full((3,), -1.0))
    # The query position MLP sits outside the official init_weights: PyTorch's default bound 1/sqrt(fan_in).
    pw = off.decoder.pos_encoder.mlp[0].weight
    assert float(pw.detach().abs().max()) <= 1 / math.sqrt(pw.shape[1]) + 1e-7 < _xavier_bound(pw)
    # Embeddings N(0, 1), the backbone untouched by the decoder's init.
    assert 0.7 < float(off.decoder.cams_embeds.detach().std()) < 1.3
    assert torch.equal(
        ours.backbone.fpn.state_dict()["lateral.0.weight"], off.backbone.fpn.state_dict()["lateral.0.weight"]
    )


def test_per_epoch_cosine_is_mmcvs() -> None:
    # 10 steps per epoch, 40 steps = 4 epochs, warm-up 5 iterations from 1/3, down to 1e-3.
    f = [lr_factor_by_epoch(s, 40, 10, 5, 1 / 3, 1e-3) for s in range(40)]
    cos = [1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * e / 4)) for e in range(4)]
    assert f[0] == pytest.approx(1 / 3) and f[4] == pytest.approx(1 / 3 + (2 / 3) * 4 / 5)
    for e in range(4):  # constant within each epoch after the warm-up
        assert f[max(5, 10 * e) : 10 * e + 10] == pytest.approx([cos[e]] * (10 - max(0, 5 - 10 * e)))
    assert f[39] == pytest.approx(0.5 * (1 + math.cos(3 * math.pi / 4)), abs=1e-3)  # epoch 3 of 4, not the end
    # A warm-up longer than an epoch ramps on the second epoch's cosine value.
    assert lr_factor_by_epoch(12, 40, 10, 20, 0.5, 0.0) == pytest.approx(cos_e(1, 4) * (0.5 + 0.5 * 12 / 20))


def cos_e(e: int, epochs: int) -> float:
    return 0.5 * (1 + math.cos(math.pi * e / epochs))


def test_official_padding_takes_the_first_invisible_voxels_with_their_labels() -> None:
    sem = np.arange(4 * 4 * 2).reshape(4, 4, 2) % 17
    mask = np.zeros((4, 4, 2), bool)
    mask[1, 2, 1] = mask[3, 0, 0] = True  # two visible voxels: flat 13 and 24
    rng = np.random.default_rng(0)
    pts, labels, valid = sample_training_points(sem, mask, 6, 0.0, rng, (0, 0, 0, 1.6, 1.6, 0.8), 0.4, pad="official")
    flat = sem.reshape(-1)
    assert sorted(labels[:2].tolist()) == sorted([flat[13], flat[24]]) and valid.tolist() == [True] * 2 + [False] * 4
    assert labels[2:].tolist() == flat[[0, 1, 2, 3]].tolist()  # grid order, their own labels
    np.testing.assert_allclose(pts[2], [0.2, 0.2, 0.2], atol=1e-6)  # voxel 0's centre
    _, labels, valid = sample_training_points(sem, mask, 6, 0.0, rng, (0, 0, 0, 1.6, 1.6, 0.8), 0.4)
    assert labels[~valid].tolist() == [255] * 4  # osp's default: ignored
    with pytest.raises(ValueError, match="pad"):
        sample_training_points(sem, mask, 6, 0.0, rng, (0, 0, 0, 1.6, 1.6, 0.8), 0.4, pad="first")


def _official_gridmask_rows(n: int, d: int, keep: int, start: int) -> np.ndarray:
    """The official loop (BEVFormer's GridMask, one axis): zero stripes on ones, flip, crop."""
    big = int(1.5 * n)
    m = np.ones(big, np.float32)
    for i in range(big // d):
        s = d * i + start
        m[s : min(s + keep, big)] = 0
    lo = (big - n) // 2
    return (1 - m[lo : lo + n]).astype(bool)


def _longest_gap(kept: np.ndarray) -> int:
    runs, run = [0], 0
    for k in kept:
        run = 0 if k else run + 1
        runs.append(run)
    return max(runs)


def test_official_grid_mask_draws_on_a_larger_canvas_and_crops() -> None:
    images = torch.ones(2, 1, 40, 64)
    edge_gaps = 0
    for seed in range(60):
        out = grid_mask(images, np.random.default_rng(seed), prob=1.0, style="official")
        rng = np.random.default_rng(seed)
        rng.random()
        d = int(rng.integers(2, 40))
        keep = min(max(int(d * 0.5 + 0.5), 1), d - 1)
        rows = _official_gridmask_rows(40, d, keep, int(rng.integers(d)))
        cols = _official_gridmask_rows(64, d, keep, int(rng.integers(d)))
        expected = torch.from_numpy(rows[:, None] | cols[None, :]).float()
        assert torch.equal(out[0, 0], expected) and torch.equal(out[1, 0], expected), seed
        # Periodic stripes never leave more than d - keep lines in a row unkept; where the
        # canvas's last stripe ends before the crop does, an edge band longer than that is left.
        edge_gaps += int(_longest_gap(rows) > d - keep)
    assert edge_gaps > 0
    with pytest.raises(ValueError, match="style"):
        grid_mask(images, np.random.default_rng(0), style="rotated")


def test_the_four_level_variant_at_0_8_scale_takes_fcos3ds_neck_inputs() -> None:
    from osp_model.train import apply_overrides

    cfg = apply_overrides(get_preset("official_r101"), ["fpn_stages=[1,2,3]", "num_levels=4"])
    assert cfg.image_size == (736, 1280) and cfg.resize == "fit_pad"
    fpn = OSP(cfg).backbone.fpn
    # FCOS3D's FPN (start_level 1 of [256, 512, 1024, 2048]) has these laterals: all shapes agree.
    assert [tuple(m.weight.shape) for m in fpn.lateral] == [(256, 512, 1, 1), (256, 1024, 1, 1), (256, 2048, 1, 1)]
    assert len(fpn.output) == 4
