"""Table 13 of `osp bench` (issue 29): ~/query_path's latency by corridor size, against
decoding the whole 80 x 80 m grid and reading the same corridor out of it.

Both answers run in one process on one cached frame of the synthetic world (the shipped
model, or --checkpoint): the service's work as the node does it (request checks, corridor,
decoder at its points, first blocked station, the reply with its cloud), and the whole grid
decoded, each corridor point then taking the label of the grid voxel it falls in.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from osp_model.bench import BenchContext, Table, timed, timed_result

# A curve that stays inside the 40 m box, so that the whole grid can answer it too.
PATH_XY = [(1.0, 0.0), (12.0, 0.0), (22.0, 4.0), (30.0, 12.0), (34.0, 22.0), (35.0, 34.0)]
TARGETS = (1_000, 10_000, 50_000)


def _half_width_for(n: int, length: float) -> float:
    """The corridor half-width whose corridor along PATH_XY holds about n points (bisection)."""
    from osp_model.corridor import corridor_points

    def count(hw: float) -> int:
        return len(corridor_points(np.array(PATH_XY), hw, (0.2, 2.2), length).points)

    lo, hi = 0.05, 40.0
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if count(mid) < n else (lo, mid)
    return hi


def _pipeline(model: Any) -> Any:
    """A pipeline with one frame of a held-out scene encoded and cached."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame, scene_seed
    from osp_model.rig import CAMERA_NAMES
    from osp_model.shipped import SHIPPED_SCALE

    from ..calibration import YamlExtrinsics
    from ..conversions import rgb_to_compressed_msg
    from ..params import default_calibration_file
    from ..pipeline import OccupancyPipeline
    from ..sync import Frame, FrameSet

    frame = render_frame(make_scene(scene_seed(1, "val", 0), 1), 0, SHIPPED_SCALE, with_gt=False)
    pipe = OccupancyPipeline(
        model, YamlExtrinsics(default_calibration_file()), CAMERA_NAMES, pois=np.zeros((1, 3), np.float32)
    )
    for i, c in enumerate(CAMERA_NAMES):
        pipe.set_intrinsics(c, frame.intrinsics[i], frame.images.shape[1:3])
    stamp = frame.timestamp * 1000
    msgs = {c: Frame(c, stamp, rgb_to_compressed_msg(frame.images[i], "jpeg", 95)) for i, c in enumerate(CAMERA_NAMES)}
    pipe.process(FrameSet(stamp, msgs))
    return pipe


def _grid_answer(pipe: Any, grid: np.ndarray, lo: np.ndarray, voxel: float, shape: np.ndarray,
                 corridor: Any, min_confidence: float) -> Any:  # fmt: skip
    """The whole grid decoded, each corridor point then taking its grid voxel's label: the
    first blocked station as a planner without the service would find it."""
    from osp_model.classes import FREE
    from osp_model.corridor import first_blocked

    res = pipe.query(grid)
    idx = np.floor((corridor.points - lo) / voxel).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < shape), axis=1)  # the grid knows nothing past its box
    flat = np.ravel_multi_index(tuple(np.clip(idx, 0, shape - 1).T), tuple(shape))
    labels = np.where(inside, res.labels[flat], FREE)
    conf = np.where(inside, res.confidence[flat], 0.0)
    return first_blocked(corridor, labels, conf, min_confidence)


def _service(pipe: Any, req: Any, defaults: Any) -> Any:
    """~/query_path's work as the node does it, without DDS."""
    from osp_interfaces.srv import QueryPath

    from ..path_query import answer_path, fill_path_response, path_request

    checked = path_request(req, defaults)
    ans = answer_path(pipe, checked, np.eye(4), defaults)
    fill_path_response(QueryPath.Response(), ans, np.eye(4), "base_link")
    return ans


def _say(b: Any) -> str:
    return f"blocked at {b.arc:.1f} m (class {b.label})" if b.blocked else "free"


def table_path(ctx: BenchContext) -> Table:
    """~/query_path at about 1k, 10k and 50k corridor points, and the whole grid for the same answer."""
    import torch

    from osp_model.checkpoint import load_model
    from osp_model.corridor import corridor_points
    from osp_model.pois import grid_centers
    from osp_model.shipped import default_checkpoint

    from ..path_query import PathDefaults, query_path_request

    model, _ = load_model(ctx.checkpoint or default_checkpoint(), map_location=ctx.device)
    model.eval().to(ctx.device)
    torch.manual_seed(0)
    pipe = _pipeline(model)
    voxel = 0.8 if ctx.quick else 0.4
    lo = np.asarray(model.cfg.scene_range[:3], np.float64)
    grid = grid_centers(model.cfg.scene_range, voxel)
    shape = np.round((np.asarray(model.cfg.scene_range[3:]) - lo) / voxel).astype(np.int64)
    defaults = PathDefaults(max_points=10**6)
    length = 45.0
    t = Table(
        f"13. Planner corridor: ~/query_path against the whole grid ({model.cfg.name} checkpoint, cached frame, "
        f"path of {length:g} m inside the box, band 0.2-2.2 m, voxels 0.2 / 0.4 / 0.8 m along it)",
        [
            "corridor points",
            "half-width (m)",
            "service (ms)",
            f"whole {voxel} m grid (ms)",
            "grid / service",
            "answer (service)",
            "answer (grid)",
        ],  # fmt: skip
    )
    reps_grid = 1 if ctx.quick else max(1, ctx.repeats // 2)
    for n in TARGETS:
        hw = _half_width_for(n, length)
        corridor = corridor_points(np.array(PATH_XY), hw, (0.2, 2.2), length)
        req = query_path_request(PATH_XY, hw)
        req.max_length = length
        t_service, ans = timed_result(lambda req=req: _service(pipe, req, defaults), ctx.repeats, ctx.device)
        t_grid, grid_blocked = timed_result(
            lambda c=corridor: _grid_answer(pipe, grid, lo, voxel, shape, c, defaults.min_confidence),
            reps_grid, ctx.device, warmup=0,
        )  # fmt: skip
        t.rows.append([f"{len(corridor.points):,}", f"{hw:.2f}", f"{1e3 * t_service:.0f}", f"{1e3 * t_grid:.0f}",
                       f"{t_grid / t_service:.1f}x", _say(ans.blocked), _say(grid_blocked)])  # fmt: skip
    t_points = timed(lambda: pipe.query(grid[:1000]), ctx.repeats, ctx.device)
    t.notes.append(
        f"service = request checks, corridor, decoder at its points, first blocked station, reply and cloud "
        f"(osp_ros/path_query.py, as the node runs it, without DDS); the whole grid is {len(grid):,} points "
        f"decoded, then each corridor point takes its grid voxel's label; 1,000 bare decoder points take "
        f"{1e3 * t_points:.0f} ms"
    )
    t.notes.append(
        "the two answers differ where the corridor's finer voxels (0.2 m near the ego) see what the grid's "
        "coarser ones average away; past the 40 m box only the corridor can answer at all"
    )
    if ctx.quick:
        t.notes.append("--quick: the whole grid at 0.8 m (1/8 of the standard 0.4 m grid's points), one repeat")
    return t
