"""`osp nuscenes-infos`: Occ3D-nuScenes info files for the osp loader, from the nuScenes tables.

    osp nuscenes-infos --dataroot data/nuscenes --version v1.0-trainval --split train \
        --occ3d-root data/occ3d-nus --out data/nuscenes/infos_train.json [--skip-missing]

Reads `<dataroot>/<version>/*.json` with `nuscenes_tables.NuScenesTables` (no
devkit) and writes one info per keyframe sample of the chosen scenes, in the layout
`osp_model.data.occ3d.Occ3DDataset` reads (the fields `osp world` writes):

- `cams[CAM]`: the sample's keyframe CAM_* sample_data: `data_path` (its nuScenes
  `filename`, relative to the data root), `cam_intrinsic` and `sensor2ego_*` (its
  calibrated_sensor), `sensor2lidar_*`: the camera at its own exposure, in the lidar frame
  at the keyframe, inv(lidar2ego) @ inv(ego2global_lidar) @ ego2global_cam @ cam2ego;
- `ego2global_*`: the ego pose of the sample's LIDAR_TOP sample_data (the keyframe
  reference, as BEVFormer/Occ3D infos take it); `lidar2ego_*`: LIDAR_TOP's calibration;
- `occ_gt_path`: `gts/<scene>/<token>/labels.npz`, relative to --occ3d-root.

Splits: `all` (every scene in the tables), a comma-separated list of scene names, or the
official `train` / `val` (the 850-scene lists of nuscenes-devkit's `nuscenes.utils.splits`,
so those two need the devkit; on a `*-mini` version they mean `mini_train` / `mini_val`).

The loader takes one data root for images and ground truth: when --occ3d-root is not the
data root, make `<dataroot>/gts` a link to `<occ3d-root>/gts` (the command says so).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import rigid_transform
from ..rig import CAMERA_NAMES
from .nuscenes_tables import NuScenesError, NuScenesTables

__all__ = [
    "GENERATOR",
    "InfoSummary",
    "MissingFileError",
    "SplitError",
    "build_infos",
    "split_scenes",
    "write_infos",
    "add_arguments",
    "run",
]

GENERATOR = "osp nuscenes-infos"
LIDAR = "LIDAR_TOP"
OFFICIAL_SPLITS = ("train", "val")


class SplitError(RuntimeError):
    """A --split that cannot be resolved (unknown scene, or no devkit for train/val)."""


class MissingFileError(RuntimeError):
    """An image or ground-truth file the infos would point at does not exist."""


@dataclass
class InfoSummary:
    """What a build found: counts for the command's report."""

    scenes: int = 0
    samples: int = 0  # infos written
    skipped_samples: int = 0  # left out for a missing file (--skip-missing)
    missing_gts: int = 0
    missing_images: int = 0
    missing_examples: list[str] = field(default_factory=list)  # the first few missing paths

    def note_missing(self, path: Path, kind: str) -> None:
        if kind == "gt":
            self.missing_gts += 1
        else:
            self.missing_images += 1
        if len(self.missing_examples) < 5:
            self.missing_examples.append(str(path))


def _devkit_split(name: str, version: str) -> list[str]:
    """The official scene list of a split from nuscenes-devkit."""
    try:
        splits = importlib.import_module("nuscenes.utils.splits")
    except ImportError as exc:
        raise SplitError(
            f"--split {name} needs the official nuScenes scene lists of nuscenes-devkit, which cannot be "
            f"imported ({exc}): install it (pip install nuscenes-devkit, or this package's `nuscenes` extra), "
            "or pass --split all or scene names (--split scene-0061,scene-0103)"
        ) from None
    # The mini tables hold 10 scenes of trainval; their official halves are mini_train/mini_val.
    attr = f"mini_{name}" if version.endswith("-mini") else name
    names = getattr(splits, attr, None)
    if not names:
        raise SplitError(f"nuscenes.utils.splits has no scene list {attr!r}")
    return list(names)


def split_scenes(split: str, version: str, available: list[str]) -> list[str]:
    """Scene names a --split value selects, in output order; all must be in `available`."""
    if split == "all":
        return sorted(available)
    if split in OFFICIAL_SPLITS:
        names = _devkit_split(split, version)
    else:
        names = [n.strip() for n in split.split(",") if n.strip()]
        if not names:
            raise SplitError("--split is empty")
    have = set(available)
    unknown = [n for n in names if n not in have]
    if unknown:
        some = ", ".join(sorted(available)[:5]) + (", ..." if len(available) > 5 else "")
        where = f"the {split} split" if split in OFFICIAL_SPLITS else "--split"
        raise SplitError(
            f"{where} names {len(unknown)} scene(s) the {version} tables lack ({', '.join(unknown[:5])}"
            f"{', ...' if len(unknown) > 5 else ''}); they have {len(available)}: {some}"
        )
    return list(dict.fromkeys(names))  # order kept, repeats dropped


