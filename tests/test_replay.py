"""`osp replay` on the fixture bag: one cloud per complete set, readable by both MCAP
readers, equal to the pipeline fed the same frames and the same ego poses in this process
(the bag's /tf and /odom: each camera moved to the anchor stamp); drops with reasons, a
stale motion source, --eval, SIGTERM, bad input. A random `tiny` checkpoint and a 20 x 20 m
PoI box keep it small.

The helpers at the top are shared with test_play.py.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml

from msg_fixtures import DRIVE_SMALL, DRIVE_SMALL_CALIBRATION
from msg_fixtures.make_fixtures import fixture_motion
from osp_model.checkpoint import load_model
from osp_model.data.scene import make_scene
from osp_model.metrics import OccupancyMetric
from osp_model.pois import box_points
from osp_model.rig import CAMERA_NAMES
from osp_ros.assembly import ConfigError, load_params_file, override_values
from osp_ros.bag_io import (
    GT_MASK_TOPIC,
    GT_TOPIC,
    BagWriter,
    gt_grid,
    open_reader,
    topic_counts,
    voxel_labels,
    voxel_mask,
)
from osp_ros.calibration import CalibrationError, YamlExtrinsics
from osp_ros.cli import main as osp_main
from osp_ros.conversions import camera_info_to_intrinsics, cloud_to_points, points_to_cloud
from osp_ros.ego_motion import EgoMotion, OdometryMotion, TfMotion
from osp_ros.extrinsics import resolve_extrinsics
from osp_ros.params import DEFAULTS
from osp_ros.pipeline import OccupancyPipeline
from osp_ros.sync import Frame, FrameSet
from osp_ros.tools.replay import ReplayOptions, add_arguments, input_remapper
from osp_ros.topics import camera_topics
from osp_ros.transforms import TransformBuffer

from helpers.bags import BOX, VOXEL, clouds_by_stamp, fixture_frames, make_checkpoint, read_bag, write_params
from helpers.timing import scaled

pytestmark = [pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
MAX_DIFF_NS = 60_000_000  # sync.max_time_diff of the params file
BEFORE_NS = 10_000_000  # sync.max_time_before
CLOUD_FIELDS = ["x", "y", "z", "confidence", "rgb", "label"]


# -- shared helpers -------------------------------------------------------------------------------


def nearest_sets(images: dict[str, list], anchor: str = "CAM_FRONT") -> list[FrameSet]:
    """The sets the documented sync rule gives: per anchor image, each camera's image nearest
    its stamp within [-max_time_before, +max_time_diff] (written here independently of sync.py)."""
    out = []
    for a, _msg in images[anchor]:
        frames = {}
        for cam in CAMERA_NAMES:
            inside = [tm for tm in images[cam] if -BEFORE_NS <= tm[0] - a <= MAX_DIFF_NS]
            if inside:
                t, m = min(inside, key=lambda tm: abs(tm[0] - a))
                frames[cam] = Frame(cam, t, m)
        if len(frames) == len(CAMERA_NAMES):
            out.append(FrameSet(a, frames))
    return out


def fixture_poses(mode: str = "auto") -> EgoMotion:
    """An EgoMotion given the fixture drive's ego poses straight from the world (scene seed 0),
    as the fixture writes them to /tf and /odom."""
    em = EgoMotion(mode, TfMotion(TransformBuffer(), "odom", "base_link"), OdometryMotion("/odom", "base_link"))
    for _, topic, msg in fixture_motion(make_scene(0, 18), 18):
        (em.add_tf if topic == "/tf" else em.add_odometry)(msg)
    return em


def reference_pipeline(ckpt: Path, motion: EgoMotion | None) -> OccupancyPipeline:
    """The pipeline of the params file, in this process, with the fixture's intrinsics."""
    # As model.threads (1) in write_params' file: replay and this pipeline run the same code with
    # one torch thread in this process, so the tests compare their clouds bit for bit.
    torch.set_num_threads(1)
    model, _ = load_model(ckpt)
    model.set_backbone_runtime(DEFAULTS["model.backbone_runtime"])  # as replay, by default
    pipe = OccupancyPipeline(
        model, YamlExtrinsics(DRIVE_SMALL_CALIBRATION), CAMERA_NAMES, pois=box_points(BOX, VOXEL), motion=motion
    )
    _, infos = fixture_frames()
    for cam, info in infos.items():
        pipe.set_intrinsics(cam, *camera_info_to_intrinsics(info))
    return pipe


