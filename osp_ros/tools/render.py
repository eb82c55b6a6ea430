"""`osp render`: pictures of a bag written by `osp replay`, or of a data set frame.

From a bag (`osp render BAG`), for one anchor stamp it writes
- `<prefix>_bev.png`: the bird's-eye semantic map of the predicted cloud (all its PoIs), and
  with ground truth (`/ground_truth/occupancy` + `/ground_truth/mask_camera`) the prediction
  masked as the ground truth is beside the ground truth itself; Occ3D palette, legend;
- `<prefix>_errors.png` (with ground truth): per bird's-eye column in the camera mask, right
  class / wrong class / missed / false occupied, with their counts;
- `<prefix>_3d.png`: the predicted occupancy as voxels in class colours seen from behind and
  above the ego, with `--path`'s corridor drawn in it;
- `<prefix>_cameras.png`: the six camera images of that stamp with the predicted points
  projected into them, coloured by class.
The stamp is `--stamp` (ns), else the last one that has both a cloud and ground truth,
else the last cloud.

From a data set frame (`osp render --data ROOT --info infos_val.json --index 3`) it runs the
model (`--checkpoint`, default the shipped one) at the frame's camera-visible voxel centres
of the standard grid and draws the same pictures against that frame's ground truth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from osp_model.grid import SCENE_RANGE, VOXEL_SIZE

CLOUD_TOPIC = "/occupancy_node/occupancy"  # what osp replay writes (the live node's topic)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", nargs="?", help="a bag with clouds (rosbag2 folder or bare .mcap), e.g. from osp replay")
    p.add_argument("--data", help="instead of a bag: a data set root (Occ3D layout)")
    p.add_argument("--info", default="infos_val.json", help="with --data: the info file")
    p.add_argument("--index", type=int, default=0, help="with --data: which sample")
    p.add_argument("--checkpoint", help="with --data: the model (default: the shipped one)")
    p.add_argument("--out", default="out", help="output folder")
    p.add_argument("--prefix", default="render", help="file name prefix")
    p.add_argument("--topic", default=CLOUD_TOPIC, help="predicted cloud topic")
    p.add_argument("--stamp", type=int, help="anchor stamp (ns) to draw")
    p.add_argument(
        "--calibration",
        help="calibration YAML (default: the bag's /tf_static, else the file beside the bag)",
    )
    p.add_argument(
        "--cameras",
        help="cameras to draw, comma-separated, in this order (default: the bag's CameraInfo topics, "
        "nuScenes' order for its six)",
    )
    p.add_argument(
        "--path",
        type=parse_path,
        help="a path to draw as a corridor in the 3D view: 'x,y x,y ...' in base_frame (m), e.g. '0,0 30,0 50,8'",
    )
    p.add_argument("--half-width", type=float, default=1.2, help="with --path: the corridor's half-width (m)")


def parse_path(text: str) -> np.ndarray:
    """'x,y x,y ...' -> (N, 2) float64 (argparse type: a bad one is a usage error)."""
    try:
        xy = np.array([[float(v) for v in pair.split(",")] for pair in text.split()], np.float64)
    except ValueError:
        xy = np.zeros((0, 0))
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
        raise argparse.ArgumentTypeError(f"a path is two or more 'x,y' pairs separated by spaces, got {text!r}")
    return xy


def _bag_resolver(reader: Any, values: dict) -> tuple[Any, Any]:
    """(resolve, expand) of the remap preset the bag's camera topics match (replay's --inputs auto)."""
    from .replay import input_remapper

    remapper = input_remapper(reader, values, "auto", [])
    return remapper.resolve, remapper.expand


def bag_cameras(reader: Any) -> tuple[str, ...]:
    """The cameras of a bag: the token before `camera_info` of each CameraInfo topic, in the
    order the bag lists them (nuScenes' order when they are its six cameras)."""
    from osp_model.rig import CAMERA_NAMES

    names: dict[str, None] = {}
    for conn in reader.connections:
        parts = conn.topic.strip("/").split("/")
        if conn.msgtype.endswith("CameraInfo") and len(parts) >= 2:
            names.setdefault(parts[-2], None)
    return CAMERA_NAMES if set(names) == set(CAMERA_NAMES) else tuple(names)


def _messages(reader: Any, topic: str) -> list[tuple[int, Any]]:
    """(header stamp ns, message) of a topic, in bag order."""
    from ..conversions import stamp_to_ns

    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:  # rosbags reads every topic when given no connections
        return []
    out = []
    for conn, _, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        out.append((stamp_to_ns(msg.header.stamp), msg))
    return out


def bev_from_points(
    xyz: np.ndarray, labels: np.ndarray, scene_range=SCENE_RANGE, cell: float = VOXEL_SIZE
) -> np.ndarray:
    """(X, Y) label map of points: each column takes its highest point's label.

    Points stand for voxels of their own spacing (0.8 m PoIs cover 2x2 cells of 0.4 m), so
    each paints a square of that size; the spacing is read off the points' coordinates.
    """
    from osp_model.classes import FREE
    from osp_model.viz import point_spacing

    nx = int(round((scene_range[3] - scene_range[0]) / cell))
    ny = int(round((scene_range[4] - scene_range[1]) / cell))
    bev = np.full((nx, ny), FREE, np.uint8)
    if len(xyz) == 0:
        return bev
    k = max(1, int(round(point_spacing(xyz, cell) / cell)))
    order = np.argsort(xyz[:, 2])  # low first: higher points paint over
    # The cell holding the point (a hair of slack for points on a cell edge), then k - 1
    # more along each axis, (k - 1) // 2 of them before it.
    i0 = np.floor((xyz[order, 0] - scene_range[0]) / cell + 1e-3).astype(np.int64) - (k - 1) // 2
    j0 = np.floor((xyz[order, 1] - scene_range[1]) / cell + 1e-3).astype(np.int64) - (k - 1) // 2
    lab = labels[order]
    for di in range(k):
        for dj in range(k):
            i, j = i0 + di, j0 + dj
            ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
            bev[i[ok], j[ok]] = lab[ok]
    return bev


def corridor_band(path: np.ndarray, half_width: float, ground: float = -1.0) -> np.ndarray:
    """(K, 2, 3) left and right ground points of a corridor along a path (for `voxel_view`)."""
    from osp_model.corridor import stations

    _, pos, normal, _ = stations(path, float("inf"))
    z = np.full((len(pos), 1), ground)
    return np.stack([np.hstack([pos + normal * half_width, z]), np.hstack([pos - normal * half_width, z])], axis=1)


def write_maps(
    out: Path,
    prefix: str,
    title: str,
    xyz: np.ndarray,
    labels: np.ndarray,
    gt: tuple[np.ndarray, np.ndarray] | None,
    corridor: tuple[np.ndarray, float] | None = None,
) -> dict[str, Any]:
    """The bird's-eye pictures of a prediction and the 3D view; with ground truth (semantics,
    camera mask), the prediction masked as the ground truth is, beside it, and the error map.

    Writes `<prefix>_bev.png` (prediction, masked prediction, ground truth), `<prefix>_errors.png`
    and `<prefix>_3d.png` (`corridor`: a path (N, 2) and its half-width drawn in it)."""
    from osp_model.classes import FREE
    from osp_model.viz import (
        bev_image,
        bev_labels,
        error_image,
        error_legend,
        error_map,
        point_spacing,
        points_to_voxels,
        side_by_side,
        voxel_view,
    )

    shape = tuple(int(round((SCENE_RANGE[a + 3] - SCENE_RANGE[a]) / VOXEL_SIZE)) for a in range(3))
    panels = [("prediction (all PoIs)", bev_image(bev_from_points(xyz, labels)))]
    shown = set(np.unique(labels).tolist())
    res: dict[str, Any] = {"errors": None}
    if gt is not None:
        sem, mask = gt
        pred = points_to_voxels(xyz, labels, SCENE_RANGE, VOXEL_SIZE, shape)
        panels += [
            ("prediction (camera mask)", bev_image(bev_labels(pred, mask))),
            ("ground truth (camera mask)", bev_image(bev_labels(sem, mask))),
        ]
        shown |= set(np.unique(sem[mask]).tolist())
        code, counts = error_map(pred, sem, mask)
        res["errors"], res["error_counts"] = out / f"{prefix}_errors.png", counts
        errors = side_by_side(
            [("errors (camera mask)", error_image(code, mask))], title=title, key=error_legend(counts)
        )
        errors.save(res["errors"])
    res["bev"] = out / f"{prefix}_bev.png"
    side_by_side(panels, sorted(c for c in shown if c != FREE), title=title).save(res["bev"])
    band = corridor_band(*corridor) if corridor is not None else None
    res["view"] = out / f"{prefix}_3d.png"
    voxel_view(xyz, labels, point_spacing(xyz, VOXEL_SIZE), corridor=band).save(res["view"])
    return res


def render_bag(
    bag: str | Path,
    out: str | Path,
    prefix: str = "render",
    topic: str = CLOUD_TOPIC,
    stamp: int | None = None,
    calibration: str | None = None,
    cameras: tuple[str, ...] | None = None,
    corridor: tuple[np.ndarray, float] | None = None,
) -> dict[str, Any]:
    """Write the pictures (`write_maps`, and the cameras) for one stamp of a bag; returns what
    was drawn."""
    from osp_model.geometry import scale_intrinsics
    from osp_model.viz import overlay_points

    from ..bag_io import GT_MASK_TOPIC, GT_TOPIC, gt_grid, open_reader
    from ..conversions import camera_info_to_intrinsics, cloud_to_points, compressed_to_rgb
    from ..extrinsics import resolve_extrinsics
    from ..params import DEFAULTS
    from ..topics import camera_topics

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reader = open_reader(bag)
    try:
        cameras = tuple(cameras or bag_cameras(reader))
        clouds = dict(_messages(reader, topic))
        if not clouds:
            raise ValueError(f"{bag} has no messages on {topic}")
        gts = dict(_messages(reader, GT_TOPIC))
        masks = dict(_messages(reader, GT_MASK_TOPIC))
        if stamp is None:
            both = sorted(set(clouds) & set(gts) & set(masks))
            stamp = both[-1] if both else max(clouds)
        if stamp not in clouds:
            raise ValueError(f"no cloud on {topic} with stamp {stamp}")
        pred = cloud_to_points(clouds[stamp])
        xyz, labels = pred["xyz"], pred["label"]
        gt = None
        if stamp in gts and stamp in masks:
            g = cloud_to_points(gts[stamp])
            gt = gt_grid(g["xyz"], g["label"], cloud_to_points(masks[stamp])["xyz"])
        title = f"stamp {stamp / 1e9:.3f} s: {len(xyz)} predicted points"
        maps = write_maps(out, prefix, title, xyz, labels, gt, corridor)

        values = dict(DEFAULTS, cameras=list(cameras))  # the extrinsics these cameras need, no others
        cam_topics = {c: camera_topics(c, "compressed", *_bag_resolver(reader, values)) for c in cameras}
        seen = {c: (_messages(reader, t.image), _messages(reader, t.info)) for c, t in cam_topics.items()}
        seen = {c: m for c, m in seen.items() if m[0] and m[1]}
        # A bag of clouds only (osp replay without --copy-all) needs no extrinsics: maps only.
        extrinsics = resolve_extrinsics(Path(bag), reader, values, calibration, cam_topics)[0] if seen else None
        images, ks, exts, names = [], [], [], []
        for cam, (imgs, infos) in seen.items():
            t_img, img = min(imgs, key=lambda tm: abs(tm[0] - stamp))
            _, info = min(infos, key=lambda tm: abs(tm[0] - t_img))
            rgb = compressed_to_rgb(img) if hasattr(img, "format") else None
            if rgb is None:
                continue
            k, size = camera_info_to_intrinsics(info)
            if size != rgb.shape[:2]:
                k = scale_intrinsics(k, rgb.shape[1] / size[1], rgb.shape[0] / size[0])
            images.append(rgb)
            ks.append(k)
            exts.append(extrinsics.get(cam))
            names.append(cam)
        cam_path = None
        if images:
            cam_path = out / f"{prefix}_cameras.png"
            overlay_points(images, names, xyz, labels, np.stack(ks), np.stack(exts)).save(cam_path)
        return {"stamp": stamp, "points": len(xyz), **maps, "cameras": cam_path, "ground_truth": gt is not None}
    finally:
        reader.close()


def render_dataset_frame(
    data: str | Path, info: str, index: int, out: str | Path, prefix: str = "render", checkpoint: str | None = None
) -> dict[str, Any]:
    """Run a model on one data set frame and write the two pictures against its ground truth."""
    import torch

    from osp_model.checkpoint import load_model
    from osp_model.classes import FREE
    from osp_model.data.occ3d import Occ3DDataset, info_cameras, load_infos
    from osp_model.geometry import Cameras
    from osp_model.pois import grid_centers
    from osp_model.preprocess import denormalize
    from osp_model.rig import rig_mismatch
    from osp_model.shipped import shipped_for
    from osp_model.viz import overlay_points

    info_path = info if Path(info).is_absolute() or Path(info).exists() else Path(data) / info
    samples = load_infos(info_path)["infos"]
    if not 0 <= index < len(samples):
        raise ValueError(f"--index {index} outside the {len(samples)} samples of {info}")
    cameras = info_cameras(samples[index])
    path = checkpoint or shipped_for(cameras)
    model, _ = load_model(path)
    mismatch = rig_mismatch(model.trained_cameras, cameras)
    if mismatch:
        raise ValueError(f"{path}: {mismatch}")
    ds = Occ3DDataset(data, info, model.cfg, train=False)
    item = ds[index]
    sem = item["semantics"].numpy()
    mask = item["mask_camera"].numpy()
    idx = np.flatnonzero(mask.reshape(-1))
    xyz = grid_centers()[idx]
    cams = Cameras(item["intrinsics"][None], item["cam2ego"][None], tuple(model.cfg.image_size))
    with torch.inference_mode():
        pred = model.predict(model.encode(item["images"][None], cams), xyz)
    labels = pred.labels.numpy().astype(np.uint8)
    full = np.full(sem.size, FREE, np.uint8)
    full[idx] = labels
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    maps = write_maps(out, prefix, f"{Path(info).name} sample {index} ({item['token']})", xyz, labels, (sem, mask))
    occ = labels != FREE
    cam_path = out / f"{prefix}_cameras.png"
    overlay_points(
        list(denormalize(item["images"], model.cfg)),
        list(cameras),
        xyz[occ],
        labels[occ],
        item["intrinsics"].numpy(),
        item["cam2ego"].numpy(),
    ).save(cam_path)
    return {
        "stamp": item["token"],
        "points": int(occ.sum()),
        **maps,
        "cameras": cam_path,
        "ground_truth": True,
    }


def run(args: argparse.Namespace) -> int:
    if (args.bag is None) == (args.data is None):
        print("osp render: give a bag, or --data (a data set frame), not both", file=sys.stderr)
        return 2
    try:
        if args.data is not None:
            res = render_dataset_frame(args.data, args.info, args.index, args.out, args.prefix, args.checkpoint)
            print(f"osp render: sample {res['stamp']} ({res['points']} occupied points): wrote {wrote(res)}")
            return 0
        res = render_bag(
            args.bag,
            args.out,
            args.prefix,
            args.topic,
            args.stamp,
            args.calibration,
            tuple(c for c in (args.cameras or "").split(",") if c) or None,
            corridor=(args.path, args.half_width) if args.path is not None else None,
        )
    except (ValueError, OSError, RuntimeError, KeyError) as exc:  # CheckpointError is a RuntimeError
        print(f"osp render: {exc}", file=sys.stderr)
        return 2
    print(
        f"osp render: stamp {res['stamp']} ({res['points']} points): wrote {wrote(res)}"
        + ("" if res["cameras"] else " (no camera images in the bag)")
    )
    return 0


def wrote(res: dict[str, Any]) -> str:
    return ", ".join(str(res[k]) for k in ("bev", "errors", "view", "cameras") if res.get(k))
