"""The OSP network end to end on a small config: shapes, chunking, gating, plugin, learning."""

import numpy as np
import pytest
import torch

from osp_model.config import get_preset
from osp_model.geometry import Cameras
from osp_model.model import OSP, Cancelled, PointPlan
from osp_model.pois import box_points, grid_centers
from osp_model.rig import rig_arrays
from osp_model.volume import VolumeBaseline, refine_volume

from helpers.model import SMALL
from helpers.tolerance import assert_argmax_agrees


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = OSP(SMALL).eval()
    k, t, _ = rig_arrays(128 / 1600)
    k[:, 1] *= 64 / (900 * 128 / 1600)  # resize 72 rows to 64
    cams = Cameras.from_numpy(k, t, SMALL.image_size)
    images = torch.randn(1, 6, 3, *SMALL.image_size)
    with torch.no_grad():
        memory = model.encode(images, cams)
    pts = torch.as_tensor(grid_centers((-20, -20, -1, 20, 20, 5.4), 0.8))
    return model, cams, images, memory, pts


def test_presets_build():
    tiny = get_preset("tiny")
    m = OSP(tiny)
    assert 5e6 < m.num_parameters() < 2e7
    osp_py, full = get_preset("official_r101"), get_preset("official_r101_full")
    assert get_preset("paper_r101") == full  # the old name
    for cfg in (osp_py, full):
        assert (cfg.depth, cfg.resnet_style, cfg.frozen_stages, cfg.frozen_bn) == (101, "caffe", 1, True)
        assert (cfg.embed_dim, cfg.num_heads, cfg.num_points, cfg.num_layers, cfg.ffn_dim) == (256, 8, 8, 3, 512)
        # The eight points of the official recipe, each a field with the official value.
        assert cfg.image_bgr and cfg.image_mean == (103.530, 116.280, 123.675) and cfg.image_std == (1.0, 1.0, 1.0)
        assert cfg.dcn_stages == (False, False, True, True)
        assert cfg.camera_embeds and cfg.level_embeds and cfg.num_level_embeds == 4 and cfg.num_cams == 6
        assert cfg.extrinsics == "sensor2lidar"
        assert cfg.grid_mask_prob == 0.7 and cfg.photometric_distortion
        assert (cfg.backbone_lr_mult, cfg.neck_lr_mult) == (0.1, 1.0)
        assert cfg.resize == "fit_pad" and not cfg.resize_antialias and not cfg.fpn_relu_first_extra
        assert cfg.aux_loss_weight == 0.0
    assert (osp_py.fpn_stages, osp_py.num_levels, osp_py.image_size) == ((2, 3), 2, (736, 1280))
    assert (full.fpn_stages, full.num_levels, full.image_size) == ((1, 2, 3), 4, (928, 1600))


def test_camera_embeddings_follow_the_slots_of_a_degraded_frame():
    """A frame without camera 2 gets the embeddings of the cameras it has, not of 0..4."""
    cfg = SMALL.replace(camera_embeds=True, level_embeds=True, num_level_embeds=4)
    torch.manual_seed(0)
    model = OSP(cfg).eval()
    k, t, _ = rig_arrays(128 / 1600)
    feats = [torch.randn(6, cfg.embed_dim, 8, 16), torch.randn(6, cfg.embed_dim, 4, 8)]
    full = model.decoder.embed_features(feats, Cameras.from_numpy(k, t, cfg.image_size))
    keep = [0, 1, 3, 4, 5]
    part = [f[keep] for f in feats]
    slotted = model.decoder.embed_features(part, Cameras.from_numpy(k[keep], t[keep], cfg.image_size, keep))
    unslotted = model.decoder.embed_features(part, Cameras.from_numpy(k[keep], t[keep], cfg.image_size))
    for lvl in range(2):
        assert torch.equal(slotted[lvl], full[lvl][keep])  # exact: the same elementwise adds per camera
        assert not torch.allclose(unslotted[lvl][2:], full[lvl][keep][2:])  # cameras 3..5 got 2..4's
        delta = full[lvl] - feats[lvl]  # camera + level embedding, constant over the map
        want = model.decoder.cams_embeds + model.decoder.level_embeds[lvl]
        assert torch.allclose(delta[:, :, 0, 0], want, atol=1e-6) and torch.allclose(
            delta.std((2, 3)), torch.zeros(6, 32), atol=1e-6
        )
    with pytest.raises(ValueError, match="camera embeddings for 6 cameras"):
        model.decoder.embed_features(feats, Cameras.from_numpy(k, t, cfg.image_size, [0, 1, 2, 3, 4, 6]))


