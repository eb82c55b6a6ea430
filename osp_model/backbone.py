"""ResNet-18/34/50/101 and an FPN: multi-scale image features.

Parameter names follow torchvision's ResNet (conv1, bn1, layer1.0.conv1, ...,
layerN.0.downsample.0/1), so torchvision or mmdet ResNet weights load with the key map in
`checkpoint.py` (torchvision: unchanged under the `backbone.` prefix; mmdet: the same names
under `img_backbone.`). Stages listed in `dcn_stages` use modulated deformable convolution
(`dcn.ModulatedDeformConv2d`, mmcv's DCNv2 names: `conv2.weight`, `conv2.conv_offset.*`) for
the 3x3 conv of every block, as mmdet's ResNet with dcn=DCNv2 and stage_with_dcn. The FPN is
mmdet-like: 1x1 lateral convs, top-down sum, 3x3 output convs, extra levels by stride-2 3x3
convs on the last output (with ReLU before them).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .dcn import ModulatedDeformConv2d


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics and affine parameters (same buffer names as BN)."""

    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # BN checkpoints carry a step counter that frozen statistics have no use for.
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def conv3x3(inplanes: int, planes: int, stride: int, dcn: bool) -> nn.Module:
    """The 3x3 conv of a residual block: plain, or DCNv2 with the same geometry (no bias)."""
    if dcn:
        return ModulatedDeformConv2d(inplanes, planes, 3, stride, 1, bias=False)
    return nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int, norm, style: str = "pytorch", dcn: bool = False):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = norm(planes)
        # mmdet has no DCN basic block; the second conv (stride 1) is the one made deformable.
        self.conv2 = conv3x3(planes, planes, 1, dcn)
        self.bn2 = norm(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), norm(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, norm, style: str = "pytorch", dcn: bool = False):
        super().__init__()
        s1, s2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, s1, bias=False)
        self.bn1 = norm(planes)
        self.conv2 = conv3x3(planes, planes, s2, dcn)
        self.bn2 = norm(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = norm(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes * 4:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes * 4, 1, stride, bias=False), norm(planes * 4))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


_NORMS = (nn.BatchNorm2d, FrozenBatchNorm2d)


