"""The synthetic world: frames, ground truth, and an Occ3D-nuScenes-layout writer (`osp world`).

A scene (`scene.make_scene`) is rendered by the nuScenes six-camera rig at 12 Hz; every 6th
frame is a keyframe (a 2 Hz sample) with Occ3D ground truth in the ego frame of that frame:

- `semantics` (X,Y,Z) uint8 over [-40,-40,-1, 40,40,5.4] at 0.4 m (17 = free), from the
  primitives sampled 2x2x2 per voxel (see `scene.voxelize`);
- `mask_camera`: voxels that rays of the six full-resolution cameras (about 0.006 rad apart)
  pass through before, or stop in, their first occupied voxel;
- `mask_lidar`: the same for a 32-beam roof lidar, 70 m range.
Every ray marks the voxels it crosses until it stops or leaves the grid (rays into the sky
included), so "visible" means "observed, free or occupied".

Each camera sees the world at its own exposure: the cameras fire one after another as in
nuScenes (`camera_time_offsets`, within 50 ms of the frame instant, which is the keyframe's
lidar time), with the ego and the objects moved on to that instant. So the calibrated
sensor2ego is exact only in the camera's own ego frame; the infos' `sensor2lidar_*` place
each camera, at its exposure, in the frame's lidar frame (as nuScenes' infos do), and each
camera entry carries its own `ego2global_*`.

Layout under the output root (as Occ3D-nuScenes):
    samples/<CAM>/<scene>__<CAM>__<timestamp>.jpg       keyframe images
    sweeps/<CAM>/<scene>__<CAM>__<timestamp>.jpg        other frames
    gts/<scene>/<sample_token>/labels.npz               semantics, mask_lidar, mask_camera
    gts/<scene>/<sample_token>/maps.npz                 (--save-maps) per-pixel class, depth
    infos_<split>.json                                  {"metadata": ..., "infos": [...]}
    world_<split>.json                                  the generation parameters
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..classes import CLASS_NAMES, FREE
from ..geometry import matrix_to_quaternion, rigid_transform
from ..rig import CAMERA_NAMES, NUSCENES_RIG
from . import render as _render
from .scene import FRAME_RATE, KEYFRAME_INTERVAL, Scene, VoxelGrid, make_scene, voxelize

VERSION = "osp-world-1.0"
BASE_TIMESTAMP = 1_533_000_000_000_000  # microseconds, an August 2018 day like nuScenes
JPEG_QUALITY = 95


@dataclass
class GroundTruth:
    """Occ3D ground truth of one keyframe (ego frame), arrays (X, Y, Z)."""

    semantics: np.ndarray  # uint8, 17 = free
    mask_camera: np.ndarray  # bool
    mask_lidar: np.ndarray  # bool
    grid: VoxelGrid


@dataclass
class Frame:
    """One 12 Hz frame: six images and what produced them."""

    index: int
    timestamp: int  # microseconds, the frame instant (the keyframe's lidar time)
    is_keyframe: bool
    ego2global: np.ndarray  # (4, 4) at the frame instant
    images: np.ndarray  # (6, H, W, 3) uint8 RGB
    classes: np.ndarray  # (6, H, W) uint8, per-pixel class of the surface seen (17 = sky)
    depth: np.ndarray  # (6, H, W) float32 along the optical axis, inf = sky
    intrinsics: np.ndarray  # (6, 3, 3) at the image size
    cam2ego: np.ndarray  # (6, 4, 4) the calibrated rig (sensor2ego, each in its own ego frame)
    gt: GroundTruth | None
    cam_ego2global: np.ndarray | None = None  # (6, 4, 4) the ego at each camera's exposure
    cam2frame: np.ndarray | None = None  # (6, 4, 4) each camera at its exposure, in the frame's ego frame

    def camera_times_us(self) -> np.ndarray:
        """(6,) microsecond stamps of the exposures."""
        offsets = camera_time_offsets()
        return np.array([self.timestamp + offsets[c] for c in CAMERA_NAMES], np.int64)


def is_keyframe(frame: int) -> bool:
    return frame % KEYFRAME_INTERVAL == 0


def frame_timestamp(scene_index: int, frame: int) -> int:
    """Microsecond timestamp of a frame; scenes are an hour apart."""
    return BASE_TIMESTAMP + scene_index * 3_600_000_000 + int(round(frame * 1e6 / FRAME_RATE))


def camera_time_offsets() -> dict[str, int]:
    """Microsecond offsets of each camera's exposure from the frame time: as in nuScenes,
    the cameras fire as the roof lidar, turning clockwise at 20 Hz, sweeps past them
    (CAM_FRONT at 0, then FRONT_RIGHT, BACK_RIGHT, BACK, BACK_LEFT, FRONT_LEFT)."""

    def yaw(name: str) -> float:
        axis = NUSCENES_RIG[name].cam2ego[:3, 2]
        return math.atan2(axis[1], axis[0])

    front = yaw("CAM_FRONT")
    return {n: int(round(((front - yaw(n)) % (2 * math.pi)) / (2 * math.pi) * 50_000)) for n in CAMERA_NAMES}


def ground_truth(scene: Scene, frame: int, extent: float = 80.0, lidar_azimuths: int = 1084) -> GroundTruth:
    """Occ3D semantics and visibility masks at a frame, in that frame's ego frame."""
    grid = VoxelGrid.occ3d(extent)
    ego2global = scene.ego_pose(frame)
    prims = scene.primitives_at(frame).transformed(np.linalg.inv(ego2global))
    semantics = voxelize(prims, scene.road, ego2global, grid)
    occupied = semantics != FREE
    o, d = _render.mask_camera_rays()
    mask_camera, _ = _render.traverse(o, d, occupied, grid)
    mask_camera |= visible_occupied(occupied, grid)
    o, d = _render.lidar_rays(lidar_azimuths)
    mask_lidar, _ = _render.traverse(o, d, occupied, grid, max_dist=_render.LIDAR_RANGE)
    return GroundTruth(semantics, mask_camera, mask_lidar, grid)


