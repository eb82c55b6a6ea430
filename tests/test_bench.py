"""`osp bench`: the tables' own consistency (not speed: timings are never asserted)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch

from osp_model import bench
from osp_model.checkpoint import load_model
from osp_model.data.occ3d import Occ3DDataset
from osp_model.data.world import generate_split
from osp_model.evaluate import evaluate
from osp_model.shipped import default_checkpoint

pytestmark = [pytest.mark.slow]


def _args(**kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    ns = p.parse_args([])
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


def test_table_markdown_layout() -> None:
    t = bench.Table("9. Example", ["a", "b"], rows=[["1", "2"]], notes=["a note"])
    assert t.markdown() == "### 9. Example\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n- a note\n"


def test_unknown_tables_and_a_missing_gpu_are_refused(monkeypatch, capsys, tmp_path: Path) -> None:
    assert bench.run(_args(tables="decoder,nonsense", out="")) == 2
    assert "unknown tables ['nonsense']" in capsys.readouterr().out
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert bench.run(_args(device="cuda", out=str(tmp_path / "b.md"))) == 2
    assert "torch sees no CUDA device" in capsys.readouterr().out
    assert not (tmp_path / "b.md").exists()


def test_a_subset_of_tables_never_replaces_the_full_file(monkeypatch, capsys, tmp_path: Path) -> None:
    fake = {n: (lambda ctx, n=n: bench.Table(f"{n}. Fake", ["x"], rows=[[n]])) for n in ("1", "2")}
    monkeypatch.setattr(bench, "TABLES", fake)
    monkeypatch.chdir(tmp_path)
    full = tmp_path / "docs" / "benchmarks.md"
    assert bench.run(_args(tables="1")) == 0
    assert not full.exists() and "markdown on stdout only" in capsys.readouterr().out
    assert bench.run(_args(tables="2", out=str(tmp_path / "two.md"))) == 0
    assert "### 2. Fake" in (tmp_path / "two.md").read_text() and not full.exists()
    assert bench.run(_args(tables="1,2")) == 0
    text = full.read_text()
    assert "### 1. Fake" in text and "### 2. Fake" in text


def test_gated_table_agrees_with_osp_eval_on_the_same_frame(tmp_path: Path) -> None:
    generate_split(tmp_path, "val", num_scenes=1, seed=1, scale=0.18, frames_per_scene=1, keyframes_only=True)
    ctx = bench.BenchContext(torch.device("cpu"), quick=False, repeats=1, data=str(tmp_path))
    table = bench.table_gated_inference(ctx)
    labels = ["full (none)", "threshold 0.8", "threshold 0.9", "threshold 0.95", "top-k shares 0.001 / 0.2"]
    assert [r[0] for r in table.rows] == labels
    work = [float(r[1]) for r in table.rows]
    assert work[0] == 1.0 and 0 < work[1] <= work[2] <= work[3] <= 1.0  # a higher bar lets fewer points leave early
    # The official shares: about 0.1 % leave after layer 1 and 20 % after layer 2 (per chunk).
    assert work[4] == pytest.approx((0.001 + 2 * 0.2 + 3 * 0.799) / 3, abs=2e-3)
    model, _ = load_model(default_checkpoint())
    ds = Occ3DDataset(tmp_path, tmp_path / "infos_val.json", model.cfg, train=False)
    for row, th in ((table.rows[0], None), (table.rows[2], 0.9), (table.rows[4], (0.001, 0.2))):
        gate = {"exit_shares": th} if isinstance(th, tuple) else {"threshold": th}
        res = evaluate(model, ds, torch.device("cpu"), **gate)
        # exact: the table and evaluate make the same predict calls on the same frame in this process
        assert row[4] == f"{res['model']['mIoU']:.2f}"
        assert float(row[1]) == pytest.approx(res["work_fraction"], abs=1e-3)
    # the change is of the unrounded mIoUs: within a rounding step of the printed ones
    assert abs(float(table.rows[2][5]) - (float(table.rows[2][4]) - float(table.rows[0][4]))) <= 0.0101


def test_ego_motion_table_scores_the_same_frames_with_and_without(monkeypatch) -> None:
    from osp_model.data.scene import make_scene
    from osp_model.data.world import camera_time_offsets, scene_seed
    from osp_ros.tools import bench_motion
    from osp_ros.tools.bench import TABLES

    assert TABLES["motion"].__name__ == "_table_ego_motion"  # `osp bench --tables motion`
    (index, frame) = bench_motion._frames(quick=True)[0]
    own = make_scene(scene_seed(1, "val", index), bench_motion.SCENE_FRAMES).ego_track[2]
    assert own > 0  # a moving ego: the compensation has something to do
    monkeypatch.setattr(bench_motion, "_frames", lambda quick: [(index, frame)])
    table = bench_motion.table_ego_motion(bench.BenchContext(torch.device("cpu"), quick=True, repeats=1))
    assert [r[0] for r in table.rows] == [f"the scenes' own ({own:.1f} m/s mean)", "15 m/s (15.0 m/s mean)"]
    late = camera_time_offsets()["CAM_FRONT_LEFT"] * 1e-6  # the largest shift: the last camera's travel
    for row, speed in zip(table.rows, (own, 15.0), strict=True):
        without, with_ = float(row[1]), float(row[2])
        # the change is of the unrounded mIoUs: within a rounding step of the printed ones
        assert abs(float(row[3]) - (with_ - without)) <= 0.0101 and 0 < without < 100 and 0 < with_ < 100
        assert float(row[5].split()[0]) == pytest.approx(speed * late, abs=0.02)


def test_path_table_sizes_its_corridors_and_answers_with_both() -> None:
    from osp_model.corridor import corridor_points
    from osp_ros.tools import bench_path
    from osp_ros.tools.bench import TABLES

    assert TABLES["path"].__name__ == "_table_path"  # `osp bench --tables path`
    table = bench_path.table_path(bench.BenchContext(torch.device("cpu"), quick=True, repeats=1))
    assert len(table.rows) == len(bench_path.TARGETS)
    for row, target in zip(table.rows, bench_path.TARGETS, strict=True):
        n, hw = int(row[0].replace(",", "")), bench_path._half_width_for(target, 45.0)
        assert row[1] == f"{hw:.2f}"
        # the bisected half-width gives the smallest corridor of at least the target (counts step
        # with whole voxels across, so the nearest is up to a station's worth over)
        assert target <= n < 1.5 * target
        assert len(corridor_points(bench_path.np.array(bench_path.PATH_XY), hw, (0.2, 2.2), 45.0).points) == n
        for answer in row[5:7]:
            assert answer == "free" or answer.startswith("blocked at ")
        assert float(row[4].rstrip("x")) > 0
