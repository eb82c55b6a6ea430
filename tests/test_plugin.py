"""Plugin mode: OSP refines any volume model on that model's features (osp_model/volume.py).

Fusion and selection are checked on a hand-made volume with known ground truth and an
oracle point predictor; the interface with a volume model that is not ours and with the
toy VolumeBaseline whose backbone OSP shares.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from osp_model.checkpoint import CheckpointError, load_backbone_weights
from osp_model.config import OSPConfig
from osp_model.geometry import Cameras
from osp_model.model import OSP
from osp_model.rig import rig_arrays
from osp_model.volume import (
    OSPPlugin,
    VolumeBaseline,
    VolumeFrame,
    VolumeModel,
    VoxelGrid,
    refine_volume,
    region_voxels,
)

from helpers.tolerance import assert_argmax_agrees

GRID = VoxelGrid((-4.0, -4.0, -1.0, 4.0, 4.0, 0.6), 0.4)  # 20 x 20 x 4 voxels
C = 18

CFG = OSPConfig(
    name="plugin_test",
    depth=18,
    num_levels=2,
    fpn_stages=(1, 2),
    embed_dim=32,
    num_heads=2,
    num_points=2,
    ffn_dim=64,
    pos_feats=8,
    image_size=(64, 128),
    dropout=0.0,
    frozen_stages=-1,
    frozen_bn=False,
)


def synthetic_volume(seed: int = 0):
    """Ground truth, and volume logits: sure and right on 60 % of voxels, unsure (and often
    wrong) on the rest."""
    rng = np.random.default_rng(seed)
    shape = GRID.shape
    gt = rng.integers(0, C, size=shape)
    logits = rng.normal(0, 0.3, size=(*shape, C)).astype(np.float32)
    sure = rng.random(shape) < 0.6
    idx = np.indices(shape)
    logits[idx[0][sure], idx[1][sure], idx[2][sure], gt[sure]] += 6.0
    return gt, logits, sure


def oracle(gt: np.ndarray, confident: np.ndarray):
    """A point predictor that is right with probability 0.95 where `confident(points)` holds,
    and uniform (knows nothing) elsewhere."""
    centres = GRID.centres()
    lookup = {tuple(np.round(c, 3)): i for i, c in enumerate(centres)}
    flat_gt = gt.reshape(-1)

    def infer(points: np.ndarray) -> np.ndarray:
        out = np.full((len(points), C), 1.0 / C, np.float32)
        for row, p in enumerate(points):
            i = lookup[tuple(np.round(p, 3))]
            if confident(p):
                out[row] = 0.05 / (C - 1)
                out[row, flat_gt[i]] = 0.95
        return out

    return infer


def test_fusion_improves_where_osp_is_confident_and_leaves_the_rest() -> None:
    gt, logits, _ = synthetic_volume()
    before = logits.argmax(-1)
    p_before = torch.as_tensor(logits).softmax(-1).numpy().reshape(-1, C)
    res = refine_volume(logits, oracle(gt, lambda p: p[0] > 0), threshold=0.9, fraction=None, **_grid())
    flat_gt, after = gt.reshape(-1), res.labels.reshape(-1)
    centres = GRID.centres()
    conf_osp = res.refined[centres[res.refined, 0] > 0]
    unsure_osp = res.refined[centres[res.refined, 0] <= 0]
    assert conf_osp.size > 100 and unsure_osp.size > 100
    # Where OSP is confident: at least as right as the volume (here: always right).
    assert np.all(after[conf_osp] == flat_gt[conf_osp])
    assert (after[conf_osp] == flat_gt[conf_osp]).mean() >= (before.reshape(-1)[conf_osp] == flat_gt[conf_osp]).mean()
    assert (before.reshape(-1)[conf_osp] != flat_gt[conf_osp]).sum() > 50  # there was something to fix
    # Where OSP knows nothing, fusion keeps the volume's label: the argmax of its probabilities
    # mixed with uniform ones, whose float32 rounding may merge two logits a few ulp apart, so a
    # label may differ from the logits' argmax only where their top two are that close.
    tol = 16 * np.finfo(np.float32).eps * float(np.abs(logits).max())
    assert_argmax_agrees(after[unsure_osp], logits.reshape(-1, C)[unsure_osp], tol=tol)
    # Voxels not refined keep the volume's probabilities exactly.
    rest = np.setdiff1d(np.arange(after.size), res.refined)
    np.testing.assert_array_equal(res.probs.reshape(-1, C)[rest], p_before[rest])
    np.testing.assert_allclose(res.probs.reshape(-1, C).sum(-1), 1.0, atol=1e-5)


def _grid() -> dict:
    return {"scene_range": GRID.scene_range, "voxel_size": GRID.voxel_size}


def test_low_confidence_selection_takes_the_least_confident() -> None:
    gt, logits, _ = synthetic_volume(1)
    conf = torch.as_tensor(logits).softmax(-1).numpy().reshape(-1, C).max(-1)  # refine_volume's own op
    res = refine_volume(logits, oracle(gt, lambda p: True), threshold=None, fraction=0.1, **_grid())
    k = int(round(0.1 * conf.size))
    assert res.refined.size == k
    # exact: the same softmax of the same logits in this process, and the same stable order
    np.testing.assert_array_equal(np.sort(res.refined), np.sort(np.argsort(conf, kind="stable")[:k]))
    assert conf[res.refined].max() <= np.sort(conf)[k - 1]
    by_threshold = refine_volume(logits, oracle(gt, lambda p: True), threshold=0.5, **_grid())
    np.testing.assert_array_equal(by_threshold.refined, np.flatnonzero(conf < 0.5))


def test_region_selection_only_touches_the_region() -> None:
    gt, logits, _ = synthetic_volume(2)
    box = [-2.0, -2.0, -1.0, 2.0, 2.0, 0.6]
    region = region_voxels(GRID, box)
    c = GRID.centres()
    inside = np.flatnonzero((np.abs(c[:, 0]) <= 2) & (np.abs(c[:, 1]) <= 2))
    np.testing.assert_array_equal(region, inside)
    assert region.size == 10 * 10 * 4
    p_before = torch.as_tensor(logits).softmax(-1).numpy().reshape(-1, C)
    # All of the region (no confidence criterion) ...
    whole = refine_volume(logits, oracle(gt, lambda p: True), threshold=None, candidates=region, **_grid())
    np.testing.assert_array_equal(whole.refined, region)
    outside = np.setdiff1d(np.arange(p_before.shape[0]), region)
    np.testing.assert_array_equal(whole.probs.reshape(-1, C)[outside], p_before[outside])
    assert np.all(whole.labels.reshape(-1)[region] == gt.reshape(-1)[region])
    # ... or its least confident 20 %.
    part = refine_volume(logits, oracle(gt, lambda p: True), threshold=None, fraction=0.2, candidates=region, **_grid())
    conf = p_before.max(-1)
    k = int(round(0.2 * region.size))
    np.testing.assert_array_equal(np.sort(part.refined), np.sort(region[np.argsort(conf[region], kind="stable")[:k]]))


class ForeignVolume(torch.nn.Module):
    """A volume model that is not ours: any features of the right shape, any logits."""

    def __init__(self, levels: list[tuple[int, int]], dim: int):
        super().__init__()
        self.levels, self.dim = levels, dim

    def volume_frame(self, images: torch.Tensor, cameras: Cameras) -> VolumeFrame:
        g = torch.Generator().manual_seed(7)
        n = images.shape[0] * images.shape[1]
        feats = [torch.randn(n, self.dim, h, w, generator=g) for h, w in self.levels]
        logits = torch.randn(images.shape[0], *GRID.shape, C, generator=g)
        return VolumeFrame(feats, cameras, logits, GRID)


def _cameras() -> Cameras:
    k, t, _ = rig_arrays(128 / 1600)
    k[:, 1] *= 64 / (900 * 128 / 1600)
    return Cameras.from_numpy(k, t, CFG.image_size)


def test_any_volume_model_through_the_interface() -> None:
    torch.manual_seed(0)
    osp = OSP(CFG).eval()

    def no_backbone(*_a, **_k):
        raise AssertionError("the plugin must not run OSP's own backbone")

    osp.backbone.forward = no_backbone
    vol = ForeignVolume([(8, 16), (4, 8)], CFG.embed_dim)
    assert isinstance(vol, VolumeModel)
    cams = _cameras()
    frame = vol.volume_frame(torch.zeros(1, 6, 3, 64, 128), cams)
    plugin = OSPPlugin(osp)
    res = plugin.refine(frame, threshold=None, fraction=0.05)
    assert res.refined.size == int(round(0.05 * np.prod(GRID.shape)))
    # The refined probabilities are the documented mix of the volume's and OSP's on these features.
    memory = osp.decoder.prepare(frame.features, cams)
    with torch.inference_mode():
        p_osp = osp.predict(memory, GRID.centres()[res.refined], return_probs=True).probs.numpy()
    p_vol = frame.logits[0].softmax(-1).numpy().reshape(-1, C)[res.refined]
    np.testing.assert_allclose(res.probs.reshape(-1, C)[res.refined], 0.5 * p_vol + 0.5 * p_osp, atol=1e-6)
    # Features that do not fit the decoder are refused with the reason.
    with pytest.raises(ValueError, match="2 feature levels"):
        OSPPlugin(OSP(CFG.replace(num_levels=3, fpn_stages=(1, 2, 3)))).memory(frame)
    bad = ForeignVolume([(8, 16), (4, 8)], 16).volume_frame(torch.zeros(1, 6, 3, 64, 128), cams)
    with pytest.raises(ValueError, match=r"E=32"):
        plugin.memory(bad)
    with pytest.raises(ValueError, match="voxels, the grid"):
        VolumeFrame(frame.features, cams, frame.logits[:, :10], GRID).frame_logits(0)


def test_shared_backbone_gives_osp_the_volume_models_features(tmp_path) -> None:
    """The toy volume model: its backbone loaded under OSP (what --backbone-from does) gives
    the decoder exactly the features the plugin hands it at run time."""
    torch.manual_seed(1)
    vol = VolumeBaseline(CFG, coarse=4).eval()
    path = tmp_path / "volume.pt"
    torch.save(vol.state_dict(), path)
    osp = OSP(CFG).eval()
    assert load_backbone_weights(osp, path) == len(osp.backbone.state_dict())
    images, cams = torch.randn(1, 6, 3, 64, 128), _cameras()
    with torch.no_grad():
        frame = vol.volume_frame(images, cams)
        own = osp.image_features(images)
        assert frame.logits.shape == (1, 200, 200, 16, C)
        for a, b in zip(frame.features, own, strict=True):
            assert torch.equal(a, b)
        res = OSPPlugin(osp).refine(frame, threshold=None, fraction=0.001)
    assert res.refined.size == 640
    # A volume model with another backbone does not load, and says why.
    other = VolumeBaseline(CFG.replace(depth=34), coarse=4)
    torch.save({"state_dict": other.state_dict()}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="unknown: backbone.resnet.layer1.2"):
        load_backbone_weights(osp, tmp_path / "other.pt")
    torch.save({"head.0.weight": torch.zeros(1)}, tmp_path / "nobackbone.pt")
    with pytest.raises(CheckpointError, match="no backbone"):
        load_backbone_weights(osp, tmp_path / "nobackbone.pt")