def visible_occupied(
    occupied: np.ndarray, grid: VoxelGrid, inset: tuple[float, float, float] = (0.05, 0.05, 1e-4)
) -> np.ndarray:
    """Occupied voxels some camera sees: nothing occupied lies between it and the voxel.

    Camera rays at a fixed angular step meet the ground only every few metres far away
    (at grazing angles one step moves the hit point by d^2/h * step), leaving stripes of
    unmarked ground; so every occupied voxel in a frustum is also tested with a ray of its
    own from the camera to the voxel's point nearest that camera, moved inside the voxel
    by `inset`: far in x and y and a hair in z, so that a ray grazing the top face of a
    ground layer does not clip the neighbouring voxel before it (down to slopes of 1/500).
    """
    from ..geometry import project_points

    rig = _render.Rig.nuscenes(1.0)
    flat = np.flatnonzero(occupied.reshape(-1))
    ijk = np.stack(np.unravel_index(flat, occupied.shape), -1)
    lo = np.asarray(grid.lo) + ijk * grid.voxel_size
    hit = project_points(lo + grid.voxel_size / 2, rig.intrinsics, rig.cam2ego, rig.image_size).hit
    cam, v = np.nonzero(hit)
    origin = rig.cam2ego[cam, :3, 3]
    ins = np.asarray(inset)
    target = np.clip(origin, lo[v] + ins, lo[v] + grid.voxel_size - ins)
    dirs = target - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    _, first = _render.traverse(origin, dirs, occupied, grid)
    out = np.zeros(occupied.size, bool)
    out[flat[v[first == flat[v]]]] = True
    return out.reshape(occupied.shape)


