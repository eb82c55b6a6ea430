"""Ray casting: camera images of analytic primitives, and rays through a voxel grid.

Images: one ray per pixel centre; the ground plane z = 0 is intersected analytically for all
rays at once, then each primitive only against the rays inside its projected bounding
rectangle (from `project_points` on its box corners, clipped at the near plane), keeping the
nearest hit in a depth buffer. Shading is deferred: once every pixel knows its nearest
primitive, normals, textures and colours are computed once per pixel.

Textures are hashed from surface coordinates (object-local for primitives, world x, y for
the ground), so they stick to surfaces as the ego and the objects move.

Voxel rays: an exact 3D DDA (Amanatides & Woo) advancing all rays together one voxel per
iteration, used for the camera and lidar visibility masks and by the tests.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..classes import FREE
from ..geometry import project_points
from ..rig import NUSCENES, Rig
from .scene import (
    CLASS_COLORS,
    KIND_BOX,
    KIND_CYLINDER,
    PAT_BAND,
    PAT_BUS,
    PAT_FACADE,
    PAT_FOLIAGE,
    PAT_GLASS,
    PAT_STRIPES,
    PAT_VEHICLE,
    Primitives,
    Road,
    VoxelGrid,
)

FAR = 160.0  # nothing is rendered beyond this distance (fog hides the cut)
NEAR = 0.05
SUN_WORLD = np.array([math.cos(0.9) * math.cos(2.3), math.cos(0.9) * math.sin(2.3), math.sin(0.9)])
SKY_HORIZON = np.array([0.80, 0.85, 0.90], np.float32)
SKY_ZENITH = np.array([0.33, 0.52, 0.84], np.float32)
_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


@dataclass
class RenderResult:
    """Per camera: images (N,H,W,3) uint8, classes (N,H,W) uint8 (17 = sky / nothing),
    depth (N,H,W) float32 along the optical axis (inf = nothing), and `prim` (N,H,W) int32,
    the primitive index hit (-1 ground, -2 nothing)."""

    images: np.ndarray
    classes: np.ndarray
    depth: np.ndarray
    prim: np.ndarray


@lru_cache(maxsize=16)
def _pixel_rays(scale: float, rig: Rig = NUSCENES) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For `rig` (cameras of one image size) at `scale`: unit ray directions through pixel
    centres in the ego frame, as (N,3,H,W) for casting and (N*H*W,3) for shading, camera
    origins (N,3), and the cosine to the optical axis (N,H,W) that turns ray length into depth."""
    rig = rig.scaled(scale)
    dirs, origins, cos = camera_rays(rig.intrinsics, rig.cam2ego, rig.image_size)
    flat = np.ascontiguousarray(dirs.transpose(0, 2, 3, 1).reshape(-1, 3))
    for arr in (dirs, flat, origins, cos):
        arr.setflags(write=False)
    return dirs, flat, origins, cos


def camera_rays(intrinsics: np.ndarray, cam2ego: np.ndarray, image_size: tuple[int, int], stride: float = 1.0):
    """Rays through pixel centres, every `stride` pixels: unit directions (N,3,h,w) in the
    ego frame, origins (N,3), and the cosine to the optical axis (N,h,w)."""
    h, w = image_size
    uu, vv = np.meshgrid(np.arange(0.5 * stride, w, stride), np.arange(0.5 * stride, h, stride))
    pix = np.stack([uu, vv, np.ones_like(uu)], 0).reshape(3, -1)
    dirs, coss = [], []
    for k, t in zip(intrinsics, cam2ego, strict=False):
        cam = np.linalg.solve(k, pix)
        cam /= np.linalg.norm(cam, axis=0, keepdims=True)
        dirs.append((t[:3, :3] @ cam).reshape(3, *uu.shape))
        coss.append(cam[2].reshape(uu.shape))
    return np.stack(dirs).astype(np.float32), cam2ego[:, :3, 3].copy(), np.stack(coss).astype(np.float32)