def test_fpn_extra_level_relu_as_mmdet():
    """mmdet's FPN (on_output, relu_before_extra_convs) feeds the first extra conv without ReLU."""
    from osp_model.backbone import FPN

    torch.manual_seed(0)
    feats = [torch.randn(1, 8, 16, 16), torch.randn(1, 16, 8, 8)]
    ours = FPN([8, 16], 4, 4, relu_first_extra=False)
    old = FPN([8, 16], 4, 4, relu_first_extra=True)
    old.load_state_dict(ours.state_dict())
    a, b = ours(feats), old(feats)
    assert [tuple(x.shape[-2:]) for x in a] == [(16, 16), (8, 8), (4, 4), (2, 2)]
    torch.testing.assert_close(a[2], ours.output[2](a[1]))  # no ReLU before the first extra
    torch.testing.assert_close(a[3], ours.output[3](torch.relu(a[2])))  # ReLU before the next
    torch.testing.assert_close(b[2], old.output[2](torch.relu(b[1])))
    assert not torch.allclose(a[2], b[2])


def test_forward_shapes_and_per_layer_logits(setup):
    model, cams, images, memory, pts = setup
    with torch.no_grad():
        outs = model(images, cams, pts[None, :500])
    assert len(outs) == 3 and all(o.shape == (1, 500, 18) for o in outs)
    assert not torch.allclose(outs[0], outs[-1])


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_chunked_predict_equals_one_pass(setup):
    model, _, _, memory, pts = setup
    with torch.no_grad():
        ref = model.decode(memory, pts[None])[-1][0].softmax(-1)
    pred = model.predict(memory, pts, chunk_size=777, return_probs=True)
    assert pred.labels.shape == (pts.shape[0],)
    assert torch.allclose(pred.probs, ref, atol=1e-5)
    assert torch.equal(pred.labels, pred.probs.argmax(-1))  # exact: its labels are its probabilities' argmax
    # Chunks of 777 against one pass (other GEMM shapes, probabilities within 1e-5): a label may
    # flip only at a near-tie of the reference (2e-5).
    assert_argmax_agrees(pred.labels, ref, tol=2e-5)
    assert pred.work_fraction == 1.0