def filter_bag(src: Path, dst: Path, keep) -> None:
    """Copy a bag's messages for which keep(topic, log time) is true (raw, same metadata)."""
    with open_reader(src) as reader, BagWriter(dst) as w:
        for c in reader.connections:
            w.add_topic(c.topic, c.msgtype, c.ext.offered_qos_profiles, msgdef=c.msgdef.data, digest=c.digest)
        for c, t, raw in reader.messages():
            if keep(c.topic, t):
                w.write(c.topic, t, raw)


def run_replay(capsys, *argv: str) -> SimpleNamespace:
    rc = osp_main(["replay", *argv, "--no-progress"])
    cap = capsys.readouterr()
    return SimpleNamespace(rc=rc, out=cap.out, err=cap.err)


# -- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> SimpleNamespace:
    tmp = tmp_path_factory.mktemp("replay")
    ckpt = tmp / "tiny_random.pt"
    make_checkpoint(ckpt)
    return SimpleNamespace(tmp=tmp, ckpt=ckpt, params=write_params(tmp / "osp.params.yaml", ckpt))


@pytest.fixture(scope="module")
def replayed(setup) -> SimpleNamespace:
    """The fixture replayed once for the module (capsys is per test: capture by hand)."""
    out = setup.tmp / "out"
    so, se = io.StringIO(), io.StringIO()
    with redirect_stdout(so), redirect_stderr(se):
        rc = osp_main(
            [
                "replay",
                str(DRIVE_SMALL),
                str(out),
                "--params",
                str(setup.params),
                "--eval",
                "--copy",
                "/CAM_FRONT/camera_info",
                "--no-progress",
                "-v",
            ]
        )
    return SimpleNamespace(rc=rc, out_bag=out, stdout=so.getvalue(), stderr=se.getvalue(), clouds=clouds_by_stamp(out))


# -- tests ---------------------------------------------------------------------------------------


