"""The fake six-camera rig the node tests publish: `frames.jpeg` CompressedImages and their
CameraInfo per camera under the nuScenes bag names (/<CAM>/image_rect_compressed,
/<CAM>/camera_info: the node takes them through the `nuscenes` remap preset), and the rig's
extrinsics on /tf_static (latched). The publisher process (helpers/publisher.py) and the
in-process graph of test_node_modes both publish through it.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage
from tf2_msgs.msg import TFMessage

from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.conversions import intrinsics_to_camera_info, ns_to_stamp, static_tf_message
from osp_ros.topics import nuscenes_image_topic, nuscenes_info_topic

from helpers import frames

__all__ = ["CAMERA_TOPICS", "CameraRig", "publish_tf_static", "rig_transforms"]

# The rig's topics as a bag has them (CameraInfo, then image, per camera).
CAMERA_TOPICS = [t for c in CAMERA_NAMES for t in (nuscenes_info_topic(c), nuscenes_image_topic(c))]


def rig_transforms() -> dict[str, tuple]:
    """{camera: (rotation wxyz, translation)} of the nuScenes rig in base_link."""
    return {c: (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in CAMERA_NAMES}


def publish_tf_static(node: Any, stamp_ns: int = frames.T0_NS) -> Any:
    """Publish the rig's extrinsics once on a latched /tf_static; returns the publisher (keep it)."""
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pub = node.create_publisher(TFMessage, "/tf_static", latched)
    pub.publish(static_tf_message(rig_transforms(), stamp_ns, "base_link"))
    return pub


class CameraRig:
    """Image and CameraInfo publishers of the six cameras on `node`."""

    def __init__(self, node: Any, depth: int = 5) -> None:
        self.k, _, self.size = frames.rig()
        self.pubs = {
            cam: (
                node.create_publisher(CompressedImage, nuscenes_image_topic(cam), depth),
                node.create_publisher(CameraInfo, nuscenes_info_topic(cam), depth),
            )
            for cam in CAMERA_NAMES
        }

    def publish_frame(
        self, i: int, silent: Collection[str] = (), corrupt: Collection[str] = (), bad_info: Collection[str] = ()
    ) -> None:
        """Frame i of every camera but the `silent` ones (images and CameraInfo), each stamped
        with its firing time; `corrupt` cameras send truncated JPEGs, `bad_info` ones a zero K and P."""
        for ci, cam in enumerate(CAMERA_NAMES):
            if cam in silent:
                continue
            stamp = ns_to_stamp(frames.stamp(cam, i))
            img = frames.jpeg(ci, i, self.size)
            img.header.stamp, img.header.frame_id = stamp, cam
            if cam in corrupt:
                img.data = img.data[: len(img.data) // 3]  # a truncated JPEG
            info = intrinsics_to_camera_info(self.k[ci], self.size, frame_id=cam, stamp=stamp)
            if cam in bad_info:
                info.k, info.p = [0.0] * 9, [0.0] * 12  # an uncalibrated camera
            self.pubs[cam][1].publish(info)
            self.pubs[cam][0].publish(img)
