"""`osp bench --tables motion`: mIoU with and without ego-motion compensation, in one run.

Held-out keyframes of the synthetic world (the shipped model's val recipe: seed 1, scale
SHIPPED_SCALE, 120-frame scenes), each camera rendered at its own exposure with the ego moving, go
through the node's OccupancyPipeline twice: once with every camera moved to the anchor stamp
by the ego's motion (osp_ros/ego_motion.py, from /tf samples of the world's ego pose at 50 Hz,
as the fixture bag carries them), once at the calibrated extrinsics (no compensation). Both
predict the camera-visible Occ3D voxels (0.4 m grid) of the same frames and are scored with
the same Occ3D metric, so the difference is the compensation's alone. Rows: the scenes' own
ego speeds, and the same frames with the ego at 15 m/s (the ego placed where it is at the
keyframe instant, only faster, as in tests/test_world.py).

A separate module so that the benchmark tables of osp_model/bench.py and osp_ros/tools/bench.py
stay untouched but for the registration.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from osp_model.bench import BenchContext, Table
from osp_model.shipped import SHIPPED_SCALE

__all__ = ["table_ego_motion"]

SCENE_FRAMES = 120  # the held-out scenes of the shipped model's recipe (docs/shipped_model.md)
FAST = 15.0  # m/s


def _frames(quick: bool) -> list[tuple[int, int]]:
    """(val scene index, keyframe) pairs of scenes whose ego moves, spread over the scenes."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import scene_seed

    want, per_scene = (2, 1) if quick else (12, 2)
    out: list[tuple[int, int]] = []
    index = 0
    while len(out) < want and index < 50:
        scene = make_scene(scene_seed(1, "val", index), SCENE_FRAMES)
        if scene.ego_track[2] > 0:
            out += [(index, f) for f in (36, 84)[:per_scene]]
        index += 1
    return out[:want]


def _at_speed(scene: Any, frame: int, speed: float | None) -> Any:
    """The scene with the ego at `speed` (None: its own), at the same place at `frame`."""
    if speed is None:
        return scene
    x0, d, v = scene.ego_track
    t = scene.time(frame)
    return dataclasses.replace(scene, ego_track=(x0 + (v - speed) * t, d, speed))


def _motion(scene: Any, index: int, anchor_ns: int) -> Any:
    """An EgoMotion fed /tf samples of the scene's ego around the anchor stamp."""
    from msg_fixtures.make_fixtures import ego_samples, motion_messages

    from ..ego_motion import EgoMotion, TfMotion
    from ..transforms import TransformBuffer

    em = EgoMotion("tf", TfMotion(TransformBuffer(cache_s=None), "odom", "base_link"))
    for _, topic, msg in motion_messages(scene, index, ego_samples(scene, index, anchor_ns, anchor_ns + 10**8)):
        if topic == "/tf":
            em.add_tf(msg)
    return em


def _score(model: Any, frame: Any, scene: Any, index: int, stride: int) -> dict[str, Any]:
    """Both runs of one frame: {variant: (pred grid, shift m)} plus the scored voxels."""
    from osp_model.data.world import camera_time_offsets
    from osp_model.pois import grid_centers
    from osp_model.rig import CAMERA_NAMES

    from ..bag_io import voxel_labels
    from ..calibration import YamlExtrinsics
    from ..conversions import rgb_to_compressed_msg
    from ..params import default_calibration_file
    from ..pipeline import OccupancyPipeline
    from ..sync import Frame, FrameSet

    gt = frame.gt
    idx = np.flatnonzero(gt.mask_camera.reshape(-1))[::stride]
    points = grid_centers(model.cfg.scene_range, 0.4)[idx]
    offsets = camera_time_offsets()
    anchor = frame.timestamp * 1000
    stamps = {c: (frame.timestamp + offsets[c]) * 1000 for c in CAMERA_NAMES}
    fs = FrameSet(
        anchor,
        {
            c: Frame(c, stamps[c], rgb_to_compressed_msg(frame.images[i], "jpeg", 95))
            for i, c in enumerate(CAMERA_NAMES)
        },
    )
    out: dict[str, Any] = {"idx": idx}
    ext = YamlExtrinsics(default_calibration_file())
    for name, motion in (("with", _motion(scene, index, anchor)), ("without", None)):
        pipe = OccupancyPipeline(model, ext, CAMERA_NAMES, pois=points, publish_free=True, motion=motion)
        for i, c in enumerate(CAMERA_NAMES):
            pipe.set_intrinsics(c, frame.intrinsics[i], frame.images.shape[1:3])
        res = pipe.process(fs)
        shift = max(float(np.linalg.norm(res.extrinsics[c][:3, 3] - ext.get(c)[:3, 3])) for c in CAMERA_NAMES)
        out[name] = (voxel_labels(res.xyz, res.label).reshape(-1), shift, res.ego_motion)
    return out


