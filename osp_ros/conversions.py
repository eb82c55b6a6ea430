"""Conversions between ROS 2 messages and numpy arrays, without a node or a running graph.

Every function takes or returns message objects (sensor_msgs, std_msgs, builtin_interfaces)
and numpy arrays, works on whole arrays at once (no per-pixel or per-point Python) and raises
`ValueError` with a message saying what is wrong for malformed input. Messages read from bags
by rosbags or mcap-ros2 have the same attribute names and are accepted as well.

Images
    `image_to_rgb` reads rgb8, bgr8, mono8, rgba8 and bgra8 with any row padding (`step`).
    rgb8 and rgba8 come back as zero-copy views of `msg.data` (writes show through); the
    other encodings need a channel shuffle and come back as fresh C-contiguous arrays.
    `compressed_to_rgb` decodes JPEG/PNG with Pillow.

PointCloud2 layout written by `points_to_cloud` (little-endian, height 1, is_dense True
unless some point is NaN/Inf)
    Every field is 4 bytes at a 4-byte offset; `msg.fields` lists them in offset order and
    absent optional fields take no space:

        name        type     offset
        x           FLOAT32  0
        y           FLOAT32  4
        z           FLOAT32  8
        confidence  FLOAT32  next slot, if given
        rgb         FLOAT32  next slot, if given (packed 0x00RRGGBB, PCL/RViz style)
        label       UINT32   next slot, if given (the class index; PCL's PointXYZL and
                             PointXYZRGBL declare label uint32, so pcl::fromROSMsg maps it)

    e.g. all three extras: x0 y4 z8 confidence12 rgb16 label20, point_step 24;
    label and confidence only: x0 y4 z8 confidence12 label16, point_step 20;
    label only: x0 y4 z8 label12, point_step 16 (PointXYZL's fields).

    `cloud_to_points` reads any cloud with FLOAT32 x, y, z (any offsets, point_step,
    row_step, height), returning x, y, z as one (N, 3) float32 array plus the known extras
    label, confidence and rgb ((N, 3) uint8) when present; other fields are ignored.
"""

from __future__ import annotations

import array
import io
from typing import TYPE_CHECKING, Any

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

from osp_model.classes import PALETTE

if TYPE_CHECKING:
    from tf2_msgs.msg import TFMessage

__all__ = [
    "IMAGE_ENCODINGS",
    "camera_info_distortion",
    "camera_info_to_intrinsics",
    "cloud_to_points",
    "compressed_to_rgb",
    "image_to_rgb",
    "intrinsics_to_camera_info",
    "label_colors",
    "ns_to_stamp",
    "odometry_msg",
    "pack_rgb",
    "points_to_cloud",
    "rgb_to_compressed_msg",
    "rgb_to_image_msg",
    "stamp_to_ns",
    "static_tf_message",
    "tf_message",
    "transform_msg",
    "unpack_rgb",
]

# Channels per pixel of the 8-bit encodings read and written here.
IMAGE_ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}

# sensor_msgs/PointField datatype constants -> little-endian numpy dtypes.
_POINTFIELD_DTYPES: dict[int, np.dtype] = {
    PointField.INT8: np.dtype("i1"),
    PointField.UINT8: np.dtype("u1"),
    PointField.INT16: np.dtype("<i2"),
    PointField.UINT16: np.dtype("<u2"),
    PointField.INT32: np.dtype("<i4"),
    PointField.UINT32: np.dtype("<u4"),
    PointField.FLOAT32: np.dtype("<f4"),
    PointField.FLOAT64: np.dtype("<f8"),
}
_POINTFIELD_NAMES = {
    PointField.INT8: "INT8",
    PointField.UINT8: "UINT8",
    PointField.INT16: "INT16",
    PointField.UINT16: "UINT16",
    PointField.INT32: "INT32",
    PointField.UINT32: "UINT32",
    PointField.FLOAT32: "FLOAT32",
    PointField.FLOAT64: "FLOAT64",
}
# Pillow decoders `compressed_to_rgb` uses (image_transport's compressed formats).
_COMPRESSED_FORMATS = ("JPEG", "PNG")
_NS = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1

StampLike = Time | int | None


# ---------------------------------------------------------------------------------------------
# helpers


