"""The synthetic world: frames, ground truth, and an Occ3D-nuScenes-layout writer (`osp world`).

A scene (`scene.make_scene`) is rendered by a camera rig (`osp_model.rig`: nuScenes' six
cameras by default, any calibration file with `--rig FILE`, a rig drawn per scene with
`--rig random`) at 12 Hz; every 6th frame is a keyframe (a 2 Hz sample) with Occ3D ground
truth in the ego frame of that frame:

- `semantics` (X,Y,Z) uint8 over [-40,-40,-1, 40,40,5.4] at 0.4 m (17 = free), from the
  primitives sampled 2x2x2 per voxel (see `scene.voxelize`);
- `mask_camera`: voxels that rays of the rig's full-resolution cameras (about 0.006 rad
  apart) pass through before, or stop in, their first occupied voxel;
- `mask_lidar`: the same for a 32-beam roof lidar, 70 m range.
Every ray marks the voxels it crosses until it stops or leaves the grid (rays into the sky
included), so "visible" means "observed, free or occupied".

Each camera sees the world at its own exposure: the cameras fire one after another as in
nuScenes (`camera_time_offsets`, within 50 ms of the frame instant, which is the keyframe's
lidar time; any rig's cameras by their yaw from its first camera), with the ego and the
objects moved on to that instant. So the calibrated sensor2ego is exact only in the
camera's own ego frame; the infos' `sensor2lidar_*` place each camera, at its exposure, in
the frame's lidar frame (as nuScenes' infos do), and each camera entry carries its own
`ego2global_*`.

Layout under the output root (as Occ3D-nuScenes):
    samples/<CAM>/<scene>__<CAM>__<timestamp>.jpg       keyframe images
    sweeps/<CAM>/<scene>__<CAM>__<timestamp>.jpg        other frames
    gts/<scene>/<sample_token>/labels.npz               semantics, mask_lidar, mask_camera
    gts/<scene>/<sample_token>/maps.npz                 (--save-maps) per-pixel class, depth
    infos_<split>.json                                  {"metadata": ..., "infos": [...]}
    world_<split>.json                                  the generation parameters

The metadata's `rig` names where the rig came from (`nuscenes`, the file, or `random` and
its seed) and its cameras; `scene_rigs` holds each scene's rig in full (`Rig.to_dict`).
Images of a rig whose cameras differ in size are written at each camera's own size
(metadata `image_size` is then null); the loader resizes each to the model's input.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from ..rig import NUSCENES, Rig, load_rig, random_rig
from . import render as _render
from .scene import EGO_GAP, FRAME_RATE, KEYFRAME_INTERVAL, Scene, VoxelGrid, make_scene, voxelize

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
    """One 12 Hz frame: the N images of the rig and what produced them.

    images, classes and depth are arrays (N, H, W, ...) when the cameras share one size, else
    lists of per-camera arrays (index both the same way: `frame.images[c]`)."""

    index: int
    timestamp: int  # microseconds, the frame instant (the keyframe's lidar time)
    is_keyframe: bool
    ego2global: np.ndarray  # (4, 4) at the frame instant
    images: np.ndarray | list[np.ndarray]  # (N, H, W, 3) uint8 RGB
    classes: np.ndarray | list[np.ndarray]  # (N, H, W) uint8, per-pixel class of the surface seen (17 = sky)
    depth: np.ndarray | list[np.ndarray]  # (N, H, W) float32 along the optical axis, inf = sky
    intrinsics: np.ndarray  # (N, 3, 3), each at its camera's image size
    cam2ego: np.ndarray  # (N, 4, 4) the calibrated rig (sensor2ego, each in its own ego frame)
    gt: GroundTruth | None
    cam_ego2global: np.ndarray | None = None  # (N, 4, 4) the ego at each camera's exposure
    cam2frame: np.ndarray | None = None  # (N, 4, 4) each camera at its exposure, in the frame's ego frame
    rig: Rig = NUSCENES  # at the rendered image sizes

    def camera_times_us(self) -> np.ndarray:
        """(N,) microsecond stamps of the exposures."""
        offsets = camera_time_offsets(self.rig)
        return np.array([self.timestamp + offsets[c] for c in self.rig.names], np.int64)


def is_keyframe(frame: int) -> bool:
    return frame % KEYFRAME_INTERVAL == 0


def frame_timestamp(scene_index: int, frame: int) -> int:
    """Microsecond timestamp of a frame; scenes are an hour apart."""
    return BASE_TIMESTAMP + scene_index * 3_600_000_000 + int(round(frame * 1e6 / FRAME_RATE))


def camera_time_offsets(rig: Rig = NUSCENES) -> dict[str, int]:
    """Microsecond offsets of each camera's exposure from the frame time: as in nuScenes,
    the cameras fire as the roof lidar, turning clockwise at 20 Hz, sweeps past them, the
    rig's first camera (the anchor) at 0 (nuScenes: CAM_FRONT, then FRONT_RIGHT, BACK_RIGHT,
    BACK, BACK_LEFT, FRONT_LEFT)."""

    def yaw(cam) -> float:
        axis = cam.cam2ego[:3, 2]
        return math.atan2(axis[1], axis[0])

    front = yaw(rig.cameras[0])
    return {c.name: int(round(((front - yaw(c)) % (2 * math.pi)) / (2 * math.pi) * 50_000)) for c in rig.cameras}


def ground_truth(
    scene: Scene, frame: int, extent: float = 80.0, lidar_azimuths: int = 1084, rig: Rig = NUSCENES
) -> GroundTruth:
    """Occ3D semantics and visibility masks at a frame, in that frame's ego frame; the camera
    mask is that of `rig`'s cameras."""
    grid = VoxelGrid.occ3d(extent)
    ego2global = scene.ego_pose(frame)
    prims = scene.primitives_at(frame).transformed(np.linalg.inv(ego2global))
    semantics = voxelize(prims, scene.road, ego2global, grid)
    occupied = semantics != FREE
    o, d = _render.mask_camera_rays(rig=rig)
    mask_camera, _ = _render.traverse(o, d, occupied, grid)
    mask_camera |= visible_occupied(occupied, grid, rig=rig)
    o, d = _render.lidar_rays(lidar_azimuths)
    mask_lidar, _ = _render.traverse(o, d, occupied, grid, max_dist=_render.LIDAR_RANGE)
    return GroundTruth(semantics, mask_camera, mask_lidar, grid)


