"""Pictures: bird's-eye semantic maps with a legend, and predicted points over the cameras.

Pure numpy + Pillow, used by `osp render` and the demo.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .classes import CLASS_NAMES, FREE, PALETTE
from .geometry import project_points

BACKGROUND = (24, 24, 28)


def bev_labels(semantics: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, Z) labels -> (X, Y) label of the highest non-free voxel per column (FREE if none)."""
    sem = np.asarray(semantics)
    occ = sem != FREE
    if mask is not None:
        occ &= np.asarray(mask, dtype=bool)
    z = sem.shape[2]
    top = z - 1 - np.argmax(occ[..., ::-1], axis=2)  # highest occupied index
    any_occ = occ.any(axis=2)
    lab = np.take_along_axis(sem, top[..., None], axis=2)[..., 0]
    return np.where(any_occ, lab, FREE)


def points_to_grid(
    xyz: np.ndarray, labels: np.ndarray, scene_range: Sequence[float], voxel: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """Scatter labelled points into an (X, Y, Z) label grid (FREE elsewhere)."""
    grid = np.full(shape, FREE, np.uint8)
    idx = np.floor((np.asarray(xyz) - np.asarray(scene_range[:3])) / voxel).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.asarray(shape)), axis=1)
    grid[tuple(idx[ok].T)] = np.asarray(labels)[ok]
    return grid


def bev_image(labels2d: np.ndarray, scale: int = 3) -> Image.Image:
    """(X, Y) labels -> RGB picture with the ego's forward (+x) up and left (+y) left."""
    rgb = PALETTE[labels2d].copy()
    rgb[labels2d == FREE] = BACKGROUND
    rgb = rgb[::-1, ::-1]  # row 0 = far ahead, column 0 = far left
    img = Image.fromarray(rgb).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)
    d = ImageDraw.Draw(img)
    cx, cy = img.width / 2, img.height / 2
    d.polygon(
        [(cx, cy - 3 * scale), (cx - 2 * scale, cy + 2 * scale), (cx + 2 * scale, cy + 2 * scale)], fill=(255, 255, 255)
    )
    return img


def legend(classes: Sequence[int], width: int = 190, row: int = 16) -> Image.Image:
    font = ImageFont.load_default()
    img = Image.new("RGB", (width, row * len(classes) + 8), BACKGROUND)
    d = ImageDraw.Draw(img)
    for i, c in enumerate(classes):
        y = 4 + i * row
        d.rectangle([6, y + 2, 18, y + row - 4], fill=tuple(int(v) for v in PALETTE[c]))
        d.text((24, y + 1), CLASS_NAMES[c], fill=(230, 230, 230), font=font)
    return img


def side_by_side(
    panels: Sequence[tuple[str, Image.Image]],
    classes: Sequence[int] | None = None,
    title: str = "",
    key: Image.Image | None = None,
) -> Image.Image:
    """Titled panels in a row plus a legend of the classes shown (or `key`, another legend)."""
    font = ImageFont.load_default()
    head = 22 if title else 0
    leg = key if key is not None else legend(classes if classes is not None else [c for c in range(FREE)])
    w = sum(p.width for _, p in panels) + 10 * (len(panels) + 1) + leg.width
    h = max(max(p.height for _, p in panels) + 20, leg.height) + head + 10
    out = Image.new("RGB", (w, h), BACKGROUND)
    d = ImageDraw.Draw(out)
    if title:
        d.text((10, 6), title, fill=(240, 240, 240), font=font)
    x = 10
    for name, p in panels:
        d.text((x, head + 2), name, fill=(240, 240, 240), font=font)
        out.paste(p, (x, head + 18))
        x += p.width + 10
    out.paste(leg, (x, head + 18))
    return out


