"""DCNv2 (osp_model/dcn.py) against a direct per-pixel formula, gradcheck, nn.Conv2d, mmcv names.

The reference below is written from mmcv's definition, one output pixel and one tap at a
time: sample the input bilinearly at (y * stride - pad + i * dilation + dy,
x * stride - pad + j * dilation + dx), zero where a corner falls outside the image (and
nothing at all when the point is at or beyond one pixel outside), times the tap's mask,
summed with the kernel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from osp_model.backbone import ImageBackbone, ResNet
from osp_model.config import get_preset
from osp_model.dcn import ModulatedDeformConv2d, modulated_deform_conv2d


def bilinear(img: np.ndarray, y: float, x: float) -> np.ndarray:
    """img (C, H, W) at continuous (y, x), mmcv's rule for points and corners outside."""
    _, h, w = img.shape
    if not (-1 < y < h and -1 < x < w):
        return np.zeros(img.shape[0])
    y0, x0 = math.floor(y), math.floor(x)
    ly, lx = y - y0, x - x0
    out = np.zeros(img.shape[0])
    for yy, xx, wt in ((y0, x0, (1 - ly) * (1 - lx)), (y0, x0 + 1, (1 - ly) * lx), (y0 + 1, x0, ly * (1 - lx))):
        if 0 <= yy < h and 0 <= xx < w:
            out += wt * img[:, yy, xx]
    if 0 <= y0 + 1 < h and 0 <= x0 + 1 < w:
        out += ly * lx * img[:, y0 + 1, x0 + 1]
    return out