def _as_u32(v: np.ndarray | int) -> np.ndarray:
    """Integers as uint32 bit patterns (two's complement for negatives)."""
    a = np.asarray(v)
    return a.view(np.uint32) if a.dtype == np.int32 else a.astype(np.int64).astype(np.uint32)


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray | int, seed: np.ndarray | int) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to [0, 1) (float32)."""
    h = (
        (_as_u32(ix) * np.uint32(0x8DA6B343))
        ^ (_as_u32(iy) * np.uint32(0xD8163841))
        ^ (_as_u32(iz) * np.uint32(0xCB1AB31F))
    )
    h ^= np.asarray(seed).astype(np.uint32)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 2D value noise in [0, 1): smoothstep-bilinear between hashed lattice values."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    tx, ty = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
    ix, iy = fx.astype(np.int32), fy.astype(np.int32)
    a, b = _hash(ix, iy, 0, seed), _hash(ix + 1, iy, 0, seed)
    c, d = _hash(ix, iy + 1, 0, seed), _hash(ix + 1, iy + 1, 0, seed)
    return (a + (b - a) * tx) * (1 - ty) + (c + (d - c) * tx) * ty


def _cell_noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, cell: float, seed: np.ndarray) -> np.ndarray:
    """Blocky 3D noise in [0, 1): one hashed value per `cell`-sized cube."""
    k = np.float32(1.0 / cell)
    return _hash(
        np.floor(x * k).astype(np.int32), np.floor(y * k).astype(np.int32), np.floor(z * k).astype(np.int32), seed
    )


# --------------------------------------------------------------------------- ray hits


def _hit_primitive(kind: int, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """Ray length to the first hit of a unit primitive from outside, inf on a miss.

    Everything is in the primitive's scaled local frame (the box is [-1,1]^3, the cylinder
    x^2+y^2<=1, |z|<=1, the ellipsoid the unit sphere); `o` is the shared ray origin (3,),
    dx/dy/dz the direction components (any shape). Scaling keeps ray parameters intact.
    """
    inf = np.float32(np.inf)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == KIND_BOX:
            tn = np.full(dx.shape, -np.inf, np.float32)
            tf = np.full(dx.shape, np.inf, np.float32)
            for oc, dc in ((o[0], dx), (o[1], dy), (o[2], dz)):
                inv = 1.0 / dc
                ta, tb = (-1.0 - oc) * inv, (1.0 - oc) * inv
                np.maximum(tn, np.minimum(ta, tb), out=tn)
                np.minimum(tf, np.maximum(ta, tb), out=tf)
            return np.where((tn <= tf) & (tn > 0), tn, inf)
        if kind == KIND_CYLINDER:
            a = dx * dx + dy * dy
            bh = o[0] * dx + o[1] * dy
            c = o[0] ** 2 + o[1] ** 2 - 1.0
            t = np.full(dx.shape, np.inf, np.float32)
            if c > 0:  # outside the infinite cylinder: the side can be seen
                disc = bh * bh - a * c
                ts = (-bh - np.sqrt(np.maximum(disc, 0))) / a
                ok = (disc >= 0) & (ts > 0) & (np.abs(o[2] + ts * dz) <= 1)
                t = np.where(ok, ts, t)
            if abs(o[2]) > 1:  # beyond a cap plane: that cap can be seen
                zc = 1.0 if o[2] > 0 else -1.0
                tc = (zc - o[2]) / dz
                px, py = o[0] + tc * dx, o[1] + tc * dy
                ok = (tc > 0) & (px * px + py * py <= 1)
                t = np.where(ok & (tc < t), tc, t)
            return t.astype(np.float32, copy=False)
        # ellipsoid
        c = float(o @ o) - 1.0
        if c <= 0:
            return np.full(dx.shape, inf, np.float32)
        a = dx * dx + dy * dy + dz * dz
        bh = o[0] * dx + o[1] * dy + o[2] * dz
        disc = bh * bh - a * c
        t = (-bh - np.sqrt(np.maximum(disc, 0))) / a
        return np.where((disc >= 0) & (t > 0), t, inf).astype(np.float32, copy=False)


def _screen_rects(prims: Primitives, rig_k: np.ndarray, rig_t: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Pixel rectangles (N, P, 4) [u0, v0, u1, v1) that contain each primitive's image in
    each camera (empty when it is behind the camera or off the image).

    The bound is that of the primitive's box clipped at the near plane: the corners in
    front of the camera plus the points where box edges cross the near plane.
    """
    n, p = len(rig_k), len(prims)
    h, w = image_size
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    loc = _CORNER_SIGNS[None] * prims.half[:, None, :]  # (P, 8, 3)
    corners = (
        np.stack(
            [
                c[:, None] * loc[..., 0] - s[:, None] * loc[..., 1],
                s[:, None] * loc[..., 0] + c[:, None] * loc[..., 1],
                loc[..., 2],
            ],
            -1,
        )
        + prims.center[:, None, :]
    )
    proj = project_points(corners.reshape(-1, 3), rig_k, rig_t, image_size)
    uv = proj.uv.reshape(n, p, 8, 2)
    z = proj.depth.reshape(n, p, 8)
    front = z > NEAR
    za, zb = z[..., _BOX_EDGES[:, 0]], z[..., _BOX_EDGES[:, 1]]
    cross = (za - NEAR) * (zb - NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(cross, (NEAR - za) / (zb - za), 0.0)
    ca, cb = corners[None, :, _BOX_EDGES[:, 0]], corners[None, :, _BOX_EDGES[:, 1]]
    cuts = (ca + f[..., None] * (cb - ca)).reshape(n, p * 12, 3)  # per camera
    cuv = project_points(cuts, rig_k[:, None], rig_t[:, None], image_size).uv.reshape(n, p, 12, 2)
    pts = np.concatenate([uv, cuv], axis=2)  # (N, P, 20, 2)
    ok = np.concatenate([front, cross], axis=2)[..., None]
    lo = np.where(ok, pts, np.inf).min(axis=2)
    hi = np.where(ok, pts, -np.inf).max(axis=2)
    visible = front.any(-1)
    lo = np.where(visible[..., None], lo, 0.0)
    hi = np.where(visible[..., None], hi, -1.0)
    # Rays go through pixel centres: pixel i is needed if its centre i + 0.5 may be covered.
    u0 = np.clip(np.floor(lo[..., 0] - 0.5), 0, w)
    v0 = np.clip(np.floor(lo[..., 1] - 0.5), 0, h)
    u1 = np.clip(np.ceil(hi[..., 0] + 0.5), 0, w)
    v1 = np.clip(np.ceil(hi[..., 1] + 0.5), 0, h)
    rect = np.stack([u0, v0, u1, v1], -1).astype(np.int64)
    rect[~visible] = 0
    return rect


def render(
    prims: Primitives,
    road: Road,
    ego2global: np.ndarray,
    scale: float,
    cameras: Sequence[int] | None = None,
    rig: Rig = NUSCENES,
) -> RenderResult:
    """Render `rig` (default nuScenes') at `scale` (0.5: 450x800 for nuScenes) seeing `prims`
    (ego frame) on the ground of `road`; `ego2global` places the ego in the world (ground
    classes, sun). `cameras` (indices into the rig) renders only those, in that order; the
    cameras rendered together must share one image size."""
    if cameras is not None:
        rig = rig.select(list(cameras))
    scaled = rig.scaled(scale)
    if not scaled.uniform:
        raise ValueError(f"render draws cameras of one image size at a time (got {scaled.image_sizes}): pass cameras=")
    dirs, flat_dirs, origins, cosang = _pixel_rays(float(scale), rig)
    rig = scaled
    n, _, h, w = dirs.shape
    tbuf = np.full((n, h, w), np.inf, np.float32)
    pbuf = np.full((n, h, w), -2, np.int32)

    # Ground plane z = 0 (the ego frame sits on it).
    dz = dirs[:, 2]
    with np.errstate(divide="ignore"):
        tg = np.where(dz < -1e-6, -origins[:, 2, None, None] / dz, np.inf).astype(np.float32)
    ground = tg < FAR
    tbuf[ground] = tg[ground]
    pbuf[ground] = -1

    # Cull by distance, then test each primitive only against the rays of its screen rectangle.
    reach = np.linalg.norm(prims.center[:, :2], axis=1) - np.linalg.norm(prims.half, axis=1)
    keep = np.flatnonzero(reach < FAR)
    sub = prims.take(keep)
    if len(sub):
        rects = _screen_rects(sub, rig.intrinsics, rig.cam2ego, rig.image_size)
        cy, sy = np.cos(sub.yaw), np.sin(sub.yaw)
        for cam, j in zip(*np.nonzero((rects[..., 2] > rects[..., 0]) & (rects[..., 3] > rects[..., 1])), strict=False):
            u0, v0, u1, v1 = rects[cam, j]
            hx, hy, hz = sub.half[j]
            rel = origins[cam] - sub.center[j]
            o = np.array([(cy[j] * rel[0] + sy[j] * rel[1]) / hx, (-sy[j] * rel[0] + cy[j] * rel[1]) / hy, rel[2] / hz])
            ddx, ddy, ddz = dirs[cam, 0, v0:v1, u0:u1], dirs[cam, 1, v0:v1, u0:u1], dirs[cam, 2, v0:v1, u0:u1]
            lx = np.float32(cy[j] / hx) * ddx + np.float32(sy[j] / hx) * ddy
            ly = np.float32(-sy[j] / hy) * ddx + np.float32(cy[j] / hy) * ddy
            t = _hit_primitive(int(sub.kind[j]), o, lx, ly, ddz * np.float32(1 / hz))
            tb = tbuf[cam, v0:v1, u0:u1]
            closer = t < tb
            tb[closer] = t[closer]
            pbuf[cam, v0:v1, u0:u1][closer] = keep[j]

    t = tbuf.reshape(-1)
    p = pbuf.reshape(-1)
    classes = np.full(t.shape, FREE, np.uint8)
    up = np.clip(flat_dirs[:, 2] * 2.0, 0, 1) ** 0.7
    colors = SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * up[:, None]
    sun = (ego2global[:3, :3].T @ SUN_WORLD).astype(np.float32)
    cam_origin = origins.astype(np.float32)
    _shade_ground(road, ego2global, cam_origin, flat_dirs, t, np.flatnonzero(p == -1), h * w, sun, classes, colors)
    _shade_objects(prims, cam_origin, flat_dirs, t, p, np.flatnonzero(p >= 0), h * w, sun, classes, colors)
    # Aerial perspective: colours fade to the horizon haze with distance.
    hit = np.isfinite(t)
    fog = np.where(hit, 1.0 - np.exp(-np.maximum(t - 15.0, 0.0) / 140.0), 0.0).astype(np.float32)
    colors += (SKY_HORIZON - colors) * fog[:, None]
    images = np.clip(colors * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(n, h, w, 3)
    depth = np.where(hit.reshape(n, h, w), tbuf * cosang, np.inf).astype(np.float32)
    return RenderResult(images, classes.reshape(n, h, w), depth, pbuf)


def _shade_ground(road, ego2global, origins, dirs, t, idx, hw, sun, classes, colors) -> None:
    if not len(idx):
        return
    cam = idx // hw
    tt = t[idx]
    d = dirs[idx]
    ex = origins[cam, 0] + tt * d[:, 0]
    ey = origins[cam, 1] + tt * d[:, 1]
    wx = ego2global[0, 0] * ex + ego2global[0, 1] * ey + ego2global[0, 3]
    wy = ego2global[1, 0] * ex + ego2global[1, 1] * ey + ego2global[1, 3]
    cls, dlat = road.ground_class(wx, wy)
    classes[idx] = cls
    n1 = _value_noise2(wx * (1 / 0.35), wy * (1 / 0.35), 11)
    n2 = _value_noise2(wx * (1 / 2.5), wy * (1 / 2.5), 12)
    col = CLASS_COLORS[cls] * (0.78 + 0.22 * n1 + 0.22 * n2)[:, None]
    # Road markings: dashed lane lines, a double yellow centre line, edge lines and zebra
    # crossings before junctions. Paint only; the class stays driveable_surface.
    r = np.flatnonzero(cls == 11)
    a, x, dr = np.abs(dlat[r]), wx[r], dlat[r]
    on_road = a < road.half_width
    cd = road.crossing_distance(x)
    lanes = on_road & (cd > 0)
    white = lanes & (np.abs(a - (road.half_width - 0.3)) < 0.08)
    for k in range(1, road.lanes):
        white |= lanes & (np.abs(a - (road.median / 2 + k * road.lane_width)) < 0.08) & (np.mod(x, 9.0) < 3.0)
    white |= on_road & (cd > 0.8) & (cd < 3.8) & (np.mod(dr, 1.2) < 0.6) & (a < road.half_width - 0.5)
    yellow = lanes & (np.abs(a - 0.12) < 0.06) if road.median == 0 else np.zeros(a.shape, bool)
    col[r[white]] = np.array([0.86, 0.86, 0.84], np.float32) * (0.9 + 0.1 * n1[r[white], None])
    col[r[yellow]] = np.array([0.85, 0.68, 0.18], np.float32)
    colors[idx] = col * np.float32(0.38 + 0.55 * max(float(sun[2]), 0.0) + 0.07)


def _shade_objects(prims, origins, dirs, t, p, idx, hw, sun, classes, colors) -> None:
    if not len(idx):
        return
    cam = idx // hw
    j = p[idx]
    table = np.concatenate(
        [np.cos(prims.yaw)[:, None], np.sin(prims.yaw)[:, None], prims.center, prims.half, prims.color], 1
    ).astype(np.float32)
    g = table[j]
    c, s = g[:, 0], g[:, 1]
    hx, hy, hz = g[:, 5], g[:, 6], g[:, 7]
    d = dirs[idx]
    tt = t[idx]
    o = origins[cam]
    rx = o[:, 0] - g[:, 2] + tt * d[:, 0]
    ry = o[:, 1] - g[:, 3] + tt * d[:, 1]
    lz = o[:, 2] - g[:, 4] + tt * d[:, 2]
    lx, ly = c * rx + s * ry, c * ry - s * rx  # metres, primitive frame
    q0, q1, q2 = lx / hx, ly / hy, lz / hz
    kind = prims.kind[j]
    box = kind == KIND_BOX
    cap = (kind == KIND_CYLINDER) & (np.abs(q2) > 0.999)
    a0, a1, a2 = np.abs(q0), np.abs(q1), np.abs(q2)
    m0 = (a0 >= a1) & (a0 >= a2)
    m1 = ~m0 & (a1 >= a2)
    m2 = ~(m0 | m1)
    s0, s1, s2 = np.sign(q0), np.sign(q1), np.sign(q2)
    nx = np.where(box, m0 * s0, np.where(cap, 0, q0 / hx))
    ny = np.where(box, m1 * s1, np.where(cap, 0, q1 / hy))
    nz = np.where(box, m2 * s2, np.where(cap, s2, np.where(kind == KIND_CYLINDER, 0, q2 / hz)))
    norm = np.sqrt(nx * nx + ny * ny + nz * nz) + np.float32(1e-9)
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    wx, wy = c * nx - s * ny, s * nx + c * ny
    light = 0.38 + 0.55 * np.clip(wx * sun[0] + wy * sun[1] + nz * sun[2], 0, 1) + 0.07 * nz

    seed = prims.seed[j]
    n1 = _cell_noise3(lx, ly, lz, 0.12, seed)
    n2 = _cell_noise3(lx, ly, lz, 0.6, seed ^ np.uint32(0x9E3779B9))
    pat = prims.pattern[j]
    tex = np.where(pat == PAT_FOLIAGE, 0.55 + 0.35 * n1 + 0.35 * n2, 0.86 + 0.14 * n1 + 0.12 * n2)
    col = g[:, 8:11] * tex[:, None]
    z_up = lz + hz  # height above the primitive's bottom
    vertical = np.abs(nz) < 0.5

    def subset(pattern: int) -> np.ndarray:
        return np.flatnonzero(pat == pattern)

    # Facades: windows (3.2 m storeys, 2.8 m bays) on the walls.
    f = subset(PAT_FACADE)
    along = np.where(m0[f], ly[f], lx[f])  # the horizontal coordinate on that face
    zf = np.mod(z_up[f], 3.2)
    win = f[vertical[f] & (np.mod(along, 2.8) > 0.9) & (zf > 1.0) & (zf < 2.5) & (z_up[f] > 1.0)]
    col[win] = np.array([0.18, 0.24, 0.32], np.float32) * (0.8 + 0.4 * n2[win, None])
    # Buses: a window band; vehicles: dark tyres at the bottom; glass: darker.
    b = subset(PAT_BUS)
    col[b[vertical[b] & (q2[b] > 0.05) & (q2[b] < 0.7)]] = np.array([0.15, 0.2, 0.26], np.float32)
    v = np.concatenate([subset(PAT_VEHICLE), b])
    col[v[z_up[v] < 0.35]] = np.array([0.07, 0.07, 0.08], np.float32)
    col[subset(PAT_GLASS)] *= np.float32(0.9)
    # Cones: a white band; barriers: red and white diagonal stripes.
    k = subset(PAT_BAND)
    col[k[(q2[k] > 0.0) & (q2[k] < 0.45)]] = np.array([0.92, 0.92, 0.9], np.float32)
    k = subset(PAT_STRIPES)
    col[k[np.mod(lx[k] + lz[k], 0.8) < 0.4]] = np.array([0.92, 0.92, 0.9], np.float32)
    colors[idx] = col * light[:, None]
    classes[idx] = prims.cls[j]


# --------------------------------------------------------------------------- voxel rays


def traverse(
    origins: np.ndarray, dirs: np.ndarray, occupied: np.ndarray, grid: VoxelGrid, max_dist: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Walk rays through a voxel grid until they leave it, pass `max_dist`, or enter an
    occupied voxel; all rays advance together, one voxel boundary per iteration.

    Returns visited (X,Y,Z) bool, every voxel some ray entered (occupied first hits
    included), and first (R,) the flat index of each ray's first occupied voxel (-1: none).
    """
    dims = np.asarray(grid.dims)
    lo = np.asarray(grid.lo, np.float64)
    vs = grid.voxel_size
    hi = lo + dims * vs
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, np.float64).reshape(-1, 3), d.shape)
    total = int(np.prod(dims))
    # One extra "sink" voxel, never occupied: finished rays park there until compaction.
    visited = np.zeros(total + 1, bool)
    first = np.full(len(d), -1, np.int64)
    occ = np.append(np.ascontiguousarray(occupied).reshape(-1).astype(bool, copy=False), False)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (lo - o) * inv, (hi - o) * inv
        zero = d == 0
        inside_slab = (o >= lo) & (o < hi)
        tmin = np.where(zero, np.where(inside_slab, -np.inf, np.inf), np.minimum(ta, tb))
        tmax = np.where(zero, np.where(inside_slab, np.inf, -np.inf), np.maximum(ta, tb))
    t_in = np.maximum(tmin.max(1), 0.0)
    # A hair short of the exit, so that rounding in the accumulated boundary distances
    # can never step a ray into a voxel outside the grid.
    t_out = np.minimum(tmax.min(1), max_dist) - 1e-7
    rays = np.flatnonzero(t_in < t_out)
    o, d, inv, t_in, t_out = o[rays], d[rays], inv[rays], t_in[rays], t_out[rays]
    idx = np.clip(np.floor((o + t_in[:, None] * d - lo) / vs).astype(np.int64), 0, dims - 1)
    step = np.sign(d).astype(np.int64)
    strides = np.array([dims[1] * dims[2], dims[2], 1], np.int64)
    with np.errstate(invalid="ignore"):
        nxt = np.where(step != 0, (lo + (idx + (step > 0)) * vs - o) * inv, np.inf)
        delta = np.where(step != 0, vs * np.abs(inv), 1e30)  # finite: 0 * delta must stay 0
    # State as rows, so that dropping finished rays is one fancy index per dtype.
    fstate = np.concatenate([nxt.T, delta.T, t_out[None]], 0)  # n0 n1 n2 d0 d1 d2 t_out
    istate = np.concatenate([(idx @ strides)[None], (step * strides).T, rays[None]], 0)  # flat f0 f1 f2 ray
    while istate.shape[1]:
        flat = istate[0]
        visited[flat] = True
        hit = occ[flat]
        if hit.any():
            first[istate[4, hit]] = flat[hit]
        n0, n1, n2 = fstate[0], fstate[1], fstate[2]
        m0 = (n0 <= n1) & (n0 <= n2)
        m1 = ~m0 & (n1 <= n2)
        m2 = ~(m0 | m1)
        t_next = np.where(m0, n0, np.where(m1, n1, n2))
        flat += np.where(m0, istate[1], np.where(m1, istate[2], istate[3]))
        n0 += m0 * fstate[3]
        n1 += m1 * fstate[4]
        n2 += m2 * fstate[5]
        done = hit | (t_next >= fstate[6])
        if done.any():
            left = istate.shape[1] - int(np.count_nonzero(done | (flat == total)))
            if left == 0:
                break
            if left < 0.75 * istate.shape[1]:  # compacting copies every row: do it rarely
                keep = ~done & (flat != total)
                fstate, istate = fstate[:, keep], istate[:, keep]
            else:
                istate[0, done] = total
                istate[1:4, done] = 0
                fstate[6, done] = np.inf
    return visited[:total].reshape(tuple(dims)), first


@lru_cache(maxsize=2)  # up to ~70 MB each for a wide 8-camera rig; a random rig per scene reuses one
def mask_camera_rays(angle_step: float = 0.006, rig: Rig = NUSCENES) -> tuple[np.ndarray, np.ndarray]:
    """Rays of the full-resolution rig, about `angle_step` rad apart (so that a 0.4 m voxel
    at 60 m still meets several), as (origins (R,3), dirs (R,3)).

    The step is an angle, not a pixel count: a low-resolution camera gets rays between its
    pixels, so that what counts as seen does not depend on how many pixels see it."""
    origins, dirs = [], []
    k_all, t_all = rig.intrinsics, rig.cam2ego
    for i, size in enumerate(rig.image_sizes):
        stride = k_all[i, 0, 0] * angle_step
        dd, oo, _ = camera_rays(k_all[i : i + 1], t_all[i : i + 1], size, stride)
        dd = dd[0].reshape(3, -1).T
        dirs.append(dd)
        origins.append(np.broadcast_to(oo[0], dd.shape))
    return np.concatenate(origins), np.concatenate(dirs).astype(np.float64)


LIDAR_TRANSLATION = np.array([0.94, 0.0, 1.84])
LIDAR_ROTATION = np.array(
    [math.cos(-math.pi / 4), 0.0, 0.0, math.sin(-math.pi / 4)]
)  # wxyz, x right, y forward, as nuScenes
LIDAR_BEAMS = 32
LIDAR_ELEVATION = (-30.67, 10.67)
LIDAR_RANGE = 70.0


@lru_cache(maxsize=4)
def lidar_rays(azimuth_steps: int = 1084) -> tuple[np.ndarray, np.ndarray]:
    """A 32-beam roof lidar (nuScenes HDL-32E geometry), as (origins (R,3), dirs (R,3))."""
    el = np.deg2rad(np.linspace(*LIDAR_ELEVATION, LIDAR_BEAMS))
    az = np.arange(azimuth_steps) * (2 * math.pi / azimuth_steps)
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    return np.broadcast_to(LIDAR_TRANSLATION, d.shape), d
