"""Deformable attention: the reference against a direct bilinear sum, and the hit path."""

import math

import torch

from osp_model.deformable_attention import ms_deform_attn, ms_deform_attn_hits, softmax_last, split_levels


def _direct(value, shapes, locs, weights):
    """Per-sample bilinear sum written out, align_corners=False, zero padding."""
    b, _, nh, d = value.shape
    _, q, _, nl, npnt, _ = locs.shape
    levels = split_levels(value, shapes)  # (B, H, D, h, w)
    out = torch.zeros(b, q, nh, d, dtype=value.dtype)
    for bi in range(b):
        for qi in range(q):
            for h in range(nh):
                for lv in range(nl):
                    hh, ww = shapes[lv]
                    for p in range(npnt):
                        x = locs[bi, qi, h, lv, p, 0].item() * ww - 0.5
                        y = locs[bi, qi, h, lv, p, 1].item() * hh - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        acc = torch.zeros(d, dtype=value.dtype)
                        for dx in (0, 1):
                            for dy in (0, 1):
                                xi, yi = x0 + dx, y0 + dy
                                wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
                                if 0 <= xi < ww and 0 <= yi < hh:
                                    acc = acc + wgt * levels[lv][bi, h, :, yi, xi]
                        out[bi, qi, h] += weights[bi, qi, h, lv, p] * acc
    return out.reshape(b, q, nh * d)


def _inputs(b=2, q=5, nh=2, d=3, shapes=((4, 6), (2, 3)), npnt=2, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in shapes)
    value = torch.randn(b, s, nh, d, generator=g, dtype=dtype)
    # Some locations fall outside [0, 1] to exercise the zero padding.
    locs = torch.rand(b, q, nh, len(shapes), npnt, 2, generator=g, dtype=dtype) * 1.2 - 0.1
    weights = (
        torch.rand(b, q, nh, len(shapes) * npnt, generator=g, dtype=dtype).softmax(-1).view(b, q, nh, len(shapes), npnt)
    )
    return value, shapes, locs, weights


def test_reference_equals_direct_bilinear_sum():
    value, shapes, locs, weights = _inputs()
    ref = ms_deform_attn(value, shapes, locs, weights)
    direct = _direct(value, shapes, locs, weights)
    assert ref.shape == (2, 5, 6)
    assert torch.allclose(ref, direct, atol=1e-12)
    assert ref.abs().sum() > 0


def test_reference_gradcheck():
    value, shapes, locs, weights = _inputs(b=1, q=3, nh=1, d=2, shapes=((3, 4), (2, 2)))
    # Keep locations away from pixel-centre lines where bilinear sampling has kinks.
    locs = (locs * 7).floor() / 7 + 0.03
    value.requires_grad_(True)
    locs.requires_grad_(True)
    weights.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda v, loc, w: ms_deform_attn(v, shapes, loc, w), (value, locs, weights), eps=1e-6, atol=1e-5
    )


def test_hit_path_equals_reference_on_hit_pairs():
    num_cams, q, nh, d, shapes, npnt = 4, 7, 2, 3, ((5, 8), (3, 4)), 3
    value, _, locs_all, weights_all = _inputs(b=num_cams, q=q, nh=nh, d=d, shapes=shapes, npnt=npnt, seed=1)
    ref = ms_deform_attn(value, shapes, locs_all, weights_all)  # every camera x every query
    hit = torch.rand(num_cams, q, generator=torch.Generator().manual_seed(2)) < 0.4
    cam, query = torch.nonzero(hit, as_tuple=True)
    levels = split_levels(value, shapes)
    out = ms_deform_attn_hits(levels, cam, locs_all[cam, query], weights_all[cam, query])
    assert out.shape == (len(cam), nh * d)
    assert len(cam) > 3
    assert torch.allclose(out, ref[cam, query], atol=1e-12)


