"""The shipped checkpoints: each loads as the `tiny` preset and, on a held-out synthetic frame
(a scene of a split it was not trained on), beats the trivial baselines: the nuScenes model on
its rig, the any-rig model on rigs it never saw."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from osp_model.checkpoint import load_model
from osp_model.classes import FREE
from osp_model.geometry import Cameras
from osp_model.metrics import OccupancyMetric
from osp_model.pois import grid_centers
from osp_model.preprocess import prepare_images
from osp_model.shipped import SHIPPED_SCALE, anyrig_checkpoint, default_checkpoint

pytestmark = [pytest.mark.slow]

# The trivial baselines' tables are of the synth24 training split (data, not model): the stage-2 eval holds them.
EVAL_JSON = Path(__file__).resolve().parents[1] / "docs" / "shipped_model_eval_stage2.json"


def _frame_miou(model, rig, scene_seed_: int, scale: float) -> tuple[float, float, float]:
    """mIoU of `model` on keyframe 6 of a held-out scene rendered through `rig`, and of the two
    trivial baselines (the tables of EVAL_JSON) on the same voxels."""
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame

    tables = json.loads(EVAL_JSON.read_text())["baseline_tables"]
    scene = make_scene(scene_seed_, num_frames=7)
    frame = render_frame(scene, 6, scale=scale, rig=rig)  # a keyframe
    images, ks = prepare_images(list(frame.images), list(frame.intrinsics), model.cfg)
    cams = Cameras.from_numpy(ks.numpy(), frame.cam2ego, model.cfg.image_size)
    sem, mask = frame.gt.semantics, frame.gt.mask_camera.astype(bool)
    idx = np.flatnonzero(mask.reshape(-1))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.inference_mode():
            pred = model.predict(model.encode(images[None], cams), grid_centers()[idx])
    finally:
        torch.set_num_threads(threads)
    full = np.full(sem.size, FREE, np.int64)
    full[idx] = pred.labels.numpy()

    def miou(p):
        m = OccupancyMetric()
        m.update(p.reshape(sem.shape), sem, mask)
        return m.miou()

    most = miou(np.full(sem.shape, tables["most_frequent_class"]))
    layers = miou(np.broadcast_to(np.asarray(tables["height_layer_majority"])[None, None, :], sem.shape).copy())
    return miou(full), most, layers


def test_shipped_checkpoint_loads_and_beats_the_trivial_baselines():
    from osp_model.data.world import scene_seed
    from osp_model.rig import NUSCENES

    model, meta = load_model(default_checkpoint(), expect_preset="tiny")
    assert meta["step"] == meta["steps_total"] and meta["stored_dtype"] == "float16"  # a finished run, exported
    ours, most, layers = _frame_miou(model, NUSCENES, scene_seed(1, "heldout", 0), SHIPPED_SCALE)
    assert ours > 3 * max(most, layers), (ours, most, layers)  # the target of the shipped model
    assert ours > 0.15


def test_the_any_rig_model_beats_the_baselines_on_rigs_it_never_saw():
    from osp_model.data.world import scene_seed
    from osp_model.rig import load_rig, random_rig

    model, meta = load_model(anyrig_checkpoint())
    assert model.cfg.name == "tiny+custom" and model.cfg.embed_dim == 64  # tiny, --set camera_geometry=true
    assert model.trained_cameras is None and model.cfg.camera_geometry and not model.cfg.camera_embeds
    robot = load_rig(Path(__file__).resolve().parents[1] / "config" / "calibration_robot4.yaml")
    # a scene and rigs of seeds outside its training worlds (11 and 12)
    for rig, scale in ((robot, 0.5), (random_rig(2024), 0.5)):
        ours, most, layers = _frame_miou(model, rig, scene_seed(5, "heldout", 0), scale)
        assert ours > 3 * max(most, layers), (len(rig), ours, most, layers)
        assert ours > 0.15
