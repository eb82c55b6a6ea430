"""Modulated deformable convolution (DCNv2) in pure PyTorch, with mmcv's parameter layout.

out[b, o, y, x] = bias[o] + sum_{c, k} W[o, c, k] * m[b, k, y, x] * I[b, c, p_k(y, x) + d[b, k, y, x]]

where p_k(y, x) = (y * stride - pad + i_k * dilation, x * stride - pad + j_k * dilation) is
the k-th tap (k = i * kw + j) of an ordinary convolution, d the learned (dy, dx) offset of that
tap, m its modulation and I[.] bilinear interpolation with zeros outside the image. These are
the semantics of mmcv's `modulated_deform_conv2d`:

- offset (B, deform_groups * 2 * K, Ho, Wo): for deform group g and tap k, channel
  g * 2K + 2k is dy and g * 2K + 2k + 1 is dx (rows first);
- mask (B, deform_groups * K, Ho, Wo): channel g * K + k, used as given (no sigmoid);
- deform group g owns input channels [g * C / dg, (g + 1) * C / dg).

`ModulatedDeformConv2d` is mmcv's `ModulatedDeformConv2dPack` (registered there as "DCNv2",
what the official ResNet-101 uses in stages 3 and 4): a plain conv `conv_offset` predicts
3 * deform_groups * K channels from the input, the first two thirds are the offsets and the
last third the mask logits (sigmoid). conv_offset starts at zero: zero offsets and mask 0.5.
Parameter names are mmcv's (`weight`, `bias`, `conv_offset.weight`, `conv_offset.bias`), so
official checkpoints load unchanged.

The sampling is one `grid_sample` for all taps: (B * dg, C / dg, K * Ho, Wo) samples, then
one batched matmul with the weight, as an im2col convolution would.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.modules.utils import _pair


def _out_size(size: int, kernel: int, stride: int, pad: int, dilation: int) -> int:
    return (size + 2 * pad - dilation * (kernel - 1) - 1) // stride + 1


def deform_sample(
    x: torch.Tensor,
    offset: torch.Tensor,
    kernel_size: tuple[int, int],
    stride: tuple[int, int],
    padding: tuple[int, int],
    dilation: tuple[int, int],
    deform_groups: int,
) -> torch.Tensor:
    """Bilinear samples of x (B, C, H, W) at every tap + offset: (B, C, K, Ho, Wo)."""
    b, c, h, w = x.shape
    kh, kw = kernel_size
    k = kh * kw
    ho, wo = offset.shape[-2:]
    dg = deform_groups
    ys = torch.arange(ho, dtype=x.dtype, device=x.device) * stride[0] - padding[0]
    xs = torch.arange(wo, dtype=x.dtype, device=x.device) * stride[1] - padding[1]
    tap_y = (torch.arange(kh, dtype=x.dtype, device=x.device) * dilation[0]).repeat_interleave(kw)
    tap_x = (torch.arange(kw, dtype=x.dtype, device=x.device) * dilation[1]).repeat(kh)
    off = offset.view(b, dg, k, 2, ho, wo)
    py = tap_y[:, None, None] + ys[None, :, None] + off[:, :, :, 0]  # (B, dg, K, Ho, Wo)
    px = tap_x[:, None, None] + xs[None, None, :] + off[:, :, :, 1]
    # grid_sample without corner alignment maps pixel p to (2p + 1) / size - 1 (also for size 1);
    # its zero padding is mmcv's: a corner outside the image contributes nothing.
    grid = torch.stack(((2 * px + 1) / w - 1, (2 * py + 1) / h - 1), dim=-1)
    grid = grid.view(b * dg, k * ho, wo, 2)
    sampled = F.grid_sample(
        x.reshape(b * dg, c // dg, h, w), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return sampled.view(b, c, k, ho, wo)


def modulated_deform_conv2d(
    x: torch.Tensor,
    offset: torch.Tensor,
    mask: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    groups: int = 1,
    deform_groups: int = 1,
) -> torch.Tensor:
    """DCNv2 with mmcv's argument order and layouts (see the module docstring); mask as given."""
    stride, padding, dilation = _pair(stride), _pair(padding), _pair(dilation)
    if x.dim() != 4:
        raise ValueError(f"input must be (B, C, H, W), got {tuple(x.shape)}")
    b, c, h, w = x.shape
    o, c_per_group, kh, kw = weight.shape
    k = kh * kw
    if c % groups or o % groups or c_per_group * groups != c:
        raise ValueError(f"weight {tuple(weight.shape)} does not fit {c} input channels in {groups} group(s)")
    if c % deform_groups:
        raise ValueError(f"{c} input channels do not split into {deform_groups} deform groups")
    ho = _out_size(h, kh, stride[0], padding[0], dilation[0])
    wo = _out_size(w, kw, stride[1], padding[1], dilation[1])
    if ho < 1 or wo < 1:
        raise ValueError(f"input {h}x{w} is smaller than the {kh}x{kw} kernel (dilated, padded)")
    if tuple(offset.shape) != (b, deform_groups * 2 * k, ho, wo):
        raise ValueError(f"offset must be {(b, deform_groups * 2 * k, ho, wo)}, got {tuple(offset.shape)}")
    if tuple(mask.shape) != (b, deform_groups * k, ho, wo):
        raise ValueError(f"mask must be {(b, deform_groups * k, ho, wo)}, got {tuple(mask.shape)}")
    dg = deform_groups
    sampled = deform_sample(x, offset, (kh, kw), stride, padding, dilation, dg)
    sampled = sampled.view(b, dg, c // dg, k, ho, wo)
    m = mask.view(b, dg, 1, k, ho, wo)
    # In place when nothing needs the unmasked samples for a gradient (inference): one less
    # copy of the largest tensor here.
    needs_grad = torch.is_grad_enabled() and (mask.requires_grad or sampled.requires_grad)
    sampled = sampled * m if needs_grad else sampled.mul_(m)
    # (B, groups, C/groups * K, L): channel-major then tap, the order of weight.view(o, C/groups * K).
    cols = sampled.reshape(b, groups, c_per_group * k, ho * wo)
    out = torch.matmul(weight.reshape(groups, o // groups, c_per_group * k), cols)
    out = out.reshape(b, o, ho, wo)
    if bias is not None:
        out = out + bias.view(1, o, 1, 1)
    return out


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer that predicts its own offsets and mask (mmcv's ModulatedDeformConv2dPack)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int],
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 0,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
        deform_groups: int = 1,
        bias: bool = True,
    ):
        super().__init__()
        if in_channels % groups or out_channels % groups:
            raise ValueError(f"channels {in_channels} -> {out_channels} do not split into {groups} groups")
        if in_channels % deform_groups:
            raise ValueError(f"{in_channels} input channels do not split into {deform_groups} deform groups")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = _pair(kernel_size)
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = groups, deform_groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, *self.kernel_size))
        if bias:
            self.bias = nn.Parameter(torch.empty(out_channels))
        else:
            self.register_parameter("bias", None)
        taps = self.kernel_size[0] * self.kernel_size[1]
        self.conv_offset = nn.Conv2d(
            in_channels, deform_groups * 3 * taps, self.kernel_size, self.stride, self.padding, self.dilation, bias=True
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The main weight as nn.Conv2d initialises its own; the offset branch at zero, so a
        # fresh layer samples the regular grid (at mask sigmoid(0) = 0.5).
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.weight.shape[1] * self.kernel_size[0] * self.kernel_size[1]
            nn.init.uniform_(self.bias, -1 / math.sqrt(fan_in), 1 / math.sqrt(fan_in))
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv_offset(x)
        n = self.deform_groups * self.kernel_size[0] * self.kernel_size[1]
        offset, mask = out[:, : 2 * n], out[:, 2 * n :].sigmoid()
        return modulated_deform_conv2d(
            x,
            offset,
            mask,
            self.weight,
            self.bias,
            self.stride,
            self.padding,
            self.dilation,
            self.groups,
            self.deform_groups,
        )

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
            f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
            f"deform_groups={self.deform_groups}, bias={self.bias is not None}"
        )


__all__ = ["ModulatedDeformConv2d", "deform_sample", "modulated_deform_conv2d"]
