"""The ~/query_path service's plain functions (osp_ros/path_query.py): request checks, the
corridor decoded on a cached frame, the reply in the path's frame. The pipeline here is an
oracle that answers with the synthetic world's ground truth, so the geometry is what is
tested: the shipped model's own accuracy along a path is measured elsewhere."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path

from osp_interfaces.srv import QueryPath
from osp_model.classes import CLASS_INDEX, FREE
from osp_model.data.scene import make_scene
from osp_model.data.world import render_frame
from osp_model.geometry import rigid_transform
from osp_ros.conversions import cloud_to_points, ns_to_stamp
from osp_ros.path_query import PathDefaults, answer_path, fill_path_response, path_request
from osp_ros.pipeline import QueryResult
from osp_ros.query import QueryError

CAR = CLASS_INDEX["car"]
STAMP = 1_533_000_000_500_000_000


class GroundTruthPipeline:
    """Answers queries with the labels of the world's keyframe 0 (confidence 0.9; unseen = 255)."""

    def __init__(self) -> None:
        gt = render_frame(make_scene(0, 18), 0, 0.1).gt
        self.sem, self.mask = gt.semantics, gt.mask_camera
        self.calls: list[tuple[int, int]] = []

    def query(self, points: np.ndarray, stamp_ns: int = 0, tolerance_ns: int | None = None) -> QueryResult:
        self.calls.append((len(points), stamp_ns))
        idx = np.floor((points - np.array([-40.0, -40.0, -1.0])) / 0.4).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.sem.shape)), axis=1)
        labels = np.full(len(points), 255, np.uint8)
        i = tuple(idx[inside].T)
        labels[inside] = np.where(self.mask[i] | (self.sem[i] != FREE), self.sem[i], 255)
        observed = labels != 255
        return QueryResult(labels, np.where(observed, 0.9, 0.0).astype(np.float32), STAMP, observed)


@pytest.fixture(scope="module")
def oracle() -> GroundTruthPipeline:
    return GroundTruthPipeline()


def request(xy, frame="base_link", stamp=0, **fields) -> QueryPath.Request:
    req = QueryPath.Request()
    req.path = Path()
    req.path.header.frame_id = frame
    req.path.header.stamp = ns_to_stamp(stamp)
    for x, y in xy:
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y = float(x), float(y)
        req.path.poses.append(p)
    for k, v in fields.items():
        setattr(req, k, v)
    return req


def car_near_face(oracle: GroundTruthPipeline) -> float:
    """x of the near face of the car ahead in the ego's lane (|y| < 1.2 m), from the ground truth."""
    ijk = np.argwhere(oracle.sem == CAR)
    xyz = ijk * 0.4 + np.array([-40.0, -40.0, -1.0])
    ahead = xyz[(xyz[:, 0] > 0) & (np.abs(xyz[:, 1] + 0.2) < 1.2)]
    return float(ahead[:, 0].min())


def test_a_path_through_the_parked_car_is_blocked_at_its_near_face(oracle) -> None:
    near = car_near_face(oracle)
    assert 10.0 < near < 20.0  # the fixture world's car ahead in the lane
    d = PathDefaults()
    req = path_request(request([(0, 0), (40, 0)]), d)
    ans = answer_path(oracle, req, np.eye(4), d)
    b = ans.blocked
    assert b.blocked and b.label == CAR
    assert abs(b.arc - near) <= 0.4  # within one voxel of the corridor (0.4 m at 10-30 m)
    assert oracle.calls[-1] == (len(ans.corridor.points), 0)


def test_a_path_beside_or_around_the_car_is_free(oracle) -> None:
    d = PathDefaults()
    near = car_near_face(oracle)
    for xy in ([(0, 2.0), (11, 2.0)], [(0, 0), (near - 4, 0), (near - 1, 2.4), (near + 6, 2.4)]):
        ans = answer_path(oracle, path_request(request(xy, half_width=0.6), d), np.eye(4), d)
        assert not ans.blocked.blocked, xy


def test_the_footprint_is_left_out_and_the_answer_stays(oracle) -> None:
    plain, d = PathDefaults(), PathDefaults(footprint=(-1.0, -1.5, 3.9, 1.5))
    req = path_request(request([(0, 0), (40, 0)]), d)
    full, cut = answer_path(oracle, req, np.eye(4), plain), answer_path(oracle, req, np.eye(4), d)
    assert oracle.calls[-1][0] == len(cut.corridor.points) < len(full.corridor.points)  # never decoded
    assert cut.corridor.points[:, 0].min() > 3.9
    assert cut.blocked.arc == pytest.approx(full.blocked.arc) and cut.blocked.label == CAR
    with pytest.raises(QueryError, match="footprint"):
        answer_path(oracle, path_request(request([(0, 0), (3, 0)]), d), np.eye(4), d)


