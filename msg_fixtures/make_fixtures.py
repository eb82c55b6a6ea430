"""Render a drive of the synthetic world into a rosbag2 MCAP bag, bit-for-bit reproducible.

    python -m msg_fixtures.make_fixtures [--out DIR] [--seconds S] [--scale K] [--seed N] [--rig FILE] [--force]
    osp fixtures ...                                          (the same options)

Writes the bag folder DIR (metadata.yaml version 9 + DIR/<name>.mcap, profile ros2, ros2msg
schemas, CDR, zstd chunks) and the calibration file the node reads next to it,
`<DIR>.calibration.yaml`. Topics, all in bag time = header stamps:

    /{CAM}/image_rect_compressed  sensor_msgs/CompressedImage  JPEG, 12 Hz, frame_id CAM
    /{CAM}/camera_info            sensor_msgs/CameraInfo       one per image, same stamp; K at the
                                                               rendered size, plumb_bob, zero D
    /tf_static                    tf2_msgs/TFMessage           base_link -> CAM_*, once, latched QoS
    /tf                           tf2_msgs/TFMessage           odom -> base_link, 50 Hz: the ego's pose
    /odom                         nav_msgs/Odometry            the same poses (and twist), 50 Hz
    /ground_truth/occupancy       sensor_msgs/PointCloud2      keyframes (every 6th frame, 2 Hz)
    /ground_truth/mask_camera     sensor_msgs/PointCloud2      keyframes; scheme in osp_ros.bag_io

Frame f's cameras carry the nuScenes-like firing offsets of `world.camera_time_offsets`
on the frame time (CAM_FRONT, the anchor, at offset 0); the ground truth of a keyframe has
its CAM_FRONT stamp. The world renders each camera at its own exposure with the ego moved on
(`world.render_frame`), and /tf and /odom carry the ego's pose (the world's ego2global, whose
frame stands for odom) on a 50 Hz grid from 40 ms before the first image to 81 ms after the
last (one sample beyond 20 ms before and 60 ms after), so the node can move each camera to
its set's anchor stamp (osp_ros/ego_motion.py). Every stamp derives from the seed-independent
frame clock of `world.frame_timestamp` (scene index 0), so nothing depends on when it runs.

With `--rig FILE` (a calibration file with `camera_intrinsic` and `image_size` for every
camera, osp_model.rig.load_rig) the drive is rendered through that rig instead: one image and
CameraInfo topic per camera of the file (each at its own size times --scale, default 1), its
frame_ids and base frame, firing offsets from each camera's yaw (the file's first camera is
the anchor), the camera mask of its cameras, and the calibration file of that rig.

The output is written into a temporary folder beside DIR and moved into place when
complete; an existing DIR is replaced only with --force.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from osp_model.shipped import SHIPPED_SCALE

__all__ = ["DEFAULT_OUT", "calibration_path", "ego_pose_at", "ego_samples", "make_fixture", "motion_messages"]

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "drive_small"
DEFAULT_SECONDS = 1.5
DEFAULT_SCALE = SHIPPED_SCALE  # 1600x900 -> 384x216, the shipped model's training scale
DEFAULT_SEED = 0
JPEG_QUALITY = 90
BASE_FRAME = "base_link"
ODOM_FRAME = "odom"
MOTION_PERIOD_NS = 20_000_000  # 50 Hz /tf and /odom
ODOM_TOPIC = "/odom"  # the `nuscenes` remap preset's ~/input/odometry


def calibration_path(bag: os.PathLike | str) -> Path:
    """The calibration file that belongs to a bag folder: `<bag>.calibration.yaml` beside it."""
    bag = Path(bag)
    return bag.with_name(bag.name + ".calibration.yaml")


def ego_pose_at(scene, scene_index: int, stamp_ns: int) -> np.ndarray:
    """The world's ego2global (4, 4) at a stamp on the frame clock of `world.frame_timestamp`."""
    from osp_model.data.scene import FRAME_RATE
    from osp_model.data.world import frame_timestamp

    since_ns = int(stamp_ns) - frame_timestamp(scene_index, 0) * 1000  # integers: no float rounding of epoch ns
    return scene.ego_pose(since_ns * 1e-9 * FRAME_RATE)


def ego_samples(
    scene, scene_index: int, first_ns: int, last_ns: int, period_ns: int = MOTION_PERIOD_NS
) -> list[tuple[int, np.ndarray]]:
    """[(stamp, ego2global)] on a grid of `period_ns` from frame 0's stamp, covering
    [first_ns, last_ns] with one sample beyond each end."""
    from osp_model.data.world import frame_timestamp

    t0 = frame_timestamp(scene_index, 0) * 1000
    k0, k1 = (first_ns - t0) // period_ns - 1, -(-(last_ns - t0) // period_ns) + 1
    return [(t0 + k * period_ns, ego_pose_at(scene, scene_index, t0 + k * period_ns)) for k in range(k0, k1 + 1)]


