"""The shipped checkpoint: it loads as the `tiny` preset and, on a held-out synthetic frame
(a scene of a split it was not trained on), beats the trivial baselines."""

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
from osp_model.shipped import SHIPPED_SCALE, default_checkpoint

pytestmark = [pytest.mark.slow]

EVAL_JSON = Path(__file__).resolve().parents[1] / "docs" / "shipped_model_eval.json"


def test_shipped_checkpoint_loads_and_beats_the_trivial_baselines():
    from osp_model.data.scene import make_scene
    from osp_model.data.world import render_frame, scene_seed

    model, meta = load_model(default_checkpoint(), expect_preset="tiny")
    assert meta["seed"] == 0 and meta["step"] == meta["steps_total"]
    tables = json.loads(EVAL_JSON.read_text())["baseline_tables"]

    scene = make_scene(scene_seed(1, "heldout", 0), num_frames=7)
    frame = render_frame(scene, 6, scale=SHIPPED_SCALE)  # a keyframe, at the training scale
    images, ks = prepare_images(list(frame.images), list(frame.intrinsics), model.cfg)
    cams = Cameras.from_numpy(ks.numpy(), frame.cam2ego, model.cfg.image_size)
    sem, mask = frame.gt.semantics, frame.gt.mask_camera.astype(bool)
    idx = np.flatnonzero(mask.reshape(-1))
    torch.set_num_threads(2)
    with torch.inference_mode():
        pred = model.predict(model.encode(images[None], cams), grid_centers()[idx])
    full = np.full(sem.size, FREE, np.int64)
    full[idx] = pred.labels.numpy()

    def miou(p):
        m = OccupancyMetric()
        m.update(p.reshape(sem.shape), sem, mask)
        return m.miou()

    ours = miou(full)
    most = miou(np.full(sem.shape, tables["most_frequent_class"]))
    layers = miou(np.broadcast_to(np.asarray(tables["height_layer_majority"])[None, None, :], sem.shape).copy())
    assert ours > 3 * max(most, layers), (ours, most, layers)  # the target of the shipped model
    assert ours > 0.15
