"""Occ3D-nuScenes loader: one Dataset for real Occ3D and for the synthetic world alike.

Info files are JSON (as `osp world` writes them) or pickle (the mmdet3d-style infos of
real Occ3D-nuScenes): a dict with an `infos` list (or a bare list). Per sample it reads
`cams[CAM]` (`data_path`, `cam_intrinsic`, `sensor2ego_rotation` wxyz,
`sensor2ego_translation`) and the ground truth from `occ_gt_path` (a labels.npz, or the
folder holding one), else from `gts/<scene_name>/<token>/labels.npz`.

Relative paths are taken relative to the data root; paths as the public infos spell them
(`./data/nuscenes/samples/CAM_FRONT/...`, `./data/occ3d/gts/...`) are also found under the
root by their `samples/`, `sweeps/` or `gts/` part.
"""

from __future__ import annotations

import json
import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from ..config import OSPConfig
from ..geometry import rigid_transform
from ..preprocess import prepare_images
from ..rig import CAMERA_NAMES

_ANCHORS = ("samples/", "sweeps/", "gts/")


def load_infos(path: str | os.PathLike) -> dict[str, Any]:
    """{'infos': [...], 'metadata': {...}} from a .json or .pkl info file.

    Pickle runs code from the file: load only info files you trust.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"info file not found: {p}")
    if p.suffix == ".json":
        data = json.loads(p.read_text())
    elif p.suffix in (".pkl", ".pickle"):
        with open(p, "rb") as f:
            data = pickle.load(f)
    else:
        raise ValueError(f"info file must be .json or .pkl, got {p}")
    if isinstance(data, list):
        data = {"infos": data, "metadata": {}}
    if not isinstance(data, dict) or "infos" not in data:
        raise ValueError(f"{p}: expected a dict with an 'infos' list or a list of infos")
    data.setdefault("metadata", {})
    return data


def info_cameras(info: Mapping[str, Any]) -> tuple[str, ...]:
    """A sample's cameras in the order a data set stacks them by default: nuScenes' six when
    it has them all, else its own `cams` in the order its info lists them."""
    cams = info.get("cams", {})
    return CAMERA_NAMES if all(c in cams for c in CAMERA_NAMES) else tuple(cams)


def data_rigs(info_file: str | os.PathLike) -> list[tuple[str, ...]]:
    """The distinct camera lists (`info_cameras`) of an info file's samples, in first-seen order."""
    seen: dict[tuple[str, ...], None] = {}
    for info in load_infos(info_file)["infos"]:
        seen.setdefault(info_cameras(info), None)
    return list(seen)