def motion_messages(
    scene, scene_index: int, samples: list[tuple[int, np.ndarray]], base_frame: str = BASE_FRAME
) -> list[tuple[int, str, object]]:
    """[(stamp, topic, message)] of /tf (odom -> base_link) and /odom for ego samples; the
    odometry's twist (in base_link) is the pose's central difference over 1 ms."""
    from osp_ros.conversions import odometry_msg, tf_message, transform_msg

    out = []
    for stamp, pose in samples:
        before, after = (
            ego_pose_at(scene, scene_index, stamp - 500_000),
            ego_pose_at(scene, scene_index, stamp + 500_000),
        )
        step_t, cos_yaw, sin_yaw = _relative_motion(before, after)  # base at -0.5 ms -> at +0.5 ms
        linear = step_t / 1e-3
        angular = (0.0, 0.0, math.atan2(sin_yaw, cos_yaw) / 1e-3)
        out.append((stamp, "/tf", tf_message([transform_msg(pose, stamp, ODOM_FRAME, base_frame)])))
        out.append((stamp, ODOM_TOPIC, odometry_msg(pose, stamp, ODOM_FRAME, base_frame, linear, angular)))
    return out


def _relative_motion(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, float, float]:
    """`after` in `before`'s frame, as (translation (3,), cos and sin of its yaw), both rigid 4x4.

    Written out term by term on purpose: numpy's `@` goes to OpenBLAS, whose kernel (chosen per
    CPU) may fuse or reorder the sums, and the twist is a difference quotient over 1 ms that
    turns a last-bit change into a visible one. Plain products and sums in a fixed order round
    the same on every IEEE-754 machine, so the fixture's bytes do not depend on the CPU.
    """
    r, d = before[:3, :3], after[:3, 3] - before[:3, 3]
    t = r[0] * d[0] + r[1] * d[1] + r[2] * d[2]  # R^T d, row by row
    ra = after[:3, :3]
    cos_yaw = float(r[0, 0] * ra[0, 0] + r[1, 0] * ra[1, 0] + r[2, 0] * ra[2, 0])  # (R^T Ra)[0, 0]
    sin_yaw = float(r[0, 1] * ra[0, 0] + r[1, 1] * ra[1, 0] + r[2, 1] * ra[2, 0])  # (R^T Ra)[1, 0]
    return t, cos_yaw, sin_yaw


def _frame_items(frame, f: int, anchor_ns: int) -> list[tuple[int, int, str, object]]:
    """(stamp, order, topic, message) of one frame: ground truth, CameraInfo before its image."""
    from std_msgs.msg import Header

    from osp_model.data.world import camera_time_offsets, is_keyframe
    from osp_ros.bag_io import GT_MASK_TOPIC, GT_TOPIC, gt_clouds
    from osp_ros.conversions import intrinsics_to_camera_info, ns_to_stamp, rgb_to_compressed_msg
    from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic

    rig = frame.rig
    offsets_us = camera_time_offsets(rig)
    items = []
    if is_keyframe(f):
        occ, mask = gt_clouds(frame.gt.semantics, frame.gt.mask_camera, anchor_ns, rig.base_frame)
        items += [(anchor_ns, 3, GT_TOPIC, occ), (anchor_ns, 4, GT_MASK_TOPIC, mask)]
    for ci, cam in enumerate(rig.names):
        stamp, frame_id = (frame.timestamp + offsets_us[cam]) * 1000, rig.frame_id(ci)
        size = frame.images[ci].shape[:2]
        info = intrinsics_to_camera_info(frame.intrinsics[ci], size, frame_id=frame_id, stamp=stamp)
        img = rgb_to_compressed_msg(
            frame.images[ci], "jpeg", JPEG_QUALITY, Header(stamp=ns_to_stamp(stamp), frame_id=frame_id)
        )
        items += [
            (stamp, 5 + 2 * ci, nuscenes_info_topic(cam), info),
            (stamp, 6 + 2 * ci, nuscenes_image_topic(cam), img),
        ]
    return items


