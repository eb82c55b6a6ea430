"""A planner's side of ~/query_path: a plain rclpy node that imports nothing of osp but its
service definition (osp_interfaces), as a planner would. It sends one path and prints the
answer as one JSON line.

    python planner_client.py SERVICE "x,y x,y ..." [--frame F] [--half-width W] [--timeout S]
"""

from __future__ import annotations

import argparse
import json
import sys

import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path

from osp_interfaces.srv import QueryPath


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("service")
    p.add_argument("path")
    p.add_argument("--frame", default="base_link")
    p.add_argument("--half-width", type=float, default=0.0)
    p.add_argument("--timeout", type=float, default=60.0)
    a = p.parse_args()
    rclpy.init()
    node = rclpy.create_node("planner_client")
    try:
        client = node.create_client(QueryPath, a.service)
        if not client.wait_for_service(timeout_sec=a.timeout):
            print(json.dumps({"error": f"no service {a.service}"}))
            return 1
        req = QueryPath.Request()
        req.path = Path()
        req.path.header.frame_id = a.frame
        for pair in a.path.split():
            pose = PoseStamped()
            pose.header.frame_id = a.frame
            pose.pose.position.x, pose.pose.position.y = (float(v) for v in pair.split(","))
            req.path.poses.append(pose)
        req.half_width = a.half_width
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=a.timeout)
        r = future.result()
        if r is None:
            print(json.dumps({"error": "no answer in time"}))
            return 1
        print(
            json.dumps(
                {
                    "success": r.success,
                    "message": r.message,
                    "stamp_ns": r.frame_stamp.sec * 10**9 + r.frame_stamp.nanosec,
                    "blocked": r.blocked,
                    "distance": r.distance,
                    "length": r.length,
                    "label": r.label,
                    "confidence": r.confidence,
                    "point": [r.point.x, r.point.y, r.point.z],
                    "cloud_frame": r.cloud.header.frame_id,
                    "cloud_points": r.cloud.width * r.cloud.height,
                    "fields": [f.name for f in r.cloud.fields],
                }
            )
        )
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
