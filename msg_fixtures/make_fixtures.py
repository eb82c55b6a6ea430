"""Render a drive of the synthetic world into a rosbag2 MCAP bag, bit-for-bit reproducible.

    python -m msg_fixtures.make_fixtures [--out DIR] [--seconds S] [--scale K] [--seed N] [--force]
    osp fixtures ...                                          (the same options)

Writes the bag folder DIR (metadata.yaml version 9 + DIR/<name>.mcap, profile ros2, ros2msg
schemas, CDR, zstd chunks) and the calibration file the node reads next to it,
`<DIR>.calibration.yaml`. Topics, all in bag time = header stamps:

    /{CAM}/image_rect_compressed  sensor_msgs/CompressedImage  JPEG, 12 Hz, frame_id CAM
    /{CAM}/camera_info            sensor_msgs/CameraInfo       one per image, same stamp; K at the
                                                               rendered size, plumb_bob, zero D
    /tf_static                    tf2_msgs/TFMessage           base_link -> CAM_*, once, latched QoS
    /ground_truth/occupancy       sensor_msgs/PointCloud2      keyframes (every 6th frame, 2 Hz)
    /ground_truth/mask_camera     sensor_msgs/PointCloud2      keyframes; scheme in osp_ros.bag_io

Frame f's cameras carry the nuScenes-like firing offsets of `world.camera_time_offsets`
on the frame time (CAM_FRONT, the anchor, at offset 0); the ground truth of a keyframe has
its CAM_FRONT stamp. Every stamp derives from the seed-independent frame clock of
`world.frame_timestamp` (scene index 0), so nothing depends on when it runs.

The output is written into a temporary folder beside DIR and moved into place when
complete; an existing DIR is replaced only with --force.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

__all__ = ["DEFAULT_OUT", "calibration_path", "make_fixture"]

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "drive_small"
DEFAULT_SECONDS = 1.5
DEFAULT_SCALE = 0.18  # 1600x900 -> 288x162; the shipped tiny model takes 288x160
DEFAULT_SEED = 0
JPEG_QUALITY = 90
BASE_FRAME = "base_link"


def calibration_path(bag: os.PathLike | str) -> Path:
    """The calibration file that belongs to a bag folder: `<bag>.calibration.yaml` beside it."""
    bag = Path(bag)
    return bag.with_name(bag.name + ".calibration.yaml")


def _write_bag(bag: Path, seconds: float, scale: float, seed: int, progress: bool) -> int:
    from std_msgs.msg import Header

    from osp_model.data.scene import FRAME_RATE, make_scene
    from osp_model.data.world import camera_time_offsets, frame_timestamp, is_keyframe, render_frame
    from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
    from osp_ros.bag_io import (
        GT_MASK_TOPIC,
        GT_TOPIC,
        BagWriter,
        gt_clouds,
        latched_qos,
        reliable_qos,
        static_transforms,
    )
    from osp_ros.conversions import intrinsics_to_camera_info, ns_to_stamp, rgb_to_compressed_msg
    from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic

    num_frames = int(round(seconds * FRAME_RATE))
    if num_frames < 1:
        raise ValueError(f"--seconds {seconds} gives no frame at {FRAME_RATE:g} Hz")
    scene = make_scene(seed, num_frames)
    offsets_us = camera_time_offsets()
    # nuScenes bag names (the Foxglove converter's): the node takes them through the `nuscenes`
    # remap preset (osp_ros/topics.py), as it would a real converted nuScenes bag.
    image_topic = {c: nuscenes_image_topic(c) for c in CAMERA_NAMES}
    info_topic = {c: nuscenes_info_topic(c) for c in CAMERA_NAMES}

    with BagWriter(bag, compress=True) as w:
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched_qos())
        w.add_topic(GT_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
        w.add_topic(GT_MASK_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
        for cam in CAMERA_NAMES:
            w.add_topic(info_topic[cam], "sensor_msgs/msg/CameraInfo", reliable_qos())
            w.add_topic(image_topic[cam], "sensor_msgs/msg/CompressedImage", reliable_qos())
        for f in range(num_frames):
            frame = render_frame(scene, f, scale, scene_index=0)
            anchor_ns = frame_timestamp(0, f) * 1000
            items = []  # (stamp, order, topic, message): written sorted, info before its image
            if f == 0:
                tf = static_transforms(
                    {c: (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in CAMERA_NAMES},
                    anchor_ns,
                    BASE_FRAME,
                )
                items.append((anchor_ns, 0, "/tf_static", tf))
            if is_keyframe(f):
                occ, mask = gt_clouds(frame.gt.semantics, frame.gt.mask_camera, anchor_ns, BASE_FRAME)
                items += [(anchor_ns, 1, GT_TOPIC, occ), (anchor_ns, 2, GT_MASK_TOPIC, mask)]
            size = frame.images.shape[1:3]
            for ci, cam in enumerate(CAMERA_NAMES):
                stamp = (frame.timestamp + offsets_us[cam]) * 1000
                info = intrinsics_to_camera_info(frame.intrinsics[ci], size, frame_id=cam, stamp=stamp)
                img = rgb_to_compressed_msg(
                    frame.images[ci], "jpeg", JPEG_QUALITY, Header(stamp=ns_to_stamp(stamp), frame_id=cam)
                )
                items += [(stamp, 3 + 2 * ci, info_topic[cam], info), (stamp, 4 + 2 * ci, image_topic[cam], img)]
            for stamp, _, topic, msg in sorted(items, key=lambda it: (it[0], it[1])):
                w.write_msg(topic, stamp, msg)
            if progress:
                print(f"frame {f + 1}/{num_frames}{' (keyframe)' if is_keyframe(f) else ''}", file=sys.stderr)
    return num_frames


def make_fixture(
    out: os.PathLike | str = DEFAULT_OUT,
    seconds: float = DEFAULT_SECONDS,
    scale: float = DEFAULT_SCALE,
    seed: int = DEFAULT_SEED,
    force: bool = False,
    progress: bool = False,
) -> Path:
    """Render `seconds` of a seeded drive at image `scale` into the bag folder `out` (and its
    calibration file beside it); returns the bag path. Same arguments -> identical bytes."""
    from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
    from osp_ros.calibration import write_calibration_yaml

    out = Path(out)
    calib = calibration_path(out)
    if (out.exists() or calib.exists()) and not force:
        raise FileExistsError(f"{out} (or {calib.name}) exists; pass force=True / --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    # Built beside the target, then moved: the MCAP inside is named after the folder, and a
    # failed run never leaves half a fixture in place.
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_bag(tmp / out.name, seconds, scale, seed, progress)
        write_calibration_yaml(
            tmp / calib.name, {c: NUSCENES_RIG[c].scaled(scale) for c in CAMERA_NAMES}, base_frame=BASE_FRAME
        )
        if out.exists():
            shutil.rmtree(out)
        if calib.exists():
            calib.unlink()
        os.replace(tmp / out.name, out)
        os.replace(tmp / calib.name, calib)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp fixtures`."""
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"bag folder to write (default: {DEFAULT_OUT})")
    parser.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, help="length of the drive (12 Hz frames)")
    parser.add_argument("--scale", type=float, default=DEFAULT_SCALE, help="image scale of the 1600x900 rig")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene seed")
    parser.add_argument("--force", action="store_true", help="replace an existing bag folder and calibration file")
    parser.add_argument("--quiet", action="store_true", help="no per-frame progress")


def run(args: argparse.Namespace) -> int:
    try:
        bag = make_fixture(args.out, args.seconds, args.scale, args.seed, args.force, progress=not args.quiet)
    except (FileExistsError, ValueError) as exc:
        print(f"osp fixtures: {exc}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in bag.iterdir())
    print(f"wrote {bag} ({size / 1e6:.2f} MB) and {calibration_path(bag)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m msg_fixtures.make_fixtures`."""
    parser = argparse.ArgumentParser(prog="python -m msg_fixtures.make_fixtures", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
