"""osp_ros.sync: anchor-camera sets, nearest-frame choice, drops with reasons, resets, LatestSlot."""

from __future__ import annotations

import threading

import pytest

from osp_ros.sync import LatestSlot, SetCollector

from helpers.timing import scaled

MS = 1_000_000
CAMS = ("A", "B", "C")


def collector(**kw) -> SetCollector:
    kw.setdefault("max_time_diff", 0.03)
    return SetCollector(CAMS, "A", **kw)


def feed(col: SetCollector, frames) -> list:
    out = []
    for cam, t_ms in frames:
        out += col.add(cam, int(t_ms * MS), f"{cam}@{t_ms}")
    return out


def stamps(frame_set) -> dict:
    return {c: f.stamp_ns // MS for c, f in frame_set.frames.items()}


def test_complete_set_is_emitted_once_every_camera_reached_the_anchor_time() -> None:
    col = collector()
    assert feed(col, [("A", 100), ("B", 95)]) == []  # B may still send something nearer
    out = feed(col, [("C", 110)])
    assert out == []  # B's newest frame (95) is before the anchor: wait
    out = feed(col, [("B", 128)])  # now B reached 100: 95 (5 ms) is the nearest
    assert len(out) == 1
    assert out[0].stamp_ns == 100 * MS and stamps(out[0]) == {"A": 100, "B": 95, "C": 110}
    assert out[0].frames["B"].payload == "B@95"
    assert col.stats.emitted == 1 and not col.stats.dropped


def test_nearest_frame_per_camera_is_chosen() -> None:
    col = collector()
    out = feed(col, [("B", 80), ("C", 90), ("B", 98), ("C", 97), ("A", 100), ("B", 104), ("C", 125)])
    assert len(out) == 1
    assert stamps(out[0]) == {"A": 100, "B": 98, "C": 97}
    assert out[0].max_offset_ns() == 3 * MS


def test_arrival_order_of_cameras_does_not_matter() -> None:
    frames = [("A", 100), ("B", 102), ("C", 98), ("C", 101)]
    col = collector()
    out = feed(col, frames)
    assert len(out) == 1 and stamps(out[0]) == {"A": 100, "B": 102, "C": 101}
    col2 = collector()
    out2 = feed(col2, list(reversed(frames)))
    assert len(out2) == 1 and stamps(out2[0]) == {"A": 100, "B": 102, "C": 101}


def test_missing_camera_drops_the_set_with_its_name_once_the_window_closed() -> None:
    col = collector()
    assert feed(col, [("A", 100), ("B", 100)]) == []
    # A newer anchor alone does not close the window: stream time must pass 100 + 30 ms.
    assert feed(col, [("A", 120)]) == []
    assert not col.stats.dropped
    out = feed(col, [("B", 131)])
    assert out == []
    assert col.stats.dropped == {"missing C": 1}
    # Nothing queued: the next set completes on its own frames.
    out = feed(col, [("C", 121)])
    assert len(out) == 1 and stamps(out[0]) == {"A": 120, "B": 131, "C": 121}


def test_two_missing_cameras_are_both_named_and_frames_out_of_window_do_not_count() -> None:
    col = collector()
    out = feed(col, [("A", 100), ("B", 40), ("C", 170), ("A", 200)])
    assert out == []
    assert col.stats.dropped == {"missing B, C": 1}


def test_wait_extends_the_window() -> None:
    col = collector(wait=0.05)
    feed(col, [("A", 100), ("B", 100), ("A", 140), ("B", 140)])
    assert not col.stats.dropped  # 140 < 100 + 30 + 50
    out = feed(col, [("C", 101)])  # the late camera still made it
    assert [s.stamp_ns // MS for s in out] == [100]
    feed(col, [("A", 200), ("B", 200), ("A", 300)])
    assert col.stats.dropped == {"missing C": 2}  # anchors 140 and 200


def test_late_frames_are_dropped_and_counted() -> None:
    col = collector()
    feed(col, [("A", 100), ("B", 100), ("A", 200), ("B", 200), ("C", 200)])
    assert col.stats.dropped == {"missing C": 1}
    assert col.stats.emitted == 1
    out = feed(col, [("C", 100)])  # its set was dropped already
    assert out == []
    assert col.stats.dropped["late"] == 1 and col.stats.late == {"C": 1}
    feed(col, [("A", 150)])  # an anchor older than a decided set
    assert col.stats.dropped["late"] == 2 and col.stats.late == {"C": 1, "A": 1}


def test_duplicate_stamps_are_dropped() -> None:
    col = collector()
    feed(col, [("A", 100), ("A", 100)])
    assert col.stats.dropped == {"duplicate": 1}


def test_clock_jump_back_resets_everything() -> None:
    col = collector(reset_threshold=1.0)
    out = feed(col, [("A", 5000), ("B", 5000), ("C", 5000), ("A", 5100), ("B", 5100)])
    assert len(out) == 1
    out = feed(col, [("A", 100)])  # bag looped: 4.9 s back
    assert out == []
    assert col.stats.resets == 1
    assert col.stats.dropped == {"clock jump back": 1}  # the pending 5100 set
    assert list(col.stats.dropped_sets) == [(5100 * MS, "clock jump back")]
    assert col.stats.late == {}  # not mistaken for late frames
    out = feed(col, [("B", 101), ("C", 100)])
    assert len(out) == 1 and stamps(out[0]) == {"A": 100, "B": 101, "C": 100}


def test_a_small_step_back_is_late_not_a_reset() -> None:
    col = collector(reset_threshold=1.0)
    feed(col, [("A", 5000), ("B", 5000), ("C", 5000)])
    feed(col, [("B", 4500)])
    assert col.stats.resets == 0 and col.stats.late == {"B": 1}


def test_required_cameras_give_degraded_sets_and_the_anchor_stays_required() -> None:
    col = collector()
    feed(col, [("A", 100), ("B", 100)])
    out = col.set_required(["B"])  # C went stale: the pending set completes without it
    assert col.required == ("A", "B")
    assert len(out) == 1 and set(out[0].frames) == {"A", "B"}
    out = feed(col, [("A", 200), ("B", 201)])
    assert len(out) == 1 and set(out[0].frames) == {"A", "B"}  # C not required: not waited for
    col.set_required(CAMS)
    out = feed(col, [("A", 300), ("B", 300), ("C", 300)])
    assert set(out[0].frames) == set(CAMS)
    with pytest.raises(ValueError, match="unknown camera"):
        col.set_required(["Z"])


def test_flush_decides_pending_sets() -> None:
    col = collector()
    # B and C are still before anchor 100 (a nearer frame could come); C has nothing within
    # 30 ms of anchor 129; stream time (130) has not passed 100 + 30 ms.
    assert feed(col, [("A", 100), ("B", 99), ("C", 98), ("A", 129), ("B", 130)]) == []
    out = col.flush()  # end of the stream: nothing nearer will come
    assert [s.stamp_ns // MS for s in out] == [100]
    assert stamps(out[0]) == {"A": 100, "B": 99, "C": 98}
    assert col.stats.dropped == {"missing C": 1}


def test_sets_come_out_in_order_over_a_long_stream() -> None:
    col = collector()
    out = []
    for i in range(50):
        t = 1000 + 100 * i
        frames = [("B", t + 7), ("A", t), ("C", t - 9)] if i % 2 else [("C", t - 9), ("B", t + 7), ("A", t)]
        if i == 20:
            frames = [f for f in frames if f[0] != "B"]
        out += feed(col, frames)
    out += col.flush()
    assert [s.stamp_ns // MS for s in out] == [1000 + 100 * i for i in range(50) if i != 20]
    assert all(stamps(s) == {"A": s.stamp_ns // MS, "B": s.stamp_ns // MS + 7, "C": s.stamp_ns // MS - 9} for s in out)
    assert col.stats.dropped == {"missing B": 1}


def test_bad_configuration_is_rejected() -> None:
    with pytest.raises(ValueError, match="anchor camera"):
        SetCollector(CAMS, "Z")
    with pytest.raises(ValueError, match="distinct"):
        SetCollector(("A", "A"), "A")
    col = collector()
    with pytest.raises(ValueError, match="unknown camera"):
        col.add("Z", 1)


def test_latest_slot_supersedes_and_counts() -> None:
    slot: LatestSlot[int] = LatestSlot()
    assert slot.take(timeout=0.0) is None
    assert slot.put(1) is False
    assert slot.put(2) is True
    assert slot.put(3) is True
    assert slot.superseded == 2
    assert slot.take(timeout=0.0) == 3
    assert slot.take(timeout=0.0) is None
    slot.put(4)
    assert slot.take() == 4
    assert slot.superseded == 2


def test_latest_slot_wakes_a_waiting_consumer_and_close_releases_it() -> None:
    slot: LatestSlot[str] = LatestSlot()
    got = []
    t = threading.Thread(target=lambda: got.append(slot.take(timeout=10.0)))
    t.start()
    slot.put("x")
    t.join(timeout=scaled(10.0))
    assert got == ["x"]
    t2 = threading.Thread(target=lambda: got.append(slot.take(timeout=10.0)))
    t2.start()
    slot.close()
    t2.join(timeout=scaled(10.0))
    assert not t2.is_alive() and got == ["x", None]


def test_rolling_rig_pairs_images_of_the_same_sweep():
    """nuScenes-like offsets: CAM_FRONT_LEFT fires 42 ms after the anchor, 41 ms after the
    previous sweep's anchor; the asymmetric window must pick the same sweep's image."""
    from osp_model.data.world import camera_time_offsets
    from osp_model.rig import CAMERA_NAMES

    offsets = {c: us * 1000 for c, us in camera_time_offsets().items()}
    assert offsets["CAM_FRONT_LEFT"] > 40_000_000
    period = 1_000_000_000 // 12
    col = SetCollector(CAMERA_NAMES, "CAM_FRONT", max_time_diff=0.06, max_time_before=0.01)
    sets = []
    for k in range(10):
        for cam in sorted(CAMERA_NAMES, key=lambda c: offsets[c]):
            sets += col.add(cam, 5_000_000_000 + k * period + offsets[cam], payload=k)
    sets += col.flush()
    assert len(sets) == 10
    for s in sets:
        ks = {f.payload for f in s.frames.values()}
        assert len(ks) == 1, {c: f.payload for c, f in s.frames.items()}
    # The symmetric window (the old rule) takes the previous sweep for CAM_FRONT_LEFT.
    sym = SetCollector(CAMERA_NAMES, "CAM_FRONT", max_time_diff=0.06)
    out = []
    for k in range(10):
        for cam in sorted(CAMERA_NAMES, key=lambda c: offsets[c]):
            out += sym.add(cam, 5_000_000_000 + k * period + offsets[cam], payload=k)
    out += sym.flush()
    assert any(s.frames["CAM_FRONT_LEFT"].payload != s.frames["CAM_FRONT"].payload for s in out)


def test_dropped_sets_are_listed_with_stamp_and_reason_up_to_drop_log() -> None:
    col = collector(drop_log=3)
    frames = []
    for i in range(6):  # C never fires: each set is dropped once the next anchor closes its window
        frames += [("A", 1000 + 100 * i), ("B", 1000 + 100 * i)]
    feed(col, frames)
    col.flush()
    assert col.stats.dropped == {"missing C": 6}
    assert list(col.stats.dropped_sets) == [((1000 + 100 * i) * MS, "missing C") for i in (3, 4, 5)]  # the newest 3
    everything = collector(drop_log=None)
    feed(everything, frames)
    everything.flush()
    assert [t // MS for t, _ in everything.stats.dropped_sets] == [1000 + 100 * i for i in range(6)]
