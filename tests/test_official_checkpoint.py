"""A complete official-format (hustvl/osp) state dict loads, strictly, into the matching preset.

The key lists with shapes are fixtures derived from the official module definitions
(tests/helpers/official_keys.py explains how): osp.py -> official_r101, osp_minibatch.py ->
official_r101_full. Random tensors with exactly those keys and shapes must load with
nothing missing and nothing unexplained; every skipped key has its reason; a missing or an
extra key fails with its official name.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from osp_model.checkpoint import (
    OFFICIAL_SKIPPED,
    CheckpointError,
    load_external_weights,
    load_official_osp,
    map_official_osp,
    official_name,
    official_skip_reason,
)
from osp_model.config import get_preset
from osp_model.geometry import Cameras
from osp_model.model import OSP
from osp_model.pois import grid_centers
from osp_model.rig import rig_arrays

from helpers.official_keys import CONFIGS, load_fixture, official_keys

# Tests that build the two ResNet-101 models and their random weights are marked slow.

PRESET_OF = {"osp": "official_r101", "osp_minibatch": "official_r101_full"}


def random_state(keys: dict[str, list[int]], seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in keys.items():
        if k.endswith("num_batches_tracked"):
            out[k] = torch.tensor(12345, dtype=torch.int64)
        elif k.endswith("running_var"):
            out[k] = torch.rand(shape, generator=gen) + 0.5
        else:
            out[k] = torch.randn(shape, generator=gen)
    return out


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def official(request):
    name = request.param
    keys = load_fixture(name)
    return name, keys, random_state(keys), OSP(get_preset(PRESET_OF[name]))


def test_fixtures_are_what_the_generator_writes() -> None:
    for name in CONFIGS:
        assert load_fixture(name) == official_keys(name), f"rerun tests/helpers/official_keys.py ({name})"
    a, b = load_fixture("osp"), load_fixture("osp_minibatch")
    # The two configs differ exactly where their recipes do: FPN inputs/levels and the
    # attention's per-level offsets and weights.
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    assert {re.sub(r"\.\d+\.", ".N.", k) for k in diff} == {
        "img_neck.lateral_convs.N.conv.weight",
        "img_neck.lateral_convs.N.conv.bias",
        "img_neck.fpn_convs.N.conv.weight",
        "img_neck.fpn_convs.N.conv.bias",
        "pts_bbox_head.transformer.encoder.layers.N.attentions.N.deformable_attention.sampling_offsets.weight",
        "pts_bbox_head.transformer.encoder.layers.N.attentions.N.deformable_attention.sampling_offsets.bias",
        "pts_bbox_head.transformer.encoder.layers.N.attentions.N.deformable_attention.attention_weights.weight",
        "pts_bbox_head.transformer.encoder.layers.N.attentions.N.deformable_attention.attention_weights.bias",
    }
    assert a["img_backbone.layer3.22.conv2.conv_offset.weight"] == [27, 256, 3, 3]
    assert a["img_backbone.layer4.0.conv2.conv_offset.bias"] == [27]
    assert "img_backbone.layer2.0.conv2.conv_offset.weight" not in a


@pytest.mark.slow
def test_complete_state_dict_loads_strict_into_the_matching_preset(official) -> None:
    name, keys, state, model = official
    mapped, skipped = map_official_osp(state)
    model.load_state_dict(mapped, strict=True)  # nothing missing, nothing unexpected
    assert len(mapped) + len(skipped) == len(keys)
    ours = model.state_dict()
    for k, v in mapped.items():  # the values landed where they belong
        assert torch.equal(ours[k], v), k
        assert official_name(k) in state and torch.equal(state[official_name(k)], v), k
    assert torch.equal(
        model.backbone.resnet.layer3[7].conv2.conv_offset.weight,
        state["img_backbone.layer3.7.conv2.conv_offset.weight"],
    )
    lvl = get_preset(PRESET_OF[name]).num_levels
    assert torch.equal(model.backbone.fpn.output[lvl - 1].bias, state[f"img_neck.fpn_convs.{lvl - 1}.conv.bias"])
    assert torch.equal(model.decoder.level_embeds, state["pts_bbox_head.transformer.level_embeds"])
    assert torch.equal(model.decoder.pos_encoder.mlp[2].weight, state["pts_bbox_head.query_embedding.2.weight"])
    # load_official_osp: the same, with nothing left unset.
    fresh = OSP(get_preset(PRESET_OF[name]))
    assert load_official_osp(fresh, state) == []
    assert torch.equal(fresh.head.mlp[6].weight, state["pts_bbox_head.transformer.point_predicter.6.weight"])


@pytest.mark.slow
def test_every_skipped_key_is_listed_with_its_reason(official) -> None:
    _, keys, state, _ = official
    mapped, skipped = map_official_osp(state)
    assert all(official_skip_reason(k) for k in skipped)
    used = {official_name(k) for k in mapped}
    assert set(skipped) == set(keys) - used  # skipped = exactly what is not loaded
    must_skip = [
        "pts_bbox_head.transformer.encoder.bev_weight",
        "pts_bbox_head.transformer.encoder.value_proj.weight",
        "pts_bbox_head.transformer.encoder.occ_bev_attn.in_proj_weight",
        "pts_bbox_head.transformer.encoder.occ_bev_attn.out_proj.bias",
        "pts_bbox_head.bev_embedding.weight",
        "pts_bbox_head.positional_encoding.row_embed.weight",
        "pts_bbox_head.transformer.decoder.0.conv.weight",
        "pts_bbox_head.transformer.decoder.1.bn.running_var",
        "pts_bbox_head.transformer.predicter.2.weight",
        "pts_bbox_head.transformer.can_bus_mlp.norm.weight",
        "pts_bbox_head.feat_adapt_pos3d.0.weight",
        "pts_bbox_head.feat_position_encoder.4.bias",
        "img_backbone.layer3.3.bn2.num_batches_tracked",
    ]
    assert set(must_skip) <= set(skipped)
    # No skipped key is one the point path reads.
    for k in skipped:
        assert not k.startswith(("pts_bbox_head.query_embedding", "pts_bbox_head.transformer.point_predicter"))
        assert ".encoder.layers." not in k and "embeds" not in k


def test_every_skip_pattern_matches_something() -> None:
    all_keys = set(load_fixture("osp")) | set(load_fixture("osp_minibatch"))
    for pat, why in OFFICIAL_SKIPPED:
        assert why and any(re.fullmatch(pat, k) for k in all_keys), pat


@pytest.mark.slow
def test_missing_and_extra_keys_fail_with_their_names(official) -> None:
    name, _, state, model = official
    gone = "img_backbone.layer3.5.conv2.conv_offset.weight"
    partial = {k: v for k, v in state.items() if k != gone}
    with pytest.raises(CheckpointError, match=re.escape(gone)):
        load_official_osp(model, partial)
    mapped, _ = map_official_osp(partial)
    with pytest.raises(RuntimeError, match=re.escape("backbone.resnet.layer3.5.conv2.conv_offset.weight")):
        model.load_state_dict(mapped, strict=True)
    # Without strict, the unset weight is reported.
    assert load_official_osp(model, partial, strict=False) == ["backbone.resnet.layer3.5.conv2.conv_offset.weight"]
    # A key of a bigger model (a fourth encoder layer) maps, but onto nothing here.
    extra = "pts_bbox_head.transformer.encoder.layers.3.norms.0.weight"
    with pytest.raises(CheckpointError, match=re.escape(extra)):
        load_official_osp(model, {**state, extra: torch.zeros(256)})
    # A key nobody knows.
    with pytest.raises(CheckpointError, match=re.escape("pts_bbox_head.transformer.mystery.weight")):
        map_official_osp({**state, "pts_bbox_head.transformer.mystery.weight": torch.zeros(1)})


@pytest.mark.slow
def test_a_config_does_not_load_into_the_other_preset(official) -> None:
    name, _, state, _ = official
    other = OSP(get_preset(PRESET_OF["osp" if name == "osp_minibatch" else "osp_minibatch"]))
    with pytest.raises(CheckpointError) as err:
        load_official_osp(other, state)
    msg = str(err.value)
    # The attention's per-level layers and the FPN's lateral convs are named, with both shapes.
    assert "layers.2.attentions.0.deformable_attention.sampling_offsets.weight" in msg
    if name == "osp":
        assert "img_neck.lateral_convs.0.conv.weight (256, 1024, 1, 1) vs (256, 512, 1, 1)" in msg
    else:  # osp_minibatch has a third lateral conv and a fourth level osp.py's model lacks
        assert "img_neck.lateral_convs.2.conv.weight" in msg and "img_neck.fpn_convs.3.conv.weight" in msg


@pytest.mark.slow
def test_dcn_offsets_need_a_dcn_preset_and_legacy_names_load(official, tmp_path) -> None:
    name, _, state, _ = official
    plain = OSP(get_preset(PRESET_OF[name]).replace(dcn_stages=(False,) * 4))
    with pytest.raises(CheckpointError, match=re.escape("img_backbone.layer3.0.conv2.conv_offset.weight")):
        load_official_osp(plain, state)
    # mmcv's old name for the offset conv (ModulatedDeformConvPack version 1): conv2_offset.
    legacy = {re.sub(r"\.conv2\.conv_offset\.", ".conv2_offset.", k): v for k, v in state.items()}
    assert "img_backbone.layer4.2.conv2_offset.bias" in legacy
    model = OSP(get_preset(PRESET_OF[name]))
    assert load_official_osp(model, legacy) == []
    assert torch.equal(
        model.backbone.resnet.layer4[2].conv2.conv_offset.bias, state["img_backbone.layer4.2.conv2.conv_offset.bias"]
    )
    # Through a file wrapped the mmcv way, as a user has it.
    path = tmp_path / f"{name}.pth"
    torch.save({"meta": {"epoch": 24}, "state_dict": state}, path)
    assert load_external_weights(OSP(get_preset(PRESET_OF[name])), path, kind="official", strict=True) == []


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["official_r101", "official_r101_full"])
def test_forward_uses_every_mapped_parameter(preset) -> None:
    """At a small image size: every parameter the map fills gets a gradient (frozen ones
    unfrozen for the check), except level-embedding rows beyond the preset's levels, which
    the official model never reads either."""
    cfg = get_preset(preset).replace(image_size=(64, 128))
    torch.manual_seed(0)
    model = OSP(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.requires_grad_(True)
            # Zero-initialised layers (the attention's offsets and weights, DCN's conv_offset)
            # pass no gradient back to what feeds them (e.g. the position MLP) at init, here
            # as in the official model: small random values make the check about wiring.
            if not p.any():
                p.normal_(0.0, 0.02)
    k, t, _ = rig_arrays(128 / 1600)
    cams = Cameras.from_numpy(k, t, cfg.image_size)  # 1600x900 at 0.08: 128x72; rows 64..71 fall outside
    images = torch.randn(1, 6, 3, *cfg.image_size)
    pts = torch.as_tensor(grid_centers((-16, -16, -1, 16, 16, 5.4), 1.6))[None]
    logits = model(images, cams, pts)[-1]
    logits.logsumexp(-1).sum().backward()
    mapped_names = {k for k in model.state_dict() if official_name(k) is not None}
    params = dict(model.named_parameters())
    assert set(params) <= mapped_names  # every parameter has an official name
    unused = []
    for n, p in params.items():
        g = p.grad
        if n == "decoder.level_embeds":
            rows = g.abs().sum(1).numpy()
            assert np.all(rows[: cfg.num_levels] > 0) and np.all(rows[cfg.num_levels :] == 0), rows
        elif g is None or not bool(g.abs().sum() > 0):
            unused.append(n)
    assert unused == []
