"""`osp nuscenes-to-bag`: one nuScenes scene as a rosbag2 MCAP bag in osp's topic layout.

    osp nuscenes-to-bag --dataroot /data/nuscenes --version v1.0-mini --scene scene-0061 \
        --out bags/scene-0061 [--occ3d-gts /data/occ3d/gts] [--keyframes-only]

Reads the nuScenes JSON tables directly (`<dataroot>/<version>/{scene,sample,sample_data,
calibrated_sensor,sensor,ego_pose,log}.json`; images under `<dataroot>/samples|sweeps/`),
so nuscenes-devkit is not needed. Writes, in bag time = the sensor timestamps:

    /{CHANNEL}/image_rect_compressed  sensor_msgs/CompressedImage  the original JPEG bytes,
                                      unchanged (nuScenes images are already undistorted);
                                      every camera sample_data of the scene: the 2 Hz
                                      keyframes and the 12 Hz sweeps (--keyframes-only: 2 Hz)
    /{CHANNEL}/camera_info            sensor_msgs/CameraInfo  same stamp; K of calibrated_sensor,
                                      size of the sample_data, plumb_bob with zero D
    /tf_static                        tf2_msgs/TFMessage  base_link -> CHANNEL of calibrated_sensor
                                      (latched QoS), once, at the first image stamp
    /tf                               tf2_msgs/TFMessage  odom -> base_link: the ego_pose of every
                                      sample_data of the scene (cameras, lidar, radars), at its
                                      timestamp; nuScenes' global frame stands for odom
    /odom                             nav_msgs/Odometry   the same poses (twist left zero)
    /ground_truth/occupancy           with --occ3d-gts DIR: DIR/<scene>/<sample token>/labels.npz
    /ground_truth/mask_camera           of each keyframe (scheme in osp_ros.bag_io), stamped
                                      with that sample's CAM_FRONT image

and `<out>.calibration.yaml` beside the bag (the format the node reads), so that
`osp replay` and the node use the same extrinsics as /tf_static. base_link is the ego
frame of nuScenes. Every camera image has an ego pose at its own timestamp, so the node
moves each camera to its set's anchor stamp exactly as the infos' sensor2lidar does (see
osp_ros/ego_motion.py); without ego_pose.json the bag has no /tf and /odom and says so.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from osp_model.data.nuscenes_tables import NuScenesError, NuScenesTables

__all__ = ["NuScenesError", "NuScenesTables", "add_arguments", "convert_scene", "ego_poses", "run"]

ANCHOR = "CAM_FRONT"
BASE_FRAME = "base_link"
ODOM_FRAME = "odom"
ODOM_TOPIC = "/odom"  # the `nuscenes` remap preset's ~/input/odometry


@dataclass
class _Image:
    stamp_ns: int
    channel: str
    path: Path
    size: tuple[int, int]  # (height, width)
    keyframe: bool
    sample_token: str


def _image_size(sd: dict, path: Path) -> tuple[int, int]:
    h, w = int(sd.get("height") or 0), int(sd.get("width") or 0)
    if h > 0 and w > 0:
        return h, w
    from PIL import Image

    with Image.open(path) as img:  # reads the header only
        return img.height, img.width


def _scene_images(db: NuScenesTables, sample_tokens: set[str], keyframes_only: bool) -> tuple[list, dict]:
    """(the scene's camera images in time order, {channel: calibrated_sensor row})."""
    images: list[_Image] = []
    calib: dict[str, dict] = {}
    for sd in db.tables["sample_data"].values():
        if sd.get("sample_token") not in sample_tokens:
            continue
        channel, modality, cs = db.channel(sd)
        if modality != "camera" or (keyframes_only and not sd.get("is_key_frame")):
            continue
        old = calib.setdefault(channel, cs)
        if old["token"] != cs["token"] and (
            old["translation"] != cs["translation"]
            or old["rotation"] != cs["rotation"]
            or old["camera_intrinsic"] != cs["camera_intrinsic"]
        ):
            raise NuScenesError(f"{channel} changes calibration within its scene ({old['token']} vs {cs['token']})")
        path = db.dataroot / sd["filename"]
        if not path.is_file():
            raise NuScenesError(f"missing image {path} (sample_data {sd['token']})")
        stamp = int(sd["timestamp"]) * 1000
        images.append(
            _Image(stamp, channel, path, _image_size(sd, path), bool(sd.get("is_key_frame")), sd["sample_token"])
        )
    images.sort(key=lambda im: (im.stamp_ns, im.channel))
    return images, calib


def _rig(calib: dict[str, dict], images: list) -> dict:
    from osp_model.rig import CameraCalibration

    rig = {}
    for channel, cs in sorted(calib.items()):
        k = np.asarray(cs.get("camera_intrinsic") or [], np.float64)
        if k.shape != (3, 3):
            raise NuScenesError(f"calibrated_sensor {cs['token']} of {channel} has no 3x3 camera_intrinsic")
        size = next(im.size for im in images if im.channel == channel)
        rig[channel] = CameraCalibration(
            channel, k, np.asarray(cs["rotation"], np.float64), np.asarray(cs["translation"], np.float64), size
        )
    return rig


def _gt_items(occ3d_gts: Path | str, scene_name: str, samples: list[dict], images: list) -> list[tuple[int, Path]]:
    gts = Path(occ3d_gts)
    anchor = {im.sample_token: im.stamp_ns for im in images if im.keyframe and im.channel == ANCHOR}
    out = []
    for s in samples:
        label_file = gts / scene_name / s["token"] / "labels.npz"
        if label_file.is_file():
            out.append((anchor.get(s["token"], int(s["timestamp"]) * 1000), label_file))
    if not out:
        raise NuScenesError(f"--occ3d-gts {gts}: no {scene_name}/<sample token>/labels.npz for this scene")
    return out


def ego_poses(db: NuScenesTables, sample_tokens: set[str]) -> list[tuple[int, np.ndarray]]:
    """[(stamp ns, ego2global 4x4)] of every sample_data of these samples that has an ego pose,
    in time order, one per timestamp."""
    from osp_model.geometry import rigid_transform

    poses: dict[int, np.ndarray] = {}
    for sd in db.tables["sample_data"].values():
        if sd.get("sample_token") not in sample_tokens or sd.get("ego_pose_token") not in db.tables["ego_pose"]:
            continue
        ep = db.tables["ego_pose"][sd["ego_pose_token"]]
        poses.setdefault(int(ep["timestamp"]) * 1000, rigid_transform(ep["rotation"], ep["translation"]))
    return sorted(poses.items(), key=lambda kv: kv[0])


def _motion_items(poses: list[tuple[int, np.ndarray]]) -> list[tuple[int, int, str, Any]]:
    from osp_ros.conversions import odometry_msg, tf_message, transform_msg

    out = []
    for stamp, pose in poses:
        out.append((stamp, 1, "/tf", tf_message([transform_msg(pose, stamp, ODOM_FRAME, BASE_FRAME)])))
        out.append((stamp, 1, ODOM_TOPIC, odometry_msg(pose, stamp, ODOM_FRAME, BASE_FRAME)))
    return out


def convert_scene(
    dataroot: Path | str,
    scene_name: str,
    out: Path | str,
    version: str = "v1.0-mini",
    occ3d_gts: Path | str | None = None,
    keyframes_only: bool = False,
    compress: bool | None = None,
    progress: bool = False,
) -> dict[str, int]:
    """Write the bag (and its calibration file); returns {topic: message count}."""
    from osp_ros.calibration import write_calibration_yaml

    out = Path(out)
    if out.exists():
        raise NuScenesError(f"{out} exists already; choose a new output path")
    db = NuScenesTables(dataroot, version)
    scene = db.scene(scene_name)
    samples = db.samples(scene)
    sample_tokens = {s["token"] for s in samples}
    images, calib = _scene_images(db, sample_tokens, keyframes_only)
    if not images:
        raise NuScenesError(f"scene {scene_name} has no camera sample_data")
    rig = _rig(calib, images)
    gt_items = [] if occ3d_gts is None else _gt_items(occ3d_gts, scene_name, samples, images)
    poses = ego_poses(db, sample_tokens)

    items: list[tuple[int, int, str, Any]] = [(images[0].stamp_ns, 0, "tf", None)]
    items += [(stamp, 2, "gt", path) for stamp, path in gt_items]
    items += [(im.stamp_ns, 3, "image", im) for im in images]
    items += _motion_items(poses)
    items.sort(key=lambda it: (it[0], it[1], it[3].channel if it[2] == "image" else it[2]))
    compress = bool(gt_items) if compress is None else compress
    counts = _write(out, rig, items, bool(gt_items), bool(poses), compress, progress)
    write_calibration_yaml(out.with_name(out.name + ".calibration.yaml"), rig, base_frame=BASE_FRAME)
    return counts


def _write(out: Path, rig: dict, items: list, with_gt: bool, with_motion: bool, compress: bool, progress: bool):
    """Write the sorted items into the bag; returns {topic: message count}."""
    from std_msgs.msg import Header

    from osp_ros.bag_io import (
        GT_MASK_TOPIC,
        GT_TOPIC,
        BagWriter,
        gt_clouds,
        latched_qos,
        reliable_qos,
        static_transforms,
    )
    from osp_ros.conversions import intrinsics_to_camera_info, ns_to_stamp
    from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic

    with BagWriter(out, compress=compress) as w:
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched_qos())
        if with_motion:
            w.add_topic("/tf", "tf2_msgs/msg/TFMessage", reliable_qos(100))
            w.add_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry", reliable_qos(50))
        if with_gt:
            w.add_topic(GT_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
            w.add_topic(GT_MASK_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
        for channel in rig:
            w.add_topic(nuscenes_info_topic(channel), "sensor_msgs/msg/CameraInfo", reliable_qos())
            w.add_topic(nuscenes_image_topic(channel), "sensor_msgs/msg/CompressedImage", reliable_qos())
        for n, (stamp, _, kind, ref) in enumerate(items):
            if kind == "tf":
                w.write_msg(
                    "/tf_static",
                    stamp,
                    static_transforms({c: (r.rotation, r.translation) for c, r in rig.items()}, stamp, BASE_FRAME),
                )
            elif kind == "gt":
                with np.load(ref) as z:
                    occ, mask = gt_clouds(z["semantics"], z["mask_camera"], stamp, BASE_FRAME)
                w.write_msg(GT_TOPIC, stamp, occ)
                w.write_msg(GT_MASK_TOPIC, stamp, mask)
            elif kind == "image":
                im: _Image = ref
                w.write_msg(
                    nuscenes_info_topic(im.channel),
                    stamp,
                    intrinsics_to_camera_info(rig[im.channel].intrinsics, im.size, frame_id=im.channel, stamp=stamp),
                )
                # A plain record: the bytes go to the bag as they are, without rclpy's per-byte setter.
                msg = SimpleNamespace(
                    header=Header(stamp=ns_to_stamp(stamp), frame_id=im.channel),
                    format="jpeg",
                    data=np.frombuffer(im.path.read_bytes(), np.uint8),
                )
                w.write_msg(nuscenes_image_topic(im.channel), stamp, msg)
            else:
                w.write_msg(kind, stamp, ref)  # /tf or /odom
            if progress and (n + 1) % 100 == 0:
                print(f"{n + 1}/{len(items)} items", file=sys.stderr)
        return dict(w.counts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp nuscenes-to-bag`."""
    parser.add_argument(
        "--dataroot", required=True, type=Path, help="nuScenes root (holds <version>/, samples/, sweeps/)"
    )
    parser.add_argument("--version", default="v1.0-mini", help="table folder under the root (default v1.0-mini)")
    parser.add_argument("--scene", required=True, help="scene name, e.g. scene-0061")
    parser.add_argument("--out", required=True, type=Path, help="output rosbag2 folder (must not exist)")
    parser.add_argument("--occ3d-gts", type=Path, help="Occ3D gts folder (<scene>/<sample token>/labels.npz)")
    parser.add_argument("--keyframes-only", action="store_true", help="only the 2 Hz keyframe images")
    parser.add_argument(
        "--compress", action="store_true", default=None, help="zstd MCAP chunks (default: on with --occ3d-gts)"
    )


def run(args: argparse.Namespace) -> int:
    try:
        counts = convert_scene(
            args.dataroot,
            args.scene,
            args.out,
            args.version,
            args.occ3d_gts,
            args.keyframes_only,
            args.compress,
            progress=True,
        )
    except NuScenesError as exc:
        print(f"osp nuscenes-to-bag: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    if "/tf" not in counts:
        print("osp nuscenes-to-bag: no ego_pose for the scene: the bag has no /tf and /odom", file=sys.stderr)
    return 0