def render_frame(
    scene: Scene,
    frame: int,
    scale: float = 0.5,
    with_gt: bool | None = None,
    extent: float = 80.0,
    scene_index: int = 0,
    exposure: bool = True,
) -> Frame:
    """Render one frame of a scene by the six cameras at `scale` (0.5: 450x800).

    With `exposure` each camera sees the world at its own firing time (the ego and the
    objects moved on by its offset); without, all at the frame instant. Ground truth (in the
    frame instant's ego frame) is computed for keyframes unless `with_gt` says otherwise.
    """
    if not 0 <= frame < scene.num_frames:
        raise ValueError(f"frame {frame} outside the scene's {scene.num_frames} frames")
    ego2global = scene.ego_pose(frame)
    rig = _render.Rig.nuscenes(scale)
    offsets = camera_time_offsets()
    parts, poses = [], []
    for c, name in enumerate(CAMERA_NAMES):
        at = frame + (offsets[name] * 1e-6 * FRAME_RATE if exposure else 0.0)  # a fractional frame index
        pose = scene.ego_pose(at)
        prims = scene.primitives_at(at).transformed(np.linalg.inv(pose))
        parts.append(_render.render(prims, scene.road, pose, scale, cameras=[c]))
        poses.append(pose)
    images, classes, depth = (np.concatenate([getattr(r, k) for r in parts]) for k in ("images", "classes", "depth"))
    cam_e2g = np.stack(poses)
    cam2frame = np.linalg.inv(ego2global)[None] @ cam_e2g @ rig.cam2ego
    key = is_keyframe(frame)
    gt = ground_truth(scene, frame, extent) if (key if with_gt is None else with_gt) else None
    stamp = frame_timestamp(scene_index, frame)
    return Frame(
        frame, stamp, key, ego2global, images, classes, depth, rig.intrinsics, rig.cam2ego, gt, cam_e2g, cam2frame
    )


# --------------------------------------------------------------------------- writer


def scene_seed(seed: int, split: str, index: int) -> int:
    """The seed of scene `index` of a split: independent of workers and of other scenes."""
    h = hashlib.sha256(f"osp-world/{seed}/{split}/{index}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def _token(*parts: Any) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue()


def _pose_fields(t: np.ndarray) -> tuple[list[float], list[float]]:
    return [float(v) for v in t[:3, 3]], [float(v) for v in matrix_to_quaternion(t[:3, :3])]


@dataclass(frozen=True)
class _Job:
    out: str
    split: str
    seed: int
    index: int
    frames: int
    scale: float
    extent: float
    keyframes_only: bool
    save_maps: bool
    jpeg_quality: int


def _write_cameras(job: _Job, frame: Frame, name: str, rig: _render.Rig) -> dict[str, dict]:
    """Write a frame's six JPEGs; return their `cams` entries of the infos."""
    out = Path(job.out)
    folder = "samples" if frame.is_keyframe else "sweeps"
    ego2lidar = np.linalg.inv(rigid_transform(_render.LIDAR_ROTATION, _render.LIDAR_TRANSLATION))
    cams = {}
    for c, (cam, ts) in enumerate(zip(CAMERA_NAMES, frame.camera_times_us().tolist(), strict=True)):
        rel = f"{folder}/{cam}/{name}__{cam}__{ts}.jpg"
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(_jpeg(frame.images[c], job.jpeg_quality))
        s2e = rig.cam2ego[c]
        s2l = ego2lidar @ frame.cam2frame[c]  # the camera at its exposure, in the frame's lidar frame
        c_t, c_r = _pose_fields(frame.cam_ego2global[c])
        cams[cam] = {
            "data_path": rel,
            "type": cam,
            "sample_data_token": _token(job.seed, job.split, job.index, frame.index, cam),
            "timestamp": ts,
            "cam_intrinsic": rig.intrinsics[c].tolist(),
            "sensor2ego_translation": [float(v) for v in s2e[:3, 3]],
            "sensor2ego_rotation": [float(v) for v in matrix_to_quaternion(s2e[:3, :3])],
            "sensor2lidar_rotation": s2l[:3, :3].tolist(),
            "sensor2lidar_translation": [float(v) for v in s2l[:3, 3]],
            "ego2global_translation": c_t,
            "ego2global_rotation": c_r,
        }
    return cams


def _write_ground_truth(job: _Job, frame: Frame, name: str, token: str) -> str:
    """Write a keyframe's labels.npz (and maps.npz with --save-maps); its path under the root."""
    gt_dir = Path(job.out) / "gts" / name / token
    gt_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        gt_dir / "labels.npz",
        semantics=frame.gt.semantics.astype(np.uint8),
        mask_lidar=frame.gt.mask_lidar.astype(np.uint8),
        mask_camera=frame.gt.mask_camera.astype(np.uint8),
    )
    if job.save_maps:
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0).astype(np.float16)
        np.savez_compressed(gt_dir / "maps.npz", classes=frame.classes, depth=depth)
    return f"gts/{name}/{token}/labels.npz"


