"""`osp train --init-from` (the official non-strict load_from) and BEVFormer-style backbones for
plugin mode: mmdet names through the official key map, tensors copied where shapes agree."""

from __future__ import annotations

import pytest
import torch

from osp_model.checkpoint import CheckpointError, load_backbone_weights, official_name
from osp_model.config import get_preset
from osp_model.load_from import load_from, load_from_file
from osp_model.model import OSP

SMALL = dict(embed_dim=32, num_heads=2, num_points=2, ffn_dim=64, pos_feats=8, image_size=(64, 128))


def _mmdet_state(model: OSP, extra: dict | None = None) -> dict[str, torch.Tensor]:
    """The model's backbone under its mmdet names (img_backbone.*, img_neck.*), plus a detection
    head's tensors, as an FCOS3D checkpoint holds them."""
    out = {official_name(k): v.clone() for k, v in model.state_dict().items() if k.startswith("backbone.")}
    out["pts_bbox_head.cls_convs.0.conv.weight"] = torch.zeros(32, 32, 3, 3)
    out.update(extra or {})
    return out


def test_init_from_copies_the_backbone_and_the_neck_tensors_whose_shapes_agree() -> None:
    torch.manual_seed(0)
    # The "FCOS3D" file: an FPN from C3 with 4 outputs; the model: osp.py's layout, C4 + C5 into 2.
    src = OSP(get_preset("tiny").replace(fpn_stages=(1, 2, 3), num_levels=4, **SMALL))
    dst = OSP(get_preset("tiny").replace(fpn_stages=(2, 3), num_levels=2, **SMALL))
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    report = load_from(dst, _mmdet_state(src))
    resnet = [k for k in before if k.startswith("backbone.resnet.")]
    assert set(resnet) <= set(report.copied)
    for k in resnet:
        assert torch.equal(dst.state_dict()[k], src.state_dict()[k]), k
    # The 3x3 output convs of the two levels fit (E -> E); the laterals take other inputs and do not.
    for k in ("backbone.fpn.output.0.weight", "backbone.fpn.output.1.bias"):
        assert k in report.copied and torch.equal(dst.state_dict()[k], src.state_dict()[k])
    for k in ("backbone.fpn.lateral.0.weight", "backbone.fpn.lateral.1.weight"):  # other inputs
        assert k not in report.copied and torch.equal(dst.state_dict()[k], before[k])
    assert any(m.startswith("img_neck.lateral_convs.0.conv.weight (32, 128, 1, 1) vs (32, 256, 1, 1)")
               for m in report.misshapen)  # fmt: skip
    assert "pts_bbox_head.cls_convs.0.conv.weight" in report.unmatched
    assert "img_neck.fpn_convs.3.conv.weight" in report.unmatched  # a level this model has not
    assert all(k.startswith(("decoder.", "head.", "backbone.fpn.lateral")) for k in report.untouched)
    parts = report.copied_by_part()
    # img_neck: the two output convs' weights and biases, and the laterals' biases (E each, as
    # mmcv's shape check lets them through too).
    assert parts["img_backbone"] == len(resnet) and parts["img_neck"] == 6
    assert "backbone.fpn.lateral.0.bias" in report.copied
    assert f"copied {len(report.copied)} tensors ({len(resnet)} img_backbone, 6 img_neck)" in report.summary()


def test_init_from_a_file_with_nothing_that_fits_is_refused(tmp_path) -> None:
    dst = OSP(get_preset("tiny").replace(**SMALL))
    torch.save({"state_dict": {"backbone.resnet.conv1.weight": torch.zeros(1)}}, tmp_path / "osp_like.pth")
    with pytest.raises(CheckpointError, match="no tensor this model takes"):
        load_from_file(dst, tmp_path / "osp_like.pth")


def test_a_bevformer_style_backbone_loads_for_plugin_mode(tmp_path) -> None:
    torch.manual_seed(1)
    src = OSP(get_preset("tiny").replace(**SMALL))
    dst = OSP(get_preset("tiny").replace(**SMALL))
    state = _mmdet_state(src, {"img_backbone.bn1.num_batches_tracked": torch.tensor(5)})
    torch.save({"meta": {}, "state_dict": state}, tmp_path / "bevformer.pth")
    n = load_backbone_weights(dst, tmp_path / "bevformer.pth")
    assert n == len(dst.backbone.state_dict())
    for k in src.backbone.state_dict():
        assert torch.equal(dst.backbone.state_dict()[k], state[official_name("backbone." + k)]), k
    # A neck of another layout does not fit a frozen backbone: refused, naming the tensors.
    other = OSP(get_preset("tiny").replace(fpn_stages=(2, 3), num_levels=2, **SMALL))
    with pytest.raises(CheckpointError, match="misshapen"):
        load_backbone_weights(other, tmp_path / "bevformer.pth")
