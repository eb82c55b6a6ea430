"""The state-dict keys and shapes of the official hustvl/osp model, derived by reading its code.

    .venv/bin/python tests/helpers/official_keys.py      # rewrites tests/fixtures/official_*.json

mmdet3d cannot run on these machines, so this module rebuilds the key list of
`BEVFormerOcc(...).state_dict()` by hand for the two official configs,
projects/configs/osp/osp.py and osp_minibatch.py. Each function below stands for one module
class and emits what its `__init__` registers, in registration order, under its prefix. How
each was read (hustvl/osp at HEAD, mmcv 1.4.0, mmdet 2.x, torch):

- BEVFormerOcc (detectors/bevformer_occ.py) is an MVXTwoStageDetector with only
  img_backbone, img_neck and pts_bbox_head configured; its GridMask holds no tensors.
- img_backbone: mmdet ResNet(depth=101, out_indices, frozen_stages=1, BN2d, style='caffe',
  dcn=DCNv2, stage_with_dcn=(F, F, T, T)). Stem: conv1 (7x7, no bias), bn1. Four ResLayers
  layer1..4 of (3, 4, 23, 3) Bottlenecks with planes 64 * 2**i, expansion 4: conv1 1x1, bn1,
  conv2 3x3, bn2, conv3 1x1, bn3, and in the first block of each stage downsample.0 (1x1
  conv) + downsample.1 (BN). All convs bias=False. Every BN (frozen or not: requires_grad
  only stops gradients) is a torch BatchNorm2d: weight, bias, running_mean, running_var and
  the scalar num_batches_tracked. In DCN stages conv2 is mmcv's ModulatedDeformConv2dPack
  ('DCNv2', bias=False): weight (planes, planes, 3, 3) and conv_offset, a Conv2d with bias
  and deform_groups * 3 * 3 * 3 = 27 outputs. All 4 stages exist whatever out_indices says.
- img_neck: mmdet FPN(in_channels, 256, num_outs, add_extra_convs='on_output'):
  lateral_convs.i and fpn_convs.i are ConvModules without norm, so each holds `conv` with
  weight and bias (bias='auto' is True without a norm); num_outs - len(in_channels) extra
  fpn_convs (256 -> 256, 3x3, stride 2) follow. osp.py: 2 inputs, 2 outputs, no extra;
  osp_minibatch.py: 3 inputs, 4 outputs, fpn_convs.3 extra.
- pts_bbox_head: BEVFormerOccHead (dense_heads/bevformer_occ_head.py, a BaseModule, not a
  DETRHead): loss_occ (mmdet CrossEntropyLoss) and MultiClassDiceLoss hold no tensors;
  positional_encoding = mmdet LearnedPositionalEncoding(num_feats=128, 50, 50): row_embed,
  col_embed; transformer; bev_embedding = Embedding(50 * 50, 256); then _init_layers:
  query_embedding (Linear 384->256, ReLU, Linear), feat_adapt_pos3d (Conv2d 1x1, ReLU,
  Conv2d 1x1), feat_position_encoder (Linear 3->256, LN, GELU, Linear, LN, GELU).
- transformer: TransformerOcc (modules/transformer_occ.py) with use_3d=True, pillar_h=4,
  out_dim 32, num_feature_levels 4 (its default: the config does not set it), num_cams 6,
  can_bus_norm True: encoder; decoder = two mmcv ConvModules (Conv3d 64->32 and 32->32,
  3x3x3, bias=False because norm_cfg_3d=BN3d is set; norm abbreviation 'bn'); predicter
  (Linear 32->64, Softplus, Linear 64->18); point_predicter (Linear, LN, ReLU, Linear, LN,
  ReLU, Linear 256->18); init_layers: level_embeds (4, 256), cams_embeds (6, 256),
  can_bus_mlp (Linear 18->128, ReLU, Linear 128->256, ReLU, then the module 'norm' = LN).
- encoder: BEVFormerEncoder (modules/encoder.py), an mmcv TransformerLayerSequence of 3
  OccBEVFormerLayers (`layers.N`), then bev_weight (1,), value_proj = Linear(256 / 4 = 64
  -> 256), occ_bev_attn = torch MultiheadAttention(256, 8) (in_proj_weight, in_proj_bias,
  out_proj; no bias_k/v, no separate q/k/v weights), sampling_offsets_3d = Linear(256,
  offset3d_num=1 * 3). num_occ_layers=1 of osp_minibatch.py builds nothing (that code is
  commented out).
- each layer: MyCustomBaseTransformerLayer with operation_order (cross_attn, norm, ffn,
  norm): attentions.0 = OccSpatialCrossAttention (dropout; deformable_attention =
  OccMSDeformableAttention3D(256, heads 8, levels _num_levels_, points 8): sampling_offsets
  Linear(256, 8 * L * 8 * 2), attention_weights Linear(256, 8 * L * 8), value_proj
  Linear(256, 256), output_proj None; then output_proj Linear(256, 256)); ffns.0 = mmcv FFN
  (layers.0 = Sequential(Linear 256->512, ReLU, Dropout), layers.1 = Linear 512->256,
  layers.2 Dropout); norms.0, norms.1 = LayerNorm(256).

The fixtures store {key: shape} in this order (the test compares the set of keys, not the
order); `num_batches_tracked` has shape [].
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
Shapes = dict[str, list[int]]

E = 256  # _dim_
FFN = 512  # _ffn_dim_
HEADS, POINTS = 8, 8  # OccMSDeformableAttention3D
BEV = 50  # bev_h_ = bev_w_
PILLAR = 4  # pillar_h_
CLASSES = 18

CONFIGS = {  # name: (ResNet out_indices, FPN in_channels, num_outs = _num_levels_)
    "osp": ((2, 3), (1024, 2048), 2),
    "osp_minibatch": ((1, 2, 3), (512, 1024, 2048), 4),
}


def fixture_path(name: str) -> Path:
    return FIXTURES / f"official_{name}_keys.json"


def bn(out: Shapes, p: str, n: int) -> None:
    for k in ("weight", "bias", "running_mean", "running_var"):
        out[f"{p}.{k}"] = [n]
    out[f"{p}.num_batches_tracked"] = []


def ln(out: Shapes, p: str, n: int) -> None:
    out[f"{p}.weight"], out[f"{p}.bias"] = [n], [n]


def linear(out: Shapes, p: str, n_in: int, n_out: int) -> None:
    out[f"{p}.weight"], out[f"{p}.bias"] = [n_out, n_in], [n_out]


def conv(out: Shapes, p: str, n_in: int, n_out: int, *kernel: int, bias: bool) -> None:
    out[f"{p}.weight"] = [n_out, n_in, *kernel]
    if bias:
        out[f"{p}.bias"] = [n_out]


def bottleneck(out: Shapes, p: str, inplanes: int, planes: int, downsample: bool, dcn: bool) -> None:
    conv(out, f"{p}.conv1", inplanes, planes, 1, 1, bias=False)
    bn(out, f"{p}.bn1", planes)
    conv(out, f"{p}.conv2", planes, planes, 3, 3, bias=False)
    if dcn:  # ModulatedDeformConv2dPack registers weight first, then conv_offset
        conv(out, f"{p}.conv2.conv_offset", planes, 27, 3, 3, bias=True)
    bn(out, f"{p}.bn2", planes)
    conv(out, f"{p}.conv3", planes, planes * 4, 1, 1, bias=False)
    bn(out, f"{p}.bn3", planes * 4)
    if downsample:
        conv(out, f"{p}.downsample.0", inplanes, planes * 4, 1, 1, bias=False)
        bn(out, f"{p}.downsample.1", planes * 4)


def resnet101(out: Shapes, p: str, stage_with_dcn=(False, False, True, True)) -> None:
    conv(out, f"{p}.conv1", 3, 64, 7, 7, bias=False)
    bn(out, f"{p}.bn1", 64)
    inplanes = 64
    for i, blocks in enumerate((3, 4, 23, 3)):
        planes = 64 * 2**i
        for j in range(blocks):
            bottleneck(out, f"{p}.layer{i + 1}.{j}", inplanes, planes, j == 0, stage_with_dcn[i])
            inplanes = planes * 4


def fpn(out: Shapes, p: str, in_channels: tuple[int, ...], num_outs: int) -> None:
    for i, c in enumerate(in_channels):
        conv(out, f"{p}.lateral_convs.{i}.conv", c, E, 1, 1, bias=True)
        conv(out, f"{p}.fpn_convs.{i}.conv", E, E, 3, 3, bias=True)
    for i in range(len(in_channels), num_outs):  # add_extra_convs='on_output': 256 in
        conv(out, f"{p}.fpn_convs.{i}.conv", E, E, 3, 3, bias=True)


def encoder_layer(out: Shapes, p: str, levels: int) -> None:
    a = f"{p}.attentions.0"
    linear(out, f"{a}.deformable_attention.sampling_offsets", E, HEADS * levels * POINTS * 2)
    linear(out, f"{a}.deformable_attention.attention_weights", E, HEADS * levels * POINTS)
    linear(out, f"{a}.deformable_attention.value_proj", E, E)
    linear(out, f"{a}.output_proj", E, E)
    linear(out, f"{p}.ffns.0.layers.0.0", E, FFN)
    linear(out, f"{p}.ffns.0.layers.1", FFN, E)
    ln(out, f"{p}.norms.0", E)
    ln(out, f"{p}.norms.1", E)


def encoder(out: Shapes, p: str, levels: int, num_layers: int = 3) -> None:
    for n in range(num_layers):
        encoder_layer(out, f"{p}.layers.{n}", levels)
    out[f"{p}.bev_weight"] = [1]
    linear(out, f"{p}.value_proj", E // PILLAR, E)
    out[f"{p}.occ_bev_attn.in_proj_weight"] = [3 * E, E]
    out[f"{p}.occ_bev_attn.in_proj_bias"] = [3 * E]
    linear(out, f"{p}.occ_bev_attn.out_proj", E, E)
    linear(out, f"{p}.sampling_offsets_3d", E, 3)


def transformer_occ(out: Shapes, p: str, levels: int) -> None:
    encoder(out, f"{p}.encoder", levels)
    mid, out_dim = E // PILLAR, 32
    conv(out, f"{p}.decoder.0.conv", mid, out_dim, 3, 3, 3, bias=False)
    bn(out, f"{p}.decoder.0.bn", out_dim)
    conv(out, f"{p}.decoder.1.conv", out_dim, out_dim, 3, 3, 3, bias=False)
    bn(out, f"{p}.decoder.1.bn", out_dim)
    linear(out, f"{p}.predicter.0", out_dim, out_dim * 2)
    linear(out, f"{p}.predicter.2", out_dim * 2, CLASSES)
    linear(out, f"{p}.point_predicter.0", E, E)
    ln(out, f"{p}.point_predicter.1", E)
    linear(out, f"{p}.point_predicter.3", E, E)
    ln(out, f"{p}.point_predicter.4", E)
    linear(out, f"{p}.point_predicter.6", E, CLASSES)
    out[f"{p}.level_embeds"] = [4, E]  # num_feature_levels: TransformerOcc's default 4
    out[f"{p}.cams_embeds"] = [6, E]
    linear(out, f"{p}.can_bus_mlp.0", 18, E // 2)
    linear(out, f"{p}.can_bus_mlp.2", E // 2, E)
    ln(out, f"{p}.can_bus_mlp.norm", E)


def occ_head(out: Shapes, p: str, levels: int) -> None:
    out[f"{p}.positional_encoding.row_embed.weight"] = [BEV, E // 2]
    out[f"{p}.positional_encoding.col_embed.weight"] = [BEV, E // 2]
    transformer_occ(out, f"{p}.transformer", levels)
    out[f"{p}.bev_embedding.weight"] = [BEV * BEV, E]
    linear(out, f"{p}.query_embedding.0", E * 3 // 2, E)
    linear(out, f"{p}.query_embedding.2", E, E)
    conv(out, f"{p}.feat_adapt_pos3d.0", E, E, 1, 1, bias=True)
    conv(out, f"{p}.feat_adapt_pos3d.2", E, E, 1, 1, bias=True)
    linear(out, f"{p}.feat_position_encoder.0", 3, E)
    ln(out, f"{p}.feat_position_encoder.1", E)
    linear(out, f"{p}.feat_position_encoder.3", E, E)
    ln(out, f"{p}.feat_position_encoder.4", E)


def official_keys(name: str) -> Shapes:
    """{key: shape} of the official model built from projects/configs/osp/<name>.py."""
    _, in_channels, levels = CONFIGS[name]
    out: Shapes = {}
    occ_head(out, "pts_bbox_head", levels)
    resnet101(out, "img_backbone")
    fpn(out, "img_neck", in_channels, levels)
    return out


def load_fixture(name: str) -> Shapes:
    """The committed fixture of one config."""
    return json.loads(fixture_path(name).read_text())["keys"]


def write_fixtures() -> list[Path]:
    paths = []
    for name in CONFIGS:
        doc = {
            "source": f"hustvl/osp projects/configs/osp/{name}.py, BEVFormerOcc.state_dict()",
            "made_by": "tests/helpers/official_keys.py (derived from the module definitions; see its docstring)",
            "keys": official_keys(name),
        }
        path = fixture_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        # One key per line: small diffs, and still a plain JSON file.
        lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in doc["keys"].items()]
        head = f'{{\n  "source": {json.dumps(doc["source"])},\n  "made_by": {json.dumps(doc["made_by"])},\n'
        path.write_text(head + '  "keys": {\n' + ",\n".join("  " + line for line in lines) + "\n  }\n}\n")
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in write_fixtures():
        print(f"wrote {p} ({len(load_fixture(p.stem[len('official_') : -len('_keys')]))} keys)")
    sys.exit(0)
