"""Position encoding values, loss values and the Occ3D metric on hand-computed cases."""

import math

import numpy as np
import torch

from osp_model.classes import FREE
from osp_model.losses import class_weights, dice_loss, occupancy_loss, weighted_ce
from osp_model.metrics import OccupancyMetric
from osp_model.position_encoding import PositionEncoder, normalize_points, sine_encoding

RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)


def test_normalize_points_to_scene_box():
    pts = torch.tensor([[-40.0, -40.0, -1.0], [40.0, 40.0, 5.4], [0.0, 20.0, 2.2], [200.0, 0.0, 0.0]])
    n = normalize_points(pts, RANGE)
    assert torch.allclose(n[0], torch.zeros(3))
    assert torch.allclose(n[1], torch.ones(3))
    assert torch.allclose(n[2], torch.tensor([0.5, 0.75, 0.5]))
    assert math.isclose(n[3, 0].item(), 3.0)  # beyond the box: extrapolated, not clipped


def test_sine_encoding_known_values():
    f, t = 4, 10000.0
    # x = 0.25 -> 2*pi*0.25 = pi/2; y = 0 ; z = 0.5 -> pi.
    enc = sine_encoding(torch.tensor([[0.25, 0.0, 0.5]]), num_feats=f, temperature=t)[0]
    assert enc.shape == (12,)
    y, x, z = enc[0:4], enc[4:8], enc[8:12]  # official order: y, x, z
    d1 = t ** (2 / f)  # frequency of features 2 and 3
    assert torch.allclose(y, torch.tensor([0.0, 1.0, 0.0, 1.0]), atol=1e-6)
    assert torch.allclose(
        x, torch.tensor([1.0, 0.0, math.sin(math.pi / 2 / d1), math.cos(math.pi / 2 / d1)]), atol=1e-6
    )
    assert torch.allclose(z, torch.tensor([0.0, -1.0, math.sin(math.pi / d1), math.cos(math.pi / d1)]), atol=1e-6)


def test_position_encoder_shapes():
    pe = PositionEncoder(embed_dim=16, num_feats=8, scene_range=RANGE)
    assert pe.mlp[0].in_features == 24
    out = pe(torch.zeros(5, 7, 3))
    assert out.shape == (5, 7, 16)


def test_class_weights_formula():
    w = class_weights([10.0, 100.0, 1000.0])
    assert torch.allclose(w, torch.tensor([1 / math.log(10.001), 1 / math.log(100.001), 1 / math.log(1000.001)]))
    full = class_weights()
    assert full.shape == (18,) and full[FREE] < full[2]  # free is common, bicycle rare


def test_weighted_ce_hand_computed():
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0], [5.0, 1.0]])
    labels = torch.tensor([1, 0, 255])
    w = torch.tensor([2.0, 1.0])
    # point 0: -log(3/4) weight 1; point 1: -log(1/2) weight 2; point 2 ignored.
    expected = (1.0 * -math.log(0.75) + 2.0 * -math.log(0.5)) / (1.0 + 2.0)
    assert math.isclose(weighted_ce(logits, labels, w).item(), expected, rel_tol=1e-6)


def test_dice_hand_computed():
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, 0.0]])  # probs [.25,.75], [.5,.5]
    labels = torch.tensor([1, 0])
    # class 0: inter .5, sum p .75, sum g 1 -> 2*.5/1.75; class 1: inter .75, sum p 1.25, g 1 -> 1.5/2.25
    expected = 1 - 0.5 * (1.0 / 1.75 + 1.5 / 2.25)
    assert math.isclose(dice_loss(logits, labels).item(), expected, rel_tol=1e-6)
    sq = 1 - 0.5 * (1.0 / (0.25**2 + 0.5**2 + 1) + 1.5 / (0.75**2 + 0.5**2 + 1))
    assert math.isclose(dice_loss(logits, labels, squared=True).item(), sq, rel_tol=1e-6)


def test_total_loss_is_ce_plus_dice_and_handles_all_ignored():
    logits = torch.randn(6, 18)
    labels = torch.tensor([0, 3, 17, 17, 255, 5])
    w = class_weights()
    total = occupancy_loss(logits, labels, w)
    assert torch.isclose(total, weighted_ce(logits, labels, w) + dice_loss(logits, labels))
    empty = occupancy_loss(logits.requires_grad_(True), torch.full((6,), 255), w)
    assert empty.item() == 0.0
    empty.backward()


def test_metric_on_hand_built_confusion():
    m = OccupancyMetric()
    # Class 4 (car): 3 right, 1 predicted as 17; class 11: 2 right; one free voxel predicted 4.
    gt = np.array([4, 4, 4, 4, 11, 11, 17, 17, 17])
    pred = np.array([4, 4, 4, 17, 11, 11, 4, 17, 17])
    m.update(pred, gt)
    iou = m.per_class_iou()
    assert math.isclose(iou[4], 3 / 5)  # TP 3, FN 1, FP 1
    assert math.isclose(iou[11], 1.0)
    assert np.isnan(iou[2])  # bicycle absent from both: ignored, not zero
    assert math.isclose(m.miou(), (0.6 + 1.0) / 2)
    # Geometric: occupied gt 6 (4 cars + 2 road), predicted occupied 6, TP 5.
    assert math.isclose(m.geometric_iou(), 5 / 7)


def test_metric_camera_mask_and_accumulation():
    gt = np.array([[1, 1], [17, 2]])
    pred = np.array([[1, 2], [17, 2]])
    mask = np.array([[True, False], [True, True]])
    m = OccupancyMetric()
    m.update(pred, gt, mask)  # the wrong voxel is masked out
    assert m.confusion.sum() == 3
    assert math.isclose(m.miou(), 1.0)
    m.update(pred, gt)  # a second frame without mask adds the mistake
    assert m.confusion[1, 2] == 1
    assert math.isclose(m.per_class_iou()[1], 2 / 3)
    assert "| **mIoU** |" in m.table()
