"""Issue 29's proof paths with the shipped model, on each keyframe of the fixture drive, through
the node's pipeline with the footprint of a nuScenes-sized car (tests/helpers/path_proof.py;
tests/test_path_query.py holds the same geometry with a ground-truth oracle). What the shipped
model must never do: miss the car ahead (a late or free answer on the path through it), or
block the path that curves around it. Where it still falls short of the whole proof (the
right class within one voxel, the path beside free) is in docs/shipped_model.md."""

import pytest

from osp_model.checkpoint import load_model
from osp_model.classes import CLASS_NAMES
from osp_model.shipped import default_checkpoint

from helpers.path_proof import KEYFRAMES, proof_answers

pytestmark = [pytest.mark.slow]


@pytest.fixture(scope="module")
def answers():
    model, _ = load_model(default_checkpoint(), expect_preset="tiny")
    return proof_answers(model.eval())


def test_the_path_through_the_car_ahead_never_misses_it(answers) -> None:
    assert [a.keyframe for a in answers] == list(KEYFRAMES)
    for a in answers:
        blocked, arc, label, _ = a.through
        assert 10.0 < a.near_face < 20.0  # the fixture world's car ahead in the ego's lane
        # blocked before the car's near face or within one corridor voxel (0.4 m) past it
        assert blocked and arc <= a.near_face + 0.4 + 1e-6, (a.keyframe, blocked, arc, CLASS_NAMES[label])


def test_the_path_around_the_car_is_free(answers) -> None:
    for a in answers:
        blocked, arc, label, _ = a.around
        assert not blocked, (a.keyframe, arc, CLASS_NAMES[label])
