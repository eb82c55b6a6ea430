"""pois.mode path without a node (osp_ros/path_pois.py): the newest path checked on arrival,
then per set moved to base_frame at the anchor stamp and turned into its corridor, or the
reason it cannot be (none yet, unusable, stale, unreachable frame, over pois.max_points)."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path

from osp_model.corridor import DEFAULT_STEPS, corridor_points
from osp_model.geometry import rigid_transform
from osp_ros.conversions import ns_to_stamp
from osp_ros.params import DEFAULTS
from osp_ros.path_pois import corridor_for_set, path_input
from osp_ros.path_query import PathDefaults, footprint_box, path_defaults, voxel_steps
from osp_ros.poi_params import parse_poi_params

ANCHOR = 1_533_000_000_500_000_000
SHAPE = PathDefaults(half_width=1.0, z_min=0.2, z_max=1.8, max_length=20.0)


def path_msg(xy, frame="", stamp=ANCHOR, z=0.0) -> Path:
    """A nav_msgs/Path; frame '' is base_frame."""
    msg = Path()
    msg.header.frame_id, msg.header.stamp = frame, ns_to_stamp(stamp)
    for x, y in xy:
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y, p.pose.position.z = float(x), float(y), z
        msg.poses.append(p)
    return msg


def identity(frame: str, at: int) -> np.ndarray:
    raise AssertionError("a path in base_frame needs no lookup")


def test_a_path_in_base_frame_gives_its_corridor() -> None:
    xy = [(1.0, 0.0), (9.0, 0.0), (15.0, 3.0)]
    newest = path_input(path_msg(xy, frame=""), 0, 100)
    corridor, why = corridor_for_set(newest, ANCHOR, identity, SHAPE, 2.0, 10**6)
    assert why == ""
    expect = corridor_points(np.array(xy), 1.0, (0.2, 1.8), 20.0, DEFAULT_STEPS)
    np.testing.assert_array_equal(corridor.points, expect.points)  # exact: the same function on the same input
    # The voxel grows along the path: 0.2 m for the first 10 m, then 0.4 m.
    np.testing.assert_allclose(np.unique(corridor.voxel[corridor.arc < 10]), [0.2], rtol=1e-6)
    np.testing.assert_allclose(np.unique(corridor.voxel[corridor.arc > 10]), [0.4], rtol=1e-6)


def test_a_path_in_another_frame_is_moved_to_base_frame_at_the_anchor_stamp() -> None:
    # map -> base_link: the ego stands at (100, 50) in map, turned 90 degrees left.
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    map_to_base = np.linalg.inv(rigid_transform(yaw, np.array([100.0, 50.0, 0.0])))
    asked = []

    def to_base(frame: str, at: int) -> np.ndarray:
        asked.append((frame, at))
        return map_to_base

    # In map the path runs from the ego 10 m along map's +y: ahead of the ego.
    newest = path_input(path_msg([(100.0, 50.0), (100.0, 60.0)], frame="/map"), 0, 100)
    corridor, why = corridor_for_set(newest, ANCHOR, to_base, SHAPE, 0.0, 10**6)
    assert why == "" and asked == [("map", ANCHOR)]
    assert np.all(np.abs(corridor.points[:, 1]) <= 1.0 + 1e-5)
    assert corridor.points[:, 0].min() == pytest.approx(0.1, abs=1e-5)
    assert corridor.points[:, 0].max() == pytest.approx(9.9, abs=1e-5)


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (path_msg([]), "the newest path (0 poses) is unusable: the path has 0 pose(s)"),
        (path_msg([(1.0, 0.0), (float("nan"), 0.0)]), "1 path pose(s) have NaN/Inf positions"),
        (path_msg([(1.0, 0.0), (1.0, 0.0)]), "the path has no length"),
        (path_msg([(0.0, 0.0), (5.0, 0.0)], stamp=ANCHOR - 2_500_000_000), "stale: 2.50 s older than the set"),
        (path_msg([(0.0, 0.0), (5.0, 0.0)], frame="odom"), "the path's frame 'odom' is unreachable at"),
        # 20 m (SHAPE's max_length): 50 stations of 10 x 8 points at 0.2 m, then 25 of 5 x 4 at 0.4 m
        (path_msg([(0.0, 0.0), (500.0, 0.0)]), "the corridor holds 4500 points, over pois.max_points 1000"),
    ],
)
def test_a_path_that_cannot_be_used_gives_the_reason(msg: Path, reason: str) -> None:
    def to_base(frame: str, at: int) -> np.ndarray:
        raise KeyError("no transform from 'odom'")

    newest = path_input(msg, 0, 100)
    corridor, why = corridor_for_set(newest, ANCHOR, to_base, SHAPE, 2.0, 1000)
    assert corridor is None and reason in why, why


def test_no_path_yet_and_the_age_limit() -> None:
    assert corridor_for_set(None, ANCHOR, identity, SHAPE, 2.0, 1000) == (None, "no path received on ~/input/path yet")
    old = path_input(path_msg([(0.0, 0.0), (5.0, 0.0)], stamp=ANCHOR - 3600 * 10**9), 0, 100)
    assert corridor_for_set(old, ANCHOR, identity, SHAPE, 0.0, 10**6)[1] == ""  # max_age 0: any age
    # A stamp 0 counts from the path's arrival on the node's clock.
    unstamped = path_input(path_msg([(0.0, 0.0), (5.0, 0.0)], stamp=0), ANCHOR - 10**9, 100)
    assert unstamped.stamp_ns == ANCHOR - 10**9
    assert corridor_for_set(unstamped, ANCHOR, identity, SHAPE, 0.5, 10**6)[1].startswith("the newest path is stale")


def test_too_many_poses_are_refused_on_arrival() -> None:
    newest = path_input(path_msg([(float(i), 0.0) for i in range(11)]), 0, 10)
    assert newest.positions is None and newest.error == "11 poses in the path, path.max_poses is 10"


def test_path_voxels_parameter() -> None:
    assert voxel_steps(DEFAULTS["path.voxels"]) == DEFAULT_STEPS
    assert path_defaults(DEFAULTS).steps == DEFAULT_STEPS
    assert voxel_steps([0.5]) == ((float("inf"), 0.5),)
    for bad, why in (
        ([0.2, 10.0], "odd count"),
        ([0.2, 10.0, 0.4, 5.0, 0.8], "increasing"),
        ([0.0, 10.0, 0.4], "each voxel must be in [0.01, 100]"),
        ([0.2, float("inf"), 0.4], "finite"),
        (["a"], "a list of numbers"),
    ):
        with pytest.raises(ValueError) as err:
            voxel_steps(bad)
        assert why in str(err.value)


def test_the_footprint_leaves_the_vehicles_own_outline_out() -> None:
    """A path from base_link starts inside the vehicle: path.footprint drops those points, the
    arc lengths still count from the path's start; all zeros (the default) keeps them all."""
    assert footprint_box(DEFAULTS["path.footprint"]) is None and path_defaults(DEFAULTS).footprint is None
    box = footprint_box([-1.0, -1.0, 3.9, 1.0])
    assert box == (-1.0, -1.0, 3.9, 1.0)
    msg = path_msg([(0.0, 0.0), (20.0, 0.0)])
    full, _ = corridor_for_set(path_input(msg, 0, 10), ANCHOR, identity, SHAPE, 0.0, 10**6)
    cut, why = corridor_for_set(path_input(msg, 0, 10), ANCHOR, identity, PathDefaults(**{**SHAPE.__dict__,
                                "footprint": box}), 0.0, 10**6)  # fmt: skip
    assert why == "" and 0 < len(cut.points) < len(full.points)
    assert cut.points[:, 0].min() > 3.9 and full.points[:, 0].min() < 0.2
    inside = full.points[:, 0] <= 3.9  # the half-width 1.0 corridor lies within |y| <= 1.0
    assert len(full.points) - len(cut.points) == int(inside.sum())
    np.testing.assert_array_equal(cut.arc, full.arc[~inside])
    short, why = corridor_for_set(path_input(path_msg([(0.0, 0.0), (3.0, 0.0)]), 0, 10), ANCHOR, identity,
                                  PathDefaults(**{**SHAPE.__dict__, "footprint": box}), 0.0, 10**6)  # fmt: skip
    assert short is None and "inside the vehicle's footprint" in why
    for bad, reason in (([1.0, 0.0, 0.0, 1.0], "x_max > x_min"), ([0.0, 1.0], "4 numbers"),
                        ([0.0, 0.0, float("nan"), 1.0], "finite"), (["a"], "list of numbers")):  # fmt: skip
        with pytest.raises(ValueError, match=reason):
            footprint_box(bad)