class Occ3DDataset(Dataset):
    """The images of a sample's cameras, calibration and Occ3D ground truth per keyframe.

    `cameras` names the cameras and their order; by default nuScenes' six (`CAMERA_NAMES`)
    when a sample has them all, else the sample's own `cams` in the order the info file
    lists them (a world rendered through another rig: `osp world --rig`). Images of any size
    are resized to the config's input, each with its own intrinsics.

    Items: `images` float32 (N,3,H,W) as `preprocess.prepare_images` makes them for the
    config (size, resize mode, channel order, mean/std); `intrinsics` float32 (N,3,3) at that size; `cam2ego`
    float32 (N,4,4); `semantics` int64 (X,Y,Z); `mask_camera`, `mask_lidar` bool (X,Y,Z);
    `token`, `scene_name`, `timestamp`, `ego2global` float64 (4,4); and when `train`,
    `points` float32 (K,3), `labels` int64 (K,), `valid` bool (K,) from
    `pois.sample_training_points`, drawn with an RNG seeded by (seed, epoch, index).

    `extrinsics` (default: the config's) "sensor2lidar" builds cam2ego as lidar2ego @
    sensor2lidar instead of sensor2ego: that folds in the ego motion between each camera's
    exposure and the keyframe, as the official lidar2img does. With `train` and the config's
    `photometric_distortion`, each view is distorted (RNG seeded by (seed, epoch, index)).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        info_file: str | os.PathLike,
        config: OSPConfig,
        train: bool,
        num_points: int = 8000,
        jitter: float = 0.19,
        seed: int = 0,
        cameras: Sequence[str] | None = None,
        extrinsics: str | None = None,
        train_region: float | None = None,
        balance: float = 0.0,
        near: float = 0.0,
        near_radius: float = 10.0,
        edge: float = 0.0,
        edge_width: int = 3,
        edge_sides: str = "free",
        ray: float = 0.0,
        ray_sides: str = "free",
    ):
        self.root = Path(root)
        info = Path(info_file)
        if not info.is_absolute() and not info.exists():
            info = self.root / info
        data = load_infos(info)
        self.info_path = info
        self.infos: list[dict] = list(data["infos"])
        self.metadata: dict = dict(data["metadata"])
        if not self.infos:
            raise ValueError(f"{info}: no samples")
        extrinsics = config.extrinsics if extrinsics is None else extrinsics
        if extrinsics not in ("sensor2ego", "sensor2lidar"):
            raise ValueError("extrinsics must be 'sensor2ego' or 'sensor2lidar'")
        self.config = config
        self.train = train
        self.num_points = num_points
        self.jitter = jitter
        self.seed = seed
        self.cameras = None if cameras is None else tuple(cameras)
        self.extrinsics = extrinsics
        self.train_region = train_region  # metres: training points only with |x|, |y| <= region / 2
        self.balance = balance  # fraction of the training points drawn class by class
        self.near, self.near_radius = near, near_radius  # fraction drawn within near_radius m of the ego
        self.edge, self.edge_width = edge, edge_width  # fraction drawn in the free space beside objects
        self.edge_sides = edge_sides  # "both": half of it on the objects' side of that boundary
        self.ray = ray  # fraction drawn on the camera rays to objects (mostly the free space before them)
        self.ray_sides = ray_sides  # "both": half of it the object voxels those rays end at
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.infos)

    def set_epoch(self, epoch: int) -> None:
        """Draw other training points from now on (same epoch: same points)."""
        self.epoch = int(epoch)

    # ----- paths

    def _resolve(self, path: str, what: str) -> Path:
        p = str(path)
        cands = [Path(p)] if os.path.isabs(p) else []
        rel = p[2:] if p.startswith("./") else p
        cands.append(self.root / rel)
        for anchor in _ANCHORS:
            i = p.find(anchor)
            if i > 0:
                cands.append(self.root / p[i:])
        for c in cands:
            if c.is_file():
                return c
        raise FileNotFoundError(f"{what} not found: {p} (looked for {', '.join(str(c) for c in cands)})")

    def gt_path(self, index: int) -> Path:
        """Path of a sample's labels.npz."""
        info = self.infos[index]
        p = info.get("occ_gt_path") or info.get("occ_path")
        if p:
            p = str(p)
            if not p.endswith(".npz"):
                p = p.rstrip("/") + "/labels.npz"
        elif "scene_name" in info and "token" in info:
            p = f"gts/{info['scene_name']}/{info['token']}/labels.npz"
        else:
            raise KeyError(f"sample {index} has neither occ_gt_path nor scene_name + token")
        return self._resolve(p, f"ground truth of sample {info.get('token', index)}")

    def grid_of(self, shape: tuple[int, ...]) -> tuple[tuple[float, ...], float]:
        """(scene_range, voxel_size) of ground truth of this shape: the info file's own
        (`osp world --extent 160` writes a wider one), else the config's range."""
        scene_range = tuple(float(v) for v in self.metadata.get("scene_range", self.config.scene_range))
        sizes = [(scene_range[a + 3] - scene_range[a]) / shape[a] for a in range(3)]
        if max(sizes) - min(sizes) > 1e-6:
            raise ValueError(
                f"ground truth of shape {tuple(shape)} does not fit scene range {list(scene_range)} with cubic voxels"
            )
        return scene_range, float(sizes[0])

    # ----- loading

    def load_labels(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantics uint8 (X,Y,Z), mask_camera bool (X,Y,Z)) without the images."""
        gt = self._load_gt(index)
        return gt["semantics"], gt["mask_camera"]

    def _load_gt(self, index: int) -> dict[str, np.ndarray]:
        path = self.gt_path(index)
        with np.load(path) as z:
            missing = [k for k in ("semantics", "mask_camera", "mask_lidar") if k not in z.files]
            if missing:
                raise KeyError(f"{path} lacks {missing} (has {z.files})")
            return {
                "semantics": z["semantics"].astype(np.uint8),
                "mask_camera": z["mask_camera"].astype(bool),
                "mask_lidar": z["mask_lidar"].astype(bool),
            }

    def _cam2ego(self, info: dict, cam: dict) -> np.ndarray:
        if self.extrinsics == "sensor2lidar":
            l2e = rigid_transform(info["lidar2ego_rotation"], info["lidar2ego_translation"])
            return l2e @ rigid_transform(np.asarray(cam["sensor2lidar_rotation"]), cam["sensor2lidar_translation"])
        return rigid_transform(cam["sensor2ego_rotation"], cam["sensor2ego_translation"])

    @staticmethod
    def _load_image(path: Path) -> np.ndarray:
        from PIL import Image

        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))

    def camera_names(self, index: int) -> tuple[str, ...]:
        """The cameras of sample `index`, in the order its item stacks them."""
        if self.cameras is not None:
            return self.cameras
        return info_cameras(self.infos[index])

    def __getitem__(self, index: int) -> dict[str, Any]:
        info = self.infos[index]
        token = info.get("token", str(index))
        rgb, ks, exts = [], [], []
        names = self.camera_names(index)
        if not names:
            raise KeyError(f"sample {token} has no cameras")
        for name in names:
            try:
                cam = info["cams"][name]
            except KeyError:
                raise KeyError(f"sample {token} has no camera {name}") from None
            rgb.append(self._load_image(self._resolve(cam["data_path"], f"image {name} of sample {token}")))
            ks.append(np.asarray(cam["cam_intrinsic"], np.float64))
            exts.append(self._cam2ego(info, cam))
        if self.train and self.config.photometric_distortion:
            from ..augment import photometric_distortion

            aug = np.random.default_rng([self.seed, self.epoch, index, 1])
            rgb = [photometric_distortion(img, aug) for img in rgb]
        # The one resize/normalise path of the project, shared with the node and replay.
        images, intrinsics = prepare_images(rgb, ks, self.config)
        gt = self._load_gt(index)
        cam2ego = np.stack(exts)
        item: dict[str, Any] = {
            "images": images,
            "intrinsics": intrinsics,
            "cam2ego": torch.from_numpy(cam2ego.astype(np.float32)),
            "semantics": torch.from_numpy(gt["semantics"].astype(np.int64)),
            "mask_camera": torch.from_numpy(gt["mask_camera"]),
            "mask_lidar": torch.from_numpy(gt["mask_lidar"]),
            "token": token,
            "scene_name": info.get("scene_name", ""),
            "timestamp": int(info.get("timestamp", 0)),
            "ego2global": torch.from_numpy(_ego2global(info)),
        }
        if self.train:
            from ..pois import sample_training_points

            sem = gt["semantics"]
            rng = np.random.default_rng([self.seed, self.epoch, index])
            scene_range, voxel = self.grid_of(sem.shape)
            mask = gt["mask_camera"]
            if self.train_region is not None:  # paper Table 4: train inside a square, test beyond it
                mask = mask & _square(sem.shape, scene_range, voxel, self.train_region)
            pts, labels, valid = sample_training_points(
                sem,
                mask,
                self.num_points,
                self.jitter,
                rng,
                scene_range,
                voxel,
                balance=self.balance,
                near=self.near,
                near_radius=self.near_radius,
                edge=self.edge,
                edge_width=self.edge_width,
                edge_sides=self.edge_sides,
                ray=self.ray,
                cam2ego=cam2ego,
                ray_sides=self.ray_sides,
                pad=self.config.pad_invisible,
            )
            item["points"] = torch.from_numpy(np.asarray(pts, np.float32))
            item["labels"] = torch.from_numpy(np.asarray(labels, np.int64))
            item["valid"] = torch.from_numpy(np.asarray(valid, bool))
        return item


def _square(shape: tuple[int, ...], scene_range: Sequence[float], voxel: float, side: float) -> np.ndarray:
    """Voxels whose centre lies in the centred square |x|, |y| <= side / 2."""
    cx = scene_range[0] + (np.arange(shape[0]) + 0.5) * voxel
    cy = scene_range[1] + (np.arange(shape[1]) + 0.5) * voxel
    inside = (np.abs(cx)[:, None] <= side / 2) & (np.abs(cy)[None, :] <= side / 2)
    return np.broadcast_to(inside[:, :, None], shape)


def _ego2global(info: dict) -> np.ndarray:
    if "ego2global_rotation" in info and "ego2global_translation" in info:
        return rigid_transform(info["ego2global_rotation"], info["ego2global_translation"])
    return np.eye(4)


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of items into a batch: tensors gain a leading batch dim, the rest
    (tokens, names, timestamps) become lists."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else vals
    return out
