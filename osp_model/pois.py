"""Points of Interest: every kind of point set the paper feeds its decoder.

- standard grids: voxel centres of any range and voxel size (Occ3D: 200x200x16 at 0.4 m);
- camera-visible selection from geometry alone (a vehicle has no ground-truth mask);
- the training sampler: K points from the camera-visible voxels, padded, jittered;
- manual PoIs: boxes, explicit arrays, regions anywhere (also beyond the 40 m box);
- adaptive selection of low-confidence points (for gated inference and the volume plugin).

All functions are numpy in, numpy out (float32 points (P, 3) in the ego frame, metres).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .classes import FREE
from .corridor import GROUND_CLASSES
from .geometry import project_points
from .grid import SCENE_RANGE
from .grid import VOXEL_SIZE as OCC3D_VOXEL_SIZE


def grid_shape(
    scene_range: Sequence[float] = SCENE_RANGE, voxel_size: float | Sequence[float] = OCC3D_VOXEL_SIZE
) -> tuple[int, int, int]:
    """Number of voxels along x, y, z (rounded: a range must be a whole number of voxels)."""
    vs = np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,))
    lo, hi = np.asarray(scene_range[:3], np.float64), np.asarray(scene_range[3:], np.float64)
    if np.any(vs <= 0):
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if np.any(hi <= lo):
        raise ValueError(f"range must have max > min on each axis, got {list(scene_range)}")
    with np.errstate(over="ignore"):  # a width beyond float range is Inf, refused just below
        n = (hi - lo) / vs
    if np.any(n >= 2**53):  # past exact float integers (and near the end of int64): uncountable
        raise ValueError(
            f"range {list(scene_range)} at {voxel_size} m voxels is too large ({n.max():.3g} voxels along an axis)"
        )
    shape = np.round(n).astype(np.int64)
    if np.any(np.abs(n - shape) > 1e-4) or np.any(shape < 1):
        raise ValueError(f"range {list(scene_range)} is not a whole number of {voxel_size} m voxels")
    return int(shape[0]), int(shape[1]), int(shape[2])


def grid_centers(
    scene_range: Sequence[float] = SCENE_RANGE, voxel_size: float | Sequence[float] = OCC3D_VOXEL_SIZE
) -> np.ndarray:
    """Voxel centres (X*Y*Z, 3), x-major so that row i*Y*Z + j*Z + k is voxel [i, j, k]."""
    nx, ny, nz = grid_shape(scene_range, voxel_size)
    vs = np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,))
    axes = [scene_range[a] + (np.arange(n) + 0.5) * vs[a] for a, n in enumerate((nx, ny, nz))]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return g.reshape(-1, 3).astype(np.float32)


def grid_count(scene_range: Sequence[float], voxel_size: float | Sequence[float]) -> int:
    """How many points `grid_centers` would return, without building them."""
    nx, ny, nz = grid_shape(scene_range, voxel_size)
    return nx * ny * nz


def points_to_voxel_index(
    points: np.ndarray, scene_range: Sequence[float] = SCENE_RANGE, voxel_size: float = OCC3D_VOXEL_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Integer voxel indices (P, 3) of points and a bool mask of those inside the grid."""
    shape = np.array(grid_shape(scene_range, voxel_size))
    idx = np.floor((points - np.asarray(scene_range[:3], np.float32)) / voxel_size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < shape), axis=-1)
    return idx, inside


def visible_mask(
    points: np.ndarray,
    intrinsics: np.ndarray,
    cam2ego: np.ndarray,
    image_size: tuple[int, int],
    min_cameras: int = 1,
) -> np.ndarray:
    """Which points project into at least `min_cameras` images (geometry only, no occlusion)."""
    hit = project_points(points.astype(np.float64), intrinsics, cam2ego, image_size).hit
    return hit.sum(axis=-2) >= min_cameras


