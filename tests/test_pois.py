"""Points of Interest: grids, visibility from geometry, the training sampler, manual, adaptive."""

import numpy as np
import pytest

from osp_model.classes import CLASS_INDEX, FREE
from osp_model.pois import (
    box_points,
    grid_centers,
    grid_count,
    grid_shape,
    manual_points,
    points_to_voxel_index,
    sample_training_points,
    select_low_confidence,
    visible_grid,
    visible_mask,
)
from osp_model.rig import rig_arrays


def test_occ3d_standard_grid():
    assert grid_shape() == (200, 200, 16)
    g = grid_centers()
    assert g.shape == (640000, 3) and g.dtype == np.float32
    assert np.allclose(g[0], [-39.8, -39.8, -0.8])
    assert np.allclose(g[-1], [39.8, 39.8, 5.2])
    # Row i*Y*Z + j*Z + k is voxel [i, j, k].
    i, j, k = 17, 150, 9
    assert np.allclose(
        g[i * 200 * 16 + j * 16 + k], [-40 + 0.4 * i + 0.2, -40 + 0.4 * j + 0.2, -1 + 0.4 * k + 0.2], atol=1e-5
    )
    idx, inside = points_to_voxel_index(g[[0, 12345, 639999]])
    assert inside.all() and np.array_equal(idx[1], np.unravel_index(12345, (200, 200, 16)))


def test_any_range_and_voxel_size():
    assert grid_shape((-10, -10, -1, 10, 10, 5.4), 0.8) == (25, 25, 8)
    assert grid_count((0, 0, 0, 4, 2, 1), 0.5) == 8 * 4 * 2
    with pytest.raises(ValueError, match="whole number"):
        grid_shape((0, 0, 0, 1, 1, 1), 0.3)
    with pytest.raises(ValueError, match="positive"):
        grid_shape((0, 0, 0, 1, 1, 1), 0.0)


def test_visible_grid_from_geometry():
    k, t, hw = rig_arrays(0.5)
    vis = visible_grid(k, t, hw, (-40, -40, -1, 40, 40, 5.4), 0.8)
    total = grid_count((-40, -40, -1, 40, 40, 5.4), 0.8)
    assert 0.5 * total < len(vis) < total
    # Right above the ego no camera looks.
    assert not visible_mask(np.array([[0.5, 0.0, 5.0]]), k, t, hw)[0]
    assert visible_mask(np.array([[20.0, 0.0, 0.0]]), k, t, hw)[0]


def test_training_sampler_counts_labels_and_jitter():
    rng = np.random.default_rng(0)
    sem = rng.integers(0, 18, size=(200, 200, 16)).astype(np.uint8)
    mask = np.zeros_like(sem, dtype=bool)
    mask[50:150, 50:150, :8] = True  # 80000 visible voxels
    pts, labels, valid = sample_training_points(sem, mask, 8000, jitter=0.19, rng=rng)
    assert pts.shape == (8000, 3) and valid.all()
    idx, inside = points_to_voxel_index(pts)
    assert inside.all()
    assert mask[tuple(idx.T)].all()  # jitter < half a voxel keeps points in their voxel
    assert np.array_equal(labels, sem[tuple(idx.T)])
    centres = np.array([-40.0, -40.0, -1.0]) + idx * 0.4 + 0.2
    off = pts - centres
    assert np.abs(off).max() <= 0.19 + 1e-5 and np.abs(off).max() > 0.15
    assert len(np.unique(idx, axis=0)) == 8000  # without replacement


def test_training_sampler_pads_when_few_visible():
    sem = np.full((200, 200, 16), 17, np.uint8)
    mask = np.zeros_like(sem, dtype=bool)
    mask[100, 100, :5] = True
    sem[100, 100, 0] = 11
    pts, labels, valid = sample_training_points(sem, mask, 100, jitter=0.0, rng=np.random.default_rng(1))
    assert valid.sum() == 5 and not valid[5:].any()
    assert (labels[~valid] == 255).all()
    assert sorted(labels[valid].tolist()) == [11, 17, 17, 17, 17]


def test_manual_pois_beyond_the_box():
    far = box_points([180, -20, -1, 220, 20, 5.4], 0.4)
    assert far.shape == (100 * 100 * 16, 3)
    assert far[:, 0].min() > 180 and far[:, 0].max() < 220
    assert manual_points([[1, 2, 3], [4, 5, 6]]).shape == (2, 3)
    assert manual_points([1, 2, 3, 4, 5, 6]).shape == (2, 3)
    with pytest.raises(ValueError, match="NaN"):
        manual_points([[0, 0, np.nan]])
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        manual_points(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="6 finite"):
        box_points([0, 0, 0, 1, 1])


