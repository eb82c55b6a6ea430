"""The 18 Occ3D-nuScenes occupancy classes, their palette and frequencies."""

from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "others",  # 0
    "barrier",  # 1
    "bicycle",  # 2
    "bus",  # 3
    "car",  # 4
    "construction_vehicle",  # 5
    "motorcycle",  # 6
    "pedestrian",  # 7
    "traffic_cone",  # 8
    "trailer",  # 9
    "truck",  # 10
    "driveable_surface",  # 11
    "other_flat",  # 12
    "sidewalk",  # 13
    "terrain",  # 14
    "manmade",  # 15
    "vegetation",  # 16
    "free",  # 17
)
NUM_CLASSES = len(CLASS_NAMES)
FREE = 17
IGNORE_INDEX = 255
CLASS_INDEX = {name: i for i, name in enumerate(CLASS_NAMES)}

# The Occ3D / nuScenes-lidarseg colours (RGB), as used by the public visualisers.
PALETTE = np.array(
    [
        (0, 0, 0),  # others
        (112, 128, 144),  # barrier
        (220, 20, 60),  # bicycle
        (255, 127, 80),  # bus
        (255, 158, 0),  # car
        (233, 150, 70),  # construction_vehicle
        (255, 61, 99),  # motorcycle
        (0, 0, 230),  # pedestrian
        (47, 79, 79),  # traffic_cone
        (255, 140, 0),  # trailer
        (255, 99, 71),  # truck
        (0, 207, 191),  # driveable_surface
        (175, 0, 75),  # other_flat
        (75, 0, 75),  # sidewalk
        (112, 180, 60),  # terrain
        (222, 184, 135),  # manmade
        (0, 175, 0),  # vegetation
        (255, 255, 255),  # free
    ],
    dtype=np.uint8,
)

# Voxel counts per class over the Occ3D-nuScenes training split, as published with the
# official OSP code; they set the class weights 1 / log(freq + 0.001) of the CE loss.
NUSCENES_CLASS_FREQUENCIES = np.array(
    [
        944004,
        1897170,
        152386,
        2391677,
        16957802,
        724139,
        189027,
        2074468,
        413451,
        2384460,
        5916653,
        175883646,
        4275424,
        51393615,
        61411620,
        105975596,
        116424404,
        1892500630,
    ],
    dtype=np.float64,
)