def test_the_reply_is_in_the_paths_frame(oracle) -> None:
    d = PathDefaults()
    # The path in a frame 'odom' whose origin is 5 m behind base_link and turned 90 degrees.
    to_base = rigid_transform(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]), np.array([-5.0, 0.0, 0.0]))
    from_base = np.linalg.inv(to_base)
    start, end = from_base @ [0, 0, 0, 1], from_base @ [40, 0, 0, 1]
    req = path_request(request([start[:2], end[:2]], frame="odom"), d)
    ans = answer_path(oracle, req, to_base, d)
    straight = answer_path(oracle, path_request(request([(0, 0), (40, 0)]), d), np.eye(4), d)
    assert ans.blocked.label == straight.blocked.label == CAR
    assert ans.blocked.arc == pytest.approx(straight.blocked.arc, abs=1e-4)
    resp = QueryPath.Response()
    msg = fill_path_response(resp, ans, from_base, "odom")
    assert resp.blocked and resp.label == CAR and resp.distance == pytest.approx(ans.blocked.arc, abs=1e-5)
    assert f"blocked at {ans.blocked.arc:.2f} m" in msg and resp.frame_stamp.sec == STAMP // 10**9
    cloud = cloud_to_points(resp.cloud)
    assert resp.cloud.header.frame_id == "odom" and len(cloud["xyz"]) == len(ans.corridor.points)
    back = cloud["xyz"].astype(np.float64) @ to_base[:3, :3].T + to_base[:3, 3]
    np.testing.assert_allclose(back, ans.corridor.points, atol=1e-4)  # float32 round trip through a rotation
    np.testing.assert_array_equal(cloud["label"], ans.labels)
    arc_field = next(f for f in resp.cloud.fields if f.name == "arc")
    raw = np.frombuffer(bytes(resp.cloud.data), np.uint8).reshape(-1, resp.cloud.point_step)
    arcs = raw[:, arc_field.offset : arc_field.offset + 4].copy().view("<f4")[:, 0]
    np.testing.assert_array_equal(arcs, ans.corridor.arc)  # exact: the same float32 values copied
    p = (from_base @ np.r_[ans.corridor.points[ans.blocked.index], 1.0])[:3]
    np.testing.assert_allclose([resp.point.x, resp.point.y, resp.point.z], p, atol=1e-4)


def test_requests_are_checked_before_any_work(oracle) -> None:
    d = PathDefaults(max_poses=50, max_points=5000)
    cases = [
        (request([(0, 0)]), "1 pose"),
        (request([(i, 0) for i in range(60)]), "60 poses in the path, path.max_poses is 50"),
        (request([(0, 0), (np.nan, 1)]), "NaN/Inf positions"),
        (request([(0, 0), (5, 0)], half_width=-1.0), "half_width must be > 0"),
        (request([(0, 0), (5, 0)], z_min=2.0, z_max=1.0), "z_max"),
        (request([(0, 0), (5, 0)], min_confidence=1.5), "min_confidence"),
        (request([(0, 0), (5, 0)], max_length=float("inf")), "max_length is inf"),
        (request([(0, 0), (5, 0)], half_width=1e20), "half_width 1e\\+20 is outside"),
        (request([(0, 0), (5, 0)], z_min=-3e38), "z_min -3e\\+38 is outside"),
    ]
    for req, reason in cases:
        with pytest.raises(QueryError, match=reason):
            path_request(req, d)
    mixed = request([(0, 0), (5, 0)])
    mixed.path.poses[1].header.frame_id = "map"
    with pytest.raises(QueryError, match="one frame"):
        path_request(mixed, d)
    n = len(oracle.calls)
    with pytest.raises(QueryError, match=r"holds \d+ points, over path.max_points, 5000"):
        answer_path(oracle, path_request(request([(0, 0), (60, 0)]), d), np.eye(4), d)
    assert len(oracle.calls) == n  # refused before the decoder ran
    ok = path_request(request([(0, 0), (5, 0)], half_width=0.0, z_min=0.0, z_max=0.0), d)
    assert (ok.half_width, ok.z_band, ok.max_length, ok.min_confidence) == (1.2, (0.2, 2.2), 60.0, 0.5)
