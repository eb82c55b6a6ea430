"""osp_ros.conversions: images, CameraInfo, PointCloud2 and stamps, against hand-built bytes."""

from __future__ import annotations

import array
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("sensor_msgs.msg", reason="needs the ROS 2 message packages")

import math  # noqa: E402
import zlib  # noqa: E402
from types import SimpleNamespace  # noqa: E402

from builtin_interfaces.msg import Time  # noqa: E402
from hypothesis import example  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from osp_model.classes import PALETTE  # noqa: E402
from osp_model.rig import NUSCENES_RIG  # noqa: E402
from osp_ros import conversions as cv  # noqa: E402
from osp_ros.conversions import (  # noqa: E402
    IMAGE_ENCODINGS,
    camera_info_to_intrinsics,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_compressed_msg,
)

from helpers.strategies import CASES, any_float, names_one_of, raises_exactly  # noqa: E402


def _rng_image(h: int = 7, w: int = 5, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _smooth_image(h: int = 48, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (h + w - 2)], -1).astype(np.uint8)


def _raw_image(pixels: np.ndarray, encoding: str, step: int) -> Image:
    """An Image built from raw bytes, independently of the code under test."""
    h, w, ch = pixels.shape
    rows = np.full((h, step), 0xAB, np.uint8)  # non-zero padding must be ignored
    rows[:, : w * ch] = pixels.reshape(h, w * ch)
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=0, step=step)
    msg.data = array.array("B", rows.tobytes())
    return msg


# --------------------------------------------------------------------------------------- images


@pytest.mark.parametrize("pad", [0, 3, 13])
def test_image_rgb8_padded_is_zero_copy_view(pad: int) -> None:
    img = _rng_image()
    msg = _raw_image(img, "rgb8", 5 * 3 + pad)
    out = cv.image_to_rgb(msg)
    assert out.shape == (7, 5, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)
    msg.data[0] = (int(img[0, 0, 0]) + 1) % 256  # the view sees writes to the message
    assert out[0, 0, 0] == (int(img[0, 0, 0]) + 1) % 256


@pytest.mark.parametrize("pad", [0, 1, 8])
def test_image_bgr8_padded(pad: int) -> None:
    img = _rng_image(seed=1)
    out = cv.image_to_rgb(_raw_image(img[..., ::-1], "bgr8", 15 + pad))
    np.testing.assert_array_equal(out, img)
    assert out.flags["C_CONTIGUOUS"]  # no negative strides (torch.from_numpy rejects them)


def test_image_mono8_replicates() -> None:
    grey = np.random.default_rng(2).integers(0, 256, (4, 6, 1), dtype=np.uint8)
    out = cv.image_to_rgb(_raw_image(grey, "mono8", 8))
    assert out.shape == (4, 6, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey[..., 0])


@pytest.mark.parametrize("encoding", ["rgba8", "bgra8"])
def test_image_with_alpha(encoding: str) -> None:
    img = _rng_image(seed=3)
    px = img if encoding == "rgba8" else img[..., ::-1]
    px = np.concatenate([px, np.full((7, 5, 1), 77, np.uint8)], -1)
    np.testing.assert_array_equal(cv.image_to_rgb(_raw_image(px, encoding, 5 * 4 + 4)), img)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
@pytest.mark.parametrize("step_pad", [0, 5])
def test_rgb_to_image_msg_round_trip(encoding: str, step_pad: int) -> None:
    img = _rng_image(6, 9, seed=4)
    if encoding == "mono8":
        img = np.repeat(img[..., :1], 3, axis=2)
    ch = cv.IMAGE_ENCODINGS[encoding]
    msg = cv.rgb_to_image_msg(img, Header(frame_id="cam"), encoding=encoding, step=9 * ch + step_pad)
    assert (msg.height, msg.width, msg.encoding, msg.step) == (6, 9, encoding, 9 * ch + step_pad)
    assert len(msg.data) == 6 * msg.step and msg.header.frame_id == "cam"
    np.testing.assert_array_equal(cv.image_to_rgb(msg), img)


def test_rgb_to_image_msg_byte_order() -> None:
    msg = cv.rgb_to_image_msg(np.array([[[10, 20, 30]]], np.uint8), encoding="bgr8")
    assert bytes(msg.data) == bytes([30, 20, 10])


