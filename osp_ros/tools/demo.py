"""`osp demo` (`make demo`): the main job on the embedded default.

Replays the committed fixture drive (`msg_fixtures/drive_small`) through the node's own
sync and inference code with the shipped checkpoint and the node's default parameters,
scores the clouds against the bag's ground truth, and writes
`out/demo.mcap` (the clouds, the camera streams and the ground truth: one MCAP file both
rosbags and mcap-ros2-support open), `out/demo_bev.png`, `out/demo_errors.png`,
`out/demo_3d.png` (with a corridor 40 m straight ahead) and `out/demo_cameras.png`.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from osp_model.rig import CAMERA_NAMES

DEMO_PATH = np.array([[0.0, 0.0], [40.0, 0.0]])  # base_link: 40 m straight ahead


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out", help="output folder")
    p.add_argument("--bag", help="input bag (default: the committed fixture drive)")
    p.add_argument("--checkpoint", help="checkpoint (default: the shipped model)")
    p.add_argument("--params", help="node params file (default: the installed config/osp.params.yaml)")


def run(args: argparse.Namespace) -> int:
    from msg_fixtures import DRIVE_SMALL

    from ..bag_io import GT_MASK_TOPIC, GT_TOPIC
    from ..topics import nuscenes_image_topic, nuscenes_info_topic
    from . import render, replay

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = Path(args.bag) if args.bag else DRIVE_SMALL
    folder = out / "demo_bag"
    if folder.exists():
        shutil.rmtree(folder)
    copy = (
        [nuscenes_image_topic(c) for c in CAMERA_NAMES]
        + [nuscenes_info_topic(c) for c in CAMERA_NAMES]
        + [GT_TOPIC, GT_MASK_TOPIC, "/tf_static"]
    )
    options = replay.ReplayOptions(
        in_bag=str(bag),
        out_bag=str(folder),
        params=args.params,
        checkpoint=args.checkpoint,
        copy=tuple(copy),
        eval=True,
        compress=True,
        progress=sys.stderr.isatty(),
    )
    print(f"osp demo: replaying {bag} through the node's pipeline", flush=True)
    t0 = time.perf_counter()
    rc, _ = replay.replay(options)
    if rc != 0:
        return rc
    wall = time.perf_counter() - t0
    mcap = out / "demo.mcap"
    inner = sorted(folder.glob("*.mcap"))
    shutil.copyfile(inner[0], mcap)
    # The 3D view draws a corridor straight ahead, as a planner's path would be drawn.
    res = render.render_bag(folder, out, prefix="demo", calibration=None, corridor=(DEMO_PATH, 1.2))
    print(f"osp demo: {wall:.1f} s in all; wrote {mcap} (also as the rosbag2 folder {folder}), {render.wrote(res)}")
    return 0