def test_one_cloud_per_set_with_the_node_layout(replayed) -> None:
    assert replayed.rc == 0, replayed.stderr
    images, _ = fixture_frames()
    anchors = [t for t, _ in images["CAM_FRONT"]]
    assert sorted(replayed.clouds) == anchors  # every set, stamped with its anchor image
    for cloud in replayed.clouds.values():
        assert cloud.header.frame_id == "base_link"
        assert [f.name for f in cloud.fields] == CLOUD_FIELDS and cloud.point_step == 24
    assert topic_counts(replayed.out_bag) == {
        "/occupancy_node/occupancy": ("sensor_msgs/msg/PointCloud2", 18),  # the live node's topic
        "/CAM_FRONT/camera_info": ("sensor_msgs/msg/CameraInfo", 18),
    }
    assert "sets: 18 seen, 18 published, 0 dropped" in replayed.stdout
    assert "latency per set: median" in replayed.stdout and "over 18 sets" in replayed.stdout
    assert replayed.stdout.count("\ncloud ") + replayed.stdout.startswith("cloud ") == 18
    assert (
        yaml.safe_load((replayed.out_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["version"] == 9
    )


def test_output_opens_in_mcap_ros2(replayed) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(replayed.out_bag / "out.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        got = {}
        for _, _channel, message, ros in reader.iter_decoded_messages(topics=["/occupancy_node/occupancy"]):
            got[message.log_time] = ros
    assert sorted(got) == sorted(replayed.clouds)
    for t, ros in got.items():
        ref = replayed.clouds[t]
        assert ros.width == ref.width > 0 and bytes(ros.data) == bytes(ref.data)


def test_clouds_equal_the_pipeline_fed_the_same_frames_and_poses(replayed, setup) -> None:
    pipe = reference_pipeline(setup.ckpt, fixture_poses())
    plain = reference_pipeline(setup.ckpt, None)
    images, _ = fixture_frames()
    sets = nearest_sets(images)
    assert len(sets) == 18
    free_dropped = moved = 0
    for fs in sets:
        res = pipe.process(fs)
        assert res.ego_motion == "tf odom -> base_link" and not res.ego_motion_reason
        ref = points_to_cloud(res.xyz, label=res.label, confidence=res.confidence, rgb=res.rgb)
        cloud = replayed.clouds[fs.stamp_ns]
        assert bytes(cloud.data) == bytes(ref.data)
        got = cloud_to_points(cloud)
        np.testing.assert_array_equal(got["label"], res.label)
        free_dropped += res.num_observed - len(res.label)
        off = plain.process(fs)
        moved += not np.array_equal(off.confidence, res.confidence) or len(off.label) != len(res.label)
    assert free_dropped > 0  # free points were left out: the counts mean something
    assert moved == 18  # and every set differs from the uncompensated one: the poses were used
    assert "ego motion: 18 set(s) from tf odom -> base_link" in replayed.stdout
    assert "ego-motion compensation from tf odom -> base_link" in replayed.stderr


def test_odometry_gives_the_same_clouds_and_none_the_uncompensated_ones(replayed, setup, capsys) -> None:
    for source in ("odometry", "none"):
        params = write_params(setup.tmp / f"{source}.params.yaml", setup.ckpt, ego_motion={"source": source})
        out = setup.tmp / f"motion_{source}"
        r = run_replay(capsys, str(DRIVE_SMALL), str(out), "--params", str(params), "--max-sets", "3")
        assert r.rc == 0, r.err
        clouds = clouds_by_stamp(out)
        assert len(clouds) == 3
        if source == "odometry":  # /odom carries the poses of /tf: interpolated alike, bit for bit
            assert "ego motion: 3 set(s) from odometry /odom" in r.out
            assert all(bytes(c.data) == bytes(replayed.clouds[t].data) for t, c in clouds.items())
        else:
            assert "\nego motion: 3 set(s) without compensation\n" in r.out  # no reason: none was asked for
            plain = reference_pipeline(setup.ckpt, None)
            images, _ = fixture_frames()
            for fs in nearest_sets(images)[:3]:
                res = plain.process(fs)
                assert bytes(clouds[fs.stamp_ns].data) == bytes(
                    points_to_cloud(res.xyz, label=res.label, confidence=res.confidence, rgb=res.rgb).data
                )


def test_motion_that_stops_leaves_the_later_sets_uncompensated_with_the_reason(replayed, setup, capsys) -> None:
    images, _ = fixture_frames()
    anchors = [t for t, _ in images["CAM_FRONT"]]
    stop = anchors[9]  # /tf and /odom end just before the 10th set
    bag = setup.tmp / "motion_stops"
    filter_bag(DRIVE_SMALL, bag, lambda topic, t: topic not in ("/tf", "/odom") or t < stop)
    newest = max(t for _, t, _ in read_bag(bag, {"/tf"}))
    out = setup.tmp / "motion_stops_out"
    r = run_replay(capsys, str(bag), str(out), "--params", str(setup.params))
    assert r.rc == 0, r.err
    assert "sets: 18 seen, 18 published, 0 dropped" in r.out  # nothing blocked, nothing lost
    # The documented rule: a set is compensated while its last image is at most
    # ego_motion.max_extrapolation (0.1 s) past the newest sample.
    sets = nearest_sets(images)
    last = {fs.stamp_ns: max(f.stamp_ns for f in fs.frames.values()) for fs in sets}
    n_on = sum(last[fs.stamp_ns] - newest <= 100_000_000 for fs in sets)
    assert 9 <= n_on < 18
    line = next(ln for ln in r.out.splitlines() if ln.startswith("ego motion: "))
    assert line.startswith(f"ego motion: {n_on} set(s) from tf odom -> base_link, {18 - n_on} set(s) without "), line
    assert "after the newest sample" in line
    assert "without ego-motion compensation: tf odom -> base_link: stamp" in r.err
    clouds = clouds_by_stamp(out)
    plain = reference_pipeline(setup.ckpt, None)
    for fs in sets[n_on : n_on + 2]:  # uncompensated: the plain pipeline's clouds
        res = plain.process(fs)
        ref = points_to_cloud(res.xyz, label=res.label, confidence=res.confidence, rgb=res.rgb)
        assert bytes(clouds[fs.stamp_ns].data) == bytes(ref.data)
    for fs in sets:
        if last[fs.stamp_ns] <= newest:  # interpolated as before the cut
            assert bytes(clouds[fs.stamp_ns].data) == bytes(replayed.clouds[fs.stamp_ns].data)


def test_eval_prints_the_miou_of_the_ground_truth(replayed) -> None:
    # The same score computed here from the bag's ground truth and the replay's clouds.
    gt: dict[int, dict] = {}
    for topic, t, msg in read_bag(DRIVE_SMALL, {GT_TOPIC, GT_MASK_TOPIC}):
        gt.setdefault(t, {})[topic] = cloud_to_points(msg)
    assert len(gt) == 3
    metric = OccupancyMetric()
    poi_mask = voxel_mask(box_points(BOX, VOXEL))
    for t, g in gt.items():
        sem, mask = gt_grid(g[GT_TOPIC]["xyz"], g[GT_TOPIC]["label"], g[GT_MASK_TOPIC]["xyz"])
        c = cloud_to_points(replayed.clouds[t])
        region = mask & poi_mask
        assert 1000 < region.sum() < poi_mask.sum()
        metric.update(voxel_labels(c["xyz"], c["label"])[region], sem[region])
    s = metric.summary()
    line = next(ln for ln in replayed.stdout.splitlines() if ln.startswith("eval: "))
    assert line == (
        f"eval: mIoU {s['mIoU']:.2f} %, geometric IoU {s['geometric_IoU']:.2f} % over 3 frame(s), "
        f"{s['voxels']} voxels (camera mask at the PoIs)"
    )


def test_a_camera_missing_for_a_stretch_is_counted_not_fatal(replayed, setup, capsys) -> None:
    images, _ = fixture_frames()
    gap = {t for t, _ in images["CAM_FRONT_RIGHT"][6:12]}  # frames 6..11 of CAM_FRONT_RIGHT
    bag = setup.tmp / "gap"
    filter_bag(DRIVE_SMALL, bag, lambda topic, t: not (topic.startswith("/CAM_FRONT_RIGHT/") and t in gap))
    out = setup.tmp / "gap_out"
    r = run_replay(
        capsys, str(bag), str(out), "--params", str(setup.params), "--calibration", str(DRIVE_SMALL_CALIBRATION)
    )
    assert r.rc == 0, r.err
    assert "sets: 18 seen, 12 published, 6 dropped" in r.out
    assert "dropped: missing CAM_FRONT_RIGHT: 6" in r.out
    clouds = clouds_by_stamp(out)
    anchors = [t for t, _ in images["CAM_FRONT"]]
    assert sorted(clouds) == anchors[:6] + anchors[12:]
    # Nothing lost silently: every set in is a cloud out or a listed drop with its reason.
    listed = [ln.strip() for ln in r.out.splitlines() if ln.strip().startswith("dropped set ")]
    assert listed == [f"dropped set {t / 1e9:.6f} s: missing CAM_FRONT_RIGHT" for t in anchors[6:12]]
    for t, c in clouds.items():  # the sets around the gap are untouched
        assert bytes(c.data) == bytes(replayed.clouds[t].data)


def test_an_autoware_bag_takes_the_presets_odom_frame_as_the_launch_file_does(setup, capsys) -> None:
    """The autoware preset's ego_motion.odom_frame map (its localization's map -> base_link)
    applies in replay too: this bag's /tf has odom -> base_link only, so the motion falls
    back to its odometry, as the node under `inputs:=autoware` would."""
    from osp_ros.topics import ODOMETRY_NAME, Remapper, preset_remaps

    def topics(preset: str) -> list[str]:
        r = Remapper(preset_remaps(preset, list(CAMERA_NAMES)))
        cams = [camera_topics(c, "compressed", r.resolve, r.expand) for c in CAMERA_NAMES]
        return [t for ct in cams for t in (ct.image, ct.info)] + [r.resolve(ODOMETRY_NAME)]

    rename = dict(zip(topics("nuscenes"), topics("autoware"), strict=True))
    bag = setup.tmp / "autoware"
    with open_reader(DRIVE_SMALL) as reader, BagWriter(bag) as w:
        for c in reader.connections:
            w.add_topic(rename.get(c.topic, c.topic), c.msgtype, c.ext.offered_qos_profiles, msgdef=c.msgdef.data,
                        digest=c.digest)  # fmt: skip
        for c, t, raw in reader.messages():
            w.write(rename.get(c.topic, c.topic), t, raw)
    r = run_replay(capsys, str(bag), str(setup.tmp / "autoware_out"), "--params", str(setup.params), "--max-sets", "3")
    assert r.rc == 0, r.err
    assert "inputs autoware: ego_motion.odom_frame map (was odom), as the launch preset sets it" in r.err
    assert "ego motion: 3 set(s) from odometry" in r.out, r.out


def test_bare_mcap_and_max_sets(replayed, setup, capsys) -> None:
    out = setup.tmp / "bare_out"
    r = run_replay(
        capsys, str(DRIVE_SMALL / "drive_small.mcap"), str(out), "--params", str(setup.params), "--max-sets", "2"
    )
    assert r.rc == 0, r.err
    assert "calibration /tf_static of the bag" in r.err  # extrinsics_source auto: the bag's TF
    assert "stopped at --max-sets" in r.out and ", 2 published," in r.out
    clouds = clouds_by_stamp(out)
    assert len(clouds) == 2
    for t, c in clouds.items():
        assert bytes(c.data) == bytes(replayed.clouds[t].data)


def _resolve(bag: Path, reader, values: dict):
    """resolve_extrinsics with the camera inputs `osp replay --inputs auto` finds in the bag."""
    remapper = input_remapper(reader, values, "auto", [])
    cams = [str(c) for c in values["cameras"]]
    topics = {c: camera_topics(c, values["image_transport"], remapper.resolve, remapper.expand) for c in cams}
    return resolve_extrinsics(bag, reader, values, None, topics)


def test_calibration_from_tf_static_when_no_file(tmp_path: Path) -> None:
    bag = tmp_path / "copy"
    filter_bag(DRIVE_SMALL, bag, lambda topic, t: True)  # a bag without a calibration file beside it
    values = dict(DEFAULTS)
    with open_reader(bag) as reader:
        ext, where = _resolve(bag, reader, values)
    assert where == "/tf_static of the bag"
    ref = YamlExtrinsics(DRIVE_SMALL_CALIBRATION)
    for cam in CAMERA_NAMES:
        np.testing.assert_allclose(ext.get(cam), ref.get(cam), rtol=0, atol=1e-12)
    nothing = tmp_path / "images_only"
    filter_bag(DRIVE_SMALL, nothing, lambda topic, t: topic != "/tf_static")
    with open_reader(nothing) as reader, pytest.raises(CalibrationError) as exc:
        _resolve(nothing, reader, values)  # auto never takes the shipped nuScenes file on its own
    assert str(exc.value).startswith("extrinsics_source auto: no /tf_static and no calibration (calibration_file")
    values["extrinsics_source"] = "yaml"
    with open_reader(nothing) as reader:
        _, where = _resolve(nothing, reader, values)
    assert where.endswith("calibration_nuscenes.yaml (default)")  # asked for: the shipped file
    values["extrinsics_source"] = "yaml"  # the file beside the bag, /tf_static or not
    with open_reader(DRIVE_SMALL) as reader:
        _, where = _resolve(DRIVE_SMALL, reader, values)
    assert where == f"{DRIVE_SMALL_CALIBRATION} (beside the bag)"
    values["extrinsics_source"] = "tf"
    with (
        open_reader(nothing) as reader,
        pytest.raises(CalibrationError, match="extrinsics_source is tf but the bag has no"),
    ):
        _resolve(nothing, reader, values)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_leaves_a_closed_bag_with_every_cloud_written(replayed, setup, sig) -> None:
    out = setup.tmp / f"term_out_{sig.name}"
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "osp_ros.cli",
            "replay",
            str(DRIVE_SMALL),
            str(out),
            "--params",
            str(setup.params),
            "--no-progress",
            "-v",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    written = []
    try:
        for line in proc.stdout:
            if line.startswith("cloud "):
                written.append(int(line.split()[1]))
                if len(written) == 3:
                    proc.send_signal(sig)
                    break
        rest, err = proc.communicate(timeout=scaled(120))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    written += [int(ln.split()[1]) for ln in rest.splitlines() if ln.startswith("cloud ")]
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted: the output bag is closed" in rest
    assert len(written) < 18  # it really stopped early
    clouds = clouds_by_stamp(out)  # rosbags reads it...
    assert sorted(clouds) == written  # ...with every cloud written before the signal, no other
    for t, c in clouds.items():
        assert bytes(c.data) == bytes(replayed.clouds[t].data)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out / f"{out.name}.mcap", "rb") as f:  # ... and so does mcap-ros2
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert n == len(written)


def test_bad_input_exits_2_with_the_reason(setup, tmp_path: Path, capsys) -> None:
    r = run_replay(capsys, str(tmp_path / "nope"), str(tmp_path / "o1"), "--params", str(setup.params))
    assert r.rc == 2 and "no such bag" in r.err
    gt_only = tmp_path / "gt_only"
    filter_bag(DRIVE_SMALL, gt_only, lambda topic, t: topic.startswith("/ground_truth/"))
    r = run_replay(capsys, str(gt_only), str(tmp_path / "o2"), "--params", str(setup.params))
    assert r.rc == 2 and "no image topics of the node's cameras in the bag" in r.err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 not a checkpoint")
    r = run_replay(
        capsys, str(DRIVE_SMALL), str(tmp_path / "o3"), "--params", str(setup.params), "--checkpoint", str(bad)
    )
    assert r.rc == 2 and "cannot load the model" in r.err and "truncated or not a torch checkpoint" in r.err
    r = run_replay(capsys, str(DRIVE_SMALL), str(setup.tmp), "--params", str(setup.params))
    assert r.rc == 2 and "exists already" in r.err
    r = run_replay(capsys, str(DRIVE_SMALL), str(tmp_path / "o4"), "--params", str(setup.params), "--copy", "/nope")
    assert r.rc == 2 and "--copy /nope: not in the bag" in r.err
    path_mode = write_params(tmp_path / "path.yaml", setup.ckpt)
    path_mode.write_text(path_mode.read_text().replace("mode: boxes", "mode: path"))
    r = run_replay(capsys, str(DRIVE_SMALL), str(tmp_path / "o5"), "--params", str(path_mode))
    assert r.rc == 2 and "pois.mode path follows ~/input/path (/occupancy_node/input/path" in r.err
    assert "which the bag lacks" in r.err
    r = run_replay(capsys, str(DRIVE_SMALL), str(tmp_path / "o5"), "--params", str(path_mode), "--eval")
    assert r.rc == 2 and "--eval scores the Occ3D grid at the PoIs; a corridor along a path is not that grid" in r.err
    bad_voxels = write_params(tmp_path / "voxels.yaml", setup.ckpt)
    doc = yaml.safe_load(bad_voxels.read_text())
    doc["occupancy_node"]["ros__parameters"]["path"] = {"voxels": [0.2, 10.0]}
    bad_voxels.write_text(yaml.safe_dump(doc))
    r = run_replay(capsys, str(DRIVE_SMALL), str(tmp_path / "o6"), "--params", str(bad_voxels))
    assert r.rc == 2 and "path.voxels" in r.err and "odd count" in r.err
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7))  # no half-made outputs