def _as_u8(data: Any) -> np.ndarray:
    """A flat uint8 view of a message's byte sequence (array.array, bytes, ndarray or list)."""
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError, BufferError):  # a list of ints, or a non-contiguous array
        return np.ascontiguousarray(np.asarray(data, dtype=np.uint8)).reshape(-1)


def _u8_array(arr: np.ndarray) -> array.array:
    """array.array('B') holding a copy of `arr`'s bytes.

    The generated message setters take array.array('B') as is; bytes or lists would be
    checked element by element in Python (seconds for an image).
    """
    out = array.array("B")
    out.frombytes(memoryview(np.ascontiguousarray(arr).reshape(-1)).cast("B"))
    return out


def _header(header: Header | None) -> Header:
    if header is None:
        return Header()
    if not isinstance(header, Header):
        raise ValueError(f"header must be a std_msgs.msg.Header or None, got {type(header).__name__}")
    return header


def _time(stamp: StampLike) -> Time:
    if stamp is None:
        return Time()
    if isinstance(stamp, (int, np.integer)):
        return ns_to_stamp(int(stamp))
    return stamp


# ---------------------------------------------------------------------------------------------
# time


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a builtin_interfaces/Time (anything with `sec` and `nanosec`)."""
    try:
        sec, nsec = int(stamp.sec), int(stamp.nanosec)
    except AttributeError as exc:
        raise ValueError(f"not a stamp (needs sec and nanosec): {stamp!r}") from exc
    if not 0 <= nsec < _NS:
        raise ValueError(f"stamp nanosec must be in [0, 1e9), got {nsec}")
    return sec * _NS + nsec


def ns_to_stamp(ns: int) -> Time:
    """builtin_interfaces/Time of an integer nanosecond count (negative ones included)."""
    ns = int(ns)
    sec, nsec = divmod(ns, _NS)  # floor division keeps nanosec in [0, 1e9) for negative ns
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f"{ns} ns is outside the int32 seconds range of builtin_interfaces/Time")
    return Time(sec=sec, nanosec=nsec)


# ---------------------------------------------------------------------------------------------
# images


def image_to_rgb(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a sensor_msgs/Image in rgb8, bgr8, mono8, rgba8 or bgra8.

    Any `step` >= width * channels is accepted (padded rows). rgb8/rgba8 give a zero-copy
    view of `msg.data`; the other encodings give a new C-contiguous array.
    """
    enc = str(msg.encoding).strip().lower()
    if enc not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}; supported: {', '.join(IMAGE_ENCODINGS)}")
    ch = IMAGE_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ValueError(f"image has zero size ({h}x{w})")
    if step < w * ch:
        raise ValueError(f"image step {step} is smaller than width * channels = {w} * {ch} = {w * ch}")
    buf = _as_u8(msg.data)
    if buf.size < h * step:
        raise ValueError(f"image data has {buf.size} bytes, fewer than height * step = {h} * {step} = {h * step}")
    # Slicing off the row padding keeps the last axis contiguous, so the split into
    # (W, C) stays a view.
    px = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc == "rgb8":
        return px
    if enc == "rgba8":
        return px[..., :3]
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    # bgr8 / bgra8: copy rather than a negative-stride view, which torch.from_numpy rejects.
    return np.ascontiguousarray(px[..., 2::-1])


