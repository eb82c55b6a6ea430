"""Training and evaluation on a tiny generated world: loss goes down, resume, DDP, eval."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from osp_model.checkpoint import load_model, read_checkpoint
from osp_model.rig import CAMERA_NAMES

from helpers.timing import scaled

pytestmark = [pytest.mark.slow]

SMALL = [
    "--set",
    "embed_dim=32",
    "--set",
    "num_heads=2",
    "--set",
    "num_points=2",
    "--set",
    "ffn_dim=64",
    "--set",
    "pos_feats=8",
    "--set",
    "image_size=[64,128]",
]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from osp_model.data.world import generate_split

    root = tmp_path_factory.mktemp("world")
    generate_split(root, "train", num_scenes=1, seed=5, scale=0.1, frames_per_scene=12, keyframes_only=True)
    generate_split(root, "val", num_scenes=1, seed=5, scale=0.1, frames_per_scene=7, keyframes_only=True)
    return root


def _osp(*args, env_extra=None, timeout=600):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "osp_ros.cli", *args], capture_output=True, text=True, env=env, timeout=scaled(timeout)
    )


def _losses(out):
    with open(out / "train_log.jsonl") as f:
        return [json.loads(line)["loss"] for line in f]


def test_short_training_lowers_the_loss_and_resumes(world, tmp_path):
    out = tmp_path / "run"
    common = [
        "train",
        "--data",
        str(world),
        "--info",
        "infos_train.json",
        "--out",
        str(out),
        "--points",
        "2000",
        "--lr",
        "2e-3",
        "--backbone-lr-mult",
        "1",
        "--warmup-steps",
        "5",
        "--no-progress",
        "--ckpt-every",
        "10",
        *SMALL,
    ]
    r = _osp(*common, "--steps", "40")
    assert r.returncode == 0, r.stderr[-2000:]
    losses = _losses(out)
    assert len(losses) == 40
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.8 * first, (first, last)
    ck = read_checkpoint(out / "final.pt")
    assert ck["step"] == 40 and ck["meta"]["points"] == 2000 and ck["config"]["embed_dim"] == 32
    model, meta = load_model(out / "final.pt")
    assert model.cfg.image_size == (64, 128)
    # camera embeddings by slot: the checkpoint names the rig they are for, the node checks it
    assert meta["cameras"] == list(CAMERA_NAMES) and model.trained_cameras == CAMERA_NAMES
    # Resume from the last checkpoint for 5 more steps: the log continues at step 41.
    r = _osp(*common, "--steps", "45", "--resume", "auto")
    assert r.returncode == 0, r.stderr[-2000:]
    with open(out / "train_log.jsonl") as f:
        steps = [json.loads(line)["step"] for line in f]
    assert steps[-5:] == [41, 42, 43, 44, 45]
    assert read_checkpoint(out / "final.pt")["step"] == 45


def test_ddp_two_processes_on_cpu(world, tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_port",
        str(29500 + os.getpid() % 1000),
        "-m",
        "osp_ros.cli",
        "train",
        "--data",
        str(world),
        "--out",
        str(out),
        "--steps",
        "4",
        "--points",
        "500",
        "--no-progress",
        "--warmup-steps",
        "1",
        *SMALL,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=scaled(600))
    assert r.returncode == 0, r.stderr[-3000:]
    ck = read_checkpoint(out / "final.pt")
    assert ck["meta"]["world_size"] == 2 and ck["step"] == 4
    assert "world size 2" in r.stdout


def test_eval_reports_miou_baselines_and_json(world, tmp_path):
    out = tmp_path / "run"
    r = _osp(
        "train", "--data", str(world), "--out", str(out), "--steps", "3", "--points", "500", "--no-progress",
        "--near", "0.25", "--edge", "0.1", "--edge-width", "2", "--edge-sides", "both",
        "--ray", "0.1", "--ray-sides", "both", *SMALL,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    meta = read_checkpoint(out / "final.pt")["meta"]
    assert (meta["near"], meta["near_radius"], meta["balance"]) == (0.25, 10.0, 0.0)
    assert (meta["edge"], meta["edge_width"], meta["edge_sides"]) == (0.1, 2, "both")
    assert (meta["ray"], meta["ray_sides"]) == (0.1, "both")
    js = tmp_path / "eval.json"
    r = _osp(
        "eval",
        "--checkpoint",
        str(out / "final.pt"),
        "--data",
        str(world),
        "--info",
        "infos_val.json",
        "--train-info",
        "infos_train.json",
        "--json",
        str(js),
    )
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(js.read_text())
    assert res["frames"] == 2
    assert 0.0 <= res["model"]["mIoU"] <= 100.0
    assert res["model"]["voxels"] > 1000
    for name in ("most_frequent_class", "height_layer_majority"):
        assert res[name]["voxels"] == res["model"]["voxels"]
    assert "mIoU" in r.stdout and "baseline height_layer_majority" in r.stdout
    # A region restricts the scored voxels.
    r = _osp(
        "eval",
        "--checkpoint",
        str(out / "final.pt"),
        "--data",
        str(world),
        "--info",
        "infos_val.json",
        "--region",
        "20",
        "--corridor",
        "0.6",
        "3.0",
        "--json",
        "-",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    reg = json.loads(r.stdout[r.stdout.index("{") :])
    assert 0 < reg["model"]["voxels"] < res["model"]["voxels"]
    # The lane corridor: one scored corridor per frame, each with one outcome.
    lane = reg["corridor"]
    assert (lane["corridors"], len(lane["per_frame"]), lane["start"], lane["half_width"]) == (2, 2, 3.0, 0.6)
    assert sum(lane[k] for k in ("found", "early", "late", "free", "phantom")) == 2
    assert "corridor" not in res and "lane corridor (half-width 0.6 m from x = 3 m)" in r.stdout


def test_eval_refuses_a_bad_checkpoint(world, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = _osp("eval", "--checkpoint", str(bad), "--data", str(world))
    assert r.returncode == 2 and "cannot read" in r.stderr