def test_poi_spec_of_path_mode_holds_no_points_of_its_own() -> None:
    values = {k: v for k, v in DEFAULTS.items() if k.startswith("pois.")}
    spec = parse_poi_params({**values, "pois.mode": "path"})
    assert (spec.mode, spec.count, spec.build().shape) == ("path", 0, (0, 3))


# -- osp replay in pois.mode path: the bag's paths, as the node takes them ----------------------


def _bag_with_paths(dst, paths) -> None:
    """drive_small with `paths` ([(log time, Path)]) on /plan."""
    from msg_fixtures import DRIVE_SMALL
    from osp_ros.bag_io import BagWriter, open_reader

    with open_reader(DRIVE_SMALL) as reader, BagWriter(dst) as w:
        for c in reader.connections:
            w.add_topic(c.topic, c.msgtype, c.ext.offered_qos_profiles, msgdef=c.msgdef.data, digest=c.digest)
        w.add_topic("/plan", "nav_msgs/msg/Path")
        for c, t, raw in reader.messages():
            w.write(c.topic, t, raw)
        for t, msg in paths:
            w.write_msg("/plan", t, msg)


@pytest.mark.slow
def test_replay_follows_the_bags_paths_through_tf_and_keeps_the_last_corridor(tmp_path) -> None:
    import io
    from contextlib import redirect_stderr, redirect_stdout

    import yaml

    from msg_fixtures import DRIVE_SMALL
    from osp_ros.bag_io import open_reader
    from osp_ros.cli import main as osp_main
    from osp_ros.conversions import cloud_to_points
    from osp_ros.transforms import TransformBuffer

    from helpers.bags import clouds_by_stamp, make_checkpoint, write_params

    t0 = 1_533_000_000_000_000_000
    buffer = TransformBuffer(cache_s=None)
    with open_reader(DRIVE_SMALL) as reader:
        for c, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic.startswith("/tf")]):
            buffer.add(reader.deserialize(raw, c.msgtype), static=c.topic == "/tf_static")
    # Path 1 in odom: 25 m straight ahead of where the ego is at 0.2 s, so that its corridor
    # moves back in base_link as the ego drives on; path 2 in base_link, curving left.
    odom_at = buffer.lookup("odom", "base_link", t0 + 200_000_000)
    ahead = np.c_[np.linspace(0.0, 25.0, 6), np.zeros(6), np.zeros(6), np.ones(6)] @ odom_at.T
    turn = [(x, 0.02 * x * x) for x in np.linspace(0.0, 20.0, 8)]
    paths = [(t0 + 200_000_000, path_msg(ahead[:, :2], frame="odom", stamp=0)),
             (t0 + 900_000_000, path_msg(turn, frame="", stamp=0))]  # fmt: skip
    bag = tmp_path / "with_paths"
    _bag_with_paths(bag, paths)
    ckpt = tmp_path / "m.pt"
    make_checkpoint(ckpt)
    shape = {"half_width": 1.0, "max_length": 20.0, "max_age": 0.0}
    params = write_params(tmp_path / "p.yaml", ckpt, publish_free=True)
    doc = yaml.safe_load(params.read_text())
    doc["occupancy_node"]["ros__parameters"].update(pois={"mode": "path"}, path=shape)
    params.write_text(yaml.safe_dump(doc))

    def replay(out: str, *extra: str) -> tuple[int, str]:
        argv = ["replay", str(bag), str(tmp_path / out), "--params", str(params), "--no-progress", *extra]
        with redirect_stdout(io.StringIO()) as so, redirect_stderr(io.StringIO()) as se:
            rc = osp_main(argv)
        return rc, so.getvalue() + se.getvalue()

    rc, log = replay("no_remap")
    assert rc == 2 and "which the bag lacks; its paths are on /plan: --remap ~/input/path:=/plan" in log
    rc, log = replay("out", "--remap", "~/input/path:=/plan")
    assert rc == 0, log
    clouds = clouds_by_stamp(tmp_path / "out")
    dropped = int(log.split("pois.mode path: no usable path yet: ")[1].split()[0].rstrip(";"))
    assert len(clouds) + dropped == 18 and 1 <= dropped <= 3  # the sets completed before path 1

    corridor_shape = path_defaults({**DEFAULTS, "path.half_width": 1.0, "path.max_length": 20.0})

    def expected(msg: Path, stamp: int) -> set:
        """The corridor of `msg` at a set's stamp, by the node's own rule (tested above), as
        float32 points: the same arithmetic as replay's, so the cloud's points are among them."""
        to_base = lambda frame, at: buffer.lookup("base_link", frame, at)  # noqa: E731
        corridor, why = corridor_for_set(path_input(msg, 0, 100), stamp, to_base, corridor_shape, 0.0, 10**7)
        assert corridor is not None, why
        return {tuple(p) for p in corridor.points.astype(np.float32)}

    firsts, turns = 0, 0
    for stamp, cloud in clouds.items():
        got = {tuple(p) for p in cloud_to_points(cloud)["xyz"]}
        first, second = expected(paths[0][1], stamp), expected(paths[1][1], stamp)
        # publish_free: the observed points of the corridor, no others (a set near 0.9 s may
        # have completed before or after path 2 was logged)
        which = first if got <= first else second
        assert got <= which and len(got) > 0.3 * len(which), (stamp, len(got), len(which))
        firsts += which is first
        turns += which is second
        if stamp < t0 + 800_000_000:
            assert which is first
        if stamp > t0 + 1_000_000_000:
            assert which is second
    assert firsts >= 5 and turns >= 4
    near = [s for s in clouds if s < t0 + 800_000_000]
    xs = [cloud_to_points(clouds[s])["xyz"][:, 0].min() for s in (near[0], near[-1])]
    assert xs[1] < xs[0] - 1.0  # the odom path stayed on the road: it came closer in base_link

    # path.max_age 0.3 s: path 1 is fresh for a few sets, then stale; its last corridor is kept
    stale = dict(shape, max_age=0.3)
    params.write_text(params.read_text().replace("max_age: 0.0", "max_age: 0.3"))
    assert yaml.safe_load(params.read_text())["occupancy_node"]["ros__parameters"]["path"] == stale
    rc, log = replay("stale", "--remap", "~/input/path:=/plan", "--max-sets", "10")
    assert rc == 0, log
    assert "pois.mode path, sets on the previous corridor: the newest path is stale: " in log
    stale_clouds = clouds_by_stamp(tmp_path / "stale")
    last_fresh = max(s for s in stale_clouds if s - paths[0][0] <= 300_000_000)  # path 1 at most 0.3 s old
    kept = {s: {tuple(p) for p in cloud_to_points(c)["xyz"]} for s, c in stale_clouds.items() if s > last_fresh}
    assert len(kept) >= 2
    for s, got in kept.items():  # the last fresh corridor's PoIs, unmoved: not the path moved to s
        assert got <= expected(paths[0][1], last_fresh) and not got <= expected(paths[0][1], s), s
