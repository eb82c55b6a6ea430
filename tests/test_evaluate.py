"""osp eval's lane corridor answers as the node's query does: unseen points are unobserved."""

from __future__ import annotations

import numpy as np
import torch

from osp_model.classes import IGNORE_INDEX
from osp_model.evaluate import observed_predict
from osp_model.geometry import Cameras
from osp_model.model import OSP
from osp_model.rig import rig_arrays

from helpers.model import SMALL


def test_points_no_camera_sees_are_unobserved_and_the_rest_as_predict() -> None:
    torch.manual_seed(0)
    model = OSP(SMALL).eval()
    k, t, _ = rig_arrays(128 / 1600)
    k[:, 1] *= 64 / (900 * 128 / 1600)
    with torch.no_grad():
        memory = model.encode(torch.randn(1, 6, 3, *SMALL.image_size), Cameras.from_numpy(k, t, SMALL.image_size))
    # 10 m ahead at 1 m is in CAM_FRONT's view; right under the roof of the ego, 5 m up, and
    # 0.5 m in front of the front camera at road level no camera sees.
    pts = np.array([[10.0, 0.0, 1.0], [0.5, 0.0, 5.0], [2.2, 0.0, 0.0], [0.0, 12.0, 1.0]], np.float32)
    labels, conf = observed_predict(model, memory, pts)
    assert labels.shape == conf.shape == (4,)
    assert labels[1] == labels[2] == IGNORE_INDEX and conf[1] == conf[2] == 0.0
    seen = model.predict(memory, torch.as_tensor(pts[[0, 3]]))
    assert labels[[0, 3]].tolist() == seen.labels.tolist() and np.all(conf[[0, 3]] > 0)
    np.testing.assert_allclose(conf[[0, 3]], seen.confidence.numpy(), rtol=1e-5)