def test_adaptive_low_confidence_selection():
    conf = np.array([0.95, 0.2, 0.85, 0.5, 0.99, 0.91])
    assert select_low_confidence(conf, threshold=0.9).tolist() == [1, 2, 3]
    assert select_low_confidence(conf, fraction=1 / 3).tolist() == [1, 3]
    assert select_low_confidence(conf, threshold=0.3, fraction=1 / 3).tolist() == [1, 3]
    assert select_low_confidence(conf, fraction=0.0).tolist() == []
    with pytest.raises(ValueError):
        select_low_confidence(conf)


def test_balanced_training_points_cover_every_visible_class():
    """Half the points class by class: a 12-voxel class is drawn whole every time instead of
    about once in three draws, and the uniform half keeps the scene's proportions."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, 0] = 11  # road
    sem[50:52, 60:62, 1:4] = 7  # a 12-voxel pedestrian
    mask = np.zeros(sem.shape, bool)
    mask[:, :, :8] = True
    plain = [sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(s))[1] for s in range(20)]
    bal = [sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(s), balance=0.5)[1] for s in range(20)]
    assert np.mean([(lb == 7).sum() for lb in plain]) < 1.0
    assert all((lb == 7).sum() >= 12 for lb in bal)  # its share exceeds its size: all of it
    for lb in bal:
        counts = np.bincount(lb, minlength=18)
        assert counts[11] > 300 and counts[FREE] > 300 and len(lb) == 2000
    # balance 0 is the plain uniform draw, draw for draw.
    a = sample_training_points(sem, mask, 500, 0.1, np.random.default_rng(3))
    b = sample_training_points(sem, mask, 500, 0.1, np.random.default_rng(3), balance=0.0)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="balance"):
        sample_training_points(sem, mask, 10, balance=1.5)


def test_edge_training_points_ask_about_the_free_space_beside_objects():
    """A fraction of the points from the free voxels within edge_width of an object (a car on
    the road here): a uniform draw hardly asks there, the edge draw gives it its share, free."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, 0] = CLASS_INDEX["driveable_surface"]
    sem[120:130, 100:105, 2:6] = CLASS_INDEX["car"]
    mask = np.zeros(sem.shape, bool)
    mask[:, :, :8] = True
    lo, v = np.array([-40.0, -40.0, -1.0]), 0.4

    def beside(pts: np.ndarray) -> np.ndarray:
        ijk = np.floor((pts - lo) / v).astype(int)
        box = (ijk[:, 0] >= 117) & (ijk[:, 0] < 133) & (ijk[:, 1] >= 97) & (ijk[:, 1] < 108)
        car = (ijk[:, 0] >= 120) & (ijk[:, 0] < 130) & (ijk[:, 1] >= 100) & (ijk[:, 1] < 105)
        return box & (ijk[:, 2] >= 2) & (ijk[:, 2] < 6) & ~car

    plain = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0))[0]
    pts, labels, valid = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0), edge=0.2)
    assert beside(plain).mean() < 0.01
    assert 0.2 <= beside(pts).mean() < 0.22 and valid.all()  # 400 of its 504 voxels
    assert np.all(labels[beside(pts)] == FREE) and np.abs(pts[:, 0]).max() > 30.0  # the rest: the whole scene
    # One voxel of reach: the band is the ring right around the car.
    ring = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(1), edge=0.05, edge_width=1)[0][:100]
    ijk = np.floor((ring - lo) / v).astype(int)
    assert ijk[:, 0].min() >= 119 and ijk[:, 0].max() <= 130 and ijk[:, 1].min() >= 99 and ijk[:, 1].max() <= 105
    for bad in ({"edge": 0.6, "near": 0.5}, {"edge": -0.1}, {"edge": 0.1, "edge_width": 0}, {"edge_sides": "car"}):
        with pytest.raises(ValueError, match="edge"):
            sample_training_points(sem, mask, 10, **bad)
    # Both sides of the boundary: half in the free band, half the car's own shell (width 1:
    # the car voxels next to that band), so the free share of the draw does not grow.
    kw = {"edge": 0.1, "edge_width": 1, "edge_sides": "both"}
    pts, labels, valid = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(2), **kw)
    ijk = np.floor((pts[:200] - lo) / v).astype(int)
    assert np.all(labels[:100] == FREE) and np.all(labels[100:200] == CLASS_INDEX["car"]) and valid.all()
    shell = np.isin(ijk[100:, 0], (120, 129)) | np.isin(ijk[100:, 1], (100, 104))
    assert shell.all() and len(np.unique(ijk[100:], axis=0)) == 100  # 100 of its 104 shell voxels, no repeat
    assert (labels == CLASS_INDEX["car"]).sum() >= 100 > (labels[200:] == CLASS_INDEX["car"]).sum()


