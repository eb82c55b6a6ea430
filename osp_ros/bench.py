"""`osp bench` with the tables that need ROS: osp_model's tables plus the node pipeline.

osp_model never imports ROS, so the node's share of the work is measured here and added
to the same registry before the shared `run` prints and writes the tables.
"""

from __future__ import annotations

import argparse

import numpy as np

from osp_model import bench as _bench
from osp_model.bench import BenchContext, Table, rig_cameras, timed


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
    from osp_model.preprocess import prepare_images

    from .conversions import compressed_to_rgb, label_colors, points_to_cloud, rgb_to_compressed_msg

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
    t = Table("6. Node pipeline overhead (tiny preset, six 800x450 JPEGs, no subscriber)", ["PoIs", "model (s)", "decode (ms)", "pack (ms)", "publish (ms)", "overhead / model"])
    try:
        decode = timed(lambda: [compressed_to_rgb(m) for m in msgs], ctx.repeats, ctx.device)
        rgb = [compressed_to_rgb(m) for m in msgs]
        for n in (20_000, 200_000):
            pts = _bench._visible_points(cfg, n)

            def model_step():
                x, _ = prepare_images(rgb, list(frame.intrinsics), cfg)
                with torch.inference_mode():
                    return model.predict(model.encode(x[None].to(ctx.device), cams), pts)

            t_model = timed(model_step, max(1, ctx.repeats // 2) if n > 50_000 else ctx.repeats, ctx.device)
            labels = rng.integers(0, 17, n).astype(np.uint8)
            conf = rng.random(n).astype(np.float32)
            xyz = pts.numpy()
            pack = timed(lambda: points_to_cloud(xyz, Header(frame_id="base_link"), label=labels, confidence=conf, rgb=label_colors(labels)), ctx.repeats, ctx.device)
            cloud = points_to_cloud(xyz, Header(frame_id="base_link"), label=labels, confidence=conf, rgb=label_colors(labels))
            publish = timed(lambda: pub.publish(cloud), ctx.repeats, ctx.device)
            share = (decode + pack + publish) / t_model
            t.rows.append([f"{n:,}", f"{t_model:.2f}", f"{1000 * decode:.1f}", f"{1000 * pack:.1f}", f"{1000 * publish:.1f}", f"{share:.1%}"])
            t.notes.append(f"{n:,} PoIs: overhead {share:.1%} of model time (target <= 5%: {'met' if share <= 0.05 else 'MISSED'})")
        t.notes.append("model = preprocess + backbone + decoder at the PoIs; publish has no subscriber (serialisation and the DDS write)")
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    return t


TABLES = dict(_bench.TABLES, node=table_node_pipeline)


def add_arguments(p: argparse.ArgumentParser) -> None:
    _bench.TABLES.update(TABLES)  # so that the --tables help and default list name them all
    _bench.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    _bench.TABLES.update(TABLES)
    return _bench.run(args)