def visible_occupied(
    occupied: np.ndarray,
    grid: VoxelGrid,
    inset: tuple[float, float, float] = (0.05, 0.05, 1e-4),
    rig: Rig = NUSCENES,
) -> np.ndarray:
    """Occupied voxels some camera of `rig` sees: nothing occupied lies between it and the voxel.

    Camera rays at a fixed angular step meet the ground only every few metres far away
    (at grazing angles one step moves the hit point by d^2/h * step), leaving stripes of
    unmarked ground; so every occupied voxel in a frustum is also tested with a ray of its
    own from the camera to the voxel's point nearest that camera, moved inside the voxel
    by `inset`: far in x and y and a hair in z, so that a ray grazing the top face of a
    ground layer does not clip the neighbouring voxel before it (down to slopes of 1/500).
    """
    flat = np.flatnonzero(occupied.reshape(-1))
    ijk = np.stack(np.unravel_index(flat, occupied.shape), -1)
    lo = np.asarray(grid.lo) + ijk * grid.voxel_size
    cam2ego = rig.cam2ego
    cam, v = np.nonzero(_framed(lo + grid.voxel_size / 2, rig, cam2ego))
    origin = cam2ego[cam, :3, 3]
    ins = np.asarray(inset)
    target = np.clip(origin, lo[v] + ins, lo[v] + grid.voxel_size - ins)
    dirs = target - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    _, first = _render.traverse(origin, dirs, occupied, grid)
    out = np.zeros(occupied.size, bool)
    out[flat[v[first == flat[v]]]] = True
    return out.reshape(occupied.shape)


def _framed(points: np.ndarray, rig: Rig, cam2ego: np.ndarray) -> np.ndarray:
    """(N, P) bool: point p projects into camera n's image (cameras of one size together)."""
    from ..geometry import project_points

    k = rig.intrinsics
    if rig.uniform:
        return project_points(points, k, cam2ego, rig.image_size).hit
    return np.concatenate(
        [project_points(points, k[i : i + 1], cam2ego[i : i + 1], hw).hit for i, hw in enumerate(rig.image_sizes)]
    )