def rgb_to_image_msg(
    rgb: np.ndarray,
    header: Header | None = None,
    encoding: str = "rgb8",
    step: int | None = None,
) -> Image:
    """sensor_msgs/Image of an (H, W, 3) uint8 RGB array (or (H, W) grey for mono8).

    encoding: rgb8, bgr8, rgba8 or bgra8 (alpha 255) from RGB input; mono8 from (H, W) or
    (H, W, 1) input, or from RGB input with equal channels. step: bytes per row, default
    width * channels; a larger value pads rows with zeros.
    """
    enc = encoding.strip().lower()
    if enc not in IMAGE_ENCODINGS:
        raise ValueError(f"unsupported image encoding {encoding!r}; supported: {', '.join(IMAGE_ENCODINGS)}")
    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        raise ValueError(f"image array must be uint8, got {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"image array must be (H, W, 3) RGB or (H, W) grey with H, W > 0, got shape {np.shape(rgb)}")
    if enc == "mono8":
        if a.shape[2] == 3:
            if not (np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 0], a[..., 2])):
                raise ValueError("mono8 needs a grey image: (H, W) or RGB with equal channels")
            a = a[..., :1]
    else:
        if a.shape[2] == 1:
            a = np.repeat(a, 3, axis=2)
        if enc.startswith("bgr"):
            a = a[..., ::-1]
        if enc.endswith("a8"):
            a = np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
    h, w, ch = a.shape
    row = w * ch
    step = row if step is None else int(step)
    if step < row:
        raise ValueError(f"step {step} is smaller than width * channels = {row}")
    if step > row:
        padded = np.zeros((h, step), np.uint8)
        padded[:, :row] = a.reshape(h, row)
        a = padded
    msg = Image()
    msg.header = _header(header)
    msg.height, msg.width, msg.encoding = h, w, enc
    msg.is_bigendian = 0
    msg.step = step
    msg.data = _u8_array(a)
    return msg


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a sensor_msgs/CompressedImage holding JPEG or PNG bytes.

    The pixel data decides the decoder; `format` (e.g. 'jpeg', 'png', or image_transport's
    'bgr8; jpeg compressed bgr8') is only quoted in errors, since both JPEG and PNG decode
    to RGB whatever channel order the sender started from. Other formats, and headers
    claiming more than Pillow's MAX_IMAGE_PIXELS, are refused (ValueError) undecoded.
    """
    from PIL import Image as PILImage
    from PIL import UnidentifiedImageError

    fmt = getattr(msg, "format", "")
    buf = _as_u8(msg.data)
    if buf.size == 0:
        raise ValueError(f"compressed image (format {fmt!r}) has no data")
    try:
        # Only the JPEG and PNG decoders: Pillow's other plugins would take arbitrary bytes
        # (TGA has no magic number) and decode them to a garbage image, or fail in their own ways.
        with PILImage.open(io.BytesIO(buf.tobytes()), formats=_COMPRESSED_FORMATS) as img:
            # Pillow only warns between its limit and twice that, then allocates the whole
            # image (half a GB) for a header of a few bytes: refuse before decoding.
            limit = PILImage.MAX_IMAGE_PIXELS
            if limit and img.width * img.height > limit:
                raise PILImage.DecompressionBombError(f"{img.width}x{img.height} is more than {limit} pixels")
            img.load()  # decodes now, so truncation is reported here
            if img.mode != "RGB":
                img = img.convert("RGB")
            out = np.array(img, dtype=np.uint8)
    except UnidentifiedImageError as exc:
        head = buf[:8].tobytes()
        raise ValueError(
            f"compressed image (format {fmt!r}, {buf.size} bytes starting {head!r}) is not a JPEG/PNG "
            "image Pillow can identify"
        ) from exc
    except PILImage.DecompressionBombError as exc:  # a header claiming a huge image: not decoded
        raise ValueError(f"compressed image (format {fmt!r}, {buf.size} bytes) is too large: {exc}") from exc
    except (OSError, SyntaxError) as exc:  # Pillow reports truncated/corrupt streams as these
        raise ValueError(f"compressed image (format {fmt!r}, {buf.size} bytes) is truncated or corrupt: {exc}") from exc
    return out


def rgb_to_compressed_msg(
    rgb: np.ndarray,
    format: str = "jpeg",
    quality: int = 90,
    header: Header | None = None,
) -> CompressedImage:
    """sensor_msgs/CompressedImage of an (H, W, 3) uint8 RGB array; format 'jpeg' or 'png'."""
    from PIL import Image as PILImage

    fmt = format.strip().lower()
    if fmt == "jpg":
        fmt = "jpeg"
    if fmt not in ("jpeg", "png"):
        raise ValueError(f"unsupported compressed format {format!r}; supported: jpeg, png")
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"image array must be (H, W, 3) uint8 with H, W > 0, got {a.dtype} {a.shape}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be in [1, 100], got {quality}")
    bio = io.BytesIO()
    img = PILImage.fromarray(np.ascontiguousarray(a), mode="RGB")
    if fmt == "jpeg":
        img.save(bio, format="JPEG", quality=int(quality))
    else:
        img.save(bio, format="PNG")
    msg = CompressedImage()
    msg.header = _header(header)
    msg.format = fmt
    msg.data = _u8_array(np.frombuffer(bio.getbuffer(), np.uint8))
    return msg


# ---------------------------------------------------------------------------------------------
# camera info


def _projection(msg: CameraInfo, rectified: bool, who: str) -> np.ndarray:
    """The 3x3 projection of the images: P's left block (rectified) or K (raw), validated."""
    name = "P" if rectified else "K"
    raw = msg.p if rectified else msg.k
    try:
        m = np.asarray(raw, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):  # e.g. strings in K of a message read from a bag
        raise ValueError(f"{who}: {name} must be {12 if rectified else 9} numbers, got {raw!r}") from None
    size = 12 if rectified else 9
    if m.size != size:
        raise ValueError(f"{who}: {name} must have {size} values, got {m.size}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{who}: {name} has non-finite values: {m.tolist()}")
    if not np.any(m):
        hint = " (no rectified projection: for raw images set images_rectified: false)" if rectified else ""
        raise ValueError(f"{who}: {name} is all zeros (an uncalibrated camera){hint}")
    if rectified:
        P = m.reshape(3, 4)
        if np.any(P[:, 3] != 0.0):
            raise ValueError(
                f"{who}: P has a translation column {P[:, 3].tolist()} (the second camera of a stereo pair); "
                "only P = [K' | 0] is supported"
            )
        K = P[:, :3].copy()
    else:
        K = m.reshape(3, 3).copy()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{who}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]} in {name}")
    if not np.allclose(K[2], (0.0, 0.0, 1.0)) or not np.isclose(K[1, 0], 0.0):
        layout = (
            "[[fx, s, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]]" if rectified else "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
        )
        raise ValueError(f"{who}: {name} must be row-major {layout}, got {m.reshape(3, -1).tolist()}")
    return K


