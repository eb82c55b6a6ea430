"""osp_interfaces: the QueryPoints service type, and a real round trip between two processes."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.ros]

pytest.importorskip("rclpy", reason="needs rclpy")

try:
    from osp_interfaces.srv import QueryPoints
except ImportError as exc:  # fail loudly: a silent skip would hide a broken build
    raise ImportError(
        f"osp_interfaces is not importable ({exc}); build it with `bash scripts/build_interfaces.sh .venv` "
        "(or `colcon build` and source the workspace with an apt ROS)"
    ) from exc

from builtin_interfaces.msg import Time  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from osp_ros.conversions import cloud_to_points, points_to_cloud, stamp_to_ns  # noqa: E402

from helpers.procs import stop  # noqa: E402
from helpers.timing import scaled  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# The server: echoes the query points with label 1 and confidence 0.5.
SERVER = r"""
import sys
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from osp_interfaces.srv import QueryPoints
from osp_ros.conversions import cloud_to_points, points_to_cloud

def answer(req, resp):
    try:
        pts = cloud_to_points(req.points)["xyz"]
    except ValueError as exc:
        resp.success, resp.message = False, str(exc)
        return resp
    n = len(pts)
    resp.cloud = points_to_cloud(pts, req.points.header, label=np.ones(n, np.uint8),
                                 confidence=np.full(n, 0.5, np.float32))
    resp.success, resp.message, resp.frame_stamp = True, f"{n} points", req.header.stamp
    return resp

rclpy.init()
node = rclpy.create_node("osp_test_query_echo")
node.create_service(QueryPoints, sys.argv[1], answer)
print("READY", flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
except Exception:
    if rclpy.ok():  # a SIGTERM before spin() started makes it fail on the dead context
        raise
finally:
    node.destroy_node()
    rclpy.try_shutdown()
"""


def test_query_points_fields() -> None:
    req, resp = QueryPoints.Request(), QueryPoints.Response()
    assert req.get_fields_and_field_types() == {"header": "std_msgs/Header", "points": "sensor_msgs/PointCloud2"}
    assert resp.get_fields_and_field_types() == {
        "success": "boolean",
        "message": "string",
        "frame_stamp": "builtin_interfaces/Time",
        "cloud": "sensor_msgs/PointCloud2",
    }


def test_query_points_cross_process_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    # Own DDS domain, discovery kept on this host, and a unique service name: other test
    # runs on the same machine neither see nor answer us.
    domain = random.Random(os.getpid() ^ time.time_ns()).randint(1, 101)
    service = f"/osp_test/query_points_{os.getpid()}_{random.randrange(1 << 30)}"
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)

    n = 10_000
    xyz = np.random.default_rng(0).uniform(-40.0, 40.0, (n, 3)).astype(np.float32)
    req = QueryPoints.Request()
    req.header = Header(frame_id="base_link", stamp=Time(sec=1_700_000_000, nanosec=5))
    req.points = points_to_cloud(xyz, Header(frame_id="base_link"))

    err = tmp_path / "server.err"
    with open(err, "wb") as err_f:
        proc = subprocess.Popen(
            [sys.executable, "-c", SERVER, service], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err_f
        )
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = None
    try:
        node = rclpy.create_node("osp_test_query_client", context=ctx)
        client = node.create_client(QueryPoints, service)
        deadline = time.monotonic() + scaled(30.0)
        while not client.wait_for_service(timeout_sec=0.5):
            assert proc.poll() is None, f"server exited with {proc.returncode}: {err.read_text()[-2000:]}"
            assert time.monotonic() < deadline, f"service {service} did not appear in {scaled(30.0):g} s"
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        t0 = time.perf_counter()
        future = client.call_async(req)
        executor.spin_until_future_complete(future, timeout_sec=scaled(30.0))
        elapsed = time.perf_counter() - t0
        assert future.done(), f"no response in {scaled(30.0):g} s; server stderr: {err.read_text()[-2000:]}"
        resp = future.result()
        executor.shutdown(timeout_sec=1.0)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        stop(proc)

    assert resp.success, resp.message
    assert resp.message == f"{n} points"
    assert stamp_to_ns(resp.frame_stamp) == 1_700_000_000_000_000_005
    assert resp.cloud.header.frame_id == "base_link"
    assert resp.cloud.width * resp.cloud.height == n
    out = cloud_to_points(resp.cloud)
    np.testing.assert_array_equal(out["xyz"], xyz)
    np.testing.assert_array_equal(out["label"], np.ones(n, np.uint8))
    np.testing.assert_array_equal(out["confidence"], np.full(n, 0.5, np.float32))
    print(f"QueryPoints round trip, {n} points: {elapsed * 1e3:.1f} ms")