def render_frame(
    scene: Scene,
    frame: int,
    scale: float = 0.5,
    with_gt: bool | None = None,
    extent: float = 80.0,
    scene_index: int = 0,
    exposure: bool = True,
    rig: Rig = NUSCENES,
) -> Frame:
    """Render one frame of a scene by the cameras of `rig` at `scale` (0.5: 450x800 for
    nuScenes), each at its own image size.

    With `exposure` each camera sees the world at its own firing time (the ego and the
    objects moved on by its offset); without, all at the frame instant. Ground truth (in the
    frame instant's ego frame, camera mask of `rig`) is computed for keyframes unless
    `with_gt` says otherwise.
    """
    if not 0 <= frame < scene.num_frames:
        raise ValueError(f"frame {frame} outside the scene's {scene.num_frames} frames")
    ego2global = scene.ego_pose(frame)
    scaled = rig.scaled(scale)
    offsets = camera_time_offsets(rig)
    parts, poses = [], []
    for c, name in enumerate(rig.names):
        at = frame + (offsets[name] * 1e-6 * FRAME_RATE if exposure else 0.0)  # a fractional frame index
        pose = scene.ego_pose(at)
        prims = scene.primitives_at(at).transformed(np.linalg.inv(pose))
        parts.append(_render.render(prims, scene.road, pose, scale, cameras=[c], rig=rig))
        poses.append(pose)
    keys = ("images", "classes", "depth")
    if scaled.uniform:
        images, classes, depth = (np.concatenate([getattr(r, k) for r in parts]) for k in keys)
    else:
        images, classes, depth = ([getattr(r, k)[0] for r in parts] for k in keys)
    cam2ego = scaled.cam2ego
    cam_e2g = np.stack(poses)
    cam2frame = np.linalg.inv(ego2global)[None] @ cam_e2g @ cam2ego
    key = is_keyframe(frame)
    gt = ground_truth(scene, frame, extent, rig=rig) if (key if with_gt is None else with_gt) else None
    stamp = frame_timestamp(scene_index, frame)
    k = scaled.intrinsics
    return Frame(frame, stamp, key, ego2global, images, classes, depth, k, cam2ego, gt, cam_e2g, cam2frame, scaled)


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
    rig: Rig | None = None  # None: a random rig per scene, drawn from rig_seed
    rig_seed: int = 0
    ego_gap: tuple[float, float] | None = None  # make_scene's: None keeps EGO_GAP


