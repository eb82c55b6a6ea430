"""Issue 29's proof paths with the shipped model, on each keyframe of the fixture drive, through
the node's pipeline with the footprint of a nuScenes-sized car (tests/helpers/path_proof.py;
tests/test_path_query.py holds the same geometry with a ground-truth oracle): the path through
the car ahead finds it within one voxel of its near face, as a car; the paths beside it and
around it are free. docs/shipped_model.md ("The lane ahead") has the answers and how the
shipped model was chosen."""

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


def test_the_path_through_the_car_ahead_finds_it_within_one_voxel(answers) -> None:
    assert [a.keyframe for a in answers] == list(KEYFRAMES)
    for a in answers:
        blocked, arc, label, _ = a.through
        assert 10.0 < a.near_face < 20.0  # the fixture world's car ahead in the ego's lane
        # one corridor voxel (0.4 m) either side of the car's near face, and a car
        assert blocked and abs(arc - a.near_face) <= 0.4 + 1e-6, (a.keyframe, blocked, arc, CLASS_NAMES[label])
        assert CLASS_NAMES[label] == "car", (a.keyframe, arc, CLASS_NAMES[label])


def test_the_paths_beside_and_around_the_car_are_free(answers) -> None:
    for a in answers:
        for name, (blocked, arc, label, _) in (("beside", a.beside), ("around", a.around)):
            assert not blocked, (a.keyframe, name, arc, CLASS_NAMES[label])
