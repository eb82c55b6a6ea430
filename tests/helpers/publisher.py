"""The fake six-camera rig (helpers/rig.py) as a process for the node tests, with /clock
(sim time), paced by the wall clock, and the rig's extrinsics on /tf_static (latched).

    python tests/helpers/publisher.py CONTROL_DIR [--period 0.1] [--no-tf] [--odometry]

Frame i has sim time frames.T0_NS + i * PERIOD_NS; each camera stamps it with its firing
offset. While CONTROL_DIR/stop_<CAMERA> exists that camera is silent (images and
CameraInfo); corrupt_<CAMERA> truncates its JPEGs; badinfo_<CAMERA> zeroes its K and P; a file
jump_back restarts the stream (and /clock) at frame 0, as a looping bag does, and is removed.
With --odometry it also sends nav_msgs/Odometry on /odom (an ego at frames.SPEED, 50 Hz, a
frame ahead: `frames.odometry`), except while CONTROL_DIR/stop_odometry exists.
Prints READY once its publishers exist.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rclpy  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import ExternalShutdownException  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from osp_model.rig import CAMERA_NAMES  # noqa: E402
from osp_ros.conversions import ns_to_stamp  # noqa: E402

from helpers import frames  # noqa: E402
from helpers.rig import CameraRig, publish_tf_static  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("control", type=Path)
    ap.add_argument("--period", type=float, default=frames.PERIOD_NS / 1e9, help="wall seconds per frame")
    ap.add_argument("--no-tf", dest="tf", action="store_false", help="publish no /tf_static")
    ap.add_argument("--odometry", action="store_true", help="publish /odom (an ego at frames.SPEED)")
    args = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("osp_test_camera_rig")
    clock_pub = node.create_publisher(Clock, "/clock", 10)
    rig = CameraRig(node, depth=5)
    if args.tf:
        publish_tf_static(node)
    odom_pub = node.create_publisher(Odometry, "/odom", 50) if args.odometry else None
    state = {"i": 0}

    def cameras_with(prefix: str) -> set[str]:
        return {cam for cam in CAMERA_NAMES if (args.control / f"{prefix}_{cam}").exists()}

    def tick() -> None:
        jump = args.control / "jump_back"
        if jump.exists():
            jump.unlink()
            state["i"] = 0
        i = state["i"]
        state["i"] += 1
        clock_pub.publish(Clock(clock=ns_to_stamp(frames.T0_NS + i * frames.PERIOD_NS)))
        if odom_pub is not None and not (args.control / "stop_odometry").exists():
            if i == 0:  # the first frame's own, too
                for msg in frames.odometry(-1):
                    odom_pub.publish(msg)
            for msg in frames.odometry(i):
                odom_pub.publish(msg)
        rig.publish_frame(
            i, silent=cameras_with("stop"), corrupt=cameras_with("corrupt"), bad_info=cameras_with("badinfo")
        )

    node.create_timer(args.period, tick)
    print("READY", flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