def rig_seed(seed: int, split: str, index: int) -> int:
    """The seed of scene `index`'s random rig (`--rig random`): independent of the scene's own."""
    h = hashlib.sha256(f"osp-world-rig/{seed}/{split}/{index}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


def scene_rig(job: _Job) -> Rig:
    """The rig a job's scene is rendered by."""
    return job.rig if job.rig is not None else random_rig(rig_seed(job.rig_seed, job.split, job.index))


def _write_cameras(job: _Job, frame: Frame, name: str) -> dict[str, dict]:
    """Write a frame's JPEGs; return their `cams` entries of the infos."""
    out = Path(job.out)
    folder = "samples" if frame.is_keyframe else "sweeps"
    ego2lidar = np.linalg.inv(rigid_transform(_render.LIDAR_ROTATION, _render.LIDAR_TRANSLATION))
    rig = frame.rig
    cams = {}
    for c, (cam, ts) in enumerate(zip(rig.names, frame.camera_times_us().tolist(), strict=True)):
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
        if frame.rig.uniform:
            depth = np.where(np.isfinite(frame.depth), frame.depth, 0).astype(np.float16)
            np.savez_compressed(gt_dir / "maps.npz", classes=frame.classes, depth=depth)
        else:  # one array per camera, each at its own size
            maps = {}
            for c, cam in enumerate(frame.rig.names):
                maps[f"classes_{cam}"] = frame.classes[c]
                maps[f"depth_{cam}"] = np.where(np.isfinite(frame.depth[c]), frame.depth[c], 0).astype(np.float16)
            np.savez_compressed(gt_dir / "maps.npz", **maps)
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


def _write_scene(job: _Job) -> tuple[list[dict], dict]:
    """Generate, render and write one scene; return its keyframe infos and its rig (`to_dict`)."""
    scene = make_scene(scene_seed(job.seed, job.split, job.index), job.frames, ego_gap=job.ego_gap)
    name = f"scene-{job.split}-{job.index:04d}"
    scene_token = _token(job.seed, job.split, job.index, "scene")
    l_t, l_r = _pose_fields(rigid_transform(_render.LIDAR_ROTATION, _render.LIDAR_TRANSLATION))
    keyframes = [f for f in range(job.frames) if is_keyframe(f)]
    tokens = {f: _token(job.seed, job.split, job.index, f, "sample") for f in keyframes}
    rig = scene_rig(job)
    infos: list[dict] = []
    sweeps: list[dict] = []
    for f in range(job.frames):
        key = is_keyframe(f)
        if job.keyframes_only and not key:
            continue
        frame = render_frame(scene, f, job.scale, with_gt=key, extent=job.extent, scene_index=job.index, rig=rig)
        cams = _write_cameras(job, frame, name)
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
    return infos, rig.scaled(job.scale).to_dict()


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
    rig: Rig | str | os.PathLike | None = None,
    rig_seed: int | None = None,
    ego_gap: tuple[float, float] | None = None,
) -> Path:
    """Write a synthetic split in the Occ3D-nuScenes layout; returns the info file's path.

    Scene i is seeded from (seed, split, i), so the output does not depend on `workers`
    (the split name is part of the seed so that train and val never share scenes).
    Workers are spawned processes: a script calling this with workers > 1 needs the usual
    `if __name__ == "__main__":` guard. Frames after a scene's last keyframe are written to
    sweeps/ but belong to no sample's `sweeps` list.

    `rig`: None (nuScenes), a `Rig`, a calibration file's path, or "random" for a rig per
    scene drawn from (`rig_seed`, default `seed`; split; scene index), at image `scale`.
    `ego_gap` (lo, hi): each scene's free road ahead of the ego in its lane, drawn in that
    range (m; None: EGO_GAP in every scene, as before).
    """
    if num_scenes < 1 or frames_per_scene < 1:
        raise ValueError("need at least one scene of at least one frame")
    source = "nuscenes" if rig is None else "random" if isinstance(rig, str) and rig == "random" else None
    if source is None:
        source = "rig" if isinstance(rig, Rig) else os.fspath(rig)
        rig = rig if isinstance(rig, Rig) else load_rig(rig)
    fixed = NUSCENES if rig is None else None if source == "random" else rig
    rig_seed = seed if rig_seed is None else int(rig_seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        _Job(str(out), split, seed, i, frames_per_scene, scale, extent, keyframes_only, save_maps, jpeg_quality)
        for i in range(num_scenes)
    ]
    gap = None if ego_gap is None else (float(ego_gap[0]), float(ego_gap[1]))
    jobs = [dataclasses.replace(j, rig=fixed, rig_seed=rig_seed, ego_gap=gap) for j in jobs]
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
    infos = [info for r, _ in results for info in r]
    params = _world_params(split, seed, num_scenes, frames_per_scene, keyframes_only, scale, extent)
    params.update(jpeg_quality=jpeg_quality, save_maps=save_maps)
    if gap is not None:  # older worlds have none: EGO_GAP
        params["ego_gap"] = list(gap)
    params.update(_rig_params(source, fixed, scale, rig_seed, {r[0]["scene_name"]: d for r, d in results if r}))
    info_path = out / f"infos_{split}.json"
    info_path.write_text(json.dumps({"metadata": params, "infos": infos}, indent=1))
    (out / f"world_{split}.json").write_text(json.dumps(params, indent=1))
    return info_path


def _world_params(
    split: str, seed: int, num_scenes: int, frames_per_scene: int, keyframes_only: bool, scale: float, extent: float
) -> dict[str, Any]:
    """The generation parameters every world file records (the rig's come from `_rig_params`)."""
    grid = VoxelGrid.occ3d(extent)
    return {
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
        "image_size": None,
        "extent": extent,
        "scene_range": list(grid.scene_range),
        "voxel_size": grid.voxel_size,
        "grid_shape": list(grid.dims),
    }