def _counting_starts(model, monkeypatch) -> list:
    calls = []
    real = model.decoder.start

    def start(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(model.decoder, "start", start)
    return calls


def _same(a, b) -> None:
    # exact: a plan holds what predict computes for the same chunks with the same ops, and both
    # run in this process with one torch thread count
    assert torch.equal(a.labels, b.labels) and torch.equal(a.probs, b.probs)
    assert torch.equal(a.exit_layer, b.exit_layer) and a.work_fraction == b.work_fraction


def test_a_point_plan_predicts_exactly_what_its_points_do(setup, monkeypatch):
    model, cams, _, memory, pts = setup
    plan = model.plan_points(pts, cams, chunk_size=777)
    assert isinstance(plan, PointPlan) and len(plan) == len(pts) and len(plan.starts) == -(-len(pts) // 777)
    first = plan.starts[0]
    assert first.pos.shape == (777, SMALL.embed_dim)
    attn = model.decoder.layers[0].attn
    with torch.inference_mode():
        fused = attn.fused_inference(pts)
    # The first attention's rows are kept only where the fused path reads them.
    assert (first.rows is not None) == fused
    if fused:
        assert first.rows.shape == (777, attn.sampling_offsets.out_features + attn.attention_weights.out_features)
    assert plan.nbytes() > sum(s.pos.numel() * 4 for s in plan.starts)
    with torch.no_grad():  # half the points leave after the first layer
        gate = model.decode(memory, pts[None])[0][0].softmax(-1).max(-1).values.median().item()
    for threshold in (None, gate):
        ref = model.predict(memory, pts, chunk_size=777, confidence_threshold=threshold, return_probs=True)
        calls = _counting_starts(model, monkeypatch)
        got = model.predict(memory, plan, chunk_size=777, confidence_threshold=threshold, return_probs=True)
        assert calls == []  # nothing recomputed
        _same(got, ref)
        monkeypatch.undo()
    assert 0 < ref.work_fraction < 1  # the gated run let points leave early


def test_a_point_plan_is_not_used_for_other_chunks_or_weights_nor_its_pairs_for_other_cameras(setup, monkeypatch):
    model, cams, images, memory, pts = setup
    plan = model.plan_points(pts, cams, chunk_size=777)
    calls = _counting_starts(model, monkeypatch)
    _same(model.predict(memory, plan, chunk_size=1000, return_probs=True),
          model.predict(memory, pts, chunk_size=1000, return_probs=True))  # fmt: skip
    assert len(calls) == 2 * -(-len(pts) // 1000)  # the plan's run fell back to the points
    calls.clear()
    moved = cams.cam2ego.clone()
    moved[..., 0, 3] += 0.5  # every camera half a metre forward
    other = Cameras(cams.intrinsics, moved, cams.image_size)
    assert plan.made_for(cams) and not plan.made_for(other) and not plan.made_for(cams, frame=1)
    with torch.no_grad():
        memory2 = model.encode(images, other)
    ref = model.predict(memory2, pts, chunk_size=777, return_probs=True)
    calls.clear()
    pairs = []
    real_pairs = model.decoder.hit_pairs
    monkeypatch.setattr(model.decoder, "hit_pairs", lambda *a: pairs.append(1) or real_pairs(*a))
    got = model.predict(memory2, plan, chunk_size=777, return_probs=True)
    _same(got, ref)
    chunks = len(plan.starts)
    # Moved cameras (ego-motion compensation): the camera-free work is kept, the points' hit
    # pairs are recomputed (one per chunk besides the three of the group points).
    assert calls == [] and len(pairs) == 4 * chunks
    pairs.clear()
    model.predict(memory, plan, chunk_size=777)
    assert len(pairs) == 3 * chunks
    weight = model.decoder.layers[0].attn.sampling_offsets.weight  # zero at init: any change shows
    saved = weight.detach().clone()
    old = model.predict(memory, plan, chunk_size=777, return_probs=True)
    try:
        with torch.no_grad():
            weight.add_(0.05)  # what an optimizer step does: the plan's numbers are stale
        new = model.predict(memory, plan, chunk_size=777, return_probs=True)
        _same(new, model.predict(memory, pts, chunk_size=777, return_probs=True))
        assert not torch.equal(new.probs, old.probs)
    finally:
        with torch.no_grad():
            weight.copy_(saved)
    with pytest.raises(ValueError, match="frame 1: the cameras hold 1 frame"):
        model.plan_points(pts, cams, frame=1)


def test_predict_stops_between_chunks_when_cancelled(setup):
    model, _, _, memory, pts = setup
    asked = []

    def cancel() -> bool:
        asked.append(1)
        return len(asked) > 2  # let two chunks run, stop before the third

    with pytest.raises(Cancelled, match="after 1554 of"):
        model.predict(memory, pts, chunk_size=777, cancel=cancel)
    assert len(asked) == 3
    assert model.predict(memory, pts[:100], cancel=lambda: False).labels.shape == (100,)


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_gated_inference_extremes(setup):
    model, _, _, memory, pts = setup
    with torch.no_grad():
        layers = model.decode(memory, pts[None])
    full = model.predict(memory, pts, return_probs=True)
    above = model.predict(memory, pts, confidence_threshold=1.01, return_probs=True)
    assert torch.allclose(above.probs, full.probs, atol=1e-6) and above.work_fraction == 1.0
    zero = model.predict(memory, pts, confidence_threshold=0.0, return_probs=True)
    assert torch.allclose(zero.probs, layers[0][0].softmax(-1), atol=1e-5)
    assert zero.work_fraction == pytest.approx(1 / 3)
    assert bool((zero.exit_layer == 0).all())
    # In between, the work done lies between the extremes and exits happen at several layers.
    conf0 = layers[0][0].softmax(-1).max(-1).values
    thr = float(conf0.median())
    mid = model.predict(memory, pts, confidence_threshold=thr)
    assert 1 / 3 < mid.work_fraction < 1.0


def test_points_beyond_the_box_and_outside_all_cameras(setup):
    model, _, _, memory, _ = setup
    far = torch.as_tensor(box_points([180, -4, -1, 220, 4, 3.0], 2.0))  # 200 m ahead
    pred = model.predict(memory, far)
    assert pred.labels.shape == (far.shape[0],)
    assert torch.isfinite(pred.confidence).all()
    # Straight above the car no camera sees: such points still get a (prior) prediction.
    up = torch.tensor([[0.0, 0.0, 40.0]])
    assert model.predict(memory, up).labels.shape == (1,)


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_gradients_reach_every_trainable_part(setup):
    _, cams, images, _, pts = setup
    torch.manual_seed(1)
    model = OSP(SMALL).train()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    # The offset and attention-weight layers start at zero, so the position embedding only
    # receives gradient once they have moved: take one step first.
    for _ in range(2):
        opt.zero_grad()
        outs = model(images, cams, pts[None, ::7])
        sum(o.logsumexp(-1).mean() for o in outs).backward()
        opt.step() if _ == 0 else None
    for name in (
        "decoder.group_offsets.weight",
        "decoder.layers.0.attn.sampling_offsets.weight",
        "decoder.layers.2.attn.value_proj.weight",
        "backbone.resnet.layer1.0.conv1.weight",
        "backbone.fpn.lateral.0.weight",
        "decoder.pos_encoder.mlp.0.weight",
    ):
        g = dict(model.named_parameters())[name].grad
        assert g is not None and g.abs().sum() > 0, name


def test_separate_gpca_weights_and_groups():
    cfg = SMALL.replace(gpca_shared=False, gpca_points=3)
    model = OSP(cfg).eval()
    assert len(model.decoder.group_layers) == 3
    assert model.decoder.group_offsets.out_features == 9
    # The first offsets of the neighbourhood grid, -1 m: (-1,-1,-1), (-1,-1,0), (-1,-1,1).
    assert torch.allclose(model.decoder.group_offsets.bias, torch.tensor([-1.0, -1, -1, -1, -1, 0, -1, -1, 1]))
    k, t, _ = rig_arrays(128 / 1600)
    cams = Cameras.from_numpy(k, t, (64, 128))
    mem = model.encode(torch.randn(1, 6, 3, 64, 128), cams)
    assert len(mem.values) == 6
    out = model.predict(mem, torch.as_tensor(grid_centers((-10, -10, -1, 10, 10, 5.4), 0.8)))
    assert out.labels.shape == (25 * 25 * 8,)


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_volume_baseline_and_plugin(setup):
    model, cams, images, memory, _ = setup
    vol = VolumeBaseline(SMALL, coarse=4).eval()
    with torch.no_grad():
        logits = vol(images, cams)
    assert logits.shape == (1, 200, 200, 16, 18)
    lg = logits[0].numpy()
    unchanged = refine_volume(lg, lambda p: (_ for _ in ()).throw(AssertionError("no call")), threshold=0.0)
    assert unchanged.refined.size == 0
    assert np.array_equal(unchanged.labels, unchanged.probs.argmax(-1))  # exact: the same array's argmax
    # The logits' argmax: softmax's float32 rounding may merge two logits a few ulp apart, so a
    # label may differ only where the top two logits are that close (16 eps of their scale).
    tol = 16 * np.finfo(np.float32).eps * max(1.0, float(np.abs(lg).max()))
    assert_argmax_agrees(unchanged.labels.reshape(-1), lg.reshape(-1, lg.shape[-1]), tol=tol)
    assert np.allclose(unchanged.probs, torch.as_tensor(lg).softmax(-1).numpy())
    # Refining 1 % of the voxels changes only those, with the weighted sum of probabilities.
    calls = []

    def osp_infer(points):
        calls.append(points.shape[0])
        return model.predict(memory, points, return_probs=True).probs.numpy()

    ref = refine_volume(lg, osp_infer, threshold=None, fraction=0.01, volume_weight=0.25)
    n = int(round(0.01 * lg[..., 0].size))
    assert calls == [n] and ref.refined.size == n
    flat_before = torch.as_tensor(lg).softmax(-1).numpy().reshape(-1, 18)
    flat_after = ref.probs.reshape(-1, 18)
    others = np.setdiff1d(np.arange(flat_before.shape[0]), ref.refined)
    assert np.allclose(flat_after[others], flat_before[others])
    assert np.allclose(flat_after[ref.refined].sum(-1), 1.0, atol=1e-5)
    # The refined voxels are the least confident ones.
    conf = flat_before.max(-1)
    assert conf[ref.refined].max() <= np.sort(conf)[n - 1] + 1e-7


@pytest.mark.slow
def test_training_step_lowers_loss_on_fixed_batch(setup):
    from osp_model.losses import class_weights, occupancy_loss

    _, cams, images, _, pts = setup
    torch.manual_seed(0)
    model = OSP(SMALL).train()
    p = pts[None, ::5]
    labels = (p[0, :, 2] < 0.5).long() * 11 + (p[0, :, 2] >= 0.5).long() * 17  # road below, free above
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    w = class_weights()
    losses = []
    for _ in range(20):
        outs = model(images, cams, p)
        loss = occupancy_loss(outs[-1][0], labels, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0], losses


def test_param_groups_slow_the_resnet_only_as_the_official_recipe():
    from osp_model.train import param_groups

    model = OSP(SMALL)
    groups = {g["name"]: g for g in param_groups(model, 2e-4, 0.1, 1.0, 0.01)}
    names = {id(p): n for n, p in model.named_parameters()}
    assert {names[id(p)].split(".")[1] for p in groups["backbone.resnet."]["params"]} == {"resnet"}
    assert {names[id(p)].split(".")[1] for p in groups["backbone.fpn."]["params"]} == {"fpn"}
    assert all(not names[id(p)].startswith("backbone.") for p in groups["rest"]["params"])
    assert sum(len(g["params"]) for g in groups.values()) == sum(p.requires_grad for p in model.parameters())
    assert groups["backbone.resnet."]["lr"] == pytest.approx(2e-5) and groups["backbone.fpn."]["lr"] == 2e-4
    assert groups["rest"]["lr"] == 2e-4 and all(g["weight_decay"] == 0.01 for g in groups.values())


@pytest.mark.slow  # several seconds of model work
def test_exit_shares_keep_the_official_adaptive_select_counts(setup):
    from osp_model.model import OFFICIAL_EXIT_SHARES, exit_counts

    model, _, _, memory, pts = setup
    n = pts.shape[0]
    assert exit_counts(n, OFFICIAL_EXIT_SHARES, 3) == [n // 1000 + 1, n * 20 // 100]
    with torch.no_grad():
        layers = [lg[0].softmax(-1) for lg in model.decode(memory, pts[None])]
    one = model.predict(memory, pts, chunk_size=n, exit_shares=OFFICIAL_EXIT_SHARES, return_probs=True)
    counts = torch.bincount(one.exit_layer, minlength=3).tolist()
    assert counts == [n // 1000 + 1, n * 20 // 100, n - n // 1000 - 1 - n * 20 // 100]
    assert one.work_fraction == pytest.approx((counts[0] + 2 * counts[1] + 3 * counts[2]) / (3 * n))
    # Each point keeps its exit layer's output; those that left first were the most confident
    # then (to the decode path's rounding: 1e-4).
    for i in range(3):
        sel = one.exit_layer == i
        assert torch.allclose(one.probs[sel], layers[i][sel], atol=1e-4), i
    conf0 = layers[0].max(-1).values
    assert float(conf0[one.exit_layer == 0].min()) >= float(conf0.topk(counts[0]).values[-1]) - 1e-4
    conf1 = layers[1].max(-1).values
    stayed = one.exit_layer == 2
    assert float(conf1[one.exit_layer == 1].min()) >= float(conf1[stayed].max()) - 1e-4
    # Per chunk, as the official: 16,384 + 3,616 points leave 17 + 4 after the first layer.
    two = model.predict(memory, pts, chunk_size=16384, exit_shares=OFFICIAL_EXIT_SHARES)
    assert torch.bincount(two.exit_layer, minlength=3).tolist()[:2] == [17 + 4, 3276 + 723]
    with pytest.raises(ValueError, match="not both"):
        model.predict(memory, pts, confidence_threshold=0.9, exit_shares=OFFICIAL_EXIT_SHARES)
    with pytest.raises(ValueError, match="sum to at most 1"):
        model.predict(memory, pts, exit_shares=(0.7, 0.5))