def test_ray_training_points_ask_about_the_free_space_a_camera_sees_an_object_through():
    """A fraction of the points on the segments from the camera that faces an object to its
    voxels: the free space that projects onto the car's pixels, which a uniform draw hardly
    asks about. A camera behind the ego (facing away, 5 m to the side) is never the origin."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[:, :, 0] = CLASS_INDEX["driveable_surface"]
    sem[125:135, 98:103, 2:6] = CLASS_INDEX["car"]  # x 10-14 m, y -0.8-1.2 m, z -0.2-1.4 m
    mask = np.zeros(sem.shape, bool)
    mask[:, :, :8] = True
    front, rear = np.eye(4), np.eye(4)
    front[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical axis (third column) along +x
    front[:3, 3] = [1.5, 0.0, 1.5]
    rear[:3, :3] = [[0, 0, -1], [1, 0, 0], [0, -1, 0]]  # along -x
    rear[:3, 3] = [0.0, 5.0, 1.5]
    rig = np.stack([rear, front])
    lo, v = np.array([-40.0, -40.0, -1.0]), 0.4

    def in_front_of_car(pts: np.ndarray) -> np.ndarray:
        ijk = np.floor((pts - lo) / v).astype(int)
        return (ijk[:, 0] >= 103) & (ijk[:, 0] < 125) & (ijk[:, 1] >= 97) & (ijk[:, 1] < 104) & (ijk[:, 2] >= 2)

    plain = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0))[0]
    pts, labels, valid = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0), ray=0.2, cam2ego=rig)
    assert in_front_of_car(plain).mean() < 0.01 and valid.all()
    # 400 draws, the repeats near the camera kept once (about 130 voxels, 6 %).
    assert in_front_of_car(pts).mean() > 0.04
    # The rear camera's segments to the car would cross x 0-10 m at y 1.6-4.8 m: the uniform share there.
    ijk = np.floor((pts - lo) / v).astype(int)
    rear_way = (ijk[:, 0] >= 100) & (ijk[:, 0] < 125) & (ijk[:, 1] >= 104) & (ijk[:, 1] < 112) & (ijk[:, 2] >= 2)
    assert rear_way.mean() < 0.01 and (labels == CLASS_INDEX["car"]).sum() > 5  # some reach the car itself
    # Both: half the segments, each with the car voxel it ends at.
    both = {"ray": 0.2, "cam2ego": rig, "ray_sides": "both"}
    p2, lb, _ = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0), **both)
    assert (lb == CLASS_INDEX["car"]).sum() >= 200 > (labels == CLASS_INDEX["car"]).sum()
    assert in_front_of_car(p2).sum() < 0.8 * in_front_of_car(pts).sum()  # half the rays (fewer of them repeat)
    # A rig whose only camera faces away from the car: no rays, the uniform draw's share.
    away = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0), ray=0.2, cam2ego=rig[:1])[0]
    assert in_front_of_car(away).mean() < 0.01 and len(away) == 2000
    with pytest.raises(ValueError, match="ray_sides"):
        sample_training_points(sem, mask, 10, **{**both, "ray_sides": "car"})
    for no_rig in (None, np.zeros((0, 4, 4))):
        with pytest.raises(ValueError, match="cam2ego"):
            sample_training_points(sem, mask, 10, ray=0.1, cam2ego=no_rig)
    with pytest.raises(ValueError, match="ray"):
        sample_training_points(sem, mask, 10, edge=0.5, ray=0.6, cam2ego=rig)


def test_near_training_points_oversample_the_ego_surroundings():
    """A fraction of the points from within near_radius of the ego: in an 80 m scene the 8 m
    disc is about 3 % of the visible voxels; with near=0.4 it holds at least 40 % of the draw,
    and the rest still covers the whole scene."""
    sem = np.full((200, 200, 16), FREE, np.uint8)
    mask = np.zeros(sem.shape, bool)
    mask[:, :, :4] = True
    for s in range(5):
        plain = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(s))[0]
        pts, labels, valid = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(s), near=0.4,
                                                    near_radius=8.0)  # fmt: skip
        r_plain, r = np.hypot(*plain[:, :2].T), np.hypot(*pts[:, :2].T)
        assert (r_plain <= 8.0).mean() < 0.06
        assert 0.4 <= (r <= 8.0).mean() < 0.46 and r.max() > 30.0
        assert len(pts) == 2000 and valid.all() and len(np.unique(pts[:800], axis=0)) == 800
    # A disc with fewer visible voxels than its share gives all it has; the uniform draw takes the rest.
    small = sample_training_points(sem, mask, 2000, 0.0, np.random.default_rng(0), near=0.5, near_radius=0.3)[0]
    assert len(small) == 2000 and (np.hypot(*small[:, :2].T) <= 0.3).sum() >= 4
    a = sample_training_points(sem, mask, 500, 0.1, np.random.default_rng(3))
    b = sample_training_points(sem, mask, 500, 0.1, np.random.default_rng(3), near=0.0)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    for bad in ({"near": 0.6, "balance": 0.5}, {"near": -0.1}, {"near": 0.2, "near_radius": 0.0}):
        with pytest.raises(ValueError, match="near"):
            sample_training_points(sem, mask, 10, **bad)