def test_image_full_size_fast_path() -> None:
    img = _rng_image(900, 1600, seed=5)
    msg = cv.rgb_to_image_msg(img)
    out = cv.image_to_rgb(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(out, img)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(encoding="16UC1"), "unsupported image encoding '16UC1'"),
        (dict(encoding="yuv422"), "supported: rgb8"),
        (dict(step=14), r"step 14 is smaller than width \* channels = 5 \* 3 = 15"),
        (dict(data_len=7 * 15 - 1), "104 bytes, fewer than height \\* step = 7 \\* 15 = 105"),
        (dict(height=0), "zero size"),
        (dict(width=0), "zero size"),
    ],
)
def test_image_errors(kwargs: dict, match: str) -> None:
    msg = _raw_image(_rng_image(), "rgb8", 15)
    if "encoding" in kwargs:
        msg.encoding = kwargs["encoding"]
    if "step" in kwargs:
        msg.step = kwargs["step"]
    if "data_len" in kwargs:
        msg.data = msg.data[: kwargs["data_len"]]
    if "height" in kwargs:
        msg.height = kwargs["height"]
    if "width" in kwargs:
        msg.width = kwargs["width"]
    with pytest.raises(ValueError, match=match):
        cv.image_to_rgb(msg)


def test_rgb_to_image_msg_errors() -> None:
    with pytest.raises(ValueError, match="uint8"):
        cv.rgb_to_image_msg(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        cv.rgb_to_image_msg(np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(ValueError, match="grey"):
        cv.rgb_to_image_msg(_rng_image(), encoding="mono8")
    with pytest.raises(ValueError, match="step 3 is smaller"):
        cv.rgb_to_image_msg(_rng_image(), step=3)


# ---------------------------------------------------------------------------------- compressed


def test_jpeg_round_trip() -> None:
    img = _smooth_image()
    msg = cv.rgb_to_compressed_msg(img, "jpeg", quality=95, header=Header(frame_id="c"))
    assert msg.format == "jpeg" and bytes(msg.data[:2]) == b"\xff\xd8" and msg.header.frame_id == "c"
    out = cv.compressed_to_rgb(msg)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img).mean() < 3.0


def test_png_round_trip_is_exact() -> None:
    img = _rng_image(33, 17, seed=6)
    msg = cv.rgb_to_compressed_msg(img, "png")
    assert msg.format == "png" and bytes(msg.data[:8]) == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(cv.compressed_to_rgb(msg), img)


def test_compressed_grey_png_becomes_rgb() -> None:
    import io

    from PIL import Image as PILImage

    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    bio = io.BytesIO()
    PILImage.fromarray(grey, mode="L").save(bio, format="PNG")
    msg = CompressedImage(format="mono8; png compressed ", data=array.array("B", bio.getvalue()))
    out = cv.compressed_to_rgb(msg)
    assert out.shape == (3, 4, 3)
    np.testing.assert_array_equal(out[..., 2], grey)


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_truncated(fmt: str) -> None:
    msg = cv.rgb_to_compressed_msg(_smooth_image(), fmt)
    msg.data = msg.data[: len(msg.data) // 2]
    with pytest.raises(ValueError, match=f"format '{fmt}'.*truncated or corrupt"):
        cv.compressed_to_rgb(msg)


def test_compressed_garbage_and_empty() -> None:
    msg = CompressedImage(format="jpeg", data=array.array("B", b"definitely not an image"))
    with pytest.raises(ValueError, match="format 'jpeg', 23 bytes starting b'definite'.*not a JPEG/PNG"):
        cv.compressed_to_rgb(msg)
    with pytest.raises(ValueError, match="format 'png'.* no data"):
        cv.compressed_to_rgb(CompressedImage(format="png"))
    with pytest.raises(ValueError, match="unsupported compressed format 'bmp'"):
        cv.rgb_to_compressed_msg(_rng_image(), "bmp")


# --------------------------------------------------------------------------------- camera info


def test_camera_info_round_trip_rig() -> None:
    cam = NUSCENES_RIG["CAM_FRONT"]
    msg = cv.intrinsics_to_camera_info(cam.intrinsics, cam.image_size, "CAM_FRONT", 1_700_000_000_123_456_789)
    assert msg.header.frame_id == "CAM_FRONT" and msg.header.stamp.sec == 1_700_000_000
    assert msg.header.stamp.nanosec == 123_456_789 and (msg.height, msg.width) == (900, 1600)
    np.testing.assert_array_equal(np.asarray(msg.p).reshape(3, 4)[:, :3], cam.intrinsics)
    k, size = cv.camera_info_to_intrinsics(msg)
    assert k.dtype == np.float64 and k.shape == (3, 3) and size == (900, 1600)
    np.testing.assert_array_equal(k, cam.intrinsics)


def test_camera_info_roi_and_binning() -> None:
    k0 = np.array([[1000.0, 0, 800], [0, 1000.0, 450], [0, 0, 1]])
    msg = cv.intrinsics_to_camera_info(k0, (900, 1600))
    msg.roi.x_offset, msg.roi.y_offset, msg.roi.width, msg.roi.height = 100, 50, 1200, 800
    msg.binning_x = msg.binning_y = 2
    k, size = cv.camera_info_to_intrinsics(msg)
    assert size == (400, 600)
    np.testing.assert_allclose(k, [[500.0, 0, 350], [0, 500.0, 200], [0, 0, 1]])


def _info_with(k: list[float], h: int = 900, w: int = 1600, rectified: bool = True) -> CameraInfo:
    """A CameraInfo whose matrix the reader uses (P = [k | 0] or K) is `k`; the other is garbage."""
    msg = CameraInfo(height=h, width=w)
    msg.header.frame_id = "CAM_X"
    k3 = np.asarray(k, dtype=np.float64).reshape(3, 3)
    other = np.full(12 if not rectified else 9, np.nan)
    if rectified:
        msg.p, msg.k = np.concatenate([k3, np.zeros((3, 1))], axis=1).reshape(-1), other
    else:
        msg.k, msg.p = k3.reshape(-1), other
    return msg


GOOD_K = [1000.0, 0.0, 800.0, 0.0, 1000.0, 450.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize(
    "k, h, w, match",
    [
        ([0.0] * 9, 900, 1600, "frame 'CAM_X'.*all zeros"),
        ([-5.0] + GOOD_K[1:], 900, 1600, "focal lengths must be positive, got fx=-5.0"),
        (GOOD_K[:4] + [0.0] + GOOD_K[5:], 900, 1600, "fy=0.0"),
        ([float("nan")] + GOOD_K[1:], 900, 1600, "non-finite"),
        (list(np.array(GOOD_K).reshape(3, 3).T.reshape(-1)), 900, 1600, "row-major"),
        (GOOD_K, 0, 1600, "image size must be positive, got height=0"),
        (GOOD_K, 900, 0, "width=0"),
    ],
)
@pytest.mark.parametrize("rectified", [True, False], ids=["P", "K"])
def test_camera_info_errors(k: list, h: int, w: int, match: str, rectified: bool) -> None:
    with pytest.raises(ValueError, match=match):
        cv.camera_info_to_intrinsics(_info_with(k, h, w, rectified), rectified=rectified)
    assert cv.camera_info_to_intrinsics(_info_with(GOOD_K, 900, 1600, rectified), rectified=rectified)[1] == (900, 1600)


def test_rectified_images_use_p_and_raw_images_k() -> None:
    """After rectification (image_proc) P holds the new camera matrix and K the raw one."""
    msg = cv.intrinsics_to_camera_info(np.array(GOOD_K).reshape(3, 3), (900, 1600), "CAM_X")
    p = np.array([[900.0, 0.0, 790.0, 0.0], [0.0, 905.0, 460.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    msg.p = p.reshape(-1)
    np.testing.assert_array_equal(cv.camera_info_to_intrinsics(msg)[0], p[:, :3])
    np.testing.assert_array_equal(cv.camera_info_to_intrinsics(msg, rectified=False)[0], np.reshape(GOOD_K, (3, 3)))
    p[0, 3] = -900.0 * 0.12  # the right camera of a 12 cm stereo pair
    msg.p = p.reshape(-1)
    with pytest.raises(ValueError, match="P has a translation column"):
        cv.camera_info_to_intrinsics(msg)
    msg.p = np.zeros(12)
    with pytest.raises(ValueError, match="P is all zeros.*images_rectified: false"):
        cv.camera_info_to_intrinsics(msg)
    msg.d = [0.1, float("nan"), 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="D has non-finite values"):
        cv.camera_info_distortion(msg)
    msg.d, msg.distortion_model = [-0.3, 0.1, 0.001, 0.0, 0.0], "Plumb_Bob"
    model, d = cv.camera_info_distortion(msg)
    assert model == "plumb_bob" and d.dtype == np.float64 and d.tolist() == [-0.3, 0.1, 0.001, 0.0, 0.0]


def test_intrinsics_to_camera_info_errors() -> None:
    with pytest.raises(ValueError, match="finite"):
        cv.intrinsics_to_camera_info(np.eye(4), (10, 10))
    with pytest.raises(ValueError, match="size"):
        cv.intrinsics_to_camera_info(np.eye(3), (0, 10))


# -------------------------------------------------------------------------------- point clouds


def _fields(msg: PointCloud2) -> list[tuple[str, int, int, int]]:
    return [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]


def test_cloud_full_layout_exact_bytes() -> None:
    xyz = np.array([[1.5, -2.25, 3.0], [0.0, 1e-3, -7.0]], np.float32)
    label = np.array([4, 17], np.uint8)
    conf = np.array([0.5, 0.875], np.float32)
    rgb = np.array([[255, 158, 0], [1, 2, 3]], np.uint8)
    hdr = Header(frame_id="base_link", stamp=Time(sec=12, nanosec=34))
    msg = cv.points_to_cloud(xyz, hdr, label=label, confidence=conf, rgb=rgb)
    F, U32 = PointField.FLOAT32, PointField.UINT32
    # label UINT32: the datatype PCL's PointXYZL / PointXYZRGBL declare for it.
    assert _fields(msg) == [
        ("x", 0, F, 1),
        ("y", 4, F, 1),
        ("z", 8, F, 1),
        ("confidence", 12, F, 1),
        ("rgb", 16, F, 1),
        ("label", 20, U32, 1),
    ]
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 2, 24, 48)
    assert msg.is_bigendian is False and msg.is_dense is True
    assert msg.header.frame_id == "base_link" and msg.header.stamp.sec == 12
    data = bytes(msg.data)
    assert len(data) == 48
    for i in range(2):
        x, y, z, c, rgb_bits, lab = struct.unpack_from("<4fII", data, 24 * i)
        assert (x, y, z) == tuple(float(v) for v in xyz[i]) and c == float(conf[i])
        r, g, b = (int(v) for v in rgb[i])
        assert rgb_bits == (r << 16) | (g << 8) | b and lab == label[i]
    out = cv.cloud_to_points(msg)
    assert set(out) == {"xyz", "label", "confidence", "rgb"}
    np.testing.assert_array_equal(out["xyz"], xyz)
    np.testing.assert_array_equal(out["label"], label)
    np.testing.assert_array_equal(out["confidence"], conf)
    np.testing.assert_array_equal(out["rgb"], rgb)
    assert out["xyz"].dtype == np.float32 and out["label"].dtype == np.uint32


@pytest.mark.parametrize(
    "extras, layout, step",
    [
        ((), [("x", 0), ("y", 4), ("z", 8)], 12),
        (("label",), [("x", 0), ("y", 4), ("z", 8), ("label", 12)], 16),
        (("label", "confidence"), [("x", 0), ("y", 4), ("z", 8), ("confidence", 12), ("label", 16)], 20),
        (("rgb",), [("x", 0), ("y", 4), ("z", 8), ("rgb", 12)], 16),
        (("label", "rgb"), [("x", 0), ("y", 4), ("z", 8), ("rgb", 12), ("label", 16)], 20),
    ],
)
def test_cloud_layout_subsets(extras: tuple, layout: list, step: int) -> None:
    n = 5
    rng = np.random.default_rng(7)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    kw = {}
    if "label" in extras:
        kw["label"] = rng.integers(0, 18, n).astype(np.uint8)
    if "confidence" in extras:
        kw["confidence"] = rng.random(n).astype(np.float32)
    if "rgb" in extras:
        kw["rgb"] = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    msg = cv.points_to_cloud(xyz, **kw)
    assert [(f.name, f.offset) for f in msg.fields] == layout
    assert msg.point_step == step and len(msg.data) == n * step
    out = cv.cloud_to_points(msg)
    np.testing.assert_array_equal(out["xyz"], xyz)
    for key, val in kw.items():
        np.testing.assert_array_equal(out[key], val)


def test_cloud_packed_rgb_float_convention() -> None:
    packed = cv.pack_rgb(np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8))
    assert packed.dtype == np.float32
    assert packed.view(np.uint32).tolist() == [0xFF0000, 0x00FF00, 0x0000FF]
    np.testing.assert_array_equal(cv.unpack_rgb(packed), [[255, 0, 0], [0, 255, 0], [0, 0, 255]])


def test_read_cloud_with_unusual_layout() -> None:
    """Organised 2x5 cloud, shuffled offsets, extra fields, padded rows, UINT32 rgb."""
    h, w, step, row_pad = 2, 5, 32, 8
    dt = np.dtype(
        {
            "names": ["intensity", "z", "ring", "x", "y", "label", "rgb"],
            "formats": ["<f4", "<f4", "<u2", "<f4", "<f4", "u1", "<u4"],
            "offsets": [0, 4, 8, 12, 20, 24, 28],
            "itemsize": step,
        }
    )
    rng = np.random.default_rng(8)
    rec = np.zeros((h, w), dt)
    rec["x"], rec["y"], rec["z"] = (rng.normal(size=(h, w)).astype(np.float32) for _ in range(3))
    rec["intensity"], rec["ring"] = 9.0, 3
    rec["label"] = rng.integers(0, 18, (h, w))
    rec["rgb"] = 0x00102030
    rows = np.zeros((h, w * step + row_pad), np.uint8)
    rows[:, : w * step] = rec.view(np.uint8).reshape(h, w * step)
    msg = PointCloud2(
        height=h, width=w, is_bigendian=False, point_step=step, row_step=w * step + row_pad, is_dense=True
    )
    pf = PointField
    msg.fields = [
        pf(name="intensity", offset=0, datatype=pf.FLOAT32, count=1),
        pf(name="z", offset=4, datatype=pf.FLOAT32, count=1),
        pf(name="ring", offset=8, datatype=pf.UINT16, count=1),
        pf(name="x", offset=12, datatype=pf.FLOAT32, count=1),
        pf(name="y", offset=20, datatype=pf.FLOAT32, count=1),
        pf(name="label", offset=24, datatype=pf.UINT8, count=1),
        pf(name="rgb", offset=28, datatype=pf.UINT32, count=1),
    ]
    msg.data = array.array("B", rows.tobytes())
    out = cv.cloud_to_points(msg)
    assert set(out) == {"xyz", "label", "rgb"}  # intensity and ring are not known fields
    expect = np.stack([rec["x"], rec["y"], rec["z"]], -1).reshape(-1, 3)
    np.testing.assert_array_equal(out["xyz"], expect)
    np.testing.assert_array_equal(out["label"], rec["label"].reshape(-1))
    np.testing.assert_array_equal(out["rgb"], np.tile([[0x10, 0x20, 0x30]], (10, 1)))
    # Without the last row's padding the data is still complete.
    msg.data = msg.data[: len(msg.data) - row_pad]
    np.testing.assert_array_equal(cv.cloud_to_points(msg)["xyz"], expect)


def _xyz_cloud(n: int = 4) -> PointCloud2:
    return cv.points_to_cloud(np.arange(n * 3, dtype=np.float32).reshape(n, 3), Header(frame_id="f"))


def test_cloud_read_errors() -> None:
    msg = _xyz_cloud()
    msg.is_bigendian = True
    with pytest.raises(ValueError, match="big-endian"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.fields = msg.fields[:2]
    with pytest.raises(ValueError, match="lacks field.*z; has x, y"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.fields[1].datatype = PointField.FLOAT64
    with pytest.raises(ValueError, match="'y' must be FLOAT32, got FLOAT64"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.fields[2].datatype = 42
    with pytest.raises(ValueError, match="unknown datatype 42"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.point_step = 10
    msg.row_step = 40
    with pytest.raises(ValueError, match="'z' .*offset 8.* point_step 10"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.row_step = 12
    with pytest.raises(ValueError, match="row_step 12 is smaller than width \\* point_step = 4 \\* 12"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.data = msg.data[:-1]
    with pytest.raises(ValueError, match="47 bytes, needs 48"):
        cv.cloud_to_points(msg)

    msg = _xyz_cloud()
    msg.fields = list(msg.fields) + [PointField(name="x", offset=0, datatype=7, count=1)]
    with pytest.raises(ValueError, match="field 'x' twice"):
        cv.cloud_to_points(msg)


def test_cloud_write_errors() -> None:
    xyz = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=r"xyz must be \(N, 3\)"):
        cv.points_to_cloud(np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match=r"label must be \(3,\)"):
        cv.points_to_cloud(xyz, label=np.zeros(2, np.uint8))
    with pytest.raises(ValueError, match=r"label values must be in \[0, 2\*\*32\)"):
        cv.points_to_cloud(xyz, label=np.array([0, 1, -1]))
    with pytest.raises(ValueError, match="label must be an integer array"):
        cv.points_to_cloud(xyz, label=np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="confidence must be a float"):
        cv.points_to_cloud(xyz, confidence=np.zeros(3, np.int32))
    with pytest.raises(ValueError, match=r"rgb must be \(3, 3\) uint8"):
        cv.points_to_cloud(xyz, rgb=np.zeros((3, 3), np.int64))
    with pytest.raises(ValueError, match="Header"):
        cv.points_to_cloud(xyz, header="base_link")


def test_cloud_empty_and_not_dense() -> None:
    msg = cv.points_to_cloud(np.zeros((0, 3), np.float32), label=np.zeros(0, np.uint8))
    assert msg.width == 0 and len(msg.data) == 0
    out = cv.cloud_to_points(msg)
    assert out["xyz"].shape == (0, 3) and out["label"].shape == (0,)
    nan = cv.points_to_cloud(np.array([[np.nan, 0, 0]], np.float64))
    assert nan.is_dense is False
    assert np.isnan(cv.cloud_to_points(nan)["xyz"][0, 0])


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(0, 300),
    with_label=st.booleans(),
    with_conf=st.booleans(),
    with_rgb=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_cloud_round_trip_property(n: int, with_label: bool, with_conf: bool, with_rgb: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    xyz = (rng.normal(size=(n, 3)) * 50).astype(np.float32)
    kw = {}
    if with_label:
        kw["label"] = rng.integers(0, 256, n).astype(np.uint8)
    if with_conf:
        kw["confidence"] = rng.random(n).astype(np.float32)
    if with_rgb:
        kw["rgb"] = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    msg = cv.points_to_cloud(xyz, **kw)
    assert msg.point_step % 4 == 0 and len(msg.data) == n * msg.point_step
    out = cv.cloud_to_points(msg)
    np.testing.assert_array_equal(out["xyz"], xyz)
    for key, val in kw.items():
        np.testing.assert_array_equal(out[key], val)


def test_label_colors() -> None:
    labels = np.array([[0, 4], [11, 17]])
    out = cv.label_colors(labels)
    assert out.shape == (2, 2, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 1], [255, 158, 0])
    np.testing.assert_array_equal(out[1, 1], PALETTE[17])
    with pytest.raises(ValueError, match=r"labels must be in \[0, 17\], got \[0, 18\]"):
        cv.label_colors(np.array([0, 18]))
    with pytest.raises(ValueError, match="integers"):
        cv.label_colors(np.array([0.5]))


# --------------------------------------------------------------------------------------- stamps


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, -1, -1_500_000_000])
def test_stamp_round_trip(ns: int) -> None:
    stamp = cv.ns_to_stamp(ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert cv.stamp_to_ns(stamp) == ns


def test_stamp_values_and_errors() -> None:
    s = cv.ns_to_stamp(-1)
    assert (s.sec, s.nanosec) == (-1, 999_999_999)
    assert cv.stamp_to_ns(Time(sec=3, nanosec=5)) == 3_000_000_005
    with pytest.raises(ValueError, match="int32"):
        cv.ns_to_stamp(2**31 * 1_000_000_000)
    with pytest.raises(ValueError, match="not a stamp"):
        cv.stamp_to_ns(5)


# -- bad input, images: generated cases (hypothesis; helpers/strategies.py) ----------

_ENCODINGS = list(IMAGE_ENCODINGS) + ["RGB8", " bgr8 ", "16UC1", "yuv422", "bayer_rggb8", "rgb16", "32FC1", "jpeg", ""]


@st.composite
def raw_images(draw) -> Image:
    enc = draw(st.one_of(st.sampled_from(_ENCODINGS), st.text(max_size=8)))
    ch = IMAGE_ENCODINGS.get(enc.strip().lower(), 3)
    h, w = draw(st.integers(0, 5)), draw(st.integers(0, 5))
    step = draw(st.one_of(st.just(w * ch), st.integers(0, w * ch + 6)))
    n = draw(st.one_of(st.just(h * step), st.integers(0, h * step + 12)))
    data = draw(st.binary(min_size=n, max_size=n))
    return Image(
        height=h, width=w, encoding=enc, step=step, is_bigendian=draw(st.integers(0, 1)), data=array.array("B", data)
    )


@settings(max_examples=250, **CASES)
@given(raw_images())
def test_raw_image_fields(msg: Image) -> None:
    """Encoding, zero size, step below width * channels, data below height * step: ValueError
    naming the field; anything else decodes to the pixels the bytes hold."""
    enc = msg.encoding.strip().lower()
    h, w, step, data = msg.height, msg.width, msg.step, bytes(msg.data)
    problems = []
    if enc not in IMAGE_ENCODINGS:
        problems.append("encoding")
    else:
        ch = IMAGE_ENCODINGS[enc]
        if h == 0 or w == 0:
            problems.append("zero size")
        if step < w * ch:
            problems.append(f"step {step} is smaller than width * channels")
        if len(data) < h * step:
            problems.append(f"image data has {len(data)} bytes, fewer than height * step")
    if problems:
        names_one_of(str(raises_exactly(ValueError, image_to_rgb, msg)), problems)
        return
    out = image_to_rgb(msg)
    rows = np.array([list(data[r * step : r * step + w * ch]) for r in range(h)], np.uint8).reshape(h, w, ch)
    expect = {
        "rgb8": rows,
        "rgba8": rows[..., :3],
        "bgr8": rows[..., ::-1],
        "bgra8": rows[..., 2::-1],
        "mono8": np.repeat(rows, 3, axis=2),
    }[enc]
    assert out.dtype == np.uint8 and out.shape == (h, w, 3)
    np.testing.assert_array_equal(out, expect)


_IMG = np.random.default_rng(0).integers(0, 256, (12, 16, 3)).astype(np.uint8)
_ENCODED = {fmt: bytes(rgb_to_compressed_msg(_IMG, fmt).data) for fmt in ("jpeg", "png")}
_MAGIC = {"jpeg": b"\xff\xd8", "png": b"\x89PNG\r\n\x1a\n"}
# Headers of formats Pillow knows but a CompressedImage does not carry (JPEG/PNG only).
_OTHER_MAGIC = [
    b"BM",
    b"GIF89a",
    b"II*\x00",
    b"MM\x00*",
    b"P6\n16 12\n255\n",
    b"\x00\x00\x01\x00",
    b"RIFF\x00\x00\x00\x00WEBP",
    b"\x0a\x05\x01\x08",
]


def _compressed(data: bytes, fmt: str = "jpeg") -> CompressedImage:
    return CompressedImage(format=fmt, data=array.array("B", data))


def _png_with_size(width: int, height: int) -> bytes:
    """The test PNG with its IHDR claiming another size (CRC fixed, so only the size lies)."""
    png = _ENCODED["png"]
    body = b"IHDR" + struct.pack(">II", width, height) + png[24:29]
    return png[:8] + struct.pack(">I", 13) + body + struct.pack(">I", zlib.crc32(body)) + png[33:]


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # Pillow's, before the refusal
@settings(max_examples=150, **CASES)
@given(
    st.one_of(
        st.binary(max_size=200),
        st.tuples(st.sampled_from(_OTHER_MAGIC), st.binary(max_size=200)).map(b"".join),
        st.tuples(st.sampled_from(list(_MAGIC.values())), st.binary(max_size=200)).map(b"".join),
        st.tuples(st.integers(1, 2**31 - 1), st.integers(1, 2**31 - 1)).map(lambda s: _png_with_size(*s)),
    )
)
@example(b"\x00\x00\x02" + bytes(9) + b"\x02\x00\x02\x00\x18\x00" + bytes(12))  # a 2x2 TGA: no magic number
@example(_png_with_size(12000, 9000))  # 108 Mpx: Pillow would only warn, then allocate it
def test_compressed_random_bytes(data: bytes) -> None:
    """Random bytes, other formats' headers, JPEG/PNG magic with junk, PNGs claiming any size:
    ValueError ('no data', 'not a JPEG/PNG', 'truncated or corrupt', 'too large'), or RGB."""
    msg = _compressed(data)
    try:
        out = compressed_to_rgb(msg)
    except ValueError as exc:
        assert type(exc) is ValueError
        text = str(exc)
        if not data:
            assert "has no data" in text
        elif (
            data.startswith(_MAGIC["png"])
            and data[12:16] == b"IHDR"
            and math.prod(struct.unpack(">II", data[16:24])) > 89478485
        ):
            assert "too large" in text  # refused before the pixels are allocated
        elif not data.startswith(tuple(_MAGIC.values())):
            assert "is not a JPEG/PNG image" in text  # never decoded by another Pillow plugin
        else:
            names_one_of(text, ["is not a JPEG/PNG image", "truncated or corrupt", "too large"])
        assert "format 'jpeg'" in text
        return
    assert data.startswith(tuple(_MAGIC.values())), "only JPEG and PNG decode"
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3 and out.size > 0


@settings(max_examples=150, **CASES)
@given(
    st.sampled_from(["jpeg", "png"]),
    st.one_of(st.none(), st.floats(0.0, 0.999)),
    st.lists(st.tuples(st.floats(0.0, 0.999), st.integers(0, 255)), max_size=6),
)
def test_compressed_damaged_jpeg_png(fmt: str, cut, flips) -> None:
    """A real JPEG/PNG cut short or with bytes overwritten: ValueError with the reason, or an
    image; a cut one never decodes to anything but the original image (PNG: exactly)."""
    data = bytearray(_ENCODED[fmt])
    for pos, value in flips:
        data[int(pos * len(data))] = value
    if cut is not None:
        data = data[: int(cut * len(data))]
    try:
        out = compressed_to_rgb(_compressed(bytes(data), fmt))
    except ValueError as exc:
        assert type(exc) is ValueError
        names_one_of(str(exc), ["has no data", "is not a JPEG/PNG image", "truncated or corrupt", "too large"])
        assert f"format '{fmt}'" in str(exc)
        return
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3
    if cut is not None and not flips:
        assert out.shape == _IMG.shape
        if fmt == "png":
            np.testing.assert_array_equal(out, _IMG)


# -- bad input, camera info: generated cases (hypothesis; helpers/strategies.py) ----------

_bad_focal = st.one_of(
    st.sampled_from([0.0, -0.0, -1.0, float("nan"), float("inf"), -float("inf")]), st.floats(max_value=0.0)
)
_bad_rows = st.sampled_from(
    [(0.0, 0.0, 0.0), (1.0, 0.0, 1.0), (0.0, 0.0, 2.0), (float("nan"), 0.0, 1.0), (0.0, float("inf"), 1.0)]
)


@st.composite
def camera_infos(draw) -> tuple[CameraInfo, bool]:
    """(CameraInfo, rectified): a calibrated K (fx, fy > 0, any principal point and skew) with at
    most one defect, in P (rectified) or K."""
    fx, fy = draw(st.floats(1e-6, 1e6)), draw(st.floats(1e-6, 1e6))
    skew, k10, bottom = draw(st.sampled_from([0.0, 0.5, -2.0])), 0.0, (0.0, 0.0, 1.0)
    defect = draw(st.sampled_from(["none"] * 4 + ["fx", "fy", "both", "k10", "skew", "row", "zeros"]))
    if defect in ("fx", "both"):
        fx = draw(_bad_focal)
    if defect in ("fy", "both"):
        fy = draw(_bad_focal)
    if defect == "k10":
        k10 = draw(st.sampled_from([3.0, -1.0, float("nan")]))
    if defect == "skew":
        skew = draw(st.sampled_from([float("nan"), float("inf")]))
    if defect == "row":
        bottom = draw(_bad_rows)
    k = [fx, skew, draw(st.floats(-1e4, 1e4)), k10, fy, draw(st.floats(-1e4, 1e4)), *bottom]
    if defect == "zeros":
        k = [0.0] * 9  # an uncalibrated camera
    msg = CameraInfo(
        height=draw(st.one_of(st.integers(1, 2000), st.just(0))),
        width=draw(st.one_of(st.integers(1, 2000), st.just(0))),
    )
    msg.header.frame_id = draw(st.sampled_from(["CAM_FRONT", "", "cam/x"]))
    # The matrix read is P = [k | 0] (rectified images, the default) or K (raw): the drawn k
    # goes there, garbage into the other one, and into D and R (not read here): harmless.
    rectified = draw(st.booleans())
    garbage = st.lists(any_float, min_size=12 if not rectified else 9, max_size=12 if not rectified else 9)
    if rectified:
        msg.p = [*k[0:3], 0.0, *k[3:6], 0.0, *k[6:9], 0.0]
        msg.k = draw(garbage)
    else:
        msg.k = k
        msg.p = draw(garbage)
    msg.d = draw(st.lists(any_float, max_size=8))
    msg.r = draw(st.lists(any_float, min_size=9, max_size=9))
    msg.binning_x, msg.binning_y = (
        draw(st.sampled_from([0, 1, 2, 4, 5000, 2**32 - 1])),
        draw(st.sampled_from([0, 1, 2, 4, 5000])),
    )
    if draw(st.booleans()):  # a region of interest, inside the image or overhanging it by up to 2 pixels
        msg.roi.x_offset, msg.roi.y_offset = draw(st.integers(0, msg.width)), draw(st.integers(0, msg.height))
        msg.roi.width = draw(st.integers(0, msg.width - msg.roi.x_offset + 2))
        msg.roi.height = draw(st.integers(0, msg.height - msg.roi.y_offset + 2))
    return msg, rectified


@settings(max_examples=200, **CASES)
@given(camera_infos())
@example((CameraInfo(height=900, width=1600, k=[1000.0, 0, 800, 0, 1000.0, 450, 0, 0, 1], binning_x=2000), False))
def test_camera_info_fields(case: tuple[CameraInfo, bool]) -> None:
    """Zero, negative, NaN or Inf focal lengths, a wrong last row, all zeros, zero size, an
    ROI outside the image, binning to nothing: ValueError naming it and the frame; else P's
    (or K's, for raw images) 3x3 and the size of the (cropped, binned) images."""
    msg, rectified = case
    K = np.asarray(msg.p, np.float64).reshape(3, 4)[:, :3] if rectified else np.asarray(msg.k, np.float64).reshape(3, 3)
    h, w = msg.height, msg.width
    problems = []
    if not np.all(np.isfinite(K)):
        problems.append("non-finite")
    else:
        if not K.any():
            problems.append("all zeros")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            problems.append("focal lengths must be positive")
        if not np.allclose(K[2], (0, 0, 1)) or not np.isclose(K[1, 0], 0):
            problems.append("row-major")
    if h == 0 or w == 0:
        problems.append("image size must be positive")
    roi = msg.roi
    crop = roi.width > 0 and roi.height > 0 and (roi.width, roi.height) != (w, h)
    if crop and (roi.x_offset + roi.width > w or roi.y_offset + roi.height > h):
        problems.append("ROI")
    ch, cw = (roi.height, roi.width) if crop else (h, w)
    bx, by = max(msg.binning_x, 1), max(msg.binning_y, 1)
    if ch < by or cw < bx:
        problems.append("leaves no pixels")
    if problems:
        exc = raises_exactly(ValueError, camera_info_to_intrinsics, msg, rectified)
        names_one_of(str(exc), problems)
        assert f"frame {msg.header.frame_id!r}" in str(exc)
        return
    k_out, size = camera_info_to_intrinsics(msg, rectified)
    assert size == (ch // by, cw // bx) and min(size) > 0
    expect = K.copy()
    if crop:
        expect[0, 2] -= roi.x_offset
        expect[1, 2] -= roi.y_offset
    expect[0] /= bx
    expect[1] /= by
    np.testing.assert_array_equal(k_out, expect)  # exact: the converter's own elementwise ops, in order


@settings(max_examples=60, **CASES)
@given(
    st.one_of(
        st.lists(st.floats(1.0, 100.0), max_size=20).filter(lambda k: len(k) != 9),
        st.lists(
            st.one_of(st.floats(1.0, 100.0), st.sampled_from(["fx", "", "1,0"]), st.just({})), min_size=9, max_size=9
        ).filter(lambda k: any(not isinstance(v, float) for v in k)),
    )
)
def test_camera_info_from_a_bag_with_a_bad_k(k: list) -> None:
    """Messages read from bags (rosbags, mcap) carry K as any-length arrays: ValueError 'K'."""
    msg = SimpleNamespace(
        header=SimpleNamespace(frame_id="CAM_FRONT"),
        k=k,
        height=900,
        width=1600,
        roi=SimpleNamespace(x_offset=0, y_offset=0, width=0, height=0),
        binning_x=0,
        binning_y=0,
    )
    exc = raises_exactly(ValueError, camera_info_to_intrinsics, msg, False)
    names_one_of(str(exc), ["K must have 9 values", "K must be 9 numbers"])
