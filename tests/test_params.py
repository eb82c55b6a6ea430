"""osp_ros.params: check_value, and the node's set-parameters callback built on it (no graph)."""

from __future__ import annotations

import math
from types import SimpleNamespace

from hypothesis import example, given, settings
from hypothesis import strategies as st

from osp_ros.occupancy_node import OccupancyNode
from osp_ros.params import DEFAULTS, PARAMS, check_value
from osp_ros.poi_params import MODES, PARAM_NAMES, validate_poi_params

from helpers.strategies import CASES, junk

# -- bad input, parameters: generated cases (hypothesis; helpers/strategies.py) ----------


def _value_ok(name: str, value) -> bool:
    """check_value's contract, spelled out per parameter type."""
    p = next((q for q in PARAMS if q.name == name), None)
    if p is None:
        return False
    d = p.default
    if isinstance(d, bool):
        return isinstance(value, bool)
    if isinstance(d, (int, float)):
        if type(value) not in ((int,) if isinstance(d, int) else (int, float)):
            return False
        return (
            p.range is None
            or (math.isfinite(value) if isinstance(value, float) else True)
            and p.range[0] <= value <= p.range[1]
        )
    if isinstance(d, str):
        return type(value) is str and (p.choices is None or value in p.choices)
    kinds = (str,) if isinstance(d[0], str) else (int, float)
    return type(value) is list and all(type(v) in kinds for v in value)


_check_values = st.one_of(
    junk,
    st.integers(),
    st.integers(-(10**400), 10**400),
    st.floats(),
    st.lists(st.one_of(st.floats(), st.integers(), st.text(max_size=3)), max_size=6),
    st.sampled_from(["compressed", "raw", "cpu", "cuda", "best_effort", "grid", "visible_grid"]),
    st.sampled_from([p.default for p in PARAMS]),
)


@settings(max_examples=250, **CASES)
@given(st.sampled_from([p.name for p in PARAMS] + ["pois.nope", "use_sim_time"]), _check_values)
@example("cache_frames", "3")
@example("service.max_points", 10**400)
@example("cameras", {"CAM_FRONT": 1})
@example("pois.range", None)
def test_check_value(name: str, value) -> None:
    """check_value (the node's per-parameter check): '' exactly for a value of the parameter's
    type (an int does for a double), choices and range; else the reason, starting with the
    name; never an exception (huge ints, NaN, nested lists, dicts included)."""
    reason = check_value(name, value)
    assert isinstance(reason, str)
    assert (reason == "") == _value_ok(name, value), f"{name}={value!r}: {reason!r}"
    if reason:
        assert reason.startswith(name) or reason == f"unknown parameter {name!r}"


_set_values = {
    "pois.voxel_size": st.one_of(st.floats(0.01, 100.0), st.sampled_from([0.1, 0.4, 0.05, 0.0, -1.0, float("nan")])),
    "pois.mode": st.one_of(st.sampled_from(MODES), st.sampled_from(["voxels", ""])),
    "pois.boxes": st.one_of(st.just([-10.0, -4.0, -1.0, -2.0, 4.0, 1.4]), st.lists(st.floats(-20, 20), max_size=13)),
    "pois.points": st.one_of(st.just([10.0, 0.0, 0.0]), st.lists(st.floats(-20, 20), max_size=7)),
    "pois.range": st.one_of(
        st.just([-40.0, -40.0, -1.0, 40.0, 40.0, 5.4]), st.lists(st.floats(-50, 50), min_size=5, max_size=7)
    ),
    "pois.max_points": st.one_of(st.integers(1, 10**7), st.integers(-5, 0), st.just(10**8)),
    "min_confidence": st.one_of(st.floats(0, 1), st.floats(1.0001, 10), st.just(float("nan"))),
    "cache_frames": st.integers(-3, 200),
    "service.max_points": st.one_of(st.integers(1, 10**7), st.just(0)),
    "stale_timeout": st.one_of(st.floats(0.05, 3600), st.just(0.0)),
    "use_sim_time": st.booleans(),  # rclpy's own: not checked here
}


@settings(max_examples=100, **CASES)
@given(
    st.dictionaries(st.sampled_from(sorted(_set_values)), st.none(), min_size=1, max_size=3).flatmap(
        lambda d: st.fixed_dictionaries({k: _set_values[k] for k in d})
    )
)
def test_on_set_parameters(changes: dict) -> None:
    """The node's set-parameters callback (no graph: called on a stand-in holding the values):
    a change set is accepted exactly when every value passes check_value and the merged PoI
    settings parse (e.g. a voxel size that makes the boxes exceed pois.max_points is refused
    with that reason); the node's values are left as they were either way."""
    values = {k: (list(v) if isinstance(v, list) else v) for k, v in DEFAULTS.items()}
    before = {k: (list(v) if isinstance(v, list) else v) for k, v in values.items()}
    node = SimpleNamespace(values=values)
    params = [SimpleNamespace(name=k, value=v) for k, v in changes.items()]
    result = OccupancyNode._on_set_parameters(node, params)
    reasons = [check_value(k, v) for k, v in changes.items() if k in DEFAULTS]
    merged = {n: changes.get(n, values[n]) for n in PARAM_NAMES}
    poi_reason = validate_poi_params(merged)[1] if any(k in PARAM_NAMES for k in changes) else ""
    first = next((r for r in reasons if r), "") or poi_reason
    assert result.successful == (first == ""), (changes, result.reason)
    assert result.reason == first
    assert values == before
