"""Camera embeddings from each camera's geometry, for a model that runs on any rig.

The official model adds a learned vector per camera *slot* to that camera's image features,
which ties it to its training rig's count and order. `CameraGeometryEmbed` (config
`camera_geometry`) gives each camera instead an embedding of what it is: where it is
mounted and where it looks (its position and axes in the ego frame) and how wide it sees
(focal lengths over image size). Two rigs that share a camera give it the same vector
whatever its name or place in the list, so the model is equivariant to the camera order
and takes any count.
"""

from __future__ import annotations

import torch
from torch import nn

from .geometry import Cameras

__all__ = ["GEOMETRY_FEATURES", "CameraGeometryEmbed", "camera_geometry_features"]

GEOMETRY_FEATURES = 14  # position (3), the camera's x, y, z axes in ego (9), fx / W and fy / H (2)
MOUNT_SCALE_M = 5.0  # positions over this: cameras sit within a few metres of the ego origin


def camera_geometry_features(cameras: Cameras) -> torch.Tensor:
    """(B*N, GEOMETRY_FEATURES) float32, batch-major as the image features are stacked."""
    k = cameras.intrinsics.reshape(-1, 3, 3).float()
    t = cameras.cam2ego.reshape(-1, 4, 4).float()
    h, w = cameras.image_size
    axes = t[:, :3, :3].transpose(1, 2).reshape(-1, 9)  # rows: the camera's x, y, z axes in ego
    fov = torch.stack([k[:, 0, 0] / w, k[:, 1, 1] / h], -1)
    return torch.cat([t[:, :3, 3] / MOUNT_SCALE_M, axes, fov], -1)


class CameraGeometryEmbed(nn.Module):
    """A 2-layer MLP from `camera_geometry_features` to one vector per camera (embed_dim)."""

    def __init__(self, embed_dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(GEOMETRY_FEATURES, embed_dim), nn.ReLU(inplace=True),
                                 nn.Linear(embed_dim, embed_dim))  # fmt: skip

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(M, GEOMETRY_FEATURES) -> (M, embed_dim)."""
        return self.mlp(features)
