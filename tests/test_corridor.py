"""Corridor PoIs along a path (osp_model/corridor.py) and the first blocked station."""

from __future__ import annotations

import numpy as np
import pytest

from osp_model.classes import CLASS_INDEX, FREE
from osp_model.corridor import (
    DEFAULT_STEPS,
    GROUND_CLASSES,
    CorridorScore,
    corridor_points,
    first_blocked,
    labels_at,
    stations,
    voxel_at,
)

CAR = CLASS_INDEX["car"]


def _distance_to_polyline(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Ground-plane distance of points (P, 2) to a polyline (N, 2)."""
    best = np.full(len(p), np.inf)
    for a, b in zip(path[:-1], path[1:], strict=True):
        t = np.clip(((p - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_stations_tile_the_path_with_growing_voxels() -> None:
    arc, pos, normal, voxel = stations(np.array([[0.0, 0.0], [70.0, 0.0]]), max_length=60.0)
    assert voxel_at(0.0) == 0.2 and voxel_at(15.0) == 0.4 and voxel_at(45.0) == 0.8
    lo, hi = arc - voxel / 2, arc + voxel / 2  # each station's extent along the path
    np.testing.assert_allclose(lo[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(lo[1:], hi[:-1], atol=1e-9)  # contiguous, no gap, no overlap
    assert hi[-1] >= 60.0 > lo[-1]
    np.testing.assert_array_equal(voxel, [voxel_at(a + 1e-6) for a in lo])  # exact: sizes from the table
    assert (voxel == 0.2).sum() == 50 and (voxel == 0.4).sum() == 50  # 10 m of 0.2 m, 20 m of 0.4 m, no more
    np.testing.assert_allclose(pos[:, 0], arc, atol=1e-9)
    np.testing.assert_allclose(normal, np.tile([0.0, 1.0], (len(arc), 1)), atol=1e-12)  # left of +x is +y


def test_corridor_points_fill_the_band_along_a_bend() -> None:
    path = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 25.0]])  # a right-angle left turn
    c = corridor_points(path, half_width=1.0, z_band=(-1.0, 2.2), max_length=100.0)
    assert c.length == pytest.approx(45.0)
    d = _distance_to_polyline(c.points[:, :2].astype(np.float64), path)
    assert d.max() <= 1.0 + 1e-5  # never outside the band
    assert (c.points[:, 2] > -1.0).all() and (c.points[:, 2] < 2.2).all()
    assert np.all(np.abs(c.lateral) <= 1.0 - c.voxel / 2 + 1e-6)
    for v in (0.2, 0.4, 0.8):  # the band is tiled to its edges: the outer points sit half a spacing in
        outer = np.abs(c.lateral[c.voxel == v]).max()
        assert outer + (2.0 / round(2.0 / v)) / 2 == pytest.approx(1.0, abs=1e-5)
    # At each station, lateral offsets x heights on the station's own voxel: 2 m / v by 3.2 m / v.
    for v in (0.2, 0.4, 0.8):
        at = c.voxel == v
        n_stations = len(np.unique(c.arc[at]))
        assert at.sum() == n_stations * round(2.0 / v) * round(3.2 / v)
    assert np.isclose(c.voxel[c.arc < 10], 0.2).all() and np.isclose(c.voxel[c.arc > 30], 0.8).all()


def test_corridor_reaches_past_the_40_m_box_when_asked() -> None:
    c = corridor_points(np.array([[0.0, 0.0], [200.0, 0.0]]), 1.0, (-1.0, 1.4), max_length=150.0)
    assert c.length == 150.0 and 149.0 < c.points[:, 0].max() < 150.8  # exact: max_length caps it


def test_bad_paths_and_bands_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="shape"):
        corridor_points(np.zeros((0, 2)), 1.0, (-1.0, 2.0))
    with pytest.raises(ValueError, match="NaN"):
        corridor_points(np.array([[0.0, 0.0], [np.nan, 1.0]]), 1.0, (-1.0, 2.0))
    with pytest.raises(ValueError, match="no length"):
        corridor_points(np.array([[3.0, 4.0], [3.0, 4.0]]), 1.0, (-1.0, 2.0))
    with pytest.raises(ValueError, match="half_width"):
        corridor_points(np.array([[0.0, 0.0], [5.0, 0.0]]), 0.0, (-1.0, 2.0))
    with pytest.raises(ValueError, match="z_band"):
        corridor_points(np.array([[0.0, 0.0], [5.0, 0.0]]), 1.0, (2.0, 2.0))
    with pytest.raises(ValueError, match="voxel steps"):
        corridor_points(np.array([[0.0, 0.0], [5.0, 0.0]]), 1.0, (0.0, 2.0), steps=((10.0, 0.2), (5.0, 0.4)))
    n = len(corridor_points(np.array([[0.0, 0.0], [50.0, 0.0]]), 1.0, (-1.0, 2.2)).points)
    with pytest.raises(ValueError, match=f"holds {n} points, over the limit of 1000"):
        corridor_points(np.array([[0.0, 0.0], [50.0, 0.0]]), 1.0, (-1.0, 2.2), max_points=1000)
    assert DEFAULT_STEPS[-1][0] == float("inf")


def _car_labels(points: np.ndarray, near: float, far: float, y: tuple[float, float]) -> np.ndarray:
    """Labels of an oracle: CAR inside the box x in [near, far], y in y, z < 1.5; free elsewhere."""
    inside = (points[:, 0] >= near) & (points[:, 0] <= far) & (points[:, 1] >= y[0]) & (points[:, 1] <= y[1])
    inside &= points[:, 2] < 1.5
    return np.where(inside, CAR, FREE).astype(np.uint8)


@pytest.mark.parametrize("near", [7.3, 12.3, 33.1])
def test_first_blocked_is_within_one_voxel_of_the_near_face(near: float) -> None:
    c = corridor_points(np.array([[0.0, 0.0], [60.0, 0.0]]), 1.0, (-1.0, 2.2))
    labels = _car_labels(c.points, near, near + 4.5, (-0.9, 0.9))
    conf = np.full(len(labels), 0.9, np.float32)
    hit = first_blocked(c, labels, conf)
    assert hit.blocked and hit.label == CAR and hit.confidence == pytest.approx(0.9)
    assert abs(hit.arc - near) <= voxel_at(near)
    assert labels[hit.index] == CAR and c.arc[hit.index] - c.voxel[hit.index] / 2 == pytest.approx(hit.arc)


def test_a_path_beside_or_around_the_car_is_free_and_confidence_gates() -> None:
    beside = corridor_points(np.array([[0.0, 3.5], [60.0, 3.5]]), 1.0, (-1.0, 2.2))
    car = (12.3, 16.8, (-0.9, 0.9))
    labels = _car_labels(beside.points, *car)
    assert (labels == FREE).all()
    free = first_blocked(beside, labels, np.full(len(labels), 0.9))
    assert not free.blocked and free.arc == beside.length and free.label == FREE and free.index == -1
    around = corridor_points(
        np.array([[0.0, 0.0], [9.0, 0.0], [12.0, 3.5], [18.0, 3.5], [21.0, 0.0], [40.0, 0.0]]), 1.0, (-1.0, 2.2)
    )
    assert not first_blocked(around, _car_labels(around.points, *car), np.full(len(around.arc), 0.9)).blocked
    through = corridor_points(np.array([[0.0, 0.0], [60.0, 0.0]]), 1.0, (-1.0, 2.2))
    labels = _car_labels(through.points, *car)
    unsure = np.where(labels == CAR, 0.3, 0.9)
    assert not first_blocked(through, labels, unsure, min_confidence=0.5).blocked
    assert first_blocked(through, labels, unsure, min_confidence=0.2).blocked
    unobserved = np.where(labels == CAR, 255, labels).astype(np.uint8)  # the service's unobserved label
    assert not first_blocked(through, unobserved, np.full(len(labels), 0.9)).blocked
    with pytest.raises(ValueError, match="corridor points"):
        first_blocked(through, labels[:-1], unsure[:-1])


def test_the_ground_does_not_block_unless_asked() -> None:
    c = corridor_points(np.array([[0.0, 0.0], [30.0, 0.0]]), 1.0, (-0.2, 2.2))
    road = np.where(c.points[:, 2] < 0.2, CLASS_INDEX["driveable_surface"], FREE).astype(np.uint8)
    conf = np.full(len(road), 0.99)
    assert not first_blocked(c, road, conf).blocked  # the default ignores the ground's classes
    strict = first_blocked(c, road, conf, ignore=())
    assert (
        strict.blocked
        and strict.label == CLASS_INDEX["driveable_surface"]
        and strict.arc == pytest.approx(0.0, abs=1e-6)
    )
    assert set(GROUND_CLASSES) == {CLASS_INDEX[n] for n in ("driveable_surface", "other_flat", "sidewalk", "terrain")}


def test_ground_truth_labels_at_points_and_the_corridor_score() -> None:
    """labels_at reads each point's voxel (unseen free and outside the grid: unknown); the score
    sorts corridors into found (within one voxel), early, late, free and phantom."""
    rng, voxel = [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], 0.4
    sem = np.full((200, 200, 16), FREE, np.uint8)
    sem[125:137, 98:103, 3:6] = CAR  # x 10.0-14.8, y -0.8-1.2, z 0.2-1.4
    mask = np.zeros(sem.shape, bool)
    mask[100:125, :, :] = True  # seen from x = 0 to the car's near face
    pts = np.array([[10.1, 0.1, 0.5], [9.9, 0.1, 0.5], [20.0, 0.0, 0.5], [50.0, 0.0, 0.5], [12.0, 0.0, -3.0]])
    np.testing.assert_array_equal(labels_at(pts, sem, mask, rng, voxel), [CAR, FREE, 255, 255, 255])
    lane = corridor_points(np.array([[0.0, 0.0], [40.0, 0.0]]), 0.6, (0.2, 2.2))
    truth = first_blocked(lane, labels_at(lane.points, sem, mask, rng, voxel), np.ones(len(lane.arc)))
    assert truth.blocked and truth.label == CAR and truth.arc == pytest.approx(10.0, abs=0.2)
    score = CorridorScore(voxel)

    def pred(near: float | None, label: int = CAR) -> tuple:
        labels = np.full(len(lane.arc), FREE)
        if near is not None:
            labels[(lane.points[:, 0] >= near) & (lane.points[:, 0] < near + 3)] = label
        return first_blocked(lane, labels, np.full(len(labels), 0.9))

    rows = [score.update(lane, truth, pred(p, lb)) for p, lb in
            ((10.3, CAR), (10.0, CLASS_INDEX["truck"]), (3.0, CAR), (12.0, CAR), (None, CAR))]  # fmt: skip
    assert [r["outcome"] for r in rows] == ["found", "found", "early", "late", "late"]
    assert [r["right_class"] for r in rows] == [True, False, True, True, False]
    empty = first_blocked(lane, np.full(len(lane.arc), FREE), np.ones(len(lane.arc)))
    assert [score.update(lane, empty, pred(p))["outcome"] for p in (None, 20.0)] == ["free", "phantom"]
    s = score.summary()
    assert (s["corridors"], s["found"], s["early"], s["late"], s["free"], s["phantom"]) == (7, 2, 1, 2, 1, 1)
    assert s["found_share"] == pytest.approx(2 / 5) and s["found_right_class"] == 1
    assert s["median_error_m"] == pytest.approx(0.2, abs=0.05)  # of -7.0, 0.0, 0.4, 2.0 (free has none)
