"""Write the two example rigs the any-rig model is scored on (docs/shipped_model.md).

config/calibration_car8.yaml: eight 70-degree cameras all round a car, 1.7 m high.
config/calibration_car5_pitched.yaml: five 90-degree cameras, 1.5 m high, the front-left
one pitched 20 degrees down. The four-camera robot (config/calibration_robot4.yaml) and the
nuScenes rig are the other two. Run from the repository root: python scripts/make_eval_rigs.py
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from osp_model.rig import CameraCalibration, camera_rotation
from osp_ros.calibration import write_calibration_yaml

REPO = Path(__file__).resolve().parents[1]


def _camera(
    name: str,
    yaw_deg: float,
    hfov_deg: float,
    size: tuple[int, int],
    height: float,
    body: tuple[float, float],
    pitch_deg: float = 0.0,
) -> CameraCalibration:
    """A pinhole camera on a car body's outline (length, width), looking along yaw."""
    h, w = size
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    yaw = math.radians(yaw_deg)
    t = np.array([1.0 + body[0] / 2 * math.cos(yaw), body[1] / 2 * math.sin(yaw), height])
    q = camera_rotation(yaw, math.radians(pitch_deg), 0.0)
    return CameraCalibration(name, k, q, t, (h, w))


def _write(path: Path, header: str, cams: list[CameraCalibration]) -> None:
    write_calibration_yaml(path, {c.name: c for c in cams})
    path.write_text(header + path.read_text())


def main(out: Path = REPO / "config") -> None:
    """Write both files into `out`."""
    names8 = [
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_LEFT",
        "CAM_BACK_LEFT",
        "CAM_BACK",
        "CAM_BACK_RIGHT",
        "CAM_RIGHT",
        "CAM_FRONT_RIGHT",
    ]
    car8 = [_camera(n, 45.0 * i, 70.0, (360, 640), 1.7, (4.4, 1.9)) for i, n in enumerate(names8)]
    _write(
        out / "calibration_car8.yaml",
        "# An eight-camera car, an example rig (scripts/make_eval_rigs.py): 70 degree lenses at\n"
        "# 640x360 every 45 degrees, 1.7 m high, level.\n",
        car8,
    )
    spec5 = [
        ("CAM_FRONT", 0.0, 0.0),
        ("CAM_FRONT_LEFT", 72.0, 20.0),
        ("CAM_BACK_LEFT", 144.0, 0.0),
        ("CAM_BACK_RIGHT", -144.0, 0.0),
        ("CAM_FRONT_RIGHT", -72.0, 0.0),
    ]
    car5 = [_camera(n, yaw, 90.0, (450, 800), 1.5, (4.2, 1.8), pitch) for n, yaw, pitch in spec5]
    _write(
        out / "calibration_car5_pitched.yaml",
        "# A five-camera car, an example rig (scripts/make_eval_rigs.py): 90 degree lenses at\n"
        "# 800x450 every 72 degrees, 1.5 m high; CAM_FRONT_LEFT is pitched 20 degrees down.\n",
        car5,
    )


if __name__ == "__main__":
    main()