def test_params_file_rules(tmp_path: Path) -> None:
    values, ignored = load_params_file(REPO / "config" / "osp.params.yaml")
    assert values == DEFAULTS and ignored == []
    f = tmp_path / "p.yaml"
    f.write_text(
        yaml.safe_dump(
            {
                "/**": {
                    "ros__parameters": {"sync": {"max_time_diff": 0.05}, "publish_free": True, "use_sim_time": True}
                },
                "occupancy_node": {"ros__parameters": {"sync": {"max_time_diff": 0.04}, "not_ours": 1}},
            }
        )
    )
    values, ignored = load_params_file(f)
    assert values["sync.max_time_diff"] == 0.04 and values["publish_free"] is True and ignored == ["not_ours"]
    f.write_text(yaml.safe_dump({"occupancy_node": {"ros__parameters": {"sync": {"max_time_diff": 1}}}}))
    with pytest.raises(ConfigError, match="sync.max_time_diff is a double parameter"):
        load_params_file(f)
    f.write_text(yaml.safe_dump({"other_node": {"ros__parameters": {}}}))
    with pytest.raises(ConfigError, match="no 'occupancy_node:' or '/\\*\\*:' section"):
        load_params_file(f)


def test_params_overrides_follow_the_params_file_rules() -> None:
    values = dict(DEFAULTS)
    ignored = override_values(values, {"sync": {"max_time_diff": 0.05}, "model.threads": 1, "not_ours": 1})
    assert values["sync.max_time_diff"] == 0.05 and values["model.threads"] == 1 and ignored == ["not_ours"]
    with pytest.raises(ConfigError, match="sync.max_time_diff is a double parameter, the overrides give 1"):
        override_values(values, {"sync": {"max_time_diff": 1}})


def test_replay_options_defaults_are_the_cli_defaults() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert ReplayOptions.from_args(p.parse_args(["in", "out"])) == ReplayOptions("in", "out")
    args = p.parse_args(["in", "out", "--remap", "a:=b", "--copy", "/x", "--copy", "/y", "--max-sets", "3"])
    opts = ReplayOptions.from_args(args)
    assert opts.remap == ("a:=b",) and opts.copy == ("/x", "/y") and opts.max_sets == 3
