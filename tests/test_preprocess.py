"""The input path: osp's preprocessing against a hand-written official pipeline, and augmentations."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from osp_model.augment import grid_mask, hsv_to_rgb, photometric_distortion, rgb_to_hsv
from osp_model.config import get_preset
from osp_model.geometry import scale_intrinsics
from osp_model.preprocess import denormalize, prepare_images
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG


def _official_style(rgb: np.ndarray, k: np.ndarray, scale: float, size_divisor: int = 32):
    """What the official test pipeline does to one view, written independently: mmcv loads BGR
    float32, RandomScaleImageMultiViewImage resizes by `scale` (cv2 bilinear, pixel centres at
    +0.5: torch's bilinear with align_corners=False) and scales rows 0 and 1 of lidar2img,
    NormalizeMultiviewImage subtracts the caffe mean (std 1, to_rgb False), PadMultiViewImage
    pads right and bottom with zeros to a multiple of 32."""
    bgr = torch.from_numpy(rgb[..., ::-1].astype(np.float32).copy()).permute(2, 0, 1)[None]
    h, w = int(rgb.shape[0] * scale), int(rgb.shape[1] * scale)
    small = F.interpolate(bgr, size=(h, w), mode="bilinear", align_corners=False, antialias=False)[0]
    norm = small - torch.tensor([103.530, 116.280, 123.675]).view(3, 1, 1)
    ph, pw = -(-h // size_divisor) * size_divisor, -(-w // size_divisor) * size_divisor
    padded = torch.zeros(3, ph, pw)
    padded[:, :h, :w] = norm
    s = np.eye(4)
    s[0, 0] = s[1, 1] = scale
    k4 = np.eye(4)
    k4[:3, :3] = k
    return padded, (s @ k4)[:3, :3]


def test_official_input_path_equals_a_hand_written_official_pipeline() -> None:
    cfg = get_preset("official_r101")
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (900, 1600, 3), dtype=np.uint8) for _ in range(2)]
    ks = [NUSCENES_RIG[c].intrinsics for c in CAMERA_NAMES[:2]]
    x, k_model = prepare_images(rgb, ks, cfg)
    assert x.shape == (2, 3, 736, 1280)
    for i in range(2):
        want, want_k = _official_style(rgb[i], ks[i], 0.8)
        assert want.shape == x[i].shape
        torch.testing.assert_close(x[i], want, atol=2e-3, rtol=0)  # float rounding on a 0..255 scale
        np.testing.assert_allclose(k_model[i].numpy(), want_k, rtol=1e-6)
        assert torch.equal(x[i, :, 720:], torch.zeros(3, 16, 1280))  # the pad, zeros after normalising
    # The full-resolution preset: no resize at all, 28 rows of padding.
    full = get_preset("official_r101_full")
    xf, kf = prepare_images(rgb[:1], ks[:1], full)
    want, want_k = _official_style(rgb[0], ks[0], 1.0)
    torch.testing.assert_close(xf[0], want, atol=1e-4, rtol=0)
    np.testing.assert_allclose(kf[0].numpy(), want_k, rtol=1e-6)
    # Pictures come back in RGB.
    back = denormalize(xf, full)[0]
    assert np.abs(back[:900].astype(int) - rgb[0].astype(int)).max() <= 1


def test_stretch_and_fit_pad_scale_the_intrinsics_with_the_image() -> None:
    tiny = get_preset("tiny").replace(resize="stretch", image_size=(160, 288))
    k = NUSCENES_RIG["CAM_FRONT"].intrinsics
    img = np.zeros((900, 1600, 3), np.uint8)
    _, ks = prepare_images([img], [k], tiny)  # stretch: 1600x900 -> 288x160, two factors
    np.testing.assert_allclose(ks[0].numpy(), scale_intrinsics(k, 288 / 1600, 160 / 900), rtol=1e-6)
    fit = tiny.replace(resize="fit_pad", image_size=(192, 288))
    x, ks = prepare_images([img], [k], fit)  # one factor 0.18: 288x162, then 30 rows of padding
    np.testing.assert_allclose(ks[0].numpy(), scale_intrinsics(k, 0.18, 0.18), rtol=1e-6)
    mean = torch.tensor(fit.image_mean).view(3, 1) / torch.tensor(fit.image_std).view(3, 1)
    torch.testing.assert_close(x[0, :, 161], (-mean).expand(3, 288))  # a black image, normalised
    assert torch.equal(x[0, :, 162:], torch.zeros(3, 30, 288))


def test_float_images_go_the_same_path_as_uint8() -> None:
    cfg = get_preset("official_r101")
    img = np.random.default_rng(1).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    small = cfg.replace(image_size=(96, 160))
    a, _ = prepare_images([img], [np.eye(3)], small)
    b, _ = prepare_images([img.astype(np.float32)], [np.eye(3)], small)
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match="uint8"):
        prepare_images([img.astype(np.float64)], [np.eye(3)], small)


def test_grid_mask_drops_square_blocks_shared_by_the_batch() -> None:
    images = torch.ones(2, 6, 3, 96, 160)
    dropped = []
    for seed in range(40):
        out = grid_mask(images, np.random.default_rng(seed), prob=1.0)
        zero = out[0, 0, 0] == 0
        assert torch.equal(out == 0, zero.expand_as(out))  # one mask for every image and channel
        rows, cols = zero.any(1), zero.any(0)
        assert torch.equal(zero, rows[:, None] & cols[None, :])  # blocks: dropped rows x dropped columns
        dropped.append(float(zero.float().mean()))
    assert 0.15 < np.mean(dropped) < 0.35  # (d - l)^2 / d^2 with l = d / 2: about a quarter
    skipped = [torch.equal(grid_mask(images, np.random.default_rng(s), prob=0.7), images) for s in range(400)]
    assert 0.22 < np.mean(skipped) < 0.38  # applied with probability 0.7
    assert grid_mask(images, np.random.default_rng(0), prob=0.0) is images


def test_hsv_round_trip_and_photometric_distortion() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0, 255, (32, 48, 3)).astype(np.float32)
    hsv = rgb_to_hsv(rgb)
    assert hsv[..., 0].min() >= 0 and hsv[..., 0].max() < 360 and hsv[..., 1].max() <= 1 + 1e-6
    np.testing.assert_allclose(hsv_to_rgb(hsv), rgb, atol=1e-3)
    pure = np.array([[[255.0, 0, 0], [0, 255.0, 0], [0, 0, 255.0]]], np.float32)
    np.testing.assert_allclose(rgb_to_hsv(pure)[0, :, 0], [0, 120, 240], atol=1e-4)
    outs = [photometric_distortion(rgb, np.random.default_rng(s)) for s in range(30)]
    assert all(o.dtype == np.float32 and o.shape == rgb.shape for o in outs)
    changed = [not np.allclose(o, rgb, atol=1e-2) for o in outs]
    assert np.mean(changed) > 0.8  # all six steps are skipped with probability 1/64 only
    again = photometric_distortion(rgb, np.random.default_rng(3))
    np.testing.assert_array_equal(again, outs[3])  # seeded: the same distortion
    # Brightness moves the mean by at most 32, contrast scales it by 0.5..1.5.
    means = np.array([o.mean() for o in outs])
    assert means.min() > 0.5 * (rgb.mean() - 32) - 1 and means.max() < 1.5 * (rgb.mean() + 32) + 1