def camera_info_to_intrinsics(msg: CameraInfo, rectified: bool = True) -> tuple[np.ndarray, tuple[int, int]]:
    """(3x3 projection float64, (height, width)) of the images a sensor_msgs/CameraInfo describes.

    rectified=True (the node's `images_rectified`): the images are rectified, so the
    projection is P's left 3x3 block (image_geometry's projection for rectified images; P
    must be [K' | 0], a stereo pair's translated P is refused). rectified=False: raw images,
    projected with K; their distortion is `camera_info_distortion`'s business.

    The matrix is validated: finite, not all zero, fx, fy > 0, last row (0, 0, 1). Binning and
    a region of interest, when set, are applied as image_geometry does: the matrix and the
    size then describe the published (cropped, binned) images rather than the full sensor.
    """
    who = f"CameraInfo (frame {msg.header.frame_id!r})"
    K = _projection(msg, rectified, who)
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise ValueError(f"{who}: image size must be positive, got height={h}, width={w}")
    roi = msg.roi
    if roi.width > 0 and roi.height > 0 and (roi.width, roi.height) != (w, h):
        if roi.x_offset + roi.width > w or roi.y_offset + roi.height > h:
            raise ValueError(f"{who}: ROI {roi.x_offset},{roi.y_offset} {roi.width}x{roi.height} exceeds {w}x{h}")
        K[0, 2] -= roi.x_offset
        K[1, 2] -= roi.y_offset
        h, w = int(roi.height), int(roi.width)
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    if bx > 1 or by > 1:
        if h < by or w < bx:
            raise ValueError(f"{who}: binning {bx}x{by} leaves no pixels of a {w}x{h} image")
        K[0] /= bx
        K[1] /= by
        h, w = h // by, w // bx
    return K, (h, w)


def camera_info_distortion(msg: CameraInfo) -> tuple[str, np.ndarray]:
    """(distortion_model, D float64) of a CameraInfo; ValueError for non-numbers or NaN/Inf."""
    who = f"CameraInfo (frame {msg.header.frame_id!r})"
    try:
        d = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{who}: D must be numbers, got {msg.d!r}") from None
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{who}: D has non-finite values: {d.tolist()}")
    return str(msg.distortion_model).strip().lower(), d


