"""The camera rig of `osp load` (osp_ros/tools/load_test.py), a process of its own:

    python -m osp_ros.tools.load_rig FOLDER RATE CONTROL

publishes the six CompressedImage streams (the JPEGs `write_frames` left in FOLDER) with
their CameraInfo on the nuScenes bag names at RATE sets per second while the file CONTROL
exists, each camera at its nuScenes firing offset and stamped with the wall clock, and keeps
the count of sets sent in CONTROL's sibling `sent`; the rig's extrinsics go out once on a
latched /tf_static (as a vehicle's robot_state_publisher does: the node adopts no
calibration on its own). Prints READY once its publishers exist;
stops on SIGINT.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

__all__ = ["publish", "write_frames"]


def write_frames(folder: Path, scale: float, seed: int) -> None:
    """Six JPEGs and their intrinsics of one synthetic frame, for the publisher."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame
    from osp_model.rig import CAMERA_NAMES

    from ..conversions import rgb_to_compressed_msg

    frame = render_frame(make_scene(seed, num_frames=1), 0, scale=scale, with_gt=False)
    meta = {"size": list(frame.images[0].shape[:2]), "cameras": {}}
    for i, cam in enumerate(CAMERA_NAMES):
        (folder / f"{cam}.jpg").write_bytes(bytes(rgb_to_compressed_msg(frame.images[i], quality=90).data))
        meta["cameras"][cam] = [float(v) for v in frame.intrinsics[i].reshape(-1)]
    (folder / "frames.json").write_text(json.dumps(meta))


def publish(folder: Path, rate: float, control: Path) -> int:
    """Publisher process body: the six streams at `rate` while `control` exists, until SIGINT."""
    import numpy as np
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage
    from tf2_msgs.msg import TFMessage

    from osp_model.data.world import camera_time_offsets
    from osp_model.rig import NUSCENES_RIG

    from ..conversions import intrinsics_to_camera_info, ns_to_stamp, static_tf_message
    from ..topics import nuscenes_image_topic, nuscenes_info_topic

    meta = json.loads((folder / "frames.json").read_text())
    size = tuple(meta["size"])
    offsets = camera_time_offsets()  # microseconds
    rclpy.init()
    node = rclpy.create_node("osp_load_camera_rig")
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    tf_pub = node.create_publisher(TFMessage, "/tf_static", latched)
    rig = {c: (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in meta["cameras"]}
    tf_pub.publish(static_tf_message(rig, ns_to_stamp(time.time_ns()), "base_link"))
    streams = []
    for cam, k in meta["cameras"].items():
        img = CompressedImage(format="jpeg", data=(folder / f"{cam}.jpg").read_bytes())
        img.header.frame_id = cam
        info = intrinsics_to_camera_info(np.asarray(k).reshape(3, 3), size, frame_id=cam)
        streams.append(
            (
                cam,
                img,
                info,
                node.create_publisher(CompressedImage, nuscenes_image_topic(cam), qos_profile_sensor_data),
                node.create_publisher(CameraInfo, nuscenes_info_topic(cam), qos_profile_sensor_data),
            )
        )
    sent = [0]
    counter = control.with_name("sent")

    # Each camera fires at its own offset in the frame (as the nuScenes rig does, 0-42 ms),
    # stamped with the time it is published. Twelve large messages sent back to back from
    # one process lost the first streams of each burst at the receiver (Fast DDS, SHM and
    # UDP alike), which a real rig of separate drivers firing in turn does not do.
    streams.sort(key=lambda s: offsets[s[0]])

    def tick() -> None:
        if not control.exists():
            return  # wait for the go
        t0 = time.monotonic_ns()
        for cam, img, info, pub_img, pub_info in streams:
            wait = (t0 + 1000 * offsets[cam] - time.monotonic_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            img.header.stamp = info.header.stamp = ns_to_stamp(time.time_ns())
            pub_info.publish(info)
            pub_img.publish(img)
        sent[0] += 1
        counter.write_text(str(sent[0]))  # read by the measuring side at the window's ends

    node.create_timer(1.0 / rate, tick)
    print("READY", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":  # the publisher process of `osp load`
    sys.exit(publish(Path(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])))