def _sweep_info(frame: Frame, cams: dict[str, dict]) -> dict:
    e_t, e_r = _pose_fields(frame.ego2global)
    keep = ("data_path", "sample_data_token", "timestamp")
    return {
        "frame_idx": frame.index,
        "timestamp": frame.timestamp,
        "ego2global_translation": e_t,
        "ego2global_rotation": e_r,
        "cams": {k: {kk: v[kk] for kk in keep} for k, v in cams.items()},
    }


def _write_scene(job: _Job) -> list[dict]:
    """Generate, render and write one scene; return its keyframe infos."""
    scene = make_scene(scene_seed(job.seed, job.split, job.index), job.frames)
    name = f"scene-{job.split}-{job.index:04d}"
    scene_token = _token(job.seed, job.split, job.index, "scene")
    l_t, l_r = _pose_fields(rigid_transform(_render.LIDAR_ROTATION, _render.LIDAR_TRANSLATION))
    keyframes = [f for f in range(job.frames) if is_keyframe(f)]
    tokens = {f: _token(job.seed, job.split, job.index, f, "sample") for f in keyframes}
    rig = _render.Rig.nuscenes(job.scale)
    infos: list[dict] = []
    sweeps: list[dict] = []
    for f in range(job.frames):
        key = is_keyframe(f)
        if job.keyframes_only and not key:
            continue
        frame = render_frame(scene, f, job.scale, with_gt=key, extent=job.extent, scene_index=job.index)
        cams = _write_cameras(job, frame, name, rig)
        if not key:
            sweeps.append(_sweep_info(frame, cams))
            continue
        k = keyframes.index(f)
        e_t, e_r = _pose_fields(frame.ego2global)
        infos.append(
            {
                "token": tokens[f],
                "scene_name": name,
                "scene_token": scene_token,
                "frame_idx": k,
                "frame_index_12hz": f,
                "timestamp": frame.timestamp,
                "prev": tokens[keyframes[k - 1]] if k > 0 else "",
                "next": tokens[keyframes[k + 1]] if k + 1 < len(keyframes) else "",
                "ego2global_translation": e_t,
                "ego2global_rotation": e_r,
                "lidar2ego_translation": l_t,
                "lidar2ego_rotation": l_r,
                "occ_gt_path": _write_ground_truth(job, frame, name, tokens[f]),
                "cams": cams,
                "sweeps": sweeps,
            }
        )
        sweeps = []
    return infos


def _init_worker() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"