def intrinsics_to_camera_info(
    K: np.ndarray,
    size: tuple[int, int],
    frame_id: str = "",
    stamp: StampLike = None,
) -> CameraInfo:
    """sensor_msgs/CameraInfo of an undistorted pinhole camera; size is (height, width)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    h, w = (int(v) for v in size)
    if h <= 0 or w <= 0:
        raise ValueError(f"size must be (height, width) > 0, got {size}")
    msg = CameraInfo()
    msg.header = Header(stamp=_time(stamp), frame_id=frame_id)
    msg.height, msg.width = h, w
    msg.distortion_model = "plumb_bob"
    msg.d = array.array("d", [0.0] * 5)
    msg.k = K.reshape(-1)
    msg.r = np.eye(3).reshape(-1)
    p = np.zeros((3, 4))
    p[:, :3] = K
    msg.p = p.reshape(-1)
    return msg


# ---------------------------------------------------------------------------------------------
# point clouds


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours -> (...,) float32 holding the bits 0x00RRGGBB (PCL/RViz 'rgb')."""
    c = np.asarray(rgb)
    if c.dtype != np.uint8 or c.shape[-1:] != (3,):
        raise ValueError(f"rgb must be (..., 3) uint8, got {c.dtype} {c.shape}")
    c = c.astype(np.uint32)
    return ((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]).astype("<u4").view("<f4")


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of `pack_rgb`: (...,) float32 or uint32 -> (..., 3) uint8."""
    u = np.ascontiguousarray(packed)
    if u.dtype.itemsize != 4 or u.dtype.kind not in "fui":
        raise ValueError(f"packed rgb must be float32 or (u)int32, got {u.dtype}")
    # Reinterpret the bits (never convert float values: the colours are denormal floats).
    u = u.view(u.dtype.str[0] + "u4").astype(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=-1).astype(np.uint8)


def _cloud_layout(label: bool, confidence: bool, rgb: bool) -> tuple[list[tuple[str, int, int]], int]:
    """[(name, PointField datatype, offset)] and point_step of the layout documented above."""
    fields = [("x", PointField.FLOAT32, 0), ("y", PointField.FLOAT32, 4), ("z", PointField.FLOAT32, 8)]
    off = 12
    for name, present in (("confidence", confidence), ("rgb", rgb)):
        if present:
            fields.append((name, PointField.FLOAT32, off))
            off += 4
    if label:
        fields.append(("label", PointField.UINT32, off))
        off += 4
    return fields, off


def points_to_cloud(
    xyz: np.ndarray,
    header: Header | None = None,
    label: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
) -> PointCloud2:
    """Unorganised sensor_msgs/PointCloud2 (height 1) of (N, 3) points and optional per-point
    label (N,) integers in [0, 2**32), confidence (N,) float32 and rgb (N, 3) uint8; layout in
    the module doc (label is written as UINT32)."""
    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        raise ValueError(f"xyz must be real numbers, got {pts.dtype}")
    n = pts.shape[0]
    if label is not None:
        label = np.asarray(label)
        if label.shape != (n,):
            raise ValueError(f"label must be ({n},), got shape {label.shape}")
        if label.dtype != np.uint32:
            if not np.issubdtype(label.dtype, np.integer):
                raise ValueError(f"label must be an integer array, got {label.dtype}")
            if n and (int(label.min()) < 0 or int(label.max()) > 2**32 - 1):
                raise ValueError(f"label values must be in [0, 2**32), got [{label.min()}, {label.max()}]")
    if confidence is not None:
        confidence = np.asarray(confidence)
        if confidence.shape != (n,):
            raise ValueError(f"confidence must be ({n},), got shape {confidence.shape}")
        if not np.issubdtype(confidence.dtype, np.floating):
            raise ValueError(f"confidence must be a float array, got {confidence.dtype}")
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be ({n}, 3) uint8, got {rgb.dtype} {rgb.shape}")

    fields, step = _cloud_layout(label is not None, confidence is not None, rgb is not None)
    dtype = np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [_POINTFIELD_DTYPES[f[1]] for f in fields],
            "offsets": [f[2] for f in fields],
            "itemsize": step,
        }
    )
    rec = np.zeros(n, dtype=dtype)  # zeros, so padding bytes are deterministic
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if confidence is not None:
        rec["confidence"] = confidence
    if rgb is not None:
        rec["rgb"] = pack_rgb(rgb)
    if label is not None:
        rec["label"] = label

    msg = PointCloud2()
    msg.header = _header(header)
    msg.height, msg.width = 1, n
    msg.fields = [PointField(name=name, offset=off, datatype=dt, count=1) for name, dt, off in fields]
    msg.is_bigendian = False
    msg.point_step = step
    msg.row_step = step * n
    msg.data = _u8_array(rec.view(np.uint8))
    # is_dense promises no NaN/Inf points; state it only when it holds.
    msg.is_dense = bool(np.isfinite(pts).all())
    return msg


_KNOWN_EXTRAS = ("label", "confidence", "rgb")


def cloud_to_points(msg: PointCloud2) -> dict[str, np.ndarray]:
    """Arrays of a little-endian sensor_msgs/PointCloud2 with FLOAT32 x, y, z fields.

    Returns {'xyz': (N, 3) float32} plus, when the cloud has them, 'label' and 'confidence'
    (N,) in their declared dtypes and 'rgb' (N, 3) uint8 (unpacked from the packed float or
    uint32). N = height * width, rows in order; other fields are ignored.
    """
    if msg.is_bigendian:
        raise ValueError("big-endian PointCloud2 is not supported")
    use = _cloud_fields(msg)
    if int(msg.height) * int(msg.width) == 0:
        out = {"xyz": np.zeros((0, 3), np.float32)}
        for name, (dt, _) in use.items():
            if name not in "xyz":
                out[name] = np.zeros((0, 3), np.uint8) if name == "rgb" else np.zeros(0, dt)
        return out
    rec = _cloud_records(msg, use)
    xyz = np.empty((len(rec), 3), np.float32)
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = rec["x"], rec["y"], rec["z"]
    out = {"xyz": xyz}
    if "label" in use:
        out["label"] = rec["label"].astype(use["label"][0].newbyteorder("="))
    if "confidence" in use:
        out["confidence"] = rec["confidence"].astype(use["confidence"][0].newbyteorder("="))
    if "rgb" in use:
        out["rgb"] = unpack_rgb(rec["rgb"])
    return out


def _cloud_fields(msg: PointCloud2) -> dict[str, tuple[np.dtype, int]]:
    """{name: (dtype, offset)} of the fields cloud_to_points reads, checked; ValueError."""
    step = int(msg.point_step)
    by_name: dict[str, Any] = {}
    for f in msg.fields:
        if f.name in by_name:
            raise ValueError(f"PointCloud2 has field {f.name!r} twice")
        by_name[f.name] = f
    missing = [c for c in "xyz" if c not in by_name]
    if missing:
        raise ValueError(f"PointCloud2 lacks field(s) {', '.join(missing)}; has {', '.join(by_name) or 'none'}")
    use = {}
    for name in ("x", "y", "z") + _KNOWN_EXTRAS:
        f = by_name.get(name)
        if f is None:
            continue
        dt = _POINTFIELD_DTYPES.get(int(f.datatype))
        if dt is None:
            raise ValueError(f"PointCloud2 field {name!r} has unknown datatype {f.datatype}")
        if name in "xyz" and int(f.datatype) != PointField.FLOAT32:
            raise ValueError(f"PointCloud2 field {name!r} must be FLOAT32, got {_POINTFIELD_NAMES[int(f.datatype)]}")
        if name == "rgb" and dt.itemsize != 4:
            raise ValueError(
                f"PointCloud2 field 'rgb' must be a 4-byte packed colour, got {_POINTFIELD_NAMES[int(f.datatype)]}"
            )
        if int(f.count) > 1:
            raise ValueError(f"PointCloud2 field {name!r} has count {f.count}; only scalar fields are read")
        if int(f.offset) < 0 or int(f.offset) + dt.itemsize > step:
            raise ValueError(
                f"PointCloud2 field {name!r} ({dt.itemsize} bytes at offset {f.offset}) does not fit "
                f"in point_step {step}"
            )
        # rgb is read as uint32 whatever its declared type: only its bits matter.
        use[name] = (np.dtype("<u4") if name == "rgb" else dt, int(f.offset))
    return use


def _cloud_records(msg: PointCloud2, use: dict[str, tuple[np.dtype, int]]) -> np.ndarray:
    """The (height * width,) structured array of a non-empty cloud's `use` fields; ValueError."""
    h, w = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    n = h * w
    if row_step < w * step:
        raise ValueError(f"PointCloud2 row_step {row_step} is smaller than width * point_step = {w} * {step}")
    buf = _as_u8(msg.data)
    need = (h - 1) * row_step + w * step  # the last row's padding may be absent
    if buf.size < need:
        raise ValueError(
            f"PointCloud2 data has {buf.size} bytes, needs {need} "
            f"(height {h}, width {w}, point_step {step}, row_step {row_step})"
        )
    dtype = np.dtype(
        {
            "names": list(use),
            "formats": [v[0] for v in use.values()],
            "offsets": [v[1] for v in use.values()],
            "itemsize": step,
        }
    )
    if h == 1 or row_step == w * step:
        return buf[: n * step].view(dtype)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, w * step), strides=(row_step, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)