NUSCENES_VIEW = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def overlay_points(
    images: Sequence[np.ndarray],
    names: Sequence[str],
    xyz: np.ndarray,
    labels: np.ndarray,
    intrinsics: np.ndarray,
    cam2ego: np.ndarray,
    max_points: int = 20000,
    seed: int = 0,
) -> Image.Image:
    """The camera images (rows of 3) with labelled points projected and coloured by class.

    intrinsics (N, 3, 3) must be those of `images`, each at its own size (a rig may mix sizes:
    each tile is its image, in a cell of the largest). nuScenes' six are laid out as its
    viewer does (front-left, front, front-right / back-left, back, back-right), any other rig
    in the order given. Far points are drawn first so that near ones stay on top.
    """
    rng = np.random.default_rng(seed)
    if len(xyz) > max_points:
        sel = rng.choice(len(xyz), max_points, replace=False)
        xyz, labels = xyz[sel], labels[sel]
    pts = np.asarray(xyz, np.float64)
    tiles = []
    font = ImageFont.load_default()
    for i, (img, name) in enumerate(zip(images, names, strict=True)):
        h, w = img.shape[:2]
        proj = project_points(pts, np.asarray(intrinsics[i : i + 1], np.float64),
                              np.asarray(cam2ego[i : i + 1], np.float64), (h, w))  # fmt: skip
        tile = Image.fromarray(np.ascontiguousarray(img))
        d = ImageDraw.Draw(tile)
        hit = np.flatnonzero(proj.hit[0])
        order = hit[np.argsort(-proj.depth[0, hit])]
        r = max(1, w // 320)
        for j in order:
            u, v = proj.uv[0, j]
            d.ellipse([u - r, v - r, u + r, v + r], fill=tuple(int(c) for c in PALETTE[labels[j]]))
        d.text((4, 2), name, fill=(255, 255, 255), font=font)
        tiles.append(tile)
    names = list(names)
    order = [names.index(n) for n in NUSCENES_VIEW] if sorted(names) == sorted(NUSCENES_VIEW) else range(len(tiles))
    ch, cw = max(t.height for t in tiles), max(t.width for t in tiles)
    grid = Image.new("RGB", (min(3, len(tiles)) * cw, ((len(tiles) + 2) // 3) * ch), BACKGROUND)
    for k, i in enumerate(order):
        grid.paste(tiles[i], ((k % 3) * cw, (k // 3) * ch))
    return grid


def point_spacing(xyz: np.ndarray, default: float) -> float:
    """The spacing of a grid of points, read off their x coordinates (`default` for one column)."""
    ux = np.unique(np.round(np.asarray(xyz)[:, 0], 3))
    return float(np.median(np.diff(ux))) if len(ux) > 1 else float(default)


def points_to_voxels(
    xyz: np.ndarray, labels: np.ndarray, scene_range: Sequence[float], voxel: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """(X, Y, Z) label grid of points that stand for voxels of their own spacing: 0.8 m PoIs
    fill 2x2x2 cells of 0.4 m (the spacing is read off the points' x coordinates), so that a
    coarse prediction can be masked and scored voxel by voxel like the ground truth."""
    xyz = np.asarray(xyz, np.float64)
    grid = np.full(shape, FREE, np.uint8)
    if len(xyz) == 0:
        return grid
    k = max(1, int(round(point_spacing(xyz, voxel) / voxel)))
    order = np.argsort(xyz[:, 2])
    base = np.floor((xyz[order] - np.asarray(scene_range[:3])) / voxel + 1e-3).astype(np.int64) - (k - 1) // 2
    lab = np.asarray(labels)[order]
    for d in np.ndindex(k, k, k):
        idx = base + np.asarray(d)
        ok = np.all((idx >= 0) & (idx < np.asarray(shape)), axis=1)
        grid[tuple(idx[ok].T)] = lab[ok]
    return grid


# Error map colours: right class, wrong class, missed (occupied, predicted free), false occupied.
ERROR_COLOURS = {"right class": (60, 200, 90), "wrong class": (250, 190, 40), "missed": (230, 50, 50)}
ERROR_COLOURS["false occupied"] = (80, 140, 255)


def error_map(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """Per bird's-eye column inside the camera mask, how the prediction's top label compares
    with the ground truth's: 0 nothing to show (both free or outside the mask), 1 right class,
    2 wrong class, 3 missed, 4 false occupied. Returns ((X, Y) codes, counts by name)."""
    p, g = bev_labels(pred, mask), bev_labels(gt, mask)
    seen = np.asarray(mask, bool).any(axis=2)
    code = np.zeros(p.shape, np.uint8)
    code[seen & (g != FREE) & (p == g)] = 1
    code[seen & (g != FREE) & (p != FREE) & (p != g)] = 2
    code[seen & (g != FREE) & (p == FREE)] = 3
    code[seen & (g == FREE) & (p != FREE)] = 4
    return code, {name: int((code == i + 1).sum()) for i, name in enumerate(ERROR_COLOURS)}


def error_image(code: np.ndarray, mask: np.ndarray | None = None, scale: int = 3) -> Image.Image:
    """The error map's codes as a picture (the ego's forward up); columns the cameras see but
    where both are free are dark grey, unseen ones the background."""
    rgb = np.empty(code.shape + (3,), np.uint8)
    rgb[:] = BACKGROUND
    if mask is not None:
        rgb[np.asarray(mask, bool).any(axis=2)] = (48, 48, 54)
    for i, colour in enumerate(ERROR_COLOURS.values()):
        rgb[code == i + 1] = colour
    rgb = rgb[::-1, ::-1]
    return Image.fromarray(rgb).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)


def error_legend(counts: dict[str, int], width: int = 190, row: int = 16) -> Image.Image:
    font = ImageFont.load_default()
    img = Image.new("RGB", (width, row * len(ERROR_COLOURS) + 8), BACKGROUND)
    d = ImageDraw.Draw(img)
    for i, (name, colour) in enumerate(ERROR_COLOURS.items()):
        y = 4 + i * row
        d.rectangle([6, y + 2, 18, y + row - 4], fill=colour)
        d.text((24, y + 1), f"{name}: {counts.get(name, 0)}", fill=(230, 230, 230), font=font)
    return img


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World -> camera rotation (rows: right, down, forward) of a camera at `eye` facing `target`."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(fwd, right), fwd])


_CUBE_FACES = (  # (outward normal, the 4 corner signs in order)
    ((0, 0, 1), ((-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1))),
    ((0, 0, -1), ((-1, -1, -1), (-1, 1, -1), (1, 1, -1), (1, -1, -1))),
    ((1, 0, 0), ((1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1))),
    ((-1, 0, 0), ((-1, -1, -1), (-1, -1, 1), (-1, 1, 1), (-1, 1, -1))),
    ((0, 1, 0), ((-1, 1, -1), (-1, 1, 1), (1, 1, 1), (1, 1, -1))),
    ((0, -1, 0), ((-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1))),
)
_FACE_SHADE = (1.0, 0.45, 0.8, 0.6, 0.7, 0.7)


def voxel_view(
    xyz: np.ndarray,
    labels: np.ndarray,
    voxel: float | np.ndarray,
    size: tuple[int, int] = (960, 540),
    eye: Sequence[float] = (-22.0, 0.0, 16.0),
    target: Sequence[float] = (14.0, 0.0, 0.0),
    corridor: np.ndarray | None = None,
) -> Image.Image:
    """The occupied points as shaded cubes in class colours, seen from behind and above the ego
    (the paper's figures), far cubes drawn first; `corridor` (K, 2, 3), each row a left and a
    right ground point along a path, is drawn as a band outline over them."""
    w, h = size
    xyz = np.asarray(xyz, np.float64)
    labels = np.asarray(labels)
    half = np.broadcast_to(np.asarray(voxel, np.float64), (len(xyz),)) / 2
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    rot, f = _look_at(eye, target), 0.9 * w

    def project(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = (p - eye) @ rot.T
        z = np.maximum(c[..., 2], 1e-3)
        return np.stack([w / 2 + f * c[..., 0] / z, h / 2 + f * c[..., 1] / z], -1), c[..., 2]

    img = Image.new("RGB", size, BACKGROUND)
    d = ImageDraw.Draw(img)
    keep = (labels != FREE) & (labels != 255)
    _, depth = project(xyz)
    keep &= depth > 1.0
    xyz, labels, half, depth = xyz[keep], labels[keep], half[keep], depth[keep]
    faces = []
    for fi, (normal, corners) in enumerate(_CUBE_FACES):
        facing = ((eye - xyz) @ np.asarray(normal, np.float64)) > 0
        idx = np.flatnonzero(facing)
        pts = xyz[idx, None, :] + np.asarray(corners, np.float64)[None] * half[idx, None, None]
        uv, _ = project(pts)
        faces += [(depth[i], fi, uv[k], labels[i]) for k, i in enumerate(idx)]
    faces.sort(key=lambda t: -t[0])  # painter's order: far first
    for _, fi, uv, lab in faces:
        colour = tuple(int(c * _FACE_SHADE[fi]) for c in PALETTE[lab])
        d.polygon([tuple(q) for q in uv], fill=colour, outline=tuple(int(c * 0.5) for c in colour))
    if corridor is not None and len(corridor) > 1:
        uv, z = project(np.asarray(corridor, np.float64))
        ok = (z > 1.0).all(axis=1)
        for side in (0, 1):
            d.line([tuple(q) for q in uv[ok, side]], fill=(255, 255, 255), width=2)
        d.line([tuple(q) for q in uv[ok].mean(axis=1)], fill=(255, 255, 255), width=1)
    # The ego: a white box of nuScenes' car size at the origin.
    ego, _ = project(np.array([[x, y, 0.0] for x, y in ((-1.0, -0.95), (3.6, -0.95), (3.6, 0.95), (-1.0, 0.95))]))
    d.polygon([tuple(q) for q in ego], outline=(255, 255, 255))
    return img
