"""Camera projection on hand-made cameras and on the nuScenes rig."""

import numpy as np
import torch

from osp_model.geometry import matrix_to_quaternion, project_points, quaternion_to_matrix, rigid_transform
from osp_model.rig import NUSCENES_RIG, rig_arrays

# A forward-looking camera 1.5 m up at x=1: camera z (optical axis) = ego x, camera x = -ego y,
# camera y = -ego z.
R_FWD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
K = np.array([[500.0, 0.0, 400.0], [0.0, 500.0, 225.0], [0.0, 0.0, 1.0]])


def _cam():
    return K[None], rigid_transform(R_FWD, [1.0, 0.0, 1.5])[None]


def test_point_on_optical_axis_projects_to_principal_point():
    k, t = _cam()
    for depth in (0.5, 7.0, 123.0):
        pr = project_points(np.array([[1.0 + depth, 0.0, 1.5]]), k, t, (450, 800))
        assert np.allclose(pr.uv[0, 0], [400.0, 225.0], atol=1e-9)
        assert np.isclose(pr.depth[0, 0], depth)
        assert pr.hit[0, 0]


def test_known_offsets_and_torch_agrees():
    k, t = _cam()
    # 10 m ahead, 2 m to the left, 1 m down from the camera: u = 400 - 500*2/10, v = 225 + 500*1/10.
    pts = np.array([[11.0, 2.0, 0.5]])
    pr = project_points(pts, k, t, (450, 800))
    assert np.allclose(pr.uv[0, 0], [300.0, 275.0])
    prt = project_points(torch.tensor(pts), torch.tensor(k), torch.tensor(t), (450, 800))
    assert torch.allclose(prt.uv, torch.tensor(pr.uv))
    assert bool(prt.hit[0, 0])


def test_behind_or_outside_do_not_hit():
    k, t = _cam()
    pts = np.array(
        [
            [-5.0, 0.0, 1.5],  # behind the camera
            [1.0, 0.0, 1.5],  # at the camera centre (depth 0)
            [5.0, 10.0, 1.5],  # far to the left, outside the image
            [5.0, 0.0, -20.0],  # far below
            [11.0, -7.9, 1.5],  # u = 400 + 500*7.9/10 = 795 < 800: inside
            [11.0, -8.1, 1.5],  # u = 805: outside
        ]
    )
    pr = project_points(pts, k, t, (450, 800))
    assert pr.hit[0].tolist() == [False, False, False, False, True, False]


def test_quaternion_round_trip_on_rig():
    for cam in NUSCENES_RIG.values():
        r = quaternion_to_matrix(cam.rotation)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
        q = matrix_to_quaternion(r)
        assert np.allclose(np.abs(q), np.abs(cam.rotation / np.linalg.norm(cam.rotation)), atol=1e-9)


def _ground_ring(radius, n=1440):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return ang, np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros_like(ang)], -1)


def test_nuscenes_rig_sees_the_ground_around_the_ego():
    k, t, hw = rig_arrays(1.0)
    # From 13 m to 30 m every ground point is in some image.
    for r in (13.0, 18.0, 24.0, 30.0):
        _, pts = _ground_ring(r)
        assert project_points(pts, k, t, hw).hit.any(0).all(), r
    # From 6 m on, almost all of it: the misses are the real rig's blind spots, namely the
    # ground right in front of the bumper (below CAM_FRONT's view under 6.5 m) and the seam
    # between CAM_BACK and its neighbours near 135 and 226 degrees.
    for r in (6.0, 8.0, 10.0):
        ang, pts = _ground_ring(r)
        seen = project_points(pts, k, t, hw).hit.any(0)
        deg = np.degrees(ang[~seen])
        assert seen.mean() > 0.3 if r == 6.0 else seen.mean() > 0.97
        near_front = (deg < 75) | (deg > 285)
        in_seam = ((deg > 125) & (deg < 140)) | ((deg > 220) & (deg < 235))
        assert np.all(near_front | in_seam), (r, deg[~(near_front | in_seam)])
    # Each camera sees its own direction 15 m out.
    for i, name in enumerate(
        ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    ):
        z = NUSCENES_RIG[name].cam2ego[:3, 2]
        p = NUSCENES_RIG[name].translation + 15 * z
        assert project_points(p[None], k, t, hw).hit[i, 0], name
