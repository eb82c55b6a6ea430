"""`osp bench` with the tables that need ROS: osp_model's tables plus the node pipeline.

osp_model never imports ROS, so the node's share of the work is measured here and added
to the same registry before the shared `run` prints and writes the tables.
"""

from __future__ import annotations

import argparse
import os
from functools import partial

import numpy as np

from osp_model import bench as _bench
from osp_model.bench import BenchContext, Table, rig_cameras, timed, timed_result
from osp_model.deformable_attention import ATTENTION_ENV


def _model_step(model, rgb, intrinsics, cams, pts, device):
    """One frame as the node runs it: preprocess, encode, predict."""
    import torch

    from osp_model.preprocess import prepare_images

    x, _ = prepare_images(rgb, list(intrinsics), model.cfg)
    with torch.inference_mode():
        return model.predict(model.encode(x[None].to(device), cams), pts)


def table_node_pipeline(ctx: BenchContext) -> Table:
    """Decode six CompressedImages, pack a PointCloud2, publish it: their share of model time."""
    import rclpy
    import torch
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from osp_model.config import get_preset
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame
    from osp_model.model import OSP

    from ..conversions import compressed_to_rgb, label_colors, points_to_cloud, rgb_to_compressed_msg

    cfg = get_preset("tiny")
    torch.manual_seed(0)
    model = OSP(cfg).eval().to(ctx.device)
    frame = render_frame(make_scene(11, num_frames=1), 0, scale=0.5, with_gt=False)  # six 800x450 images
    msgs = [rgb_to_compressed_msg(img, quality=90) for img in frame.images]
    cams = rig_cameras(cfg, ctx.device)
    rng = np.random.default_rng(0)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("osp_bench", context=context)
    pub = node.create_publisher(PointCloud2, "~/bench_cloud", 1)
    t = Table(
        "6. Node pipeline overhead (tiny preset, six 800x450 JPEGs, no subscriber)",
        ["PoIs", "model (s)", "decode (ms)", "pack (ms)", "publish (ms)", "overhead / model"],
    )
    try:
        decode = timed(lambda: [compressed_to_rgb(m) for m in msgs], ctx.repeats, ctx.device)
        rgb = [compressed_to_rgb(m) for m in msgs]
        for n in (20_000, 200_000):
            pts = _bench._visible_points(cfg, n)

            t_model = timed(
                partial(_model_step, model, rgb, frame.intrinsics, cams, pts, ctx.device),
                max(1, ctx.repeats // 2) if n > 50_000 else ctx.repeats,
                ctx.device,
            )
            labels = rng.integers(0, 17, n).astype(np.uint8)
            conf = rng.random(n).astype(np.float32)
            xyz = pts.numpy()
            cloud_args = (xyz, Header(frame_id="base_link"))
            cloud_kw = dict(label=labels, confidence=conf, rgb=label_colors(labels))
            pack, cloud = timed_result(partial(points_to_cloud, *cloud_args, **cloud_kw), ctx.repeats, ctx.device)
            publish = timed(partial(pub.publish, cloud), ctx.repeats, ctx.device)
            share = (decode + pack + publish) / t_model
            t.rows.append(
                [
                    f"{n:,}",
                    f"{t_model:.2f}",
                    f"{1000 * decode:.1f}",
                    f"{1000 * pack:.1f}",
                    f"{1000 * publish:.1f}",
                    f"{share:.1%}",
                ]
            )
            t.notes.append(
                f"{n:,} PoIs: overhead {share:.1%} of model time (target <= 5%: {'met' if share <= 0.05 else 'MISSED'})"
            )
        t.notes.append(
            "model = preprocess + backbone + decoder at the PoIs; publish has no subscriber (serialisation "
            "and the DDS write)"
        )
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    return t


def _replay_once(ctx: BenchContext, params: dict, tmp: str, name: str):
    """`osp replay` of the fixture drive with these parameter overrides; (wall s, stats)."""
    import contextlib
    import io
    import time

    from msg_fixtures import DRIVE_SMALL

    from .replay import ReplayOptions, replay

    options = ReplayOptions(
        in_bag=str(DRIVE_SMALL),
        out_bag=os.path.join(tmp, name),
        params_overrides=params,
        checkpoint=ctx.checkpoint,
        progress=False,
    )
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc, stats = replay(options)
    if rc != 0:
        raise RuntimeError(f"osp replay failed with exit status {rc}")
    return time.perf_counter() - t0, stats


def _replay_row(ctx: BenchContext, path: str, label: str, name: str, params: dict, tmp: str):
    """One `osp replay` on attention path `path`: (table row, sets/s after the first set, median
    PoIs the cameras saw)."""
    import statistics

    # Today's path is the hit path with the fp32 backbone; the new one the fused path with the
    # backbone runtime the node picks by default.
    runtime = "fp32" if path == "hits" else "auto"
    params = dict(params, model={"device": ctx.device.type, "backbone_runtime": runtime})
    saved = os.environ.get(ATTENTION_ENV)
    os.environ[ATTENTION_ENV] = path  # the node's pipeline picks its path from the environment
    try:
        wall, st = _replay_once(ctx, params, tmp, name)
    finally:
        if saved is None:
            os.environ.pop(ATTENTION_ENV, None)
        else:
            os.environ[ATTENTION_ENV] = saved
    ms = sorted(1000 * v for v in st.latency_s)
    p90 = ms[min(len(ms) - 1, int(round(0.9 * (len(ms) - 1))))]
    stage = {k: 1000 * statistics.median(v) for k, v in st.stage_s.items()}
    rate = st.published / st.loop_s if st.loop_s else 0.0
    steady = st.steady_rate or 0.0
    row = [
        f"{path}, {st.backbone_runtime} backbone",
        f"{label}: {statistics.median(st.observed):,.0f}",
        f"{st.published}",
        f"{rate:.2f}",
        f"{steady:.2f}",
        f"{statistics.median(ms):.0f}",
        f"{p90:.0f}",
        f"{ms[-1]:.0f}",
        f"{stage.get('decode_images', 0):.0f}",
        f"{stage.get('encode', 0):.0f}",
        f"{stage.get('decode_points', 0):.0f}",
        f"{stage.get('pack', 0):.0f}",
        f"{wall:.1f}",
    ]
    return row, steady, statistics.median(st.observed)


def table_end_to_end(ctx: BenchContext) -> Table:
    """`osp replay` of the fixture drive with the shipped model: sets per second, latency per set."""
    import tempfile

    import yaml

    from ..params import default_params_file

    region = yaml.safe_load(default_params_file().with_name("region_40m.params.yaml").read_text())["/**"][
        "ros__parameters"
    ]
    paths = _bench._paths(ctx)
    new = paths[-1]
    cases = [(p, "40 x 40 m grid (config/region_40m.params.yaml)", "region_40m", region) for p in paths]
    # --quick: the default grid on the new path only (today's takes ~30 s there).
    cases += [(p, "80 x 80 m visible grid (the default)", "default", {}) for p in paths if p == new or not ctx.quick]
    t = Table(
        "7. End to end: `osp replay` of the fixture drive (18 sets of six 384x216 JPEGs), shipped model",
        [
            "path",
            "PoIs: median the cameras see",
            "sets",
            "sets/s",
            "sets/s after the first",
            "latency median (ms)",
            "p90 (ms)",
            "max (ms)",
            "images (ms)",
            "backbone (ms)",
            "decoder (ms)",
            "pack (ms)",
            "command (s)",
        ],
    )
    rates, observed = {}, {}
    with tempfile.TemporaryDirectory(prefix="osp-bench-") as tmp:
        for path, label, name, params in cases:
            row, rates[name, path], observed[name, path] = _replay_row(ctx, path, label, f"{name}-{path}", params, tmp)
            t.rows.append(row)
    r = rates["region_40m", new]
    if new != "hits":
        ratio = r / rates["region_40m", "hits"]
        t.notes.append(
            f"20,000 PoIs: {new} {r:.2f} sets/s after the first set, {ratio:.2f}x today's path (hits, fp32 "
            "backbone) in the same run "
            f"(target >= 3x: {'met' if ratio >= 3 else 'MISSED'})"
        )
    else:
        t.notes.append(f"20,000 PoIs: {r:.2f} sets/s after the first set (the fused path is not available here)")
    d = rates["default", new]
    t.notes.append(
        f"default visible grid ({observed['default', new]:,.0f} PoIs the cameras see, median): {new} {d:.2f} "
        f"sets/s after the first set (target >= 2: {'met' if d >= 2 else 'MISSED'})"
    )
    t.notes.append(
        "sets/s = clouds written / wall time of the replay loop (bag read, JPEG decode, model, bag write); "
        "the first set also pays torch's one-off warm-up (its latency is the max); command = the whole run "
        "with imports and model load"
    )
    t.notes.append(
        "the stage columns are medians per set: images = JPEG decode + resize + normalise, backbone = "
        "ResNet-18 + FPN + value maps, decoder = the point decoder at the PoIs the cameras see"
    )
    t.notes.append(
        "backbone: fp32 = eager float32 (today's), bf16 = channels_last under bfloat16 autocast, what "
        "model.backbone_runtime auto picks where the CPU has native bfloat16 (AMX / AVX512-BF16)"
    )
    return t


TABLES = dict(_bench.TABLES, node=table_node_pipeline, replay=table_end_to_end)


def add_arguments(p: argparse.ArgumentParser) -> None:
    _bench.TABLES.update(TABLES)  # so that the --tables help and default list name them all
    _bench.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    _bench.TABLES.update(TABLES)
    return _bench.run(args)


def _table_ego_motion(ctx: BenchContext) -> Table:
    """Table 10, ego-motion compensation (issue 17): in osp_ros/tools/bench_motion.py."""
    from .bench_motion import table_ego_motion

    return table_ego_motion(ctx)


TABLES["motion"] = _table_ego_motion


def _table_path(ctx: BenchContext) -> Table:
    """Table 13, ~/query_path against the whole grid (issue 29): in osp_ros/tools/bench_path.py."""
    from .bench_path import table_path

    return table_path(ctx)


TABLES["path"] = _table_path
