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
    panels: Sequence[tuple[str, Image.Image]], classes: Sequence[int] | None = None, title: str = ""
) -> Image.Image:
    """Titled panels in a row plus a legend of the classes shown."""
    font = ImageFont.load_default()
    head = 22 if title else 0
    leg = legend(classes if classes is not None else [c for c in range(FREE)])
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
    """The camera images (2 rows of 3) with labelled points projected and coloured by class.

    intrinsics (N, 3, 3) must be those of `images` at their own size. Far points are drawn
    first so that near ones stay on top.
    """
    rng = np.random.default_rng(seed)
    if len(xyz) > max_points:
        sel = rng.choice(len(xyz), max_points, replace=False)
        xyz, labels = xyz[sel], labels[sel]
    h, w = images[0].shape[:2]
    proj = project_points(
        np.asarray(xyz, np.float64), np.asarray(intrinsics, np.float64), np.asarray(cam2ego, np.float64), (h, w)
    )
    tiles = []
    font = ImageFont.load_default()
    for i, (img, name) in enumerate(zip(images, names, strict=False)):
        tile = Image.fromarray(np.ascontiguousarray(img))
        d = ImageDraw.Draw(tile)
        hit = np.flatnonzero(proj.hit[i])
        order = hit[np.argsort(-proj.depth[i, hit])]
        r = max(1, w // 320)
        for j in order:
            u, v = proj.uv[i, j]
            d.ellipse([u - r, v - r, u + r, v + r], fill=tuple(int(c) for c in PALETTE[labels[j]]))
        d.text((4, 2), name, fill=(255, 255, 255), font=font)
        tiles.append(tile)
    # nuScenes viewing order: front-left, front, front-right / back-left, back, back-right.
    order = [
        names.index(n) if n in names else i
        for i, n in enumerate(
            ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
        )
    ][: len(tiles)]
    grid = Image.new("RGB", (3 * w, ((len(tiles) + 2) // 3) * h), BACKGROUND)
    for k, i in enumerate(order):
        grid.paste(tiles[i], ((k % 3) * w, (k // 3) * h))
    return grid