def reference(x, offset, mask, weight, bias, stride, pad, dil, groups, dg) -> np.ndarray:
    """The per-pixel formula in float64 numpy loops (mask used as given)."""
    x, offset, mask, weight = (np.asarray(t, np.float64) for t in (x, offset, mask, weight))
    b, c, _, _ = x.shape
    o, cpg, kh, kw = weight.shape
    ho, wo = offset.shape[-2:]
    out = np.zeros((b, o, ho, wo))
    cg = c // dg
    for n in range(b):
        for yo in range(ho):
            for xo in range(wo):
                cols = np.zeros((c, kh * kw))  # the deformed im2col column of this pixel
                for i in range(kh):
                    for j in range(kw):
                        k = i * kw + j
                        for g in range(dg):
                            dy = offset[n, g * 2 * kh * kw + 2 * k, yo, xo]
                            dx = offset[n, g * 2 * kh * kw + 2 * k + 1, yo, xo]
                            m = mask[n, g * kh * kw + k, yo, xo]
                            py = yo * stride - pad + i * dil + dy
                            px = xo * stride - pad + j * dil + dx
                            cols[g * cg : (g + 1) * cg, k] = m * bilinear(x[n, g * cg : (g + 1) * cg], py, px)
                for og in range(groups):
                    o_sl = slice(og * (o // groups), (og + 1) * (o // groups))
                    c_sl = slice(og * cpg, (og + 1) * cpg)
                    out[n, o_sl, yo, xo] = weight[o_sl].reshape(o // groups, -1) @ cols[c_sl].reshape(-1)
    if bias is not None:
        out += np.asarray(bias, np.float64)[None, :, None, None]
    return out


CASES = [  # (C, O, H, W, stride, pad, dilation, groups, deform_groups)
    (4, 3, 5, 6, 1, 1, 1, 1, 1),
    (4, 6, 7, 6, 2, 1, 1, 1, 1),
    (4, 4, 7, 8, 1, 2, 2, 2, 2),
    (2, 2, 1, 4, 1, 1, 1, 1, 1),  # a one-row image
]


def _random_inputs(case, seed: int, dtype=torch.float64):
    c, o, h, w, s, p, d, g, dg = case
    gen = torch.Generator().manual_seed(seed)
    ho = (h + 2 * p - d * 2 - 1) // s + 1
    wo = (w + 2 * p - d * 2 - 1) // s + 1
    x = torch.randn(2, c, h, w, generator=gen, dtype=dtype)
    # Offsets up to +-2.5 px: samples fall between pixels, at the border and outside the image.
    offset = (torch.rand(2, dg * 18, ho, wo, generator=gen, dtype=dtype) - 0.5) * 5
    mask = torch.rand(2, dg * 9, ho, wo, generator=gen, dtype=dtype)
    weight = torch.randn(o, c // g, 3, 3, generator=gen, dtype=dtype)
    bias = torch.randn(o, generator=gen, dtype=dtype)
    return x, offset, mask, weight, bias


@pytest.mark.parametrize(
    "case", CASES, ids=[f"c{c[0]}o{c[1]}_{c[2]}x{c[3]}_s{c[4]}p{c[5]}d{c[6]}g{c[7]}dg{c[8]}" for c in CASES]
)
def test_matches_the_per_pixel_formula(case) -> None:
    x, offset, mask, weight, bias = _random_inputs(case, seed=1)
    _, _, _, _, s, p, d, g, dg = case
    got = modulated_deform_conv2d(x, offset, mask, weight, bias, s, p, d, g, dg)
    want = reference(x, offset, mask, weight, bias, s, p, d, g, dg)
    assert got.shape == want.shape
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    # The samples outside the image matter: with the offsets zeroed the answer differs.
    assert not np.allclose(modulated_deform_conv2d(x, offset * 0, mask, weight, bias, s, p, d, g, dg).numpy(), want)


def test_the_layer_reads_offsets_then_mask_logits_from_conv_offset() -> None:
    """mmcv's Pack: conv_offset's first 2/3 channels are (dy, dx) per tap, the last 1/3 mask logits."""
    torch.manual_seed(0)
    layer = ModulatedDeformConv2d(4, 5, 3, stride=1, padding=1, deform_groups=2, bias=True).double()
    with torch.no_grad():
        layer.conv_offset.weight.normal_(0, 0.3)
        layer.conv_offset.bias.normal_(0, 0.5)
    x = torch.randn(1, 4, 6, 7, dtype=torch.float64)
    out = layer.conv_offset(x).detach()
    offset, logits = out[:, :36], out[:, 36:]
    want = reference(x, offset, torch.sigmoid(logits), layer.weight.detach(), layer.bias.detach(), 1, 1, 1, 1, 2)
    np.testing.assert_allclose(layer(x).detach().numpy(), want, rtol=1e-12, atol=1e-12)


def test_gradcheck_float64() -> None:
    x, offset, mask, weight, bias = _random_inputs((2, 3, 4, 5, 1, 1, 1, 1, 1), seed=2)
    x, offset, mask, weight, bias = (
        t[:1] if t.dim() == 4 and t.shape[0] == 2 else t for t in (x, offset, mask, weight, bias)
    )
    args = [t.clone().requires_grad_(True) for t in (x, offset, mask, weight, bias)]

    def fn(*a):
        return modulated_deform_conv2d(*a, 1, 1, 1, 1, 1)

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-6, rtol=1e-5)
    # Strided and grouped as well.
    x, offset, mask, weight, bias = _random_inputs((4, 4, 6, 6, 2, 1, 1, 2, 2), seed=3)
    args = [
        t[:1].clone().requires_grad_(True) if t.dim() == 4 and t.shape[0] == 2 else t.clone().requires_grad_(True)
        for t in (x, offset, mask, weight, bias)
    ]

    def fn2(*a):
        return modulated_deform_conv2d(*a, 2, 1, 1, 2, 2)

    assert torch.autograd.gradcheck(fn2, args, eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "stride,pad,dil,groups", [(1, 1, 1, 1), (2, 1, 1, 1), (1, 2, 2, 1), (2, 0, 1, 2), (1, 1, 1, 4)]
)
def test_zero_offsets_and_unit_mask_are_nn_conv2d(stride, pad, dil, groups) -> None:
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 8, 9, 11, generator=gen, dtype=torch.float64)
    weight = torch.randn(4, 8 // groups, 3, 3, generator=gen, dtype=torch.float64)
    bias = torch.randn(4, generator=gen, dtype=torch.float64)
    want = F.conv2d(x, weight, bias, stride, pad, dil, groups)
    offset = torch.zeros(2, 18, *want.shape[-2:], dtype=torch.float64)
    mask = torch.ones(2, 9, *want.shape[-2:], dtype=torch.float64)
    got = modulated_deform_conv2d(x, offset, mask, weight, bias, stride, pad, dil, groups, 1)
    torch.testing.assert_close(got, want)  # float64 tolerances


def test_fresh_layer_is_half_a_conv_and_has_mmcv_names() -> None:
    layer = ModulatedDeformConv2d(8, 6, 3, stride=2, padding=1, bias=False).double()
    assert {k: tuple(v.shape) for k, v in layer.state_dict().items()} == {
        "weight": (6, 8, 3, 3),
        "conv_offset.weight": (27, 8, 3, 3),  # 3 * K: 2K offsets + K mask logits, deform_groups 1
        "conv_offset.bias": (27,),
    }
    assert not layer.conv_offset.weight.any() and not layer.conv_offset.bias.any()
    x = torch.randn(1, 8, 10, 12, dtype=torch.float64)
    # Zero offsets and sigmoid(0) = 0.5: half of the plain strided convolution.
    torch.testing.assert_close(layer(x), 0.5 * F.conv2d(x, layer.weight, None, 2, 1))


def test_bad_shapes_are_named() -> None:
    x = torch.randn(1, 4, 5, 5)
    w = torch.randn(3, 4, 3, 3)
    with pytest.raises(ValueError, match=r"offset must be \(1, 18, 5, 5\)"):
        modulated_deform_conv2d(x, torch.zeros(1, 9, 5, 5), torch.ones(1, 9, 5, 5), w, None, 1, 1)
    with pytest.raises(ValueError, match=r"mask must be \(1, 9, 5, 5\)"):
        modulated_deform_conv2d(x, torch.zeros(1, 18, 5, 5), torch.ones(1, 18, 5, 5), w, None, 1, 1)
    with pytest.raises(ValueError, match="deform groups"):
        ModulatedDeformConv2d(4, 4, 3, deform_groups=3)


def test_resnet_dcn_stages_follow_mmdet() -> None:
    """official_r101: DCNv2 in every 3x3 conv of stages 3 and 4 (caffe: stride 1), plain elsewhere."""
    cfg = get_preset("official_r101")
    net = ResNet(cfg.depth, cfg.fpn_stages, True, 1, cfg.resnet_style, cfg.dcn_stages)
    kinds = {}
    for i, n in enumerate((3, 4, 23, 3)):
        layer = getattr(net, f"layer{i + 1}")
        assert len(layer) == n
        kinds[i] = {type(b.conv2) for b in layer}
        for b in layer:
            assert tuple(b.conv2.stride) == (1, 1)  # caffe style: the stride sits on conv1
    assert kinds == {0: {torch.nn.Conv2d}, 1: {torch.nn.Conv2d}, 2: {ModulatedDeformConv2d}, 3: {ModulatedDeformConv2d}}
    keys = set(net.state_dict())
    assert "layer3.0.conv2.conv_offset.weight" in keys and "layer4.2.conv2.conv_offset.bias" in keys
    assert not any(k.startswith(("layer1.", "layer2.")) and "conv_offset" in k for k in keys)
    # pytorch style puts the stride on the deformable conv itself.
    py = ResNet(50, (3,), True, -1, "pytorch", (False, False, False, True))
    assert tuple(py.layer4[0].conv2.stride) == (2, 2) and isinstance(py.layer4[0].conv2, ModulatedDeformConv2d)
    # A basic-block ResNet gets it in its second 3x3 conv.
    r18 = ResNet(18, (3,), True, -1, "pytorch", (False, False, False, True))
    assert isinstance(r18.layer4[1].conv2, ModulatedDeformConv2d) and isinstance(r18.layer4[1].conv1, torch.nn.Conv2d)


def test_dcn_backbone_runs_and_trains_its_offsets() -> None:
    """A small DCN backbone: features of the right shapes, and the offset branch gets gradient."""
    cfg = get_preset("tiny").replace(dcn_stages=(False, False, True, True), image_size=(64, 96))
    torch.manual_seed(0)
    bb = ImageBackbone.from_config(cfg)
    x = torch.randn(2, 3, 64, 96)
    feats = bb(x)
    assert [tuple(f.shape) for f in feats] == [(2, 64, 8, 12), (2, 64, 4, 6), (2, 64, 2, 3)]
    sum(f.square().mean() for f in feats).backward()
    off = bb.resnet.layer3[0].conv2.conv_offset.weight.grad
    assert off is not None and float(off.abs().sum()) > 0
