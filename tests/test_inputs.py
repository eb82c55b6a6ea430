"""The node's inputs without a graph: topic names and remapping (checked against rcl's own
resolution), the transform buffer, the extrinsics source decision, and raw distorted images
(a distorted CameraInfo moves a point by pixels that undistortion gives back)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from osp_model.config import get_preset
from osp_model.geometry import matrix_to_quaternion, rigid_transform
from osp_model.model import OSP
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros import assembly, undistort
from osp_ros.calibration import CalibrationError, YamlExtrinsics
from osp_ros.cli import main as osp_main
from osp_ros.conversions import intrinsics_to_camera_info, static_tf_message
from osp_ros.extrinsics import NodeExtrinsics, optical_frame_problem, pose_difference
from osp_ros.pipeline import OccupancyPipeline
from osp_ros.topics import Remapper, camera_topics, parse_remap, preset_remaps
from osp_ros.transforms import TransformBuffer

from helpers.procs import REPO

# -- topics ----------------------------------------------------------------------------------


def _topics(rules, cam="CAM_FRONT", transport="compressed", ns="/"):
    r = Remapper(rules, namespace=ns)
    return camera_topics(cam, transport, r.resolve, r.expand)


def test_private_inputs_and_the_image_transport_rule() -> None:
    t = _topics([], ns="/perception")
    assert (t.image, t.info) == (
        "/perception/occupancy_node/input/CAM_FRONT/image/compressed",
        "/perception/occupancy_node/input/CAM_FRONT/camera_info",
    )
    assert _topics([], transport="raw").image == "/occupancy_node/input/CAM_FRONT/image"
    # Remapping the base moves /compressed and camera_info along (image_transport's layout).
    t = _topics([("~/input/CAM_FRONT/image", "/sensing/camera/camera0/image_rect_color")])
    assert (t.image, t.info) == (
        "/sensing/camera/camera0/image_rect_color/compressed",
        "/sensing/camera/camera0/camera_info",
    )
    # A remap of the transport topic or of camera_info itself wins.
    t = _topics([("~/input/CAM_FRONT/image", "/cam/image_rect"), ("~/input/CAM_FRONT/image/compressed", "/cam/jpeg")])
    assert (t.image, t.info) == ("/cam/jpeg", "/cam/camera_info")
    t = _topics(preset_remaps("nuscenes", CAMERA_NAMES), cam="CAM_BACK")
    assert (t.image, t.info) == ("/CAM_BACK/image_rect_compressed", "/CAM_BACK/camera_info")
    t = _topics(preset_remaps("autoware", CAMERA_NAMES), cam="CAM_BACK", transport="raw")
    assert (t.image, t.info) == ("/sensing/camera/camera3/image_rect_color", "/sensing/camera/camera3/camera_info")
    with pytest.raises(ValueError, match="FROM:=TO"):
        parse_remap("~/input/CAM_FRONT/image=/x")
    with pytest.raises(ValueError, match="unknown remap preset"):
        preset_remaps("kitti", CAMERA_NAMES)


@pytest.mark.ros
def test_remapper_resolves_as_rcl_does() -> None:
    """The same rules given to a real node (`--ros-args -r`, a namespace) resolve the same."""
    import rclpy
    from rclpy.context import Context

    rules = [("~/input/CAM_FRONT/image", "/front/image_rect"), ("/perception/input/x", "/y")]
    rules += preset_remaps("nuscenes", ["CAM_BACK"])
    args = ["--ros-args", "-r", "__ns:=/perception"] + [a for s, d in rules for a in ("-r", f"{s}:={d}")]
    ctx = Context()
    rclpy.init(context=ctx, domain_id=222)
    try:
        node = rclpy.create_node("occupancy_node", context=ctx, cli_args=args)
        ours = Remapper(rules, namespace="/perception")
        for cam in ("CAM_FRONT", "CAM_BACK", "CAM_LEFT"):
            for transport in ("raw", "compressed"):
                real = camera_topics(
                    cam, transport, node.resolve_topic_name, lambda n: node.resolve_topic_name(n, only_expand=True)
                )
                assert real == camera_topics(cam, transport, ours.resolve, ours.expand), (cam, transport)
        assert ours.resolve("input/x") == node.resolve_topic_name("input/x") == "/y"
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_osp_remaps_prints_the_preset(capsys, tmp_path) -> None:
    args = ["remaps", "autoware", "--cameras", "CAM_FRONT,CAM_BACK", "--autoware-cameras", "camera0,camera3"]
    assert osp_main(args) == 0
    out = capsys.readouterr()
    words = out.out.split()
    assert words[:-2:2] == ["-r"] * 7  # three per camera, then the odometry's, then the preset's parameter
    assert words[-4:] == ["-r", "~/input/odometry:=/localization/kinematic_state", "-p", "ego_motion.odom_frame:=map"]
    rules = preset_remaps("autoware", ["CAM_FRONT", "CAM_BACK"], ["camera0", "camera3"])
    assert [parse_remap(w) for w in words[1:-2:2]] == rules
    assert ("~/input/CAM_BACK/camera_info", "/sensing/camera/camera3/camera_info") in rules
    assert out.err == "# autoware cameras: CAM_FRONT <- camera0, CAM_BACK <- camera3; ego_motion.odom_frame map\n"
    # The default mapping is explicit and covers the default cameras only: two cameras need theirs.
    assert osp_main(["remaps", "autoware", "--cameras", "CAM_FRONT,CAM_BACK"]) == 2
    assert "autoware.cameras has 6 entries" in capsys.readouterr().err
    # A params file's own mapping (a rig whose camera0 looks back) is what the remaps use.
    params = tmp_path / "p.yaml"
    cams = ["camera3", "camera1", "camera2", "camera0", "camera4", "camera5"]
    params.write_text(f"/**:\n  ros__parameters:\n    autoware:\n      cameras: [{', '.join(cams)}]\n")
    assert osp_main(["remaps", "autoware", "--params", str(params)]) == 0
    words = capsys.readouterr().out.split()
    assert "~/input/CAM_BACK/image/compressed:=/sensing/camera/camera0/image_rect_color/compressed" in words
    assert "~/input/CAM_FRONT/image:=/sensing/camera/camera3/image_rect_color" in words
    with pytest.raises(ValueError, match="distinct"):
        preset_remaps("autoware", ["CAM_FRONT", "CAM_BACK"], ["camera0", "camera0"])
    assert osp_main(["remaps", "nuscenes"]) == 0 and "-p" not in capsys.readouterr().out.split()


# -- transforms -------------------------------------------------------------------------------


def test_transform_buffer_looks_up_through_the_common_ancestor() -> None:
    rig = {c: (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in ("CAM_FRONT", "CAM_BACK")}
    buf = TransformBuffer()
    assert buf.add(static_tf_message(rig, 0, "base_link")) == 2
    assert buf.add(static_tf_message(rig, 0, "base_link")) == 0 and buf.version == 2  # nothing new
    front, back = NUSCENES_RIG["CAM_FRONT"].cam2ego, NUSCENES_RIG["CAM_BACK"].cam2ego
    np.testing.assert_array_equal(buf.lookup("base_link", "CAM_FRONT"), front)  # one edge: exact
    # Between two children of base_link: back -> base -> front.
    np.testing.assert_allclose(buf.lookup("CAM_FRONT", "CAM_BACK"), np.linalg.inv(front) @ back, atol=1e-12)
    np.testing.assert_allclose(buf.lookup("CAM_BACK", "base_link"), np.linalg.inv(back), atol=1e-12)
    lift = rigid_transform(np.array([1.0, 0.0, 0.0, 0.0]), [0.0, 0.0, 0.5])
    buf.add(static_tf_message({"base_link": ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.5))}, 0, "base_footprint"))
    np.testing.assert_allclose(buf.lookup("base_footprint", "CAM_BACK"), lift @ back, atol=1e-12)
    with pytest.raises(KeyError, match="no transform between 'CAM_FRONT' and 'odom'"):
        buf.lookup("odom", "CAM_FRONT")
    assert buf.can_transform("/base_footprint", "CAM_FRONT") and not buf.can_transform("map", "CAM_FRONT")


# -- extrinsics source --------------------------------------------------------------------------


def _yaml() -> YamlExtrinsics:
    return YamlExtrinsics(REPO / "config" / "calibration_nuscenes.yaml")


def test_auto_takes_tf_once_it_reaches_every_camera() -> None:
    ext = NodeExtrinsics("auto", "base_link", CAMERA_NAMES, _yaml(), wait_s=2.0)
    with pytest.raises(KeyError, match="waiting for /tf_static"):
        ext.get("CAM_FRONT")
    for cam in CAMERA_NAMES:
        ext.set_camera_frame(cam, cam.lower())  # the CameraInfo frame_ids differ from the YAML's
    rig = {c.lower(): (NUSCENES_RIG[c].rotation, NUSCENES_RIG[c].translation) for c in CAMERA_NAMES}
    ext.add_tf(static_tf_message(rig, 0, "base_link"))
    assert ext.decide(0.1) == (False, "extrinsics from /tf_static: every camera's frame reaches base_link")
    assert ext.choice == "tf" and ext.in_use == "tf" and ext.decide(5.0) is None  # tf for good
    for cam in CAMERA_NAMES:
        np.testing.assert_array_equal(ext.get(cam), _yaml().get(cam))


def test_auto_uses_a_given_yaml_after_the_wait_and_moves_to_tf_when_it_comes() -> None:
    ext = NodeExtrinsics("auto", "base_link", CAMERA_NAMES, _yaml(), wait_s=2.0)
    for cam in CAMERA_NAMES:
        ext.set_camera_frame(cam, cam)
    # A rig that is not the YAML's: every camera 0.3 m higher and turned 10 degrees about z.
    turn = (math.cos(math.radians(5)), 0.0, 0.0, math.sin(math.radians(5)))
    other = {}
    for c in CAMERA_NAMES:
        m = rigid_transform(turn, [0.0, 0.0, 0.3]) @ NUSCENES_RIG[c].cam2ego
        other[c] = (matrix_to_quaternion(m[:3, :3]), m[:3, 3])
    ext.add_tf(static_tf_message({c: other[c] for c in CAMERA_NAMES[:-1]}, 0, "base_link"))
    assert ext.decide(1.0) is None and ext.tf_lacks() == ["CAM_BACK_RIGHT"]
    assert ext.drop_reason(["CAM_FRONT", "CAM_BACK_RIGHT"]) == (
        "no extrinsics CAM_BACK_RIGHT: waiting for /tf_static (frame 'CAM_BACK_RIGHT' in 'base_link')"
    )
    warn, line = ext.decide(2.5)
    assert warn and "calibration_nuscenes.yaml (calibration_file) until /tf_static reaches every camera" in line
    assert line.endswith(
        "after 2 s, /tf_static does not reach CAM_BACK_RIGHT (frame 'CAM_BACK_RIGHT') from 'base_link'"
    )
    assert ext.choice == "yaml" and ext.reason("CAM_BACK_RIGHT") is None
    np.testing.assert_array_equal(ext.get("CAM_FRONT"), _yaml().get("CAM_FRONT"))
    diffs = ext.tf_differences(0.01, 0.5)
    assert [d[0] for d in diffs] == list(CAMERA_NAMES[:-1])
    for _, dm, ddeg in diffs:  # 0.3 m up plus the turn's lever arm; exactly the 10 degrees
        assert dm > 0.3 and ddeg == pytest.approx(10.0, abs=1e-6)
    # /tf_static reaches the last camera long after: auto moves to it, and says from what.
    ext.add_tf(static_tf_message({"CAM_BACK_RIGHT": other["CAM_BACK_RIGHT"]}, 0, "base_link"))
    warn, line = ext.decide(60.0)
    assert not warn and line.startswith("extrinsics from /tf_static: every camera's frame reaches base_link")
    assert "switching from" in line and "deg (" in line
    assert ext.choice == "tf" and ext.in_use.startswith("tf; switched from ") and ext.tf_differences() == []
    for c in CAMERA_NAMES:
        np.testing.assert_allclose(ext.get(c)[:3, 3], other[c][1], atol=1e-12)


def test_auto_without_a_yaml_waits_for_tf_for_good() -> None:
    ext = NodeExtrinsics("auto", "base_link", CAMERA_NAMES, None, wait_s=2.0)
    assert ext.decide(1.0) is None and ext.choice is None and ext.in_use == "waiting for /tf_static"
    warn, line = ext.decide(2.5)
    assert warn and "no extrinsics after 2 s and no calibration_file" in line and ext.choice is None
    assert ext.decide(100.0) is None and ext.choice is None  # said once; still waiting
    assert ext.reason("CAM_FRONT") == "CAM_FRONT: waiting for /tf_static (no CameraInfo frame_id to look it up by yet)"
    ext.set_camera_frame("CAM_FRONT", "cam_front_optical")
    assert ext.waiting()["CAM_FRONT"] == "cam_front_optical"
    assert ext.drop_reason(["CAM_FRONT"]) == (
        "no extrinsics CAM_FRONT: waiting for /tf_static (frame 'cam_front_optical' in 'base_link')"
    )
    with pytest.raises(CalibrationError, match="not a unit quaternion"):
        ext.add_tf(static_tf_message({"x": ((2.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))}, 0, "base_link"))


def test_optical_frame_check_tells_a_body_frame() -> None:
    front = NUSCENES_RIG["CAM_FRONT"].cam2ego
    assert optical_frame_problem("CAM_FRONT", front, "base_link") is None
    for cam in CAMERA_NAMES:  # every nuScenes camera is an optical frame
        assert optical_frame_problem(cam, NUSCENES_RIG[cam].cam2ego, "base_link") is None
    body = np.eye(4)  # camera_link: x forward, y left, z up, as base_link
    body[:3, 3] = (1.5, 0.0, 1.6)
    problem = optical_frame_problem("camera_link", body, "base_link")
    assert problem.startswith("frame 'camera_link' does not look like an optical frame")
    assert "its axes point x forward, y left, z up (a body frame such as camera_link" in problem
    assert pose_difference(front, front) == (0.0, 0.0)


# -- raw, distorted images ---------------------------------------------------------------------

K = np.array([[200.0, 0.0, 160.0], [0.0, 200.0, 90.0], [0.0, 0.0, 1.0]])
SIZE = (180, 320)
D = [-0.25, 0.08, 0.001, -0.0005, 0.0]  # plumb_bob (k1, k2, p1, p2, k3): strong barrel distortion


def _dot_image(u: float, v: float) -> np.ndarray:
    y, x = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    img = np.zeros(SIZE + (3,), np.uint8)
    img[(x - u) ** 2 + (y - v) ** 2 <= 4.0**2] = 255
    return img


def _centroid(img: np.ndarray) -> np.ndarray:
    w = img[..., 0].astype(np.float64)
    y, x = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    return np.array([(w * x).sum() / w.sum(), (w * y).sum() / w.sum()])


def test_a_distorted_camera_info_is_undistorted_and_p_is_not_k() -> None:
    """A point at normalised (0.6, 0.35) images at K's pinhole pixel only after undistortion."""
    x, y = np.array(0.6), np.array(0.35)
    pinhole = K[:2, :2] @ [0.6, 0.35] + K[:2, 2]
    xd, yd = undistort.distort_normalized(x, y, "plumb_bob", D)
    raw_px = K[:2, :2] @ [float(xd), float(yd)] + K[:2, 2]
    assert np.linalg.norm(raw_px - pinhole) > 10.0  # the distortion moves it by pixels
    info = intrinsics_to_camera_info(K, SIZE, frame_id="CAM_FRONT")
    info.d = D
    p = K.copy()
    p[:2, :2] *= 0.9  # rectification (image_proc) chose another camera matrix for the rectified images
    info.p = np.concatenate([p, np.zeros((3, 1))], axis=1).reshape(-1)
    torch.manual_seed(0)
    one_camera = get_preset("tiny").replace(camera_embeds=False)  # slot embeddings would refuse a 1-camera rig
    pipe = OccupancyPipeline(OSP(one_camera).eval(), _yaml(), ["CAM_FRONT"], pois=np.zeros((1, 3)))

    assert assembly.intrinsics_from_info(pipe, "CAM_FRONT", info, rectified=True)
    np.testing.assert_array_equal(pipe.intrinsics("CAM_FRONT")[0], p)  # rectified images: P, D unused
    assert not pipe.undistorts("CAM_FRONT")
    img, err = pipe._image("CAM_FRONT", _dot_image(*raw_px), SIZE)
    assert not err and np.linalg.norm(_centroid(img) - raw_px) < 0.5  # left as it came

    assert assembly.intrinsics_from_info(pipe, "CAM_FRONT", info, rectified=False)
    np.testing.assert_array_equal(pipe.intrinsics("CAM_FRONT")[0], K)  # raw images: K, and D undone
    assert pipe.undistorts("CAM_FRONT")
    img, err = pipe._image("CAM_FRONT", _dot_image(*raw_px), SIZE)
    assert not err and np.linalg.norm(_centroid(img) - pinhole) < 0.5  # where K projects the point

    info.distortion_model = "equidistant"
    with pytest.raises(ValueError, match="distortion model 'equidistant' with non-zero D is not supported"):
        assembly.intrinsics_from_info(pipe, "CAM_FRONT", info, rectified=False)
    info.d = [0.0] * 4  # a zero D of any model needs nothing
    assert assembly.intrinsics_from_info(pipe, "CAM_FRONT", info, rectified=False)
    assert not pipe.undistorts("CAM_FRONT")