def label_colors(labels: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 Occ3D palette colours of integer class labels (0-17)."""
    lab = np.asarray(labels)
    if not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels must be integers, got {lab.dtype}")
    if lab.size and (lab.min() < 0 or lab.max() >= len(PALETTE)):
        raise ValueError(f"labels must be in [0, {len(PALETTE) - 1}], got [{lab.min()}, {lab.max()}]")
    return PALETTE[lab]


# ---------------------------------------------------------------------------------------------
# transforms


def static_tf_message(
    cameras: dict[str, tuple[Any, Any]], stamp: StampLike = None, base_frame: str = "base_link"
) -> TFMessage:
    """tf2_msgs/TFMessage of base_frame -> camera transforms, as /tf_static carries them.

    cameras: {child frame: (rotation (w, x, y, z), translation (x, y, z))}, camera -> base.
    """
    from geometry_msgs.msg import TransformStamped
    from tf2_msgs.msg import TFMessage

    out = TFMessage()
    for frame, (q, t) in cameras.items():
        w, x, y, z = (float(v) for v in q)
        msg = TransformStamped()
        msg.header = Header(stamp=_time(stamp), frame_id=base_frame)
        msg.child_frame_id = frame
        tr, rot = msg.transform.translation, msg.transform.rotation
        tr.x, tr.y, tr.z = (float(v) for v in t)
        rot.x, rot.y, rot.z, rot.w = x, y, z, w
        out.transforms.append(msg)
    return out


def _pose_fields(matrix: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(q (w, x, y, z), t) of a finite rigid 4x4 transform; ValueError otherwise."""
    from osp_model.geometry import matrix_to_quaternion

    m = np.asarray(matrix, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: expected a finite 4x4 transform, got shape {m.shape}")
    return matrix_to_quaternion(m[:3, :3]), m[:3, 3]


def transform_msg(matrix: np.ndarray, stamp: StampLike, parent: str, child: str) -> Any:
    """geometry_msgs/TransformStamped of a child -> parent 4x4 transform at a stamp."""
    from geometry_msgs.msg import TransformStamped

    (w, x, y, z), t = _pose_fields(matrix, f"transform {parent} -> {child}")
    msg = TransformStamped()
    msg.header = Header(stamp=_time(stamp), frame_id=parent)
    msg.child_frame_id = child
    tr, rot = msg.transform.translation, msg.transform.rotation
    tr.x, tr.y, tr.z = (float(v) for v in t)
    rot.x, rot.y, rot.z, rot.w = float(x), float(y), float(z), float(w)
    return msg


def tf_message(transforms: list[Any]) -> TFMessage:
    """tf2_msgs/TFMessage of TransformStamped messages (as /tf carries them)."""
    from tf2_msgs.msg import TFMessage

    return TFMessage(transforms=list(transforms))


def odometry_msg(
    matrix: np.ndarray,
    stamp: StampLike,
    parent: str = "odom",
    child: str = "base_link",
    linear: Any = (0.0, 0.0, 0.0),
    angular: Any = (0.0, 0.0, 0.0),
) -> Any:
    """nav_msgs/Odometry: the pose of `child` in `parent` (child -> parent 4x4) at a stamp, and
    its twist in the child frame (m/s, rad/s); covariances are left zero (unknown)."""
    from nav_msgs.msg import Odometry

    (w, x, y, z), t = _pose_fields(matrix, f"odometry {parent} -> {child}")
    msg = Odometry()
    msg.header = Header(stamp=_time(stamp), frame_id=parent)
    msg.child_frame_id = child
    pos, rot = msg.pose.pose.position, msg.pose.pose.orientation
    pos.x, pos.y, pos.z = (float(v) for v in t)
    rot.x, rot.y, rot.z, rot.w = float(x), float(y), float(z), float(w)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z = (float(v) for v in linear)
    ang.x, ang.y, ang.z = (float(v) for v in angular)
    return msg
