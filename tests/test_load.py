"""`osp load` harness, briefly: three real processes, the figures add up (no time is asserted)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from osp_ros.tools import load_test

from helpers.timing import scaled

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_a_short_load_run_reports_consistent_figures(tmp_path: Path) -> None:
    params = tmp_path / "small.params.yaml"
    params.write_text(
        "occupancy_node:\n  ros__parameters:\n    pois:\n      mode: boxes\n    model:\n      threads: 1\n"
    )
    p = argparse.ArgumentParser()
    load_test.add_arguments(p)
    args = p.parse_args(
        ["--seconds", f"{scaled(4):g}", "--rate", "6", "--scale", "0.18", "--warmup", "0", "--params", str(params)]
        + ["--out", ""]
    )
    res = load_test.measure(args, log=lambda _m: None)
    print(res)  # shown when an assertion below fails
    assert res["image_size"] == [162, 288] and res["sets_published_by_rig"] > 0
    assert res["sets_processed"] >= 1 and res["clouds_received"] >= 1
    # Every complete set is processed or superseded by a newer one; only the set in the
    # worker and the one waiting in the slot can straddle the window's ends: the node's
    # queue of pending sets cannot grow.
    assert abs(res["sets_emitted"] - (res["sets_processed"] + res["sets_superseded"])) <= 2
    assert res["frames_failed"] == 0 and res["node_tracebacks"] == 0 and res["node_exit"] == 0
    assert res["rss_start_mib"] > 50 and res["rss_max_mib"] >= res["rss_end_mib"] > 50
    lat = res["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    md = load_test.report(res, "osp load --seconds 4")
    assert "| sets processed (clouds published) |" in md and "RSS growth" in md


def test_rss_growth_is_a_trend_not_a_single_sample() -> None:
    mib = 2**20
    # A node whose RSS swings by 50 MiB from second to second, with no trend, starting low.
    swing = [(float(t), (620 if t == 0 else 650 + (25 if t % 3 else -25)) * mib) for t in range(60)]
    assert swing[-1][1] / swing[0][1] - 1 > 0.05  # the end sample over the start sample
    assert abs(load_test.rss_growth(swing)) < 0.02
    creep = [(float(t), (600 + t) * mib) for t in range(60)]  # 1 MiB a second: +10 %
    assert 0.07 < load_test.rss_growth(creep) < 0.10
    assert load_test.rss_growth([(0.0, 5 * mib)]) == 0.0