def _rig_params(source: str, fixed: Rig | None, scale: float, seed: int, scene_rigs: dict[str, dict]) -> dict:
    """`image_size` (null when the cameras differ), `rig` (its source and, for one rig for
    all scenes, the rig itself), `scene_rigs` for random rigs, the lidar, the class names."""
    out: dict[str, Any] = {}
    if fixed is not None:
        scaled = fixed.scaled(scale)
        out["image_size"] = list(scaled.image_size) if scaled.uniform else None
        out["rig"] = {"source": source, **scaled.to_dict()}
    else:
        out["rig"] = {"source": "random", "seed": seed}
        out["scene_rigs"] = scene_rigs
    out["lidar"] = {
        "translation": _render.LIDAR_TRANSLATION.tolist(),
        "beams": _render.LIDAR_BEAMS,
        "elevation_deg": list(_render.LIDAR_ELEVATION),
        "range": _render.LIDAR_RANGE,
    }
    out["class_names"] = list(CLASS_NAMES)
    return out


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp world`."""
    parser.add_argument("--out", required=True, help="output root (Occ3D-nuScenes layout)")
    parser.add_argument("--split", default="train", help="split name: writes infos_<split>.json")
    parser.add_argument("--scenes", type=int, default=4, help="number of scenes")
    parser.add_argument(
        "--frames-per-scene", type=int, default=120, help="12 Hz frames per scene (every 6th is a keyframe)"
    )
    parser.add_argument(
        "--scale",
        type=float,
        default=None,
        help="image scale of the rig's cameras (default 0.5 for nuScenes' 1600x900: 800x450; 1 for --rig)",
    )
    parser.add_argument(
        "--rig",
        default=None,
        metavar="FILE|random",
        help="render through this rig: a calibration file (osp_ros/calibration.py format, with camera_intrinsic "
        "and image_size for every camera), or 'random' for a rig of 3 to 8 cameras drawn per scene "
        "(default: nuScenes' six cameras)",
    )
    parser.add_argument("--rig-seed", type=int, default=None, help="seed of --rig random (default: --seed)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--ego-gap",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help=f"draw each scene's free road ahead of the ego in its lane from LO..HI m (default: {EGO_GAP:g} m in every "
        "scene); past about 45 m the lane ahead is free within the box",
    )
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (output does not depend on it)")
    parser.add_argument(
        "--extent", type=float, default=80.0, choices=(80.0, 160.0), help="ground-truth box side in metres"
    )
    parser.add_argument("--keyframes-only", action="store_true", help="skip the non-keyframe sweeps")
    parser.add_argument("--save-maps", action="store_true", help="also store per-pixel class and depth maps")
    parser.add_argument("--jpeg-quality", type=int, default=JPEG_QUALITY)


def run(args: argparse.Namespace) -> int:
    from ..rig import RigError

    t0 = time.time()
    scale = args.scale if args.scale is not None else 0.5 if args.rig is None else 1.0
    if args.ego_gap is not None and not 0.0 <= args.ego_gap[0] <= args.ego_gap[1]:
        print(f"osp world: --ego-gap needs 0 <= LO <= HI, got {args.ego_gap[0]:g} {args.ego_gap[1]:g}", file=sys.stderr)
        return 2
    try:
        if args.rig not in (None, "random"):
            load_rig(args.rig)  # refused here with the reason, before any output
        if args.rig_seed is not None and args.rig != "random":
            raise RigError("--rig-seed goes with --rig random")
    except RigError as exc:
        print(f"osp world: {exc}", file=sys.stderr)
        return 2
    path = generate_split(
        args.out,
        args.split,
        args.scenes,
        args.seed,
        scale,
        args.frames_per_scene,
        args.extent,
        args.workers,
        args.keyframes_only,
        args.save_maps,
        args.jpeg_quality,
        progress=True,
        rig=args.rig,
        rig_seed=args.rig_seed,
        ego_gap=args.ego_gap,
    )
    n = len(json.loads(path.read_text())["infos"])
    print(f"wrote {n} samples of {args.scenes} scenes to {path} in {time.time() - t0:.1f} s")
    return 0
