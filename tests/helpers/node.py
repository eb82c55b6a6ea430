"""What the node tests share: the random checkpoint, the in-process reference pipeline the
node's clouds must equal, and query requests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from builtin_interfaces.msg import Time
from std_msgs.msg import Header

from osp_interfaces.srv import QueryPoints
from osp_model.checkpoint import load_model, save_checkpoint
from osp_model.config import get_preset
from osp_model.model import OSP
from osp_model.pois import box_points
from osp_model.rig import CAMERA_NAMES
from osp_ros.calibration import YamlExtrinsics
from osp_ros.conversions import compressed_to_rgb, points_to_cloud
from osp_ros.ego_motion import EgoMotion, OdometryMotion
from osp_ros.params import DEFAULTS
from osp_ros.pipeline import OccupancyPipeline
from osp_ros.sync import Frame, FrameSet

from helpers import frames
from helpers.model import balance_free
from helpers.procs import REPO

BOX = [-10.0, -10.0, -1.0, 10.0, 10.0, 2.2]  # the node's default pois.boxes: 20 x 20 m at 0.8 m
VOXEL = 0.8


def make_checkpoint(path: Path) -> None:
    """A random tiny model, its free logit shifted so that about half the points come out free."""
    torch.manual_seed(0)
    model = OSP(get_preset("tiny")).eval()
    k, t, size = frames.rig()
    imgs = [compressed_to_rgb(frames.jpeg(i, 0, size)) for i in range(6)]
    balance_free(model, imgs, k, t, box_points(BOX, VOXEL))
    save_checkpoint(path, model, model.cfg, {"note": "random weights for tests"})


class Reference:
    """The same checkpoint in this process, fed the same images (and with `motion`, the same
    odometry as the publisher's --odometry) through the same pipeline."""

    def __init__(self, checkpoint: Path, motion: bool = False) -> None:
        # As the node (model.threads 1): the same code with one torch thread on this machine in
        # both processes, so the tests compare the node's clouds with these bit for bit.
        torch.set_num_threads(1)
        model, _ = load_model(checkpoint)
        model.set_backbone_runtime(DEFAULTS["model.backbone_runtime"])  # the node's default backbone
        self.extrinsics = YamlExtrinsics(REPO / "config" / "calibration_nuscenes.yaml")
        self.model = model
        self.motion = motion
        self._pipes: dict[tuple, OccupancyPipeline] = {}

    def pipeline(self, pois: Any) -> OccupancyPipeline:
        """A pipeline predicting `pois`: a box (list of 6) at VOXEL, a PoiSpec, or points (P, 3)."""
        if isinstance(pois, np.ndarray):
            key = ("points", pois.shape, pois.tobytes())
        else:
            key = tuple(pois) if isinstance(pois, list) else pois
        if key not in self._pipes:
            pts = box_points(pois, VOXEL) if isinstance(pois, list) else pois
            pipe = OccupancyPipeline(self.model, self.extrinsics, CAMERA_NAMES, pois=pts, cache_frames=50)
            k, _, size = frames.rig()
            for i, cam in enumerate(CAMERA_NAMES):
                pipe.set_intrinsics(cam, k[i], size)
            self._pipes[key] = pipe
        return self._pipes[key]

    def process(self, stamp_ns: int, box: Any = BOX, cameras=CAMERA_NAMES, motion: bool | None = None):
        """(FrameResult, pipeline) of the rig's frame at an anchor stamp, from `cameras` only,
        compensated with the odometry around it when `motion` (default: the Reference's)."""
        i = frames.frame_index(stamp_ns)
        _, _, size = frames.rig()
        fs = FrameSet(
            stamp_ns, {c: Frame(c, frames.stamp(c, i), frames.jpeg(CAMERA_NAMES.index(c), i, size)) for c in cameras}
        )
        pipe = self.pipeline(box)
        pipe.motion = None
        if self.motion if motion is None else motion:
            # The samples around frame i (sent with frames i-2 .. i): what the node interpolates.
            pipe.motion = EgoMotion("auto", odometry=OdometryMotion("/odom", "base_link"))
            for msg in [m for j in (i - 2, i - 1, i) for m in frames.odometry(j)]:
                pipe.motion.add_odometry(msg)
        return pipe.process(fs), pipe


def query_request(xyz: np.ndarray, stamp_ns: int = 0, frame_id: str = "base_link") -> QueryPoints.Request:
    req = QueryPoints.Request()
    req.header = Header(frame_id=frame_id, stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9))
    req.points = points_to_cloud(xyz.astype(np.float32), Header(frame_id=frame_id))
    return req


def query_points() -> np.ndarray:
    rng = np.random.default_rng(1)
    q = np.concatenate([rng.uniform(-15, 15, (400, 2)), rng.uniform(-1, 3, (400, 1))], axis=1).astype(np.float32)
    q[0] = (0.0, 0.0, 40.0)  # straight up: no camera sees it
    return q
