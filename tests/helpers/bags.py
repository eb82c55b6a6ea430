"""The fixture bag (msg_fixtures' small drive) for the replay, play and render tests: its
frames and clouds read back, a random checkpoint balanced on its images, a params file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import yaml

from msg_fixtures import DRIVE_SMALL, DRIVE_SMALL_CALIBRATION
from osp_model.checkpoint import save_checkpoint
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.pois import box_points
from osp_model.rig import CAMERA_NAMES
from osp_ros.bag_io import open_reader
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import camera_info_to_intrinsics, compressed_to_rgb

from helpers.model import balance_free

BOX = [-10.0, -10.0, -1.0, 10.0, 10.0, 2.2]
VOXEL = 0.8


def read_bag(path: Path, topics: set | None = None) -> list[tuple[str, int, object]]:
    """[(topic, log time, rosbags message)] in bag order."""
    with open_reader(path) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        return [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages(connections=conns)]


def clouds_by_stamp(path: Path, topic: str = "/occupancy_node/occupancy") -> dict[int, object]:
    out = {}
    for _, t, msg in read_bag(path, {topic}):
        assert t == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        out[t] = msg
    return out


def fixture_frames() -> tuple[dict[str, list[tuple[int, object]]], dict[str, object]]:
    """({camera: [(stamp, CompressedImage)]}, {camera: CameraInfo}) of the fixture bag."""
    images: dict[str, list] = {c: [] for c in CAMERA_NAMES}
    infos = {}
    for topic, t, msg in read_bag(DRIVE_SMALL):
        cam = topic.split("/")[1]
        if topic.endswith("/image_rect_compressed"):
            images[cam].append((t, msg))
        elif topic.endswith("/camera_info"):
            infos[cam] = msg
    return images, infos


def make_checkpoint(path: Path) -> None:
    """A random tiny model whose free logit is shifted so that about half the box comes out free."""
    torch.manual_seed(0)
    model = OSP(get_preset("tiny")).eval()
    images, infos = fixture_frames()
    rgb = [compressed_to_rgb(images[c][0][1]) for c in CAMERA_NAMES]
    ks = [camera_info_to_intrinsics(infos[c])[0] for c in CAMERA_NAMES]
    cam2ego = np.stack([YamlExtrinsics(DRIVE_SMALL_CALIBRATION).get(c) for c in CAMERA_NAMES])
    balance_free(model, rgb, ks, cam2ego, box_points(BOX, VOXEL))
    save_checkpoint(path, model, model.cfg, {"note": "random weights for tests"})


def write_params(path: Path, checkpoint: Path, calibration: Path | None = None, **extra) -> Path:
    """A params file in the node's format: a PoI box, one torch thread, no degraded mode
    (and `extra` top-level groups, e.g. ego_motion={"source": "none"})."""
    p = {
        "model": {"checkpoint": str(checkpoint), "threads": 1},
        "pois": {"mode": "boxes", "boxes": BOX, "voxel_size": VOXEL},
        "sync": {"min_cameras": 6},
        **extra,
    }
    if calibration is not None:
        p["calibration_file"] = str(calibration)
    path.write_text(yaml.safe_dump({"occupancy_node": {"ros__parameters": p}}))
    return path


def assert_same_messages(a: object, b: object, atol: float, where: str = "") -> None:
    """Two deserialized messages field by field: strings, integers and byte arrays equal,
    floats within `atol` (a PointCloud2's float fields decoded, then the same rule)."""
    from dataclasses import fields, is_dataclass

    from osp_ros.conversions import cloud_to_points

    if is_dataclass(a) and hasattr(a, "point_step") and hasattr(a, "fields"):  # PointCloud2
        assert_same_messages(a.header, b.header, atol, f"{where}.header")
        pa, pb = cloud_to_points(a), cloud_to_points(b)
        assert pa.keys() == pb.keys(), where
        for k in pa:
            assert_same_messages(pa[k], pb[k], atol, f"{where}.{k}")
    elif is_dataclass(a):
        assert type(a).__name__ == type(b).__name__, where  # each reader builds its own classes
        for f in fields(a):
            assert_same_messages(getattr(a, f.name), getattr(b, f.name), atol, f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=where)
        else:
            np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_messages(x, y, atol, f"{where}[{i}]")
    elif isinstance(a, float):
        assert isinstance(b, float) and abs(a - b) <= atol, f"{where}: {a!r} != {b!r}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"
