"""The attention paths (reference, hits, fused) against each other and the fallback.

Every path test runs over the paths this environment has: reference and hits always, fused
when the extension is built (`make setup`). CI runs the suite with the extension, and the
fallback in the same run: `test_without_the_extension_*` here and `OSP_NO_EXTENSION=1 make
test-fast` in .ci/run.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from osp_model import fused_attention
from osp_model.config import get_preset
from osp_model.deformable_attention import (
    ATTENTION_PATHS,
    attention_path,
    fused_available,
    ms_deform_attn_fused,
    pack_values,
    split_levels,
    unpack_values,
)
from osp_model.geometry import Cameras
from osp_model.model import OSP

from helpers.attention import pairs, perturbed_tiny, reference
from helpers.tolerance import assert_argmax_agrees, assert_same_hit_pairs, near_frustum_edge

TESTS = Path(__file__).resolve().parent
PATHS = [p for p in ATTENTION_PATHS if p != "fused" or fused_available()]
# Skips only where the extension cannot be there (no compiler, or the deliberate
# OSP_NO_EXTENSION run): `test_extension_is_built_where_a_compiler_is` fails a missing build.
needs_fused = pytest.mark.skipif(not fused_available(), reason=f"fused extension: {fused_attention.status()}")


@needs_fused
def test_fused_equals_reference_per_pair() -> None:
    args = pairs()
    out = ms_deform_attn_fused(*args)
    ref = reference(*args)
    assert out.shape == (6, 2 * 3)
    assert ref.abs().sum() > 1
    assert (out - ref).abs().max() < 1e-12


@needs_fused
@pytest.mark.parametrize("d", [16, 32])
def test_fused_vectorised_channel_counts(d: int) -> None:
    # The kernel has compile-time loops for 8/16/32/64 channels per head, float32.
    args = pairs(nh=2, d=d, dtype=torch.float32, seed=4)
    ref = reference(*args)
    assert (ms_deform_attn_fused(*args) - ref).abs().max() < 1e-5
    # The kernel's own float32 softmax (a polynomial exp) on logits of the same weights.
    logits = args[-1].log() - 3.0
    assert (ms_deform_attn_fused(*args[:-1], logits, logits=True) - ref).abs().max() < 1e-5


@needs_fused
@pytest.mark.parametrize("logits", [False, True])
def test_fused_gradcheck_float64(logits: bool) -> None:
    value, shapes, cam, point, uv, offsets, weights = pairs()
    # Locations away from pixel-centre lines, where bilinear sampling has kinks.
    offsets = (offsets * 3).round() / 3 + 0.11
    inputs = [t.clone().requires_grad_(True) for t in (value, uv, offsets, weights * 3)]

    def fn(v, u, o, w):
        return ms_deform_attn_fused(v, shapes, cam, point, u, o, w, logits=logits)

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6)


@needs_fused
@pytest.mark.parametrize("logits", [False, True])
def test_fused_gradients_equal_reference(logits: bool) -> None:
    value, shapes, cam, point, uv, offsets, weights = pairs(seed=2)
    raw = weights.log() + 0.7  # softmax over each head's (level, point) gives the weights back
    g = torch.randn(len(cam), 6, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    grads = []
    for fused in (True, False):
        ins = [t.clone().requires_grad_(True) for t in (value, uv, offsets, raw if logits else weights)]
        if fused:
            out = ms_deform_attn_fused(ins[0], shapes, cam, point, ins[1], ins[2], ins[3], logits=logits)
        else:
            w = ins[3].view(6, 2, -1).softmax(-1).reshape(6, -1) if logits else ins[3]
            out = reference(ins[0], shapes, cam, point, ins[1], ins[2], w)
        (out * g).sum().backward()
        grads.append([t.grad for t in ins])
    for fused_grad, ref_grad in zip(*grads, strict=True):
        assert fused_grad.abs().sum() > 0
        assert (fused_grad - ref_grad).abs().max() < 1e-12


@needs_fused
@pytest.mark.parametrize("group", [1, 2])
def test_fused_mean_equals_the_pairs_averaged_per_row(group: int) -> None:
    # Inference's one call: each row's pairs (rows point // group) summed then divided by their
    # count, as index_add_ and a division do; a row without pairs is zero.
    value, shapes, cam, point, uv, offsets, weights = pairs(seed=3)
    per_pair = ms_deform_attn_fused(value, shapes, cam, point, uv, offsets, weights)
    rows = 6 // group + 1
    owner = point // group
    want = torch.zeros(rows, per_pair.shape[1], dtype=per_pair.dtype).index_add_(0, owner, per_pair)
    count = torch.bincount(owner, minlength=rows)
    want = want / count.clamp(min=1)[:, None].to(want.dtype)
    got = fused_attention.hits_attention_mean(value, shapes, cam, point, uv, offsets, weights, False, group, rows)
    # Rows with no pair, one pair (the kernel writes it in place) and several (summed after).
    assert got.shape == (rows, 6) and bool((count == 0).any()) and bool((count == 1).any()) and bool((count > 1).any())
    assert (got[count == 0] == 0).all() and got[count > 0].abs().sum() > 0.5
    assert (got - want).abs().max() < 1e-12
    with pytest.raises(RuntimeError, match="not below rows"):
        fused_attention.hits_attention_mean(value, shapes, cam, point, uv, offsets, weights, False, group, 2)
    # The linear layer's biases, added by the kernel to every row, give the same result.
    gen = torch.Generator().manual_seed(8)
    ob = torch.randn(offsets.shape[1], generator=gen, dtype=offsets.dtype)
    wb = torch.rand(weights.shape[1], generator=gen, dtype=weights.dtype) * 0.1
    mean = fused_attention.hits_attention_mean
    biased = mean(value, shapes, cam, point, uv, offsets - ob, weights - wb, False, group, rows, ob, wb)
    assert (biased - got).abs().max() < 1e-12
    with pytest.raises(RuntimeError, match="offset_bias must be"):
        mean(value, shapes, cam, point, uv, offsets, weights, False, group, rows, ob[:-1], wb)


@needs_fused
def test_fused_prefetches_large_maps_without_changing_results() -> None:
    # Maps of 2 MB per camera (over the cache): every tap is prefetched a pair ahead of its use.
    value, shapes, cam, point, uv, offsets, weights = pairs(shapes=((96, 160), (48, 80)), nh=2, d=16, seed=6)
    value, uv, offsets, weights = (t.float() for t in (value, uv, offsets, weights))
    assert value[0].numel() * 4 > 2**20
    ref = reference(value.double(), shapes, cam, point, uv.double(), offsets.double(), weights.double())
    assert (ms_deform_attn_fused(value, shapes, cam, point, uv, offsets, weights) - ref).abs().max() < 1e-5


@needs_fused
@pytest.mark.parametrize("widths", sorted(fused_attention.BLOCK_WIDTHS))
def test_decoder_block_equals_the_layers_torch_ops(widths: tuple[int, int]) -> None:
    # The layer after its attention in one call: rows in tiles of 32 and register blocks of
    # 6 and 2, so the counts cover full tiles, partial blocks and no rows at all.
    from osp_model.decoder import DecoderLayer

    e, f = widths
    torch.manual_seed(0)
    cfg = get_preset("tiny").replace(embed_dim=e, ffn_dim=f, num_heads=4)
    layer = DecoderLayer(cfg).eval()
    with torch.no_grad():
        for p in layer.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    ffn1, ffn2 = layer.ffn[0], layer.ffn[3]
    for q in (0, 1, 7, 33, 100):
        mean, query = torch.randn(q, e), torch.randn(q, e)
        with torch.inference_mode():
            x = layer.norm1(layer.attn.output_proj(mean) + query)
            want = layer.norm2(x + layer.ffn(x))
            got, _ = fused_attention.decoder_block(
                mean, query, layer.attn.output_proj, layer.norm1, ffn1, ffn2, layer.norm2
            )
        assert got.shape == (q, e)
        if q:
            assert want.abs().max() > 1 and (got - want).abs().max() < 1e-5
    assert fused_attention.decoder_block_supported(e, f, torch.zeros(1))
    assert not fused_attention.decoder_block_supported(e, f, torch.zeros(1, dtype=torch.float64))
    assert not fused_attention.decoder_block_supported(96, 192, torch.zeros(1))
    wide = DecoderLayer(get_preset("tiny").replace(embed_dim=96, ffn_dim=192, num_heads=4)).eval()
    with pytest.raises(RuntimeError, match="no kernel for embed_dim 96"):
        fused_attention.decoder_block(
            torch.zeros(2, 96),
            torch.zeros(2, 96),
            wide.attn.output_proj,
            wide.norm1,
            wide.ffn[0],
            wide.ffn[3],
            wide.norm2,
        )


@needs_fused
def test_position_mlp_in_one_call_equals_torch() -> None:
    from osp_model.position_encoding import PositionEncoder

    torch.manual_seed(0)
    for embed, feats in ((64, 32), (32, 8)):
        enc = PositionEncoder(embed, feats, get_preset("tiny").scene_range)
        # leading dims, 90 rows (full and partial tiles), some far beyond the 40 m box
        pts = torch.rand(2, 45, 3) * 80 - 40
        pts[1, :5] *= 6
        with torch.inference_mode():
            enc.attention = "fused"
            got = enc(pts)
            enc.attention = "hits"  # torch's normalisation, sine features and MLP
            want = enc(pts)
        assert got.shape == (2, 45, embed) and want.abs().max() > 0.1
        assert (got - want).abs().max() < 1e-5
    box = torch.zeros(3), torch.ones(3)
    lin, dim_t = torch.nn.Linear(24, 48), torch.ones(8)
    assert fused_attention.position_encoding(torch.zeros(3, 3), *box, dim_t, lin, torch.nn.Linear(48, 48)) is None
    assert fused_attention.position_encoding(torch.zeros(3, 3).double(), *box, dim_t, lin, lin) is None


@needs_fused
def test_compiled_hit_pairs_equal_torchs() -> None:
    from osp_model.decoder import make_hit_pairs
    from osp_model.rig import rig_arrays

    k, t, hw = rig_arrays(384 / 1600)
    one = Cameras.from_numpy(k, t, hw)
    two = Cameras(torch.cat([one.intrinsics, one.intrinsics]), torch.cat([one.cam2ego, one.cam2ego.flip(1)]), hw)
    gen = torch.Generator().manual_seed(3)
    pts = (torch.rand(3000, 3, generator=gen) - 0.5) * torch.tensor([160.0, 160.0, 12.0])  # many beyond 40 m
    pts[:5] = torch.tensor([[0.0, 0.0, 1.5]] * 5)  # at the cameras' centres: no depth
    pts[5] = float("nan")
    for cams, frame in (
        (one, torch.zeros(3000, dtype=torch.long)),
        (two, torch.randint(0, 2, (3000,), generator=gen)),  # frames interleaved
        (one, torch.zeros(0, dtype=torch.long)),
    ):
        p = pts[: len(frame)]
        with torch.inference_mode():
            want = make_hit_pairs(p, frame, cams)
            got = make_hit_pairs(p, frame, cams, compiled=True)
        # The two projections round differently (FMA, order): a point within 1e-3 px of an
        # image edge may be a hit in one only; every other pair is the same, in the same order.
        edge = np.zeros(len(frame), bool)
        for b in range(cams.intrinsics.shape[0]):
            sel = (frame == b).numpy()
            edge[sel] = near_frustum_edge(p[sel], cams.intrinsics[b], cams.cam2ego[b], hw)
        assert_same_hit_pairs(got, want, edge, uv_tol=1e-6)
        assert len(frame) == 0 or 1000 < len(want.point) < 2 * len(frame)
    with pytest.raises(RuntimeError, match="out of range"):
        make_hit_pairs(pts[:4], torch.full((4,), 2), two, compiled=True)
    grad = pts[:10].clone().requires_grad_(True)  # training: torch's pairs, differentiable uv
    assert make_hit_pairs(grad, torch.zeros(10, dtype=torch.long), one, compiled=True).uv.requires_grad


@needs_fused
def test_compiled_hit_pairs_follow_cameras_changed_in_place() -> None:
    # The ops' camera arguments are kept between calls for the same numbers, never the same objects.
    from osp_model.decoder import make_hit_pairs
    from osp_model.rig import rig_arrays

    k, t, hw = rig_arrays(384 / 1600)
    cams = Cameras.from_numpy(k, t, hw)
    pts = (torch.rand(2000, 3, generator=torch.Generator().manual_seed(4)) - 0.5) * torch.tensor([80.0, 80.0, 6.0])
    frame = torch.zeros(2000, dtype=torch.long)
    with torch.inference_mode():
        before = make_hit_pairs(pts, frame, cams, compiled=True)
        cams.cam2ego[..., :3, 3] += torch.tensor([5.0, 0.0, 0.0])  # the rig moved 5 m, same tensor
        cams.intrinsics[..., 0, 0] *= 1.5  # and zoomed
        moved = make_hit_pairs(pts, frame, cams, compiled=True)
        want = make_hit_pairs(pts, frame, cams)
    assert not torch.equal(moved.point, before.point)
    # As in test_compiled_hit_pairs_equal_torchs: the same pairs but at an image edge.
    edge = near_frustum_edge(pts, cams.intrinsics[0], cams.cam2ego[0], hw)
    assert_same_hit_pairs(moved, want, edge, uv_tol=1e-6)


@needs_fused
def test_locality_order_sorts_points_as_the_kernel_sorts_pairs() -> None:
    from osp_model.decoder import make_hit_pairs
    from osp_model.rig import rig_arrays

    k, t, hw = rig_arrays(384 / 1600)
    cams = Cameras.from_numpy(k, t, hw)
    gen = torch.Generator().manual_seed(5)
    pts = (torch.rand(4000, 3, generator=gen) - 0.5) * torch.tensor([120.0, 120.0, 10.0])
    pts[:20, 2] = 60.0  # straight above the car: no camera sees them
    frame = torch.zeros(4000, dtype=torch.long)
    order = fused_attention.locality_order(pts, frame, cams)
    assert torch.equal(order.sort().values, torch.arange(4000))  # a permutation
    pairs = make_hit_pairs(pts, frame, cams)
    cell = (pairs.camera * 32 + (pairs.uv[:, 1] * 32).long()) * 32 + (pairs.uv[:, 0] * 32).long()
    first = torch.full((4000,), 6 * 32 * 32, dtype=torch.long).scatter_reduce(0, pairs.point, cell, "amin")
    assert bool((first[order].diff() >= 0).all())  # by first camera, then cell
    seen = int((first < 6 * 32 * 32).sum())
    assert 1000 < seen < 3980
    position = torch.empty(4000, dtype=torch.long).scatter_(0, order, torch.arange(4000))
    assert bool((position[:20] >= seen).all())  # the unseen come last
    unseen = order[seen:]
    assert bool((unseen.diff() > 0).all())  # in their own order


@needs_fused
def test_predict_in_locality_order_returns_the_callers_order() -> None:
    from osp_model.bench import rig_cameras

    model = perturbed_tiny(seed=2)
    model.set_attention("fused")
    cams = rig_cameras(model.cfg, torch.device("cpu"))
    torch.manual_seed(2)
    pts = (torch.rand(3000, 3) - 0.5) * torch.tensor([100.0, 100.0, 8.0])
    with torch.inference_mode():
        memory = model.encode(torch.randn(1, 6, 3, *model.cfg.image_size), cams)
        want = model.decode(memory, pts[None])[-1][0].softmax(-1)  # the caller's order throughout
    assert not torch.equal(
        model.decoder.locality_order(pts, torch.zeros(3000, dtype=torch.long), cams), torch.arange(3000)
    )
    got = model.predict(memory, pts, chunk_size=1000, return_probs=True)
    assert (got.probs - want).abs().max() < 1e-5
    assert torch.equal(got.labels, got.probs.argmax(-1))  # exact: its labels are its probabilities' argmax
    # Another path's probabilities (within 1e-5): a label may flip only at a near-tie (2e-5).
    assert_argmax_agrees(got.labels, want, tol=2e-5)
    assert len(set(got.labels.tolist())) > 1


@needs_fused
@pytest.mark.parametrize(("embed", "classes"), [(64, 18), (32, 5)])
def test_point_head_in_one_call_equals_torch(embed: int, classes: int) -> None:
    from osp_model.head import PointHead

    torch.manual_seed(1)
    head = PointHead(embed, classes).eval()
    with torch.no_grad():
        for m in head.mlp:
            if isinstance(m, torch.nn.LayerNorm):  # not the identity they start as
                m.weight.normal_(1, 0.2)
                m.bias.normal_(0, 0.2)
    x = torch.randn(77, embed)  # full and partial tiles
    with torch.inference_mode():
        head.attention = "hits"
        want = head(x)
        head.attention = "fused"
        got = head(x)
    assert got.shape == (77, classes) and want.abs().max() > 0.5
    assert (got - want).abs().max() < 1e-5
    assert fused_attention.point_head(torch.zeros(0, embed), head.mlp).shape == (0, classes)
    assert fused_attention.point_head(torch.zeros(3, 48), PointHead(48, 18).mlp) is None  # torch's ops
    assert fused_attention.point_head(torch.zeros(3, 64), PointHead(64, 40).mlp) is None


@needs_fused
def test_sum_linear_equals_the_matmul_of_the_sum() -> None:
    torch.manual_seed(4)
    for width, out in ((64, 144), (32, 48), (64, 16)):
        x, y, w = torch.randn(83, width), torch.randn(83, width), torch.randn(out, width)
        got = fused_attention.sum_linear(x, y, w)
        assert got.shape == (83, out)
        assert (got - (x + y) @ w.t()).abs().max() < 1e-4 * w.abs().sum(1).max()
        alone = fused_attention.sum_linear(x, None, w)  # no y: x @ w^T (queries of zeros)
        assert alone.shape == (83, out)
        assert (alone - x @ w.t()).abs().max() < 1e-4 * w.abs().sum(1).max()
        # exact: x + 0 is x, then the same tile GEMM on the same rows (each row's sums in a fixed order)
        assert torch.equal(alone, fused_attention.sum_linear(x, torch.zeros_like(x), w))
    assert fused_attention.sum_linear(torch.zeros(0, 64), torch.zeros(0, 64), w.new_zeros(32, 64)).shape == (0, 32)
    assert fused_attention.sum_linear(x, y, torch.zeros(40, 64)) is None  # not a multiple of 16
    assert fused_attention.sum_linear(torch.zeros(2, 48), torch.zeros(2, 48), torch.zeros(16, 48)) is None


@needs_fused
def test_head_probabilities_in_one_call_equal_torchs_softmax() -> None:
    from osp_model.head import PointHead

    torch.manual_seed(2)
    head = PointHead(64, 18).eval()
    with torch.no_grad():
        head.mlp[-1].weight.mul_(5)  # confident rows as well as flat ones
    x = torch.randn(90, 64)
    with torch.inference_mode():
        head.attention = "hits"
        want = head(x).softmax(-1)
        assert torch.equal(head.probabilities(x), want)  # exact: off the fused path it is these torch ops
        head.attention = "fused"
        got = head.probabilities(x)
    assert got.shape == (90, 18) and want.max() > 0.5
    assert (got - want).abs().max() < 1e-6 and (got.sum(-1) - 1).abs().max() < 1e-5
    assert_argmax_agrees(got.argmax(-1), want, tol=2e-6)  # within 1e-6: a flip only at a near-tie
    x[4, 7] = float("nan")  # a bad input row stays bad through the relus, as in torch
    with torch.inference_mode():
        bad = head.probabilities(x)
        head.attention = "hits"
        assert torch.equal(bad.isnan(), head.probabilities(x).isnan())
        head.attention = "fused"
    assert bool(bad[4].isnan().all()) and int(bad.isnan().sum()) == 18
    with torch.no_grad():
        head.mlp[-1].bias[3] = float("nan")  # a corrupt class: NaN rows, as torch's softmax gives
    with torch.inference_mode():
        assert bool(head.probabilities(x).isnan().all())


@needs_fused
@pytest.mark.parametrize("m", [1, 2, 5])
def test_decoder_block_gives_the_group_points_of_its_output(m: int) -> None:
    torch.manual_seed(3)
    layer = OSP(get_preset("tiny")).decoder.layers[0].eval()
    offsets = torch.nn.Linear(64, 3 * m)
    mean, query, points = torch.randn(41, 64), torch.randn(41, 64), torch.randn(41, 3) * 30
    args = (layer.attn.output_proj, layer.norm1, layer.ffn[0], layer.ffn[3], layer.norm2)
    with torch.inference_mode():
        alone, none = fused_attention.decoder_block(mean, query, *args)
        out, got = fused_attention.decoder_block(mean, query, *args, group=(points, offsets))
        want = (points[:, None, :] + offsets(out).view(-1, m, 3)).reshape(-1, 3)
        wide = fused_attention.decoder_block(mean, query, *args, group=(points, torch.nn.Linear(64, 18)))
    # exact: the group points are an extra output; each row's output is the same kernel's arithmetic
    assert none is None and torch.equal(out, alone)
    assert got.shape == (41 * m, 3) and (want - points.repeat_interleave(m, 0)).abs().max() > 0.1
    assert (got - want).abs().max() < 1e-5
    assert wide[1] is None and torch.equal(wide[0], alone)  # M = 6: the caller runs torch's layer


@needs_fused
def test_class_max_equals_torchs_max() -> None:
    x = torch.rand(3000, 18, generator=torch.Generator().manual_seed(6))
    x[5, 3] = x[5, 9] = 2.0  # a tie: the first column, as torch
    x[6, 7] = float("nan")  # NaN is the largest, as torch
    x[7, 2] = x[7, 4] = float("nan")
    got, want = fused_attention.class_max(x), x.max(-1)
    # exact: a maximum selects one of its inputs, no arithmetic
    assert torch.equal(got[1], want[1]) and got[1][5] == 3 and got[1][6] == 7 and got[1][7] == 2
    finite = ~want[0].isnan()
    assert torch.equal(got[0][finite], want[0][finite]) and got[0].isnan().tolist() == (~finite).tolist()
    assert int((~finite).sum()) == 2
    empty = fused_attention.class_max(torch.zeros(0, 18))
    assert empty[0].shape == (0,) and empty[1].dtype == torch.long


@needs_fused
def test_decoder_block_reads_a_stride_zero_query_as_one_row() -> None:
    # The first layer's queries are zeros: one row expanded, never written out.
    torch.manual_seed(5)
    layer = OSP(get_preset("tiny")).decoder.layers[0].eval()
    mean = torch.randn(50, 64)
    ffn1, ffn2 = layer.ffn[0], layer.ffn[3]
    args = (layer.attn.output_proj, layer.norm1, ffn1, ffn2, layer.norm2)
    with torch.inference_mode():
        for row in (torch.zeros(1, 64), torch.randn(1, 64)):
            got = fused_attention.decoder_block(mean, row.expand(50, -1), *args)[0]
            # exact: the same numbers through the same per-row arithmetic, read with another stride
            assert torch.equal(got, fused_attention.decoder_block(mean, row.repeat(50, 1), *args)[0])


@needs_fused
def test_pair_order_changes_no_result() -> None:
    # The kernel sorts pairs by image cell unless they nearly are (predict's points are): both
    # branches, and any order of the pairs, give each pair the same row.
    value, shapes, cam, point, uv, offsets, weights = pairs(num_cams=2, q=400, shapes=((20, 30), (10, 15)), seed=9)
    gen = torch.Generator().manual_seed(1)
    cam = torch.arange(2).repeat_interleave(300)
    point = torch.randint(0, 400, (600,), generator=gen)
    uv = torch.rand(600, 2, generator=gen, dtype=value.dtype)
    cell = (cam * 32 + (uv[:, 1] * 32).long()) * 32 + (uv[:, 0] * 32).long()
    ordered = torch.argsort(cell, stable=True)  # camera-major still
    args = (value, shapes)
    shuffled = ms_deform_attn_fused(*args, cam, point, uv, offsets, weights)
    o = ordered
    in_order = ms_deform_attn_fused(*args, cam[o], point[o], uv[o], offsets, weights)
    assert shuffled.abs().sum() > 1
    assert torch.equal(in_order, shuffled[o])  # exact: each pair's row is computed alone, in a fixed order


@needs_fused
def test_fused_rejects_bad_input() -> None:
    value, shapes, cam, point, uv, offsets, weights = pairs()
    with pytest.raises(RuntimeError, match="level shapes"):
        ms_deform_attn_fused(value, ((5, 7), (3, 3)), cam, point, uv, offsets, weights)
    with pytest.raises(RuntimeError, match="share one dtype"):
        ms_deform_attn_fused(value.float(), shapes, cam, point, uv, offsets, weights)
    far = offsets.clone()
    far[0, 0] = float("nan")
    far[1, 1] = 1e30
    out = ms_deform_attn_fused(value, shapes, cam, point, uv, far, weights)  # no crash, finite
    assert torch.isfinite(out).all()
    bad = cam.flip(0).contiguous()
    ins = value.clone().requires_grad_(True)
    with pytest.raises(RuntimeError, match="sorted by camera"):
        ms_deform_attn_fused(ins, shapes, bad, point, uv, offsets, weights).sum().backward()


def test_pack_and_unpack_values_round_trip() -> None:
    value, shapes, *_ = pairs()
    levels = split_levels(value, shapes)
    packed = pack_values(levels)
    assert packed.is_contiguous() and torch.equal(packed, value)  # exact: copies
    assert all(torch.equal(a, b) for a, b in zip(unpack_values(packed, shapes), levels, strict=True))


def test_attention_path_selection(monkeypatch) -> None:
    monkeypatch.delenv("OSP_ATTENTION", raising=False)
    assert attention_path("cpu") == ("fused" if fused_available() else "hits")
    monkeypatch.setenv("OSP_ATTENTION", "hits")
    assert attention_path("cpu") == "hits"
    assert attention_path("cpu", "reference") == "reference"  # an explicit request wins
    monkeypatch.setenv("OSP_ATTENTION", "fastest")
    with pytest.raises(ValueError, match="attention path must be one of"):
        attention_path("cpu")


def test_without_the_extension_the_hit_path_runs(monkeypatch) -> None:
    monkeypatch.delenv("OSP_ATTENTION", raising=False)
    monkeypatch.setattr(fused_attention, "_state", {"ok": False, "reason": "not built (test)"})
    assert not fused_available() and attention_path("cpu") == "hits"
    with pytest.raises(RuntimeError, match="not available on cpu: not built"):
        attention_path("cpu", "fused")
    model = OSP(get_preset("tiny")).eval()
    with pytest.raises(RuntimeError, match="not available"):
        model.set_attention("fused")


def test_without_the_extension_osp_imports_and_predicts_in_a_fresh_process(tmp_path) -> None:
    # A fresh interpreter: nothing compiles at import, and the model runs on the hit path.
    code = (
        "import torch\n"
        "from osp_model.deformable_attention import attention_path\n"
        "from osp_model import bench\n"
        "from osp_model.config import get_preset\n"
        "cfg = get_preset('tiny')\n"
        "model, _, _, memory = bench._model_and_memory(bench.BenchContext(torch.device('cpu'), True, 1), cfg)\n"
        "pred = model.predict(memory, bench._visible_points(cfg, 300))\n"
        "print(attention_path('cpu'), tuple(pred.labels.shape))\n"
    )
    env = dict(os.environ, OSP_NO_EXTENSION="1", OSP_EXT_DIR=str(tmp_path / "none"))
    env.pop("OSP_ATTENTION", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["hits", "(300,)"]
    assert not (tmp_path / "none").exists()  # nothing was built


def test_extension_is_built_where_a_compiler_is() -> None:
    # `make setup` builds it ahead of time; a missing build where gcc exists is a setup bug.
    if os.environ.get("OSP_NO_EXTENSION"):
        assert not fused_available() and attention_path("cpu") == "hits"
    elif shutil.which(os.environ.get("CXX", "c++")):
        assert fused_available(), fused_attention.status()
        assert fused_attention.library_path().is_file()
    else:
        assert attention_path("cpu") == "hits"


@pytest.mark.slow  # a build of the extension (~30-70 s)
@pytest.mark.skipif(
    platform.machine() not in ("x86_64", "AMD64")
    or shutil.which("gcc") is None
    or bool(os.environ.get("OSP_NO_EXTENSION")),
    reason="the portable build targets x86-64-v3 with gcc",
)
def test_extension_without_avx512_equals_torch(tmp_path) -> None:
    # The fallbacks other CPUs run (plain loops where AVX-512 is absent), built and compared.
    env = dict(os.environ, OSP_EXT_DIR=str(tmp_path), PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent)]))
    res = subprocess.run(
        [sys.executable, str(TESTS / "helpers" / "portable_build.py")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    diffs = json.loads(res.stdout.strip().splitlines()[-1])
    assert diffs["logit_scale"] > 0.5
    assert diffs["head"] < 1e-5 and diffs["sum_linear"] < 1e-3 and diffs["hit_pairs_uv"] < 1e-6
    assert diffs["decoder_logits"] < 1e-4 and diffs["predict_probs"] < 1e-5 and diffs["visible_any_mismatches"] == 0
    assert 100 < diffs["visible_count"] < 3000 and diffs["class_max_mismatches"] == 0
    assert diffs["visible_at_edges"] <= 3  # the points left out of those comparisons: 0.1 % at most
    assert any(p.name.endswith(".so") for p in tmp_path.rglob("*"))  # built where the test said


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
def test_decoder_paths_agree_on_the_tiny_preset_at_20k_pois() -> None:
    from osp_model import bench

    model = perturbed_tiny()
    cfg = model.cfg
    cams = bench.rig_cameras(cfg, torch.device("cpu"))
    pts = bench._visible_points(cfg, 20000)
    with torch.inference_mode():
        memory = model.encode(torch.randn(1, 6, 3, *cfg.image_size), cams)
        logits = {}
        for path in PATHS:
            model.set_attention(path)
            logits[path] = model.decode(memory, pts[None])[-1]
    base = logits["hits"]
    assert base.shape == (1, 20000, 18) and base.std() > 0.05
    for path, out in logits.items():
        assert (out - base).abs().max() <= 1e-4, path


@pytest.mark.slow  # several seconds of model work: `make test` runs it, `make test-fast` does not
@pytest.mark.parametrize("path", PATHS)
def test_training_gradients_of_every_path_equal_the_hit_path(path: str) -> None:
    # The decoder and head in float64 on image features that take gradients (what the
    # backbone would get); float32 sums in another order differ by ~1e-4 relative, which
    # would hide a real error of that size.
    from osp_model import bench

    model = perturbed_tiny(1).train().double()
    cfg = model.cfg
    cams = bench.rig_cameras(cfg, torch.device("cpu"))
    two = Cameras(
        cams.intrinsics.expand(2, -1, -1, -1).double(), cams.cam2ego.expand(2, -1, -1, -1).double(), cams.image_size
    )
    gen = torch.Generator().manual_seed(3)
    h, w = cfg.image_size
    feats = [torch.randn(12, cfg.embed_dim, h // s, w // s, generator=gen, dtype=torch.float64) for s in (8, 16, 32)]
    pts = bench._visible_points(cfg, 600).view(2, 300, 3).double()
    grads = {}
    for p in ("hits", path):
        model.zero_grad()
        model.set_attention(p)
        levels = [f.clone().requires_grad_(True) for f in feats]
        logits = model.decode(model.decoder.prepare(levels, two), pts)
        sum(out.square().mean() for out in logits).backward()
        grads[p] = {n: t.grad.clone() for n, t in model.named_parameters() if t.grad is not None}
        grads[p].update({f"level{i}": f.grad for i, f in enumerate(levels)})
    assert grads[path].keys() == grads["hits"].keys()
    worst = max(((grads[path][n] - g).abs().max() / (g.abs().max() + 1e-30)).item() for n, g in grads["hits"].items())
    assert worst < 1e-9
    # Gradient reaches the GPCA offset layer through the sampling locations.
    assert grads[path]["decoder.group_offsets.weight"].abs().sum() > 0
    assert grads[path]["level0"].abs().sum() > 0


@needs_fused
def test_fused_sine_encoding_equals_torch() -> None:
    from osp_model.position_encoding import PositionEncoder, normalize_points, sine_encoding

    pe = PositionEncoder(embed_dim=16, num_feats=32, scene_range=(-40, -40, -1, 40, 40, 5.4))
    # Points far outside the box too (a 200 m query): angles up to ~100 rad.
    pts = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * 500 - 250
    ref = sine_encoding(normalize_points(pts, pe.scene_range), 32)
    with torch.inference_mode():
        pe.attention = "hits"
        torch_out = pe(pts[None])
        pe.attention = "fused"
        fused_out = pe(pts[None])
        i = torch.arange(32, dtype=torch.float32)
        dim_t = 10000.0 ** (2 * torch.div(i, 2, rounding_mode="floor") / 32)
        enc = fused_attention.sine_encoding(normalize_points(pts, pe.scene_range), dim_t)
    assert enc.shape == ref.shape == (4000, 96)
    assert (enc - ref).abs().max() < 2e-5  # float32 range reduction of angles up to ~100 rad
    assert fused_out.shape == (1, 4000, 16)
    assert (fused_out - torch_out).abs().max() < 1e-4
