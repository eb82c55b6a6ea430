"""A tiny data set in the nuScenes table layout (test_nuscenes_to_bag, test_nuscenes_infos):
two scenes, six cameras with the real rig calibration, keyframes and sweeps, a lidar that
must be left out (but whose ego poses count), an ego driving and turning, and Occ3D labels
for some samples."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
from PIL import Image

from osp_model.data.world import camera_time_offsets
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG

SCENE = "scene-0061"
T0 = 1_532_402_927_647_951  # microseconds, like scene-0061's first sample
SAMPLE_PERIOD = 500_000
SWEEP_PERIOD = 83_333


def ego_pose(t_us: int) -> tuple[list[float], list[float]]:
    """(translation, rotation wxyz) of the fake ego at a time: 10 m/s along x, turning 0.2 rad/s."""
    dt = (t_us - T0) / 1e6
    yaw = 0.2 * dt
    return [400.0 + 10.0 * dt, 1100.0 + dt * dt, 0.0], [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def jpeg(seed: int) -> bytes:
    img = np.full((900, 1600, 3), (40 + seed * 7) % 256, np.uint8)
    img[100 + seed % 50 : 400, 200 : 600 + seed] = (200, seed % 256, 90)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=75)
    return buf.getvalue()


def write_dataset(root: Path, with_occ: bool = True) -> dict:
    """The tiny data set; returns what the checks need."""
    tables: dict[str, list] = {
        n: [] for n in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")
    }
    tables["log"].append(
        {
            "token": token("log"),
            "logfile": "n015-2018-07-24-11-22-45+0800",
            "vehicle": "n015",
            "date_captured": "2018-07-24",
            "location": "singapore-onenorth",
        }
    )
    sensors = {c: token("sensor", c) for c in (*CAMERA_NAMES, "LIDAR_TOP")}
    for name, tok in sensors.items():
        tables["sensor"].append(
            {"token": tok, "channel": name, "modality": "lidar" if name == "LIDAR_TOP" else "camera"}
        )
        rig = NUSCENES_RIG.get(name)
        tables["calibrated_sensor"].append(
            {
                "token": token("cs", name),
                "sensor_token": tok,
                "translation": rig.translation.tolist() if rig else [0.94, 0.0, 1.84],
                "rotation": rig.rotation.tolist() if rig else [0.7071, 0.0, 0.0, 0.7071],
                "camera_intrinsic": rig.intrinsics.tolist() if rig else [],
            }
        )
    offsets = camera_time_offsets()
    files: dict[str, bytes] = {}
    info = {"images": {c: [] for c in CAMERA_NAMES}, "samples": [], "gt": {}}
    for scene, n_samples, t0 in ((SCENE, 3, T0), ("scene-0103", 1, T0 + 3_600_000_000)):
        s_tokens = [token(scene, "sample", i) for i in range(n_samples)]
        tables["scene"].append(
            {
                "token": token(scene),
                "log_token": token("log"),
                "nbr_samples": n_samples,
                "name": scene,
                "description": "test",
                "first_sample_token": s_tokens[0],
                "last_sample_token": s_tokens[-1],
            }
        )
        for i, tok in enumerate(s_tokens):
            ts = t0 + i * SAMPLE_PERIOD
            tables["sample"].append(
                {
                    "token": tok,
                    "timestamp": ts,
                    "scene_token": token(scene),
                    "prev": s_tokens[i - 1] if i else "",
                    "next": s_tokens[i + 1] if i + 1 < n_samples else "",
                }
            )
            if scene == SCENE:
                info["samples"].append((tok, ts))
            # keyframe + (between keyframes) one sweep per camera; the lidar keyframe has no file
            shots = [(ts, True)] + ([(ts + SWEEP_PERIOD, False)] if i + 1 < n_samples else [])
            for cam in (*CAMERA_NAMES, "LIDAR_TOP"):
                for t, key in shots:
                    t_cam = t + offsets.get(cam, 0)
                    folder = "samples" if key else "sweeps"
                    fmt = "pcd" if cam == "LIDAR_TOP" else "jpg"
                    fname = f"{folder}/{cam}/{scene}__{cam}__{t_cam}.{fmt}"
                    sd_tok = token("sd", scene, cam, t_cam)
                    translation, rotation = ego_pose(t_cam)
                    tables["ego_pose"].append(
                        {"token": sd_tok, "timestamp": t_cam, "translation": translation, "rotation": rotation}
                    )
                    tables["sample_data"].append(
                        {
                            "token": sd_tok,
                            "sample_token": tok,
                            "ego_pose_token": sd_tok,
                            "calibrated_sensor_token": token("cs", cam),
                            "timestamp": t_cam,
                            "fileformat": fmt,
                            "is_key_frame": key,
                            "height": 0 if cam == "LIDAR_TOP" else 900,
                            "width": 0 if cam == "LIDAR_TOP" else 1600,
                            "filename": fname,
                            "prev": "",
                            "next": "",
                        }
                    )
                    if cam != "LIDAR_TOP":
                        files[fname] = jpeg(len(files))
                        if scene == SCENE:
                            info["images"][cam].append((t_cam * 1000, fname, key))
    ver = root / "v1.0-mini"
    ver.mkdir(parents=True)
    for name, rows in tables.items():
        (ver / f"{name}.json").write_text(json.dumps(rows))
    for fname, data in files.items():
        (root / fname).parent.mkdir(parents=True, exist_ok=True)
        (root / fname).write_bytes(data)
    info["files"] = files
    if with_occ:
        rng = np.random.default_rng(0)
        for tok, _ in info["samples"][:2]:  # the last sample has no labels: it gets no GT
            sem = rng.integers(0, 18, (200, 200, 16)).astype(np.uint8)
            mask = rng.random((200, 200, 16)) < 0.3
            d = root / "gts" / SCENE / tok
            d.mkdir(parents=True)
            np.savez_compressed(
                d / "labels.npz", semantics=sem, mask_camera=mask.astype(np.uint8), mask_lidar=mask.astype(np.uint8)
            )
            info["gt"][tok] = (sem, mask)
    return info
