"""Comparisons of results that two float paths compute (issue #25).

Floats out of torch's (MKL/oneDNN) or numpy's (OpenBLAS) reductions and out of the compiled
kernels differ in their last bits with the CPU family, torch's thread count and the kernel.
A test compares such floats across paths within a stated tolerance, and the decisions taken
on them (an argmax, a frustum test) exactly except where the floats lie within that
tolerance of the decision's boundary, where either side is right.
"""

from __future__ import annotations

import numpy as np

from osp_model.geometry import DEPTH_EPS, project_points

# float32 projections of points in or near an image differ from float64 ones by < 1e-4 px
# (measured: 7e-5 px at 384x216 for points out to 60 m, either path): a point within
# 1e-3 px of an image edge may land on either side of it.
EDGE_PX = 1e-3
DEPTH_M = 1e-4  # likewise for the depth limit (DEPTH_EPS): camera z of points to ~100 m


def assert_argmax_agrees(labels, ref_scores, tol: float, min_agreement: float = 0.999) -> None:
    """`labels` (N,): the argmax that another float path took of scores equal to `ref_scores`
    (N, C) within `tol` (absolute). A label may differ from the reference's argmax only where
    the reference scores its class within `tol` of its best one (a near-tie), and at no more
    than 1 - `min_agreement` of the points (or one point, of a small set): more is a bug,
    not rounding."""
    labels = np.asarray(labels).astype(np.int64).reshape(-1)
    ref = np.asarray(ref_scores, dtype=np.float64).reshape(len(labels), -1)
    if not len(labels):
        return
    differ = labels != ref.argmax(-1)
    gap = ref.max(-1) - np.take_along_axis(ref, labels[:, None], -1)[:, 0]
    wrong = differ & ~(gap <= tol)
    assert not wrong.any(), f"{int(wrong.sum())} labels differ where the reference leads by more than {tol:g}"
    limit = max(1.0, (1 - min_agreement) * len(labels))
    assert differ.sum() <= limit, f"{int(differ.sum())} of {len(labels)} labels differ"


def near_frustum_edge(points, intrinsics, cam2ego, image_size, limits_hw=None, px: float = EDGE_PX) -> np.ndarray:
    """(P,) bool: the points that lie, in float64, within `px` pixels of an edge of some
    camera's image (or of its part `limits_hw`, (N, 2) (height, width)) or within DEPTH_M of
    its depth limit: where two float32 frustum tests may take different sides."""
    pr = project_points(
        np.asarray(points, np.float64), np.asarray(intrinsics, np.float64), np.asarray(cam2ego, np.float64), image_size
    )
    h, w = image_size
    lim = np.full((len(pr.uv), 2), (h, w), np.float64)
    if limits_hw is not None:
        lim = np.minimum(lim, np.asarray(limits_hw, np.float64))
    lh, lw = lim[:, 0:1], lim[:, 1:2]
    u, v, d = pr.uv[..., 0], pr.uv[..., 1], pr.depth
    within = (u > -px) & (u < lw + px) & (v > -px) & (v < lh + px) & (d > DEPTH_EPS - DEPTH_M)
    on_edge = (np.abs(u) <= px) | (np.abs(u - lw) <= px) | (np.abs(v) <= px) | (np.abs(v - lh) <= px)
    return (within & (on_edge | (np.abs(d - DEPTH_EPS) <= DEPTH_M))).any(0)


def assert_same_hit_pairs(got, want, edge, uv_tol: float, min_agreement: float = 0.999) -> None:
    """Two paths' HitPairs: both sorted by camera then point, the same pairs but those of
    points in `edge` ((P,) bool, see near_frustum_edge), which either may hold, and uv within
    `uv_tol` on the pairs they share. At most 1 - `min_agreement` of the pairs (or one pair)
    may differ."""
    edge = np.asarray(edge, bool)
    keys = []
    for pairs in (got, want):
        point, camera = np.asarray(pairs.point, np.int64), np.asarray(pairs.camera, np.int64)
        key = camera * len(edge) + point
        assert (np.diff(key) > 0).all(), "pairs not sorted by camera, then point"
        keys.append(key)
    shared, gi, wi = np.intersect1d(keys[0], keys[1], assume_unique=True, return_indices=True)
    only = np.setxor1d(keys[0], keys[1], assume_unique=True)
    assert edge[only % len(edge)].all(), f"{int((~edge[only % len(edge)]).sum())} pairs differ away from an edge"
    limit = max(1.0, (1 - min_agreement) * len(keys[1]))
    assert len(only) <= limit, f"{len(only)} of {len(keys[1])} pairs differ"
    uv_got, uv_want = np.asarray(got.uv, np.float64), np.asarray(want.uv, np.float64)
    assert uv_got.shape[1:] == uv_want.shape[1:] == (2,)
    worst = np.abs(uv_got[gi] - uv_want[wi]).max() if len(shared) else 0.0
    assert worst < uv_tol, f"uv differ by {worst:g} on a shared pair"
