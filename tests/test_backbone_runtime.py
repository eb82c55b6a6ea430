"""The backbone runtimes (fp32, channels_last, bf16, auto): what each computes, and where."""

from __future__ import annotations

import copy

import pytest
import torch

from osp_model import backbone_runtime
from osp_model.backbone import FrozenBatchNorm2d, fold_batchnorm
from osp_model.backbone_runtime import BACKBONE_RUNTIMES, native_bf16, resolve
from osp_model.model import OSP

from helpers.model import SMALL


def _model_and_images() -> tuple[OSP, torch.Tensor]:
    torch.manual_seed(0)
    model = OSP(SMALL).eval()
    images = torch.randn(1, 6, 3, *SMALL.image_size, generator=torch.Generator().manual_seed(1))
    return model, images


def test_auto_resolves_to_bf16_only_where_the_cpu_has_it_natively() -> None:
    assert resolve("auto", "cpu") == ("bf16" if native_bf16("cpu") else "channels_last")
    for name in ("fp32", "channels_last", "bf16"):
        assert resolve(name, "cpu") == name
    with pytest.raises(ValueError, match="unknown backbone runtime 'int8'"):
        resolve("int8", "cpu")


def test_auto_never_picks_emulated_bf16(monkeypatch) -> None:
    monkeypatch.setattr(backbone_runtime, "_cpu_flags", lambda: frozenset({"avx512f", "avx2"}))
    assert not native_bf16("cpu") and resolve("auto", "cpu") == "channels_last"
    monkeypatch.setattr(backbone_runtime, "_cpu_flags", lambda: frozenset({"avx512f", "amx_bf16"}))
    assert native_bf16("cpu") and resolve("auto", "cpu") == "bf16"


def test_runtimes_give_the_fp32_features_within_their_precision() -> None:
    model, images = _model_and_images()
    with torch.inference_mode():
        ref = model.image_features(images)
        assert model.set_backbone_runtime("channels_last") == "channels_last"
        cl = model.image_features(images)
        assert model.set_backbone_runtime("bf16") == "bf16"
        bf = model.image_features(images)
    assert [f.shape for f in cl] == [f.shape for f in ref] and all(f.dtype == torch.float32 for f in bf)
    for r, c, b in zip(ref, cl, bf, strict=True):
        scale = r.abs().max()
        assert scale > 0.1
        assert (c - r).abs().max() <= 1e-4 * scale
        # bfloat16 keeps 8 bits of mantissa: a few per cent of the largest feature at worst.
        err = (b - r).abs().max()
        assert 0 < err <= 0.05 * scale


def test_training_runs_fp32_whatever_the_runtime() -> None:
    model, images = _model_and_images()
    model.train()  # BatchNorm on batch statistics: both runs see the same normalisation
    with torch.no_grad():
        ref = model.image_features(images)
        model.set_backbone_runtime("bf16")
        out = model.image_features(images)
    for r, o in zip(ref, out, strict=True):
        # fp32 to rounding (the weights are channels_last now); bf16 would be ~1e-2 off.
        assert o.dtype == torch.float32 and (o - r).abs().max() <= 1e-5 * r.abs().max()


def test_the_node_parameter_offers_every_runtime_and_defaults_to_auto() -> None:
    from osp_ros.params import spec

    p = spec("model.backbone_runtime")
    assert p.default == "auto" and tuple(p.choices) == BACKBONE_RUNTIMES


def _random_statistics(module: torch.nn.Module, seed: int = 2) -> None:
    """Norm statistics and affines far from BN's init, so that folding them shows."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (torch.nn.BatchNorm2d, FrozenBatchNorm2d)):
                n = m.running_mean.numel()
                m.running_mean.copy_(torch.randn(n, generator=gen) * 0.5)
                m.running_var.copy_(torch.rand(n, generator=gen) * 2 + 0.2)
                m.weight.copy_(torch.randn(n, generator=gen))
                m.bias.copy_(torch.randn(n, generator=gen) * 0.3)


@pytest.mark.parametrize("frozen", [False, True])
def test_folding_the_norms_into_the_convs_keeps_the_float32_features(frozen: bool) -> None:
    torch.manual_seed(0)
    model = OSP(SMALL.replace(frozen_bn=frozen)).eval()
    _random_statistics(model.backbone)
    images = torch.randn(6, 3, *SMALL.image_size, generator=torch.Generator().manual_seed(1))
    norms = sum(isinstance(m, (torch.nn.BatchNorm2d, FrozenBatchNorm2d)) for m in model.backbone.modules())
    with torch.no_grad():
        ref = model.backbone(images)
        folded = fold_batchnorm(copy.deepcopy(model.backbone))
        out = folded(images)
    assert norms == 20 and not any(isinstance(m, (torch.nn.BatchNorm2d, FrozenBatchNorm2d)) for m in folded.modules())
    for r, o in zip(ref, out, strict=True):
        assert r.abs().max() > 0.1 and (o - r).abs().max() <= 1e-5 * r.abs().max()


def test_bf16_runs_a_prepared_copy_that_follows_the_weights() -> None:
    model, images = _model_and_images()
    _random_statistics(model.backbone)
    before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    model.set_backbone_runtime("bf16")
    with torch.inference_mode():
        ref = backbone_runtime.run(model.backbone, images.flatten(0, 1), "bf16")  # autocast alone
        out = model.image_features(images)
        again = model.image_features(images)
    prepared = model._runtime_backbone("bf16")
    assert prepared is model._runtime_backbone("bf16")  # made once while the weights stay
    convs = [m for m in prepared.modules() if type(m) is torch.nn.Conv2d]
    assert convs and all(m.weight.dtype == torch.bfloat16 for m in convs)
    assert all(torch.equal(v, before[k]) for k, v in model.backbone.state_dict().items())  # the model's own
    for r, o, a in zip(ref, out, again, strict=True):
        # exact o == a: the same prepared copy run twice on the same images in this process
        assert torch.equal(o, a) and 0 < (o - r).abs().max() <= 0.05 * r.abs().max()
    with torch.no_grad():
        model.backbone.resnet.bn1.weight.mul_(2.0)  # an optimizer step or load_state_dict would
    with torch.inference_mode():
        changed = model.image_features(images)
        fresh = backbone_runtime.run(backbone_runtime.prepare(model.backbone, "bf16"), images.flatten(0, 1), "bf16")
    assert model._runtime_backbone("bf16") is not prepared
    # exact: image_features runs this same prepare and run on the same images
    assert all(torch.equal(c, f) for c, f in zip(changed, fresh, strict=True))
    assert not torch.equal(changed[0], out[0])
    assert backbone_runtime.prepare(model.backbone, "channels_last") is model.backbone
