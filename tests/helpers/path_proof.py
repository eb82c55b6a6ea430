"""Issue 29's proof paths on the fixture drive, answered by a real model through the node's
pipeline (`OccupancyPipeline` + `answer_path`), against the fixture world's ground truth.

Used by tests/test_path_proof.py for the shipped model; `python tests/helpers/path_proof.py
CHECKPOINT` prints the same table for a candidate checkpoint before it is shipped."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from osp_model.model import OSP

# The fixture's keyframes (0, 0.5 and 1.0 s of its 12 Hz drive) and the footprint of a
# nuScenes-sized car in base_link (no camera sees inside the body; the world renders none).
KEYFRAMES = (0, 6, 12)
FOOTPRINT = (-1.0, -1.2, 3.9, 1.2)
BESIDE = [(0.0, 2.0), (11.0, 2.0)]


@dataclass(frozen=True)
class ProofAnswer:
    """One keyframe's three answers, each (blocked, arc m, label, confidence), and the truth."""

    keyframe: int
    near_face: float  # the truth: x of the near face of the car ahead in the ego's lane
    through: tuple[bool, float, int, float]  # (blocked, arc, label, confidence)
    beside: tuple[bool, float, int, float]
    around: tuple[bool, float, int, float]


def near_face(frame: int) -> float:
    """x (base_link) of the near face of the car ahead in the ego's lane (voxel centres within
    1.2 m of y = 0, the through path's corridor) in the fixture world's ground truth at `frame`."""
    from msg_fixtures.make_fixtures import DEFAULT_SECONDS, DEFAULT_SEED
    from osp_model.classes import CLASS_INDEX
    from osp_model.data.scene import FRAME_RATE, make_scene
    from osp_model.data.world import render_frame
    from osp_model.grid import SCENE_RANGE, VOXEL_SIZE

    scene = make_scene(DEFAULT_SEED, int(round(DEFAULT_SECONDS * FRAME_RATE)))
    sem = render_frame(scene, frame, 0.1).gt.semantics  # ground truth only: the image scale does not matter
    corner = np.argwhere(sem == CLASS_INDEX["car"]) * VOXEL_SIZE + np.asarray(SCENE_RANGE[:3])
    centre_y = corner[:, 1] + VOXEL_SIZE / 2
    return float(corner[(corner[:, 0] > 0) & (np.abs(centre_y) < 1.2), 0].min())


def around(near: float) -> list[tuple[float, float]]:
    """A path that leaves the lane before the car ahead and passes it on its left."""
    return [(0.0, 0.0), (near - 4.0, 0.0), (near - 1.0, 2.4), (near + 6.0, 2.4)]


def proof_answers(model: OSP) -> list[ProofAnswer]:
    """The three proof paths on each keyframe of the fixture drive, decoded by `model`."""
    from msg_fixtures import DRIVE_SMALL_CALIBRATION
    from osp_model.rig import CAMERA_NAMES
    from osp_ros.calibration import YamlExtrinsics
    from osp_ros.conversions import camera_info_to_intrinsics
    from osp_ros.path_query import PathDefaults, answer_path, path_request, query_path_request
    from osp_ros.pipeline import OccupancyPipeline
    from osp_ros.sync import Frame, FrameSet

    from helpers.bags import fixture_frames

    images, infos = fixture_frames()
    pipe = OccupancyPipeline(
        model, YamlExtrinsics(DRIVE_SMALL_CALIBRATION), CAMERA_NAMES, pois=np.zeros((1, 3), np.float32)
    )
    for c in CAMERA_NAMES:
        pipe.set_intrinsics(c, *camera_info_to_intrinsics(infos[c]))
    d = PathDefaults(footprint=FOOTPRINT)

    def ask(xy, stamp: int, half_width: float = 0.0) -> tuple[bool, float, int, float]:
        req = query_path_request(xy, half_width)
        ans = answer_path(pipe, path_request(req, d), np.eye(4), d, tolerance_ns=0)
        assert ans.frame_stamp_ns == stamp
        b = ans.blocked
        return bool(b.blocked), float(b.arc), int(b.label), float(b.confidence)

    out = []
    for k in KEYFRAMES:
        stamp = images[CAMERA_NAMES[0]][k][0]
        frames = {c: Frame(c, images[c][k][0], images[c][k][1]) for c in CAMERA_NAMES}
        pipe.process(FrameSet(stamp, frames))
        near = near_face(k)
        out.append(
            ProofAnswer(
                k,
                near,
                ask([(0.0, 0.0), (40.0, 0.0)], stamp),
                ask(BESIDE, stamp, half_width=0.6),
                ask(around(near), stamp, half_width=0.6),
            )
        )
    return out


def main(argv: list[str]) -> int:
    from osp_model.checkpoint import load_model
    from osp_model.classes import CLASS_INDEX, CLASS_NAMES

    model, _ = load_model(argv[0])
    model.eval()

    def say(b) -> str:
        return f"{b[1]:.1f} m {CLASS_NAMES[b[2]]} ({b[3]:.2f})" if b[0] else "free"

    passed = 0
    for a in proof_answers(model):
        ok = a.through[0] and a.through[2] == CLASS_INDEX["car"] and abs(a.through[1] - a.near_face) <= 0.4 + 1e-6
        passed += int(ok) + int(not a.beside[0]) + int(not a.around[0])
        print(f"keyframe {a.keyframe}: truth {a.near_face:.1f} | {say(a.through)} | {say(a.beside)} | {say(a.around)}")
    print(f"{passed} of {3 * len(KEYFRAMES)} checks")
    return 0 if passed == 3 * len(KEYFRAMES) else 1


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    raise SystemExit(main(sys.argv[1:]))
