"""The backbone runtimes (fp32, channels_last, bf16, auto): what each computes, and where."""

from __future__ import annotations

import pytest
import torch

from osp_model import backbone_runtime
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