def _pose(row: dict) -> np.ndarray:
    return rigid_transform(row["rotation"], row["translation"])


def _floats(values: Any) -> list[float]:
    return [float(v) for v in values]


def build_infos(
    dataroot: Path | str,
    version: str = "v1.0-trainval",
    split: str = "all",
    occ3d_root: Path | str | None = None,
    skip_missing: bool = False,
) -> tuple[dict[str, Any], InfoSummary]:
    """({'infos': [...], 'metadata': {...}}, summary) for the scenes of `split`.

    A missing image or labels.npz raises MissingFileError naming it, unless `skip_missing`:
    then the sample is left out and counted. Table problems raise NuScenesError, a bad
    split SplitError.
    """
    dataroot = Path(dataroot)
    occ3d_root = Path(occ3d_root) if occ3d_root is not None else dataroot
    if split in OFFICIAL_SPLITS:
        _devkit_split(split, version)  # no devkit: say so before reading GBs of trainval tables
    db = NuScenesTables(dataroot, version)
    if not db.tables["ego_pose"]:
        raise NuScenesError(f"the ego_pose table of {dataroot / version} is missing or empty; the infos need it")
    scenes = {row["name"]: row for row in db.tables["scene"].values()}
    names = split_scenes(split, version, list(scenes))
    samples_of = {name: db.samples(scenes[name]) for name in names}
    key_data = _keyframe_data(db, {s["token"] for ss in samples_of.values() for s in ss})
    summary = InfoSummary(scenes=len(names))
    infos: list[dict] = []
    for name in names:
        for idx, sample in enumerate(samples_of[name]):
            token = sample["token"]
            data = key_data.get(token, {})
            lacking = [c for c in (LIDAR, *CAMERA_NAMES) if c not in data]
            if lacking:
                raise NuScenesError(f"sample {token} of {name} has no keyframe sample_data for {', '.join(lacking)}")
            gt_rel = f"gts/{name}/{token}/labels.npz"
            missing = _missing_files(dataroot, occ3d_root / gt_rel, data)
            if missing:
                _skip_or_raise(missing, f"sample {token} of {name}", skip_missing, summary)
                continue
            info = _sample_info(db, sample, data, gt_rel)
            infos.append(dict(info, scene_name=name, scene_token=scenes[name]["token"], frame_idx=idx))
    summary.samples = len(infos)
    metadata = {
        "version": version,
        "generator": GENERATOR,
        "split": split,
        "num_scenes": len(names),
        "num_samples": len(infos),
        "cameras": list(CAMERA_NAMES),
        "ego2global_reference": LIDAR,
        "skipped_samples": summary.skipped_samples,
    }
    return {"metadata": metadata, "infos": infos}, summary


def _keyframe_data(db: NuScenesTables, wanted: set[str]) -> dict[str, dict[str, tuple[dict, dict]]]:
    """{sample token: {channel: (sample_data, calibrated_sensor)}} of the keyframes of `wanted`,
    in one pass over sample_data (millions of rows in trainval; the JSON sample table has no
    `data` index)."""
    key_data: dict[str, dict[str, tuple[dict, dict]]] = {}
    for sd in db.tables["sample_data"].values():
        if sd.get("sample_token") in wanted and sd.get("is_key_frame"):
            channel, _, cs = db.channel(sd)
            if channel == LIDAR or channel in CAMERA_NAMES:
                slot = key_data.setdefault(sd["sample_token"], {})
                if channel in slot:
                    raise NuScenesError(f"sample {sd['sample_token']} has two keyframe {channel} sample_data")
                slot[channel] = (sd, cs)
    return key_data


def _missing_files(dataroot: Path, gt: Path, data: dict[str, tuple[dict, dict]]) -> list[tuple[Path, str]]:
    missing = [(gt, "gt")] if not gt.is_file() else []
    images = [dataroot / data[c][0]["filename"] for c in CAMERA_NAMES]
    return missing + [(path, "image") for path in images if not path.is_file()]


def _skip_or_raise(missing: list[tuple[Path, str]], what: str, skip: bool, summary: InfoSummary) -> None:
    if not skip:
        path, kind = missing[0]
        name = "ground truth" if kind == "gt" else "image"
        raise MissingFileError(f"missing {name} {path} ({what}); --skip-missing leaves such samples out")
    for path, kind in missing:
        summary.note_missing(path, kind)
    summary.skipped_samples += 1