def _folded(conv: nn.Conv2d, norm: nn.Module) -> nn.Conv2d:
    """One conv computing norm(conv(x)) with the norm's statistics (inference only)."""
    scale = norm.weight.detach() * (norm.running_var + norm.eps).rsqrt()
    out = nn.Conv2d(
        conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation, conv.groups,
        bias=True, device=conv.weight.device,
    )  # fmt: skip
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(norm.running_mean)
    with torch.no_grad():
        out.weight.copy_(conv.weight.detach() * scale[:, None, None, None])
        out.bias.copy_((bias - norm.running_mean) * scale + norm.bias.detach())
    return out


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold, in place, every norm of this file's ResNet that follows a plain Conv2d into the
    conv (its weight scaled, a bias added) and leave nn.Identity in its place: inference
    only, the statistics are frozen into the weights. A deformable conv keeps its norm.
    Returns `module`."""
    for m in module.modules():
        for conv_name, norm_name in (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3")):
            conv, norm = getattr(m, conv_name, None), getattr(m, norm_name, None)
            if type(conv) is nn.Conv2d and isinstance(norm, _NORMS):
                setattr(m, conv_name, _folded(conv, norm))
                setattr(m, norm_name, nn.Identity())
        if isinstance(m, nn.Sequential) and len(m) == 2 and type(m[0]) is nn.Conv2d and isinstance(m[1], _NORMS):
            m[0], m[1] = _folded(m[0], m[1]), nn.Identity()  # a downsample branch
    return module


RESNET_SPECS = {
    18: (BasicBlock, (2, 2, 2, 2)),
    34: (BasicBlock, (3, 4, 6, 3)),
    50: (Bottleneck, (3, 4, 6, 3)),
    101: (Bottleneck, (3, 4, 23, 3)),
}


class ResNet(nn.Module):
    """ResNet returning the outputs of the requested stages (0..3 = C2..C5).

    `dcn_stages[i]` makes the 3x3 convs of stage i deformable (DCNv2).
    """

    def __init__(
        self,
        depth: int,
        out_stages: Sequence[int] = (1, 2, 3),
        frozen_bn: bool = True,
        frozen_stages: int = -1,
        style: str = "pytorch",
        dcn_stages: Sequence[bool] = (False, False, False, False),
    ):
        super().__init__()
        if len(dcn_stages) != 4:
            raise ValueError(f"dcn_stages has one flag per stage (4), got {tuple(dcn_stages)}")
        block, layers = RESNET_SPECS[depth]
        norm = FrozenBatchNorm2d if frozen_bn else nn.BatchNorm2d
        self.out_stages = tuple(out_stages)
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = norm(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        self.out_channels = []
        for i, (planes, n) in enumerate(zip((64, 128, 256, 512), layers, strict=False)):
            blocks = []
            for j in range(n):
                stride = (1 if i == 0 else 2) if j == 0 else 1
                blocks.append(block(inplanes, planes, stride, norm, style, bool(dcn_stages[i])))
                inplanes = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(inplanes)
        self.out_channels = [self.out_channels[s] for s in self.out_stages]
        self.frozen_stages = frozen_stages
        self._freeze()

    def _freeze(self) -> None:
        if self.frozen_stages < 0:
            return
        mods = [self.conv1, self.bn1] + [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        for m in mods:
            for p in m.parameters():
                p.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for i in range(4):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in self.out_stages:
                outs.append(x)
            if i >= max(self.out_stages):
                break
        return outs


class FPN(nn.Module):
    """Feature pyramid with `num_outs` levels of `out_channels` each.

    Extra levels (num_outs > inputs) are stride-2 3x3 convs on the previous output, with a ReLU
    before each; `relu_first_extra=False` leaves it out before the first one, as mmdet's FPN
    with add_extra_convs="on_output" and relu_before_extra_convs=True does.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_outs: int, relu_first_extra: bool = True):
        super().__init__()
        self.num_ins = len(in_channels)
        self.num_outs = num_outs
        self.relu_first_extra = relu_first_extra
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        for _ in range(num_outs - self.num_ins):
            self.output.append(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        lat = [conv(f) for conv, f in zip(self.lateral, feats, strict=True)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        outs = [self.output[i](lat[i]) for i in range(self.num_ins)]
        for i in range(self.num_ins, self.num_outs):
            src = outs[-1] if (i == self.num_ins and not self.relu_first_extra) else F.relu(outs[-1])
            outs.append(self.output[i](src))
        return outs


class ImageBackbone(nn.Module):
    """ResNet + FPN: (B, 3, H, W) -> list of (B, C, H / s, W / s), strides 8, 16, 32, 64 ..."""

    def __init__(
        self,
        depth: int,
        fpn_stages: Sequence[int],
        num_levels: int,
        out_channels: int,
        frozen_bn: bool = True,
        frozen_stages: int = -1,
        style: str = "pytorch",
        relu_first_extra: bool = True,
        dcn_stages: Sequence[bool] = (False, False, False, False),
    ):
        super().__init__()
        self.resnet = ResNet(depth, fpn_stages, frozen_bn, frozen_stages, style, dcn_stages)
        self.fpn = FPN(self.resnet.out_channels, out_channels, num_levels, relu_first_extra)

    @classmethod
    def from_config(cls, cfg) -> ImageBackbone:
        """The backbone an OSPConfig describes."""
        return cls(
            cfg.depth,
            cfg.fpn_stages,
            cfg.num_levels,
            cfg.embed_dim,
            cfg.frozen_bn,
            cfg.frozen_stages,
            cfg.resnet_style,
            cfg.fpn_relu_first_extra,
            cfg.dcn_stages,
        )

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.fpn(self.resnet(images))