def table_ego_motion(ctx: BenchContext) -> Table:
    """mIoU of held-out frames of a moving ego, compensated and not, in the same run."""
    import torch

    from osp_model.checkpoint import load_model
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame, scene_seed
    from osp_model.metrics import OccupancyMetric
    from osp_model.shipped import default_checkpoint

    model, _ = load_model(ctx.checkpoint or default_checkpoint(), map_location=ctx.device)
    model.eval().to(ctx.device)
    torch.manual_seed(0)
    picks = _frames(ctx.quick)
    stride = 4 if ctx.quick else 1
    t = Table(
        f"10. Ego-motion compensation ({model.cfg.name} checkpoint, {len(picks)} held-out keyframes, camera-visible "
        "Occ3D voxels)",
        ["ego speed", "mIoU without", "mIoU with", "change", "geometric IoU without / with", "largest camera shift"],
    )
    for label, speed in (("the scenes' own", None), (f"{FAST:g} m/s", FAST)):
        metrics = {k: OccupancyMetric() for k in ("with", "without")}
        shifts, speeds = [], []
        for index, f in picks:
            scene = _at_speed(make_scene(scene_seed(1, "val", index), SCENE_FRAMES), f, speed)
            speeds.append(scene.ego_track[2])
            frame = render_frame(scene, f, SHIPPED_SCALE, with_gt=True, scene_index=index)
            got = _score(model, frame, scene, index, stride)
            sem = frame.gt.semantics.reshape(-1)[got["idx"]]
            for k in metrics:
                metrics[k].update(got[k][0][got["idx"]], sem)
            assert got["with"][2] == "tf odom -> base_link" and got["without"][2] == "none"
            shifts.append(got["with"][1])
        s = {k: m.summary() for k, m in metrics.items()}
        t.rows.append(
            [
                f"{label} ({np.mean(speeds):.1f} m/s mean)",
                f"{s['without']['mIoU']:.2f}",
                f"{s['with']['mIoU']:.2f}",
                f"{s['with']['mIoU'] - s['without']['mIoU']:+.2f}",
                f"{s['without']['geometric_IoU']:.2f} / {s['with']['geometric_IoU']:.2f}",
                f"{max(shifts):.2f} m",
            ]
        )
    sub = f", every {stride}th camera-visible voxel (--quick)" if stride > 1 else ""
    t.notes.append(
        f"data: keyframes {', '.join(f'{i}:{f}' for i, f in picks)} (val scene index:frame, seed 1, "
        f"scale {SHIPPED_SCALE:g}, scenes whose ego moves), each camera rendered at its exposure; "
        f"{s['with']['voxels']:,} scored voxels{sub}"
    )
    t.notes.append(
        "with = osp_ros.pipeline moving each camera to the anchor (CAM_FRONT) stamp by the ego's motion from /tf "
        "samples at 50 Hz; without = the calibrated extrinsics (ego_motion.source none); largest camera shift = "
        "the biggest correction of a camera position (CAM_FRONT_LEFT, 42 ms after the anchor)"
    )
    t.notes.append(
        f"the checkpoint was trained with extrinsics={model.cfg.extrinsics!r}; a model trained with 'sensor2lidar' "
        "(the official recipe) has only ever seen compensated geometry"
    )
    return t
