"""A synthetic scene with the ego moving at a chosen speed, and its motion as messages."""

from __future__ import annotations

import dataclasses

import numpy as np

from osp_model.data.scene import make_scene
from osp_model.data.world import scene_seed


def moving_ego_scene(speed: float = 15.0, frame: int = 12):
    """A scene whose ego passes its usual place at `frame` at `speed`, every object parked
    where it is then: only the ego moves."""
    scene = make_scene(scene_seed(0, "train", 3), num_frames=frame + 1)
    x0, d, v = scene.ego_track
    t = scene.time(frame)
    return dataclasses.replace(
        scene,
        ego_track=(x0 + (v - speed) * t, d, speed),
        obj_moving=np.zeros_like(scene.obj_moving),
        obj_pose=scene.object_poses(frame),
    )