def _add_topics(w, cameras: tuple[str, ...]) -> None:
    from osp_ros.bag_io import GT_MASK_TOPIC, GT_TOPIC, latched_qos, reliable_qos
    from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic

    w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched_qos())
    w.add_topic("/tf", "tf2_msgs/msg/TFMessage", reliable_qos(100))
    w.add_topic(ODOM_TOPIC, "nav_msgs/msg/Odometry", reliable_qos(50))
    w.add_topic(GT_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
    w.add_topic(GT_MASK_TOPIC, "sensor_msgs/msg/PointCloud2", reliable_qos())
    # nuScenes bag names (the Foxglove converter's): the node takes them through the `nuscenes`
    # remap preset (osp_ros/topics.py), as it would a real converted nuScenes bag.
    for cam in cameras:
        w.add_topic(nuscenes_info_topic(cam), "sensor_msgs/msg/CameraInfo", reliable_qos())
        w.add_topic(nuscenes_image_topic(cam), "sensor_msgs/msg/CompressedImage", reliable_qos())


def fixture_motion(scene, num_frames: int, rig=None) -> list[tuple[int, str, object]]:
    """The fixture's /tf and /odom messages (scene index 0): from 20 ms before frame 0 to 60 ms
    after the last frame's last camera (of `rig`, default nuScenes')."""
    from osp_model.data.world import camera_time_offsets, frame_timestamp
    from osp_model.rig import NUSCENES

    rig = NUSCENES if rig is None else rig
    last = (frame_timestamp(0, num_frames - 1) + max(camera_time_offsets(rig).values())) * 1000
    first = frame_timestamp(0, 0) * 1000
    samples = ego_samples(scene, 0, first - MOTION_PERIOD_NS, last + 3 * MOTION_PERIOD_NS)
    return motion_messages(scene, 0, samples, rig.base_frame)


def _write_bag(bag: Path, seconds: float, scale: float, seed: int, progress: bool, rig) -> int:
    from osp_model.data.scene import FRAME_RATE, make_scene
    from osp_model.data.world import frame_timestamp, is_keyframe, render_frame
    from osp_ros.bag_io import BagWriter, static_transforms

    num_frames = int(round(seconds * FRAME_RATE))
    if num_frames < 1:
        raise ValueError(f"--seconds {seconds} gives no frame at {FRAME_RATE:g} Hz")
    scene = make_scene(seed, num_frames)
    order = {"/tf": 1, ODOM_TOPIC: 2}
    motion = [(stamp, order[topic], topic, msg) for stamp, topic, msg in fixture_motion(scene, num_frames, rig)]
    with BagWriter(bag, compress=True) as w:
        _add_topics(w, rig.names)
        for f in range(num_frames):
            frame = render_frame(scene, f, scale, scene_index=0, rig=rig)
            anchor_ns = frame_timestamp(0, f) * 1000
            items = _frame_items(frame, f, anchor_ns)
            if f == 0:
                poses = {rig.frame_id(i): (c.rotation, c.translation) for i, c in enumerate(rig.cameras)}
                items.append((anchor_ns, 0, "/tf_static", static_transforms(poses, anchor_ns, rig.base_frame)))
            # The motion up to the next frame's anchor goes with this frame (the rest with the last).
            until = frame_timestamp(0, f + 1) * 1000 if f + 1 < num_frames else None
            items += [m for m in motion if until is None or m[0] < until]
            motion = [m for m in motion if until is not None and m[0] >= until]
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
    rig=None,
) -> Path:
    """Render `seconds` of a seeded drive at image `scale` into the bag folder `out` (and its
    calibration file beside it) through `rig` (an osp_model.rig.Rig, default nuScenes');
    returns the bag path. Same arguments -> identical bytes."""
    from osp_model.rig import NUSCENES
    from osp_ros.calibration import write_calibration_yaml

    rig = NUSCENES if rig is None else rig
    out = Path(out)
    calib = calibration_path(out)
    if (out.exists() or calib.exists()) and not force:
        raise FileExistsError(f"{out} (or {calib.name}) exists; pass force=True / --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    # Built beside the target, then moved: the MCAP inside is named after the folder, and a
    # failed run never leaves half a fixture in place.
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_bag(tmp / out.name, seconds, scale, seed, progress, rig)
        frame_ids = {c: rig.frame_id(i) for i, c in enumerate(rig.names)}
        write_calibration_yaml(
            tmp / calib.name, rig.scaled(scale).as_mapping(), base_frame=rig.base_frame, frame_ids=frame_ids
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
    parser.add_argument(
        "--scale",
        type=float,
        default=None,
        help=f"image scale of the rig's cameras (default {DEFAULT_SCALE} for nuScenes' 1600x900, 1 with --rig)",
    )
    parser.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="render through this rig: a calibration file with camera_intrinsic and image_size for every camera "
        "(default: nuScenes' six cameras)",
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene seed")
    parser.add_argument("--force", action="store_true", help="replace an existing bag folder and calibration file")
    parser.add_argument("--quiet", action="store_true", help="no per-frame progress")


def run(args: argparse.Namespace) -> int:
    from osp_model.rig import load_rig

    scale = args.scale if args.scale is not None else DEFAULT_SCALE if args.rig is None else 1.0
    try:
        rig = None if args.rig is None else load_rig(args.rig)
        bag = make_fixture(args.out, args.seconds, scale, args.seed, args.force, progress=not args.quiet, rig=rig)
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