def generate_split(
    out_dir: str | os.PathLike,
    split: str = "train",
    num_scenes: int = 2,
    seed: int = 0,
    scale: float = 0.5,
    frames_per_scene: int = 120,
    extent: float = 80.0,
    workers: int = 1,
    keyframes_only: bool = False,
    save_maps: bool = False,
    jpeg_quality: int = JPEG_QUALITY,
    progress: bool = False,
) -> Path:
    """Write a synthetic split in the Occ3D-nuScenes layout; returns the info file's path.

    Scene i is seeded from (seed, split, i), so the output does not depend on `workers`
    (the split name is part of the seed so that train and val never share scenes).
    Workers are spawned processes: a script calling this with workers > 1 needs the usual
    `if __name__ == "__main__":` guard. Frames after a scene's last keyframe are written to
    sweeps/ but belong to no sample's `sweeps` list.
    """
    if num_scenes < 1 or frames_per_scene < 1:
        raise ValueError("need at least one scene of at least one frame")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        _Job(str(out), split, seed, i, frames_per_scene, scale, extent, keyframes_only, save_maps, jpeg_quality)
        for i in range(num_scenes)
    ]
    t0 = time.time()
    if workers <= 1 or num_scenes == 1:
        results = []
        for i, job in enumerate(jobs):
            results.append(_write_scene(job))
            if progress:
                print(f"scene {i + 1}/{num_scenes} done ({time.time() - t0:.1f} s)", file=sys.stderr)
    else:
        # spawn: workers start clean even when the parent has torch's thread pools running.
        with mp.get_context("spawn").Pool(min(workers, num_scenes), initializer=_init_worker) as pool:
            results = []
            for i, r in enumerate(pool.imap(_write_scene, jobs)):
                results.append(r)
                if progress:
                    print(f"scene {i + 1}/{num_scenes} done ({time.time() - t0:.1f} s)", file=sys.stderr)
    infos = [info for r in results for info in r]
    grid = VoxelGrid.occ3d(extent)
    image_size = _render.Rig.nuscenes(scale).image_size
    params = {
        "version": VERSION,
        "generator": "osp_model.data.world",
        "split": split,
        "seed": seed,
        "num_scenes": num_scenes,
        "frames_per_scene": frames_per_scene,
        "frame_rate": FRAME_RATE,
        "keyframe_interval": KEYFRAME_INTERVAL,
        "keyframes_only": keyframes_only,
        "scale": scale,
        "image_size": list(image_size),
        "extent": extent,
        "scene_range": list(grid.scene_range),
        "voxel_size": grid.voxel_size,
        "grid_shape": list(grid.dims),
        "jpeg_quality": jpeg_quality,
        "save_maps": save_maps,
        "lidar": {
            "translation": _render.LIDAR_TRANSLATION.tolist(),
            "beams": _render.LIDAR_BEAMS,
            "elevation_deg": list(_render.LIDAR_ELEVATION),
            "range": _render.LIDAR_RANGE,
        },
        "class_names": list(CLASS_NAMES),
    }
    info_path = out / f"infos_{split}.json"
    info_path.write_text(json.dumps({"metadata": params, "infos": infos}, indent=1))
    (out / f"world_{split}.json").write_text(json.dumps(params, indent=1))
    return info_path


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp world`."""
    parser.add_argument("--out", required=True, help="output root (Occ3D-nuScenes layout)")
    parser.add_argument("--split", default="train", help="split name: writes infos_<split>.json")
    parser.add_argument("--scenes", type=int, default=4, help="number of scenes")
    parser.add_argument(
        "--frames-per-scene", type=int, default=120, help="12 Hz frames per scene (every 6th is a keyframe)"
    )
    parser.add_argument("--scale", type=float, default=0.5, help="image scale of the 1600x900 rig (0.5: 800x450)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (output does not depend on it)")
    parser.add_argument(
        "--extent", type=float, default=80.0, choices=(80.0, 160.0), help="ground-truth box side in metres"
    )
    parser.add_argument("--keyframes-only", action="store_true", help="skip the non-keyframe sweeps")
    parser.add_argument("--save-maps", action="store_true", help="also store per-pixel class and depth maps")
    parser.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY)


def run(args: argparse.Namespace) -> int:
    t0 = time.time()
    path = generate_split(
        args.out,
        args.split,
        args.scenes,
        args.seed,
        args.scale,
        args.frames_per_scene,
        args.extent,
        args.workers,
        args.keyframes_only,
        args.save_maps,
        args.jpeg_quality,
        progress=True,
    )
    n = len(json.loads(path.read_text())["infos"])
    print(f"wrote {n} samples of {args.scenes} scenes to {path} in {time.time() - t0:.1f} s")
    return 0