def test_hit_path_gradients_match_reference():
    num_cams, q, shapes = 3, 4, ((4, 4), (2, 2))
    value, _, locs, weights = _inputs(b=num_cams, q=q, nh=2, d=2, shapes=shapes, npnt=2, seed=3)
    cam = torch.tensor([0, 0, 1, 2, 2])
    query = torch.tensor([0, 3, 1, 1, 2])
    for path in ("ref", "hits"):
        v = value.clone().requires_grad_(True)
        loc = locs[cam, query].clone().requires_grad_(True)
        if path == "ref":
            full_loc = locs.clone()
            full_loc[cam, query] = loc
            out = ms_deform_attn(v, shapes, full_loc, weights)[cam, query]
        else:
            out = ms_deform_attn_hits(split_levels(v, shapes), cam, loc, weights[cam, query])
        out.square().sum().backward()
        if path == "ref":
            g_ref = (v.grad.clone(), loc.grad.clone())
        else:
            g_hit = (v.grad.clone(), loc.grad.clone())
    assert torch.allclose(g_ref[0], g_hit[0], atol=1e-10)
    assert torch.allclose(g_ref[1], g_hit[1], atol=1e-10)


def test_hit_path_rejects_unsorted_cameras():
    value, shapes, locs, weights = _inputs(b=2, q=2)
    levels = split_levels(value, shapes)
    cam = torch.tensor([1, 0])
    try:
        ms_deform_attn_hits(levels, cam, locs[cam, torch.tensor([0, 1])], weights[cam, torch.tensor([0, 1])])
    except ValueError as exc:
        assert "sorted" in str(exc)
    else:
        raise AssertionError("unsorted pairs were accepted")


def test_softmax_last_equals_softmax_with_and_without_autograd() -> None:
    # Both sides are compared with the float64 softmax, not with each other: torch's own
    # float32 softmax takes vectorised or scalar exp paths depending on the thread split and
    # alignment. The bound is float32's resolution: exp(x - max) of logits up to |x| ~ 100
    # is exact to ~|x| ulp relative, i.e. ~1e-5 for the tiny probabilities, while a wrong
    # axis or a missing max shift is off by O(0.1) or gives NaN.
    torch.manual_seed(0)
    x = torch.randn(257, 4, 12) * 30  # large logits: the max shift must keep exp finite
    ref = x.double().softmax(-1)
    eps = torch.finfo(torch.float32).eps
    tol = 16 * eps  # absolute, on probabilities in [0, 1]
    with torch.inference_mode():
        fast = softmax_last(x.clone())
    assert torch.isfinite(fast).all()
    assert (fast.double() - ref).abs().max() <= tol
    assert (x.softmax(-1).double() - ref).abs().max() <= tol  # the two agree through the reference
    assert (fast.double().sum(-1) - 1).abs().max() <= tol
    a = x.clone().requires_grad_(True)
    b = x.double().requires_grad_(True)
    g = torch.randn_like(x)
    (softmax_last(a) * g).sum().backward()
    (b.softmax(-1) * g.double()).sum().backward()
    # d/dx_i = p_i (g_i - sum_j p_j g_j): float32 error ~ eps times the size of its terms.
    bound = 16 * eps * (g.abs().amax(-1, keepdim=True).double() + 1)
    assert ((a.grad.double() - b.grad).abs() <= bound).all()


def test_hits_accept_grid_coordinates() -> None:
    torch.manual_seed(1)
    levels = [torch.randn(2, 2, 3, 5, 7), torch.randn(2, 2, 3, 3, 4)]
    cam = torch.tensor([0, 0, 1])
    locs = torch.rand(3, 2, 2, 4, 2)
    w = torch.rand(3, 2, 2, 4)
    plain = ms_deform_attn_hits(levels, cam, locs, w)
    assert torch.allclose(ms_deform_attn_hits(levels, cam, 2 * locs - 1, w, grid_coords=True), plain, atol=1e-6)
