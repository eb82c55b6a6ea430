"""The Occ3D-nuScenes voxel grid, in one place: its box, voxel size and shape.

Semantics arrays are (X, Y, Z) = GRID_SHAPE over SCENE_RANGE in the ego frame; voxel (i, j, k)
is centred at SCENE_RANGE[:3] + (i + 0.5, j + 0.5, k + 0.5) * VOXEL_SIZE. The class of an
empty voxel is `classes.FREE`.
"""

from __future__ import annotations

SCENE_RANGE: tuple[float, ...] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)  # xmin, ymin, zmin, xmax, ymax, zmax (m)
VOXEL_SIZE = 0.4  # metres, every axis
GRID_SHAPE: tuple[int, int, int] = (200, 200, 16)

__all__ = ["GRID_SHAPE", "SCENE_RANGE", "VOXEL_SIZE"]
