"""Pictures (osp_model/viz.py): the masked prediction grid, the error map and the 3D view."""

from __future__ import annotations

import numpy as np

from osp_model.classes import CLASS_INDEX, FREE, PALETTE
from osp_model.viz import ERROR_COLOURS, error_image, error_map, points_to_voxels, voxel_view

CAR, ROAD, TRUCK = CLASS_INDEX["car"], CLASS_INDEX["driveable_surface"], CLASS_INDEX["truck"]
RANGE = (-4.0, -4.0, -1.0, 4.0, 4.0, 2.2)
SHAPE = (20, 20, 8)  # 0.4 m


def test_points_fill_the_voxels_of_their_own_spacing() -> None:
    xyz = np.array([[0.2, 0.2, 0.2], [1.0, 0.2, 0.2]], np.float32)  # a 0.8 m grid's points
    grid = points_to_voxels(xyz, np.array([CAR, ROAD]), RANGE, 0.4, SHAPE)
    assert (grid == CAR).sum() == 8 and (grid == ROAD).sum() == 8  # 2x2x2 cells each
    assert (grid[10:12, 10:12, 3:5] == CAR).all() and (grid[12:14, 10:12, 3:5] == ROAD).all()
    one = points_to_voxels(np.array([[0.2, 0.2, 0.2], [0.6, 0.2, 0.2]]), np.array([CAR, CAR]), RANGE, 0.4, SHAPE)
    assert (one == CAR).sum() == 2
    assert (points_to_voxels(np.zeros((0, 3)), np.zeros(0), RANGE, 0.4, SHAPE) == FREE).all()


def test_error_map_counts_each_kind_inside_the_mask() -> None:
    gt = np.full(SHAPE, FREE, np.uint8)
    pred = gt.copy()
    mask = np.zeros(SHAPE, bool)
    mask[:10] = True  # the cameras see the back half
    gt[1, 1, 0], pred[1, 1, 0] = CAR, CAR  # right class
    gt[2, 2, 0], pred[2, 2, 0] = CAR, TRUCK  # wrong class
    gt[3, 3, 0] = CAR  # missed
    pred[4, 4, 0] = CAR  # false occupied
    pred[15, 15, 0] = CAR  # outside the mask: not counted
    code, counts = error_map(pred, gt, mask)
    assert counts == {"right class": 1, "wrong class": 1, "missed": 1, "false occupied": 1}
    assert code[1, 1] == 1 and code[2, 2] == 2 and code[3, 3] == 3 and code[4, 4] == 4 and code[15, 15] == 0
    img = np.asarray(error_image(code, mask, scale=1))
    # Forward (+x) is up and left (+y) is left: voxel (i, j) is pixel (X-1-i, Y-1-j).
    assert tuple(img[SHAPE[0] - 1 - 3, SHAPE[1] - 1 - 3]) == ERROR_COLOURS["missed"]
    assert tuple(img[SHAPE[0] - 1 - 4, SHAPE[1] - 1 - 4]) == ERROR_COLOURS["false occupied"]


def test_3d_view_draws_cubes_in_class_colours_where_they_are_and_the_corridor() -> None:
    car = np.array([[10.0 + dx, 4.0 + dy, z] for dx in (0, 0.4) for dy in (0, 0.4) for z in (0.2, 0.6)])
    bare = np.asarray(voxel_view(car, np.full(len(car), CAR), 0.4))
    top = tuple(int(c) for c in PALETTE[CAR])  # the top faces, unshaded
    ys, xs = np.nonzero(np.all(bare == top, axis=2))
    assert len(xs) > 20
    assert xs.mean() < bare.shape[1] / 2  # the car is left of the ego (+y), ahead: left half, above centre
    assert (bare == 255).all(axis=2).sum() > 0  # the ego's outline
    band = np.array([[[x, 1.2, -1.0], [x, -1.2, -1.0]] for x in np.arange(0.0, 30.0, 0.5)])
    drawn = np.asarray(voxel_view(car, np.full(len(car), CAR), 0.4, corridor=band))
    assert (drawn == 255).all(axis=2).sum() > (bare == 255).all(axis=2).sum() + 200
    free = np.asarray(voxel_view(car, np.full(len(car), FREE), 0.4))
    assert not np.all(free == top, axis=2).any()  # free points are not drawn