def visible_grid(
    intrinsics: np.ndarray,
    cam2ego: np.ndarray,
    image_size: tuple[int, int],
    scene_range: Sequence[float] = SCENE_RANGE,
    voxel_size: float = OCC3D_VOXEL_SIZE,
) -> np.ndarray:
    """Centres of the grid voxels that some camera sees (by frustum, from calibration alone)."""
    pts = grid_centers(scene_range, voxel_size)
    return pts[visible_mask(pts, intrinsics, cam2ego, image_size)]


def sample_training_points(
    semantics: np.ndarray,
    mask_camera: np.ndarray,
    num_points: int = 8000,
    jitter: float = 0.19,
    rng: np.random.Generator | None = None,
    scene_range: Sequence[float] = SCENE_RANGE,
    voxel_size: float = OCC3D_VOXEL_SIZE,
    balance: float = 0.0,
    pad: str = "ignore",
    near: float = 0.0,
    near_radius: float = 10.0,
    edge: float = 0.0,
    edge_width: int = 3,
    edge_sides: str = "free",
    ray: float = 0.0,
    cam2ego: np.ndarray | None = None,
    ray_sides: str = "free",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The training PoIs: K voxel centres drawn from the camera-visible voxels, jittered.

    A fraction `balance` of the K is drawn class by class: each class present among the
    visible voxels gets an equal share (fewer when it has fewer voxels; the rest goes to the
    uniform draw), so a pedestrian's dozen voxels are seen every step, not once in a few
    hundred. A fraction `near` is drawn uniformly from the visible voxels whose centre lies
    within `near_radius` metres of the ego in the ground plane, where a planner asks most and
    where a voxel is a small share of the scene (fewer when there are fewer; the rest goes to
    the uniform draw). A fraction `edge` is drawn uniformly from the visible free voxels within
    `edge_width` voxels (in x and y, same layer) of an object voxel (any class but free and the
    ground's): the free space right beside a vehicle, which a camera model dilates the object
    into and a uniform draw rarely asks about (`edge_sides="both"`: half of them from the
    object's own visible voxels along that boundary, see `_beside_objects`). A fraction `ray`
    is drawn on the segments from a camera (`cam2ego` (N, 4, 4), the rig) to visible object
    voxels, each label the truth's there: mostly the free space in front of an object, which
    looks like the object from that camera (`ray_sides="both"`: half of them the object voxels
    the rays end at), see `_on_rays`. The other points are drawn uniformly from the visible
    voxels (the official sampling, all fractions 0).
    When fewer than K voxels are visible, the rest is padded with invisible voxels marked
    invalid (valid=False) so that batches keep one shape: with `pad="ignore"` random ones
    labelled 255 (ignored), with `pad="official"` the first invisible voxels in grid order with
    their own labels, trained on as the official `sample_pts` does (use_mask=False). The
    jitter is uniform in [-jitter, +jitter] per axis (official code: 0.19 m; the paper's text
    says 0.1 m); the label stays the voxel's, as a jittered point is still inside it when
    jitter < voxel_size / 2.
    Returns points (K, 3) float32, labels (K,) int64, valid (K,) bool.
    """
    rng = np.random.default_rng() if rng is None else rng
    if semantics.shape != mask_camera.shape:
        raise ValueError(f"semantics {semantics.shape} and mask_camera {mask_camera.shape} differ")
    has_rig = cam2ego is not None and len(cam2ego) > 0
    _check_draw(balance, near, near_radius, edge, edge_width, edge_sides, pad, ray, has_rig, ray_sides)
    flat_sem = semantics.reshape(-1)
    vis = np.flatnonzero(mask_camera.reshape(-1).astype(bool))
    if len(vis) >= num_points:
        balanced = _class_balanced(vis, flat_sem[vis], int(round(balance * num_points)), rng)
        close = _near(vis, int(round(near * num_points)), near_radius, semantics.shape, scene_range, voxel_size, rng)
        beside = _beside_objects(
            semantics, mask_camera, int(round(edge * num_points)), int(edge_width), rng, edge_sides
        )
        n_ray = int(round(ray * num_points))
        rays = _on_rays(semantics, mask_camera, n_ray, cam2ego, scene_range, voxel_size, rng, ray_sides)
        special = np.concatenate([balanced, close, beside, rays])[:num_points]  # each rounded: may pass K by one
        uniform = rng.choice(vis, size=num_points - len(special), replace=False)
        chosen = np.concatenate([special, uniform])
        valid = np.ones(num_points, dtype=bool)
    else:
        chosen, valid = _padded(vis, mask_camera, num_points, pad, rng)
    centres = _index_to_centre(chosen, semantics.shape, scene_range, voxel_size)
    if jitter > 0:
        centres = centres + rng.uniform(-jitter, jitter, size=centres.shape)
    labels = flat_sem[chosen].astype(np.int64)
    if pad != "official":
        labels[~valid] = 255
    return centres.astype(np.float32), labels, valid


def _padded(
    vis: np.ndarray, mask_camera: np.ndarray, num_points: int, pad: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """All `vis` voxels, then invisible ones up to `num_points` (see `sample_training_points`'s
    `pad`): (flat indices, valid)."""
    invis = np.flatnonzero(~mask_camera.reshape(-1).astype(bool))
    need = num_points - len(vis)
    if pad == "official":
        filler = np.resize(invis, need)  # grid order; cycles only if the grid has fewer voxels than K
    else:
        filler = rng.choice(invis, size=need, replace=len(invis) < need)
    return np.concatenate([rng.permutation(vis), filler]), np.arange(num_points) < len(vis)


def _check_draw(
    balance: float, near: float, near_radius: float, edge: float, edge_width: int, edge_sides: str, pad: str,
    ray: float = 0.0, has_rig: bool = False, ray_sides: str = "free",
) -> None:  # fmt: skip
    """ValueError, with the reason, for draw settings `sample_training_points` cannot honour."""
    if not 0.0 <= balance <= 1.0:
        raise ValueError(f"balance must be in [0, 1], got {balance}")
    if not 0.0 <= near <= 1.0 or balance + near > 1.0:
        raise ValueError(f"near must be in [0, 1 - balance], got near {near} with balance {balance}")
    if not near_radius > 0:
        raise ValueError(f"near_radius must be > 0 m, got {near_radius}")
    if not 0.0 <= edge <= 1.0 or balance + near + edge > 1.0:
        raise ValueError(
            f"edge must be in [0, 1 - balance - near], got edge {edge} with balance {balance}, near {near}"
        )
    if int(edge_width) != edge_width or edge_width < 1:
        raise ValueError(f"edge_width must be a whole number of voxels >= 1, got {edge_width}")
    if edge_sides not in ("free", "both"):
        raise ValueError(f"edge_sides must be 'free' or 'both', got {edge_sides!r}")
    if not 0.0 <= ray <= 1.0 or balance + near + edge + ray > 1.0:
        raise ValueError(
            f"ray must be in [0, 1 - balance - near - edge], got ray {ray} with balance {balance}, near {near}, "
            f"edge {edge}"
        )
    if ray > 0 and not has_rig:
        raise ValueError("ray > 0 needs the rig (cam2ego, one or more cameras) to draw the camera rays from")
    if ray_sides not in ("free", "both"):
        raise ValueError(f"ray_sides must be 'free' or 'both', got {ray_sides!r}")
    if pad not in ("ignore", "official"):
        raise ValueError(f"pad must be 'ignore' or 'official', got {pad!r}")


def _class_balanced(voxels: np.ndarray, labels: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Up to `count` of `voxels`, an equal share per label present (without replacement)."""
    if count <= 0:
        return voxels[:0]
    classes, sizes = np.unique(labels, return_counts=True)
    order = np.argsort(sizes)  # the smallest classes first: what they cannot fill goes to the next
    picked = []
    left = count
    for i, c in enumerate(classes[order]):
        share = left // (len(classes) - i)
        members = voxels[labels == c]
        take = min(share, len(members))
        picked.append(rng.choice(members, size=take, replace=False))
        left -= take
    return np.concatenate(picked)


def _near(
    voxels: np.ndarray,
    count: int,
    radius: float,
    shape: tuple[int, ...],
    scene_range: Sequence[float],
    voxel_size: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Up to `count` of `voxels` (flat indices) whose centre is within `radius` m of the ego
    in the ground plane, uniformly (without replacement)."""
    if count <= 0:
        return voxels[:0]
    xy = _index_to_centre(voxels, shape, scene_range, voxel_size)[:, :2]
    inside = voxels[np.einsum("ij,ij->i", xy, xy) <= radius * radius]
    return rng.choice(inside, size=min(count, len(inside)), replace=False)


def _grow_xy(mask: np.ndarray, width: int) -> np.ndarray:
    """`mask` grown to every voxel within `width` voxels of it in x and in y (a square of
    2 * width + 1 across, same layer)."""
    out = mask.copy()
    for axis in (0, 1):  # separable: x then y gives the square, at 2 * width shifts
        grown = out.copy()
        for d in range(1, width + 1):
            lo, hi = [slice(None)] * 3, [slice(None)] * 3
            lo[axis], hi[axis] = slice(d, None), slice(None, -d)
            grown[tuple(lo)] |= out[tuple(hi)]
            grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _objects(semantics: np.ndarray) -> np.ndarray:
    """Voxels of an object class (any but free and the ground's), as the edge and ray draws see them."""
    return ~np.isin(semantics, (FREE, *GROUND_CLASSES))


def _beside_objects(
    semantics: np.ndarray, mask_camera: np.ndarray, count: int, width: int, rng: np.random.Generator,
    sides: str = "free",
) -> np.ndarray:  # fmt: skip
    """Up to `count` flat indices of visible free voxels within `width` voxels (x, y) of an
    object voxel, uniformly (without replacement). sides="both": half of them instead from
    the visible object voxels within `width` of such a free voxel (the object's side of the
    same boundary), so that the draw sharpens the boundary without tilting the class prior
    toward free."""
    if count <= 0:
        return np.zeros(0, np.int64)
    obj = _objects(semantics)
    seen = mask_camera.astype(bool)
    free_side = _grow_xy(obj, width) & (semantics == FREE) & seen
    cand = np.flatnonzero(free_side.reshape(-1))
    if sides == "free":
        return rng.choice(cand, size=min(count, len(cand)), replace=False)
    inside = np.flatnonzero((_grow_xy(free_side, width) & obj & seen).reshape(-1))
    # Each side at most half: where an object shows few voxels, fewer points, not more free ones.
    n_obj = min(count // 2, len(inside))
    n_free = min(count - count // 2, len(cand))
    return np.concatenate([rng.choice(cand, size=n_free, replace=False), rng.choice(inside, size=n_obj, replace=False)])


def _on_rays(
    semantics: np.ndarray,
    mask_camera: np.ndarray,
    count: int,
    cam2ego: np.ndarray | None,
    scene_range: Sequence[float],
    voxel_size: float,
    rng: np.random.Generator,
    sides: str = "free",
) -> np.ndarray:
    """Up to `count` flat indices of visible voxels on the segments from a camera to visible
    object voxels (any class but free and the ground's), a uniform fraction of the way along;
    sides="both": half of the segments, each with the object voxel it ends at.

    Object voxels are drawn with replacement, and each is paired with the camera whose optical
    axis (cam2ego's third column) points most straight at it, so the segment is a ray that
    camera sees the object along: every point on it projects onto the object's pixels there,
    and only the 3D position says it is in front of the object (free) or on it. A voxel no
    camera faces (every axis at 90 degrees or more from it) is skipped, and points outside the
    grid or the camera mask are dropped (fewer points; the rest goes to the uniform draw); ray
    points that repeat are kept once, the end voxels of sides="both" as drawn."""
    if count <= 0:
        return np.zeros(0, np.int64)
    obj = np.flatnonzero((_objects(semantics) & mask_camera).reshape(-1))
    if len(obj) == 0:
        return np.zeros(0, np.int64)
    targets = rng.choice(obj, size=count if sides == "free" else count - count // 2, replace=True)
    ends = _index_to_centre(targets, semantics.shape, scene_range, voxel_size)
    cams = np.asarray(cam2ego, np.float64).reshape(-1, 4, 4)
    origins, axes = cams[:, :3, 3], cams[:, :3, 2]
    to = ends[:, None, :] - origins[None]  # (count, N, 3)
    facing = np.einsum("knc,nc->kn", to, axes) / np.maximum(np.linalg.norm(to, axis=-1), 1e-9)
    faced = facing.max(axis=1) > 0
    targets, ends, start = targets[faced], ends[faced], origins[np.argmax(facing, axis=1)][faced]
    pts = start + rng.uniform(0.0, 1.0, size=(len(ends), 1)) * (ends - start)
    ijk = np.floor((pts - np.asarray(scene_range[:3], np.float64)) / voxel_size).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.asarray(semantics.shape)), axis=1)
    flat = np.unique(np.ravel_multi_index(tuple(ijk[inside].T), semantics.shape))
    flat = flat[mask_camera.reshape(-1)[flat].astype(bool)]
    if sides == "free":
        return flat
    # The pixel's answer at the object's depth beside its answers in front of it.
    return np.concatenate([flat, targets[: count // 2]])


def _index_to_centre(
    flat: np.ndarray, shape: tuple[int, ...], scene_range: Sequence[float], voxel_size: float
) -> np.ndarray:
    ijk = np.stack(np.unravel_index(flat, shape), axis=-1).astype(np.float64)
    return np.asarray(scene_range[:3], np.float64) + (ijk + 0.5) * voxel_size


def box_points(box: Sequence[float], voxel_size: float = OCC3D_VOXEL_SIZE) -> np.ndarray:
    """Manual PoIs: voxel centres filling an axis-aligned box [xmin, ymin, zmin, xmax, ymax, zmax].

    Any box works, also outside the 80 m scene (e.g. [160, -20, -1, 240, 20, 5.4] samples
    a region 200 m ahead); the position encoding simply extrapolates there.
    """
    box = [float(v) for v in box]
    if len(box) != 6 or not np.all(np.isfinite(box)):
        raise ValueError(f"a box is 6 finite numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {box}")
    return grid_centers(box, voxel_size)


def manual_points(points: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """Manual PoIs from an explicit (P, 3) array, validated (finite, 3 columns)."""
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim == 1 and arr.size % 3 == 0:
        arr = arr.reshape(-1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("points contain NaN or Inf")
    return arr


def select_low_confidence(
    confidence: np.ndarray, threshold: float | None = None, fraction: float | None = None
) -> np.ndarray:
    """Adaptive PoIs: indices of the least confident points.

    Either every point with confidence < threshold, or the `fraction` least confident ones
    (paper: ~20 %); with both, the union. Indices come back sorted.
    """
    if threshold is None and fraction is None:
        raise ValueError("give a confidence threshold, a fraction, or both")
    conf = np.asarray(confidence).reshape(-1)
    chosen = np.zeros(conf.shape[0], dtype=bool)
    if threshold is not None:
        chosen |= conf < threshold
    if fraction is not None:
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction}")
        k = int(round(fraction * conf.shape[0]))
        if k > 0:
            chosen[np.argpartition(conf, k - 1)[:k]] = True
    return np.flatnonzero(chosen)
