"""Deterministic synthetic camera frames: the publisher process and the checker both call
`render`, so the checker can rebuild exactly the images behind any published stamp."""

from __future__ import annotations

import numpy as np

from osp_model.rig import CAMERA_NAMES, rig_arrays

SCALE = 0.2  # nuScenes 1600x900 -> 320x180
PERIOD_NS = 100_000_000  # 10 Hz
T0_NS = 1_000_000_000_000  # 1000 s: a sim-time timeline well away from zero
# Per-camera firing offsets (ms), nuScenes-like: the anchor CAM_FRONT fires first, the others
# within sync.max_time_diff after it (sync.max_time_before is 10 ms).
OFFSETS_NS = {name: off * 1_000_000 for name, off in zip(CAMERA_NAMES, (0, 8, 42, 25, 33, 17), strict=False)}
SPEED = 15.0  # m/s of the ego along odom's x, as the publisher's --odometry reports it
ODOM_PERIOD_NS = 20_000_000  # 50 Hz


def rig(scale: float = SCALE) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K (6,3,3), cam2ego (6,4,4), (height, width)) of the nuScenes rig at `scale`."""
    return rig_arrays(scale)


def render(cam_index: int, frame: int, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8: gradients plus a box and a disc that move with the frame."""
    h, w = size
    y, x = np.mgrid[0:h, 0:w]
    r = (x * 255 // w + 40 * cam_index + 7 * frame) % 256
    g = (y * 255 // h + 13 * frame + 31 * cam_index) % 256
    b = ((x + y) * 2 + 17 * cam_index + 11 * frame) % 256
    img = np.stack([r, g, b], axis=-1).astype(np.uint8)
    bx = (frame * 9 + cam_index * 37) % max(1, w - w // 4)
    img[h // 3 : h // 3 + h // 4, bx : bx + w // 4] = (250, 30 + 20 * cam_index, 40)
    cy, cx = (2 * h) // 3, (frame * 5 + cam_index * 53) % w
    img[(y - cy) ** 2 + (x - cx) ** 2 < (h // 8) ** 2] = (20, 200, 220 - 30 * cam_index)
    return img


def jpeg(cam_index: int, frame: int, size: tuple[int, int]):
    """The CompressedImage (JPEG, quality 90) the publisher sends; the same bytes every call."""
    from osp_ros.conversions import rgb_to_compressed_msg

    return rgb_to_compressed_msg(render(cam_index, frame, size), "jpeg", 90)


def frame_index(stamp_ns: int) -> int:
    """Frame number of an anchor (CAM_FRONT) stamp."""
    i, rem = divmod(stamp_ns - T0_NS, PERIOD_NS)
    if rem:
        raise ValueError(f"{stamp_ns} is not an anchor stamp")
    return int(i)


def stamp(cam: str, frame: int) -> int:
    return T0_NS + frame * PERIOD_NS + OFFSETS_NS[cam]


def ego_pose(stamp_ns: int) -> np.ndarray:
    """base_link -> odom of an ego driving straight along x at SPEED from T0."""
    pose = np.eye(4)
    pose[0, 3] = SPEED * (stamp_ns - T0_NS) / 1e9
    return pose


def odometry(frame: int) -> list:
    """The nav_msgs/Odometry messages the publisher sends with frame `frame` (a tick ahead:
    those of the frame after it), 50 Hz over that frame's period."""
    from osp_ros.conversions import odometry_msg

    start = T0_NS + (frame + 1) * PERIOD_NS
    return [
        odometry_msg(ego_pose(t), t, "odom", "base_link", linear=(SPEED, 0.0, 0.0))
        for t in range(start, start + PERIOD_NS, ODOM_PERIOD_NS)
    ]