def _sample_info(db: NuScenesTables, sample: dict, data: dict[str, tuple[dict, dict]], gt_rel: str) -> dict:
    """One sample's info: the lidar keyframe as the reference, and its six cameras."""
    lidar_sd, lidar_cs = data[LIDAR]
    pose = db.get("ego_pose", lidar_sd["ego_pose_token"])
    global2lidar = np.linalg.inv(_pose(lidar_cs)) @ np.linalg.inv(_pose(pose))
    return {
        "token": sample["token"],
        "timestamp": int(sample["timestamp"]),
        "prev": sample.get("prev", ""),
        "next": sample.get("next", ""),
        "ego2global_translation": _floats(pose["translation"]),
        "ego2global_rotation": _floats(pose["rotation"]),
        "lidar2ego_translation": _floats(lidar_cs["translation"]),
        "lidar2ego_rotation": _floats(lidar_cs["rotation"]),
        "occ_gt_path": gt_rel,
        "cams": {cam: _camera_info(db, cam, *data[cam], global2lidar) for cam in CAMERA_NAMES},
    }


def _camera_info(db: NuScenesTables, cam: str, sd: dict, cs: dict, global2lidar: np.ndarray) -> dict:
    k = np.asarray(cs.get("camera_intrinsic") or [], np.float64)
    if k.shape != (3, 3):
        raise NuScenesError(f"calibrated_sensor {cs['token']} of {cam} has no 3x3 camera_intrinsic")
    # The camera fires up to ~50 ms away from the lidar keyframe; its own ego pose carries
    # the car's motion in between into the lidar-frame extrinsics.
    cam_pose = db.get("ego_pose", sd["ego_pose_token"])
    s2l = global2lidar @ _pose(cam_pose) @ _pose(cs)
    return {
        "data_path": sd["filename"],
        "type": cam,
        "sample_data_token": sd["token"],
        "timestamp": int(sd["timestamp"]),
        "cam_intrinsic": k.tolist(),
        "sensor2ego_translation": _floats(cs["translation"]),
        "sensor2ego_rotation": _floats(cs["rotation"]),
        "sensor2lidar_rotation": s2l[:3, :3].tolist(),
        "sensor2lidar_translation": _floats(s2l[:3, 3]),
        "ego2global_translation": _floats(cam_pose["translation"]),
        "ego2global_rotation": _floats(cam_pose["rotation"]),
    }


def write_infos(data: dict[str, Any], out: Path | str) -> Path:
    """Write an info dict as JSON (the loader's .json format)."""
    out = Path(out)
    if out.suffix != ".json":
        raise ValueError(f"--out must be a .json file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data))  # compact: trainval's 28k samples would be large indented
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `osp nuscenes-infos`."""
    parser.add_argument("--dataroot", required=True, type=Path, help="nuScenes root (holds <version>/, samples/)")
    parser.add_argument(
        "--version", default="v1.0-trainval", help="table folder under the root (default v1.0-trainval)"
    )
    parser.add_argument(
        "--split", default="all", help="train, val (need nuscenes-devkit), all, or scene names: scene-0061,scene-0103"
    )
    parser.add_argument(
        "--occ3d-root", type=Path, help="folder holding Occ3D's gts/<scene>/<token>/labels.npz (default: --dataroot)"
    )
    parser.add_argument("--out", required=True, type=Path, help="info file to write (.json)")
    parser.add_argument(
        "--skip-missing",
        action="store_true",
        help="leave out samples whose image or labels.npz is missing (default: error)",
    )


def run(args: argparse.Namespace) -> int:

    occ3d_root = args.occ3d_root if args.occ3d_root is not None else args.dataroot
    if Path(args.out).suffix != ".json":  # before the build, which takes minutes on trainval
        print(f"osp nuscenes-infos: error: --out must be a .json file, got {args.out}", file=sys.stderr)
        return 2
    try:
        data, summary = build_infos(args.dataroot, args.version, args.split, occ3d_root, args.skip_missing)
        if not data["infos"]:  # the loader refuses an empty info file: write none
            raise MissingFileError(
                f"no samples left to write ({summary.skipped_samples} skipped for missing files, "
                f"e.g. {summary.missing_examples[0] if summary.missing_examples else '-'})"
            )
        out = write_infos(data, args.out)
    except (NuScenesError, SplitError, MissingFileError, ValueError) as exc:
        print(f"osp nuscenes-infos: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {summary.samples} samples of {summary.scenes} scenes to {out}")
    if summary.skipped_samples:
        print(
            f"warning: skipped {summary.skipped_samples} samples with missing files "
            f"({summary.missing_gts} labels.npz, {summary.missing_images} images), e.g. {summary.missing_examples[0]}",
            file=sys.stderr,
        )
    if (Path(args.dataroot) / "gts").resolve() != (Path(occ3d_root) / "gts").resolve():
        # The loader resolves images and ground truth against one data root.
        print(
            f"note: the loader reads gts/ under its data root: link {Path(args.dataroot) / 'gts'} -> "
            f"{Path(occ3d_root) / 'gts'} and pass --data {args.dataroot}",
            file=sys.stderr,
        )
    return 0
