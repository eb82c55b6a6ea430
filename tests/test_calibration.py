"""osp_ros.calibration: the YAML format against the nuScenes rig, its errors, /tf_static feeding."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from osp_model.geometry import matrix_to_quaternion, rigid_transform
from osp_model.rig import CAMERA_NAMES, NUSCENES_RIG
from osp_ros.calibration import (
    CalibrationError,
    ExtrinsicsSource,
    StaticTransformExtrinsics,
    YamlExtrinsics,
    write_calibration_yaml,
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "config" / "calibration_nuscenes.yaml"

GOOD = """\
base_frame: base_link
cameras:
  CAM_A:
    frame_id: cam_a_optical
    translation: [1.0, 2.0, 3.0]
    rotation: [1.0, 0.0, 0.0, 0.0]
  CAM_B:
    translation: [0, 0, 1.5e-1]
    rotation: [0.7071067811865476, 0.0, 0.0, 0.7071067811865476]
"""


def test_shipped_file_matches_rig() -> None:
    ext = YamlExtrinsics(SHIPPED)
    assert isinstance(ext, ExtrinsicsSource)
    assert ext.base_frame == "base_link" and ext.cameras == CAMERA_NAMES
    for name in CAMERA_NAMES:
        cam = NUSCENES_RIG[name]
        assert ext.frame_id(name) == name
        # exact: the file holds the rig's numbers (repr round trip); see the regeneration test
        np.testing.assert_array_equal(ext.rotation(name), cam.rotation)
        np.testing.assert_array_equal(ext.translation(name), cam.translation)
        np.testing.assert_allclose(ext.get(name), cam.cam2ego, rtol=0, atol=1e-15)
        k, size = ext.intrinsics(name)
        np.testing.assert_array_equal(k, cam.intrinsics)
        assert size == cam.image_size


def test_shipped_file_is_regenerated_identically(tmp_path: Path) -> None:
    out = tmp_path / "cal.yaml"
    write_calibration_yaml(out, NUSCENES_RIG)
    assert out.read_text() == SHIPPED.read_text(), "run: python -m osp_ros.calibration config/calibration_nuscenes.yaml"


def test_round_trip_with_frame_ids_and_lookup(tmp_path: Path) -> None:
    path = tmp_path / "cal.yaml"
    frames = {n: n.lower() + "_optical" for n in CAMERA_NAMES}
    write_calibration_yaml(path, NUSCENES_RIG, base_frame="ego", frame_ids=frames, with_intrinsics=False)
    ext = YamlExtrinsics(path)
    assert ext.base_frame == "ego"
    for name in CAMERA_NAMES:
        by_frame, by_name = ext.get(frames[name]), ext.get(name)
        np.testing.assert_array_equal(by_frame, by_name)
        np.testing.assert_allclose(by_frame, NUSCENES_RIG[name].cam2ego, atol=1e-15)
        assert ext.intrinsics(name) is None
        assert frames[name] in ext and "/" + frames[name] in ext
    assert "CAM_NOPE" not in ext
    with pytest.raises(KeyError, match="CAM_NOPE.*known frame_ids: cam_front_optical"):
        ext.get("CAM_NOPE")


def test_get_returns_a_copy_and_geometry_is_right() -> None:
    ext = YamlExtrinsics.from_string(GOOD)
    a = ext.get("cam_a_optical")
    a[0, 3] = 99.0
    np.testing.assert_array_equal(ext.get("CAM_A")[:3, 3], [1.0, 2.0, 3.0])
    b = ext.get("CAM_B")  # frame_id defaults to the name; 90 degrees about z
    np.testing.assert_allclose(b[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(b[:3, 3], [0.0, 0.0, 0.15])


@pytest.mark.parametrize(
    "old, new, match",
    [
        (
            "rotation: [1.0, 0.0, 0.0, 0.0]",
            "rotation: [1.1, 0.0, 0.0, 0.0]",
            "camera CAM_A: rotation is not a unit quaternion \\(norm 1.1\\)",
        ),
        ("rotation: [1.0, 0.0, 0.0, 0.0]", "rotation: [.nan, 0.0, 0.0, 0.0]", "camera CAM_A: rotation has non-finite"),
        (
            "rotation: [1.0, 0.0, 0.0, 0.0]",
            "rotation: [1.0, 0.0, 0.0]",
            "camera CAM_A: rotation must be a list of 4 numbers",
        ),
        ("    rotation: [1.0, 0.0, 0.0, 0.0]\n", "", "camera CAM_A: missing key 'rotation'"),
        ("    translation: [0, 0, 1.5e-1]\n", "", "camera CAM_B: missing key 'translation'"),
        ("translation: [1.0, 2.0, 3.0]", "translation: [1.0, two, 3.0]", "camera CAM_A: translation must be numbers"),
        (
            "translation: [1.0, 2.0, 3.0]",
            "translaton: [1.0, 2.0, 3.0]",
            "camera CAM_A: unknown key\\(s\\) \\['translaton'\\]",
        ),
        ("frame_id: cam_a_optical", "frame_id: CAM_B", "camera CAM_B: frame_id 'CAM_B' is also used by camera CAM_A"),
        ("base_frame: base_link\n", "", "missing key 'base_frame'"),
        ("base_frame: base_link", "base_frame: ''", "base_frame must be a non-empty string"),
        ("cameras:", "cams:", "missing key 'cameras'"),
        (
            "    frame_id: cam_a_optical\n",
            "    frame_id: cam_a_optical\n    image_size: [900, 1600]\n",
            "camera CAM_A: camera_intrinsic and image_size go together",
        ),
        ("base_frame: base_link", "base_frame: [unclosed", "not valid YAML"),
    ],
)
def test_yaml_errors(tmp_path: Path, old: str, new: str, match: str) -> None:
    assert old in GOOD
    path = tmp_path / "bad.yaml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(CalibrationError, match=match) as info:
        YamlExtrinsics(path)
    assert str(path) in str(info.value)  # errors say which file
    assert isinstance(info.value, ValueError)


def test_yaml_not_a_mapping_and_empty_cameras() -> None:
    with pytest.raises(CalibrationError, match="expected a mapping"):
        YamlExtrinsics.from_string("- just\n- a list\n")
    with pytest.raises(CalibrationError, match="cameras must be a non-empty mapping"):
        YamlExtrinsics.from_string("base_frame: b\ncameras: {}\n")
    with pytest.raises(FileNotFoundError):
        YamlExtrinsics("/nonexistent/calibration.yaml")


def test_near_unit_quaternion_is_renormalised() -> None:
    ext = YamlExtrinsics.from_string(GOOD.replace("[1.0, 0.0, 0.0, 0.0]", "[1.0005, 0.0, 0.0, 0.0]"))
    np.testing.assert_allclose(ext.rotation("CAM_A"), [1.0, 0.0, 0.0, 0.0], atol=1e-15)


# ------------------------------------------------------------------------ static transforms


def _tf(parent: str, child: str, t4: np.ndarray):
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    q = matrix_to_quaternion(t4[:3, :3])  # (w, x, y, z)
    tr = msg.transform.translation
    tr.x, tr.y, tr.z = (float(v) for v in t4[:3, 3])
    rot = msg.transform.rotation
    rot.w, rot.x, rot.y, rot.z = (float(v) for v in q)
    return msg


def test_static_transforms_from_rig() -> None:
    pytest.importorskip("geometry_msgs.msg")
    src = StaticTransformExtrinsics("base_link", aliases={n: n.lower() for n in CAMERA_NAMES})
    src.add_all(_tf("base_link", n.lower(), NUSCENES_RIG[n].cam2ego) for n in CAMERA_NAMES)
    assert isinstance(src, ExtrinsicsSource) and src.base_frame == "base_link"
    for n in CAMERA_NAMES:
        np.testing.assert_allclose(src.get(n.lower()), NUSCENES_RIG[n].cam2ego, atol=1e-12)
        np.testing.assert_allclose(src.get(n), NUSCENES_RIG[n].cam2ego, atol=1e-12)  # by alias


def test_static_transform_chain_and_tfmessage() -> None:
    pytest.importorskip("geometry_msgs.msg")
    mount = rigid_transform(np.array([0.9238795325112867, 0.0, 0.0, 0.3826834323650898]), [1.0, 0.0, 1.2])
    optical = rigid_transform(np.array([0.5, -0.5, 0.5, -0.5]), [0.0, 0.05, 0.0])
    src = StaticTransformExtrinsics("/base_link")
    # A TFMessage-like batch, child before parent, with ROS 1 style leading slashes.
    src.add(
        SimpleNamespace(transforms=[_tf("cam_link", "/cam_optical", optical), _tf("/base_link", "cam_link", mount)])
    )
    np.testing.assert_allclose(src.get("cam_optical"), mount @ optical, atol=1e-12)
    p_cam = np.array([0.0, 0.0, 2.0, 1.0])  # 2 m along the optical axis
    np.testing.assert_allclose(src.get("cam_optical") @ p_cam, mount @ (optical @ p_cam), atol=1e-12)
    assert set(src.frames) == {"cam_optical", "cam_link"}
    np.testing.assert_array_equal(src.get("base_link"), np.eye(4))


def test_static_transform_errors() -> None:
    pytest.importorskip("geometry_msgs.msg")
    src = StaticTransformExtrinsics("base_link")
    src.add(_tf("odom", "cam", np.eye(4)))
    with pytest.raises(
        KeyError, match="no transform between 'cam' and 'base_link' \\(from 'cam' the tree reaches 'odom'"
    ):
        src.get("cam")
    assert "cam" not in src
    src.add(_tf("cam", "odom", np.eye(4)))
    with pytest.raises(KeyError, match="form a loop"):
        src.get("cam")
    bad = _tf("base_link", "cam2", np.eye(4))
    bad.transform.rotation.w = 2.0
    with pytest.raises(CalibrationError, match="transform 'base_link' -> 'cam2': rotation is not a unit quaternion"):
        src.add(bad)
    with pytest.raises(CalibrationError, match="own parent"):
        src.add(_tf("cam", "cam", np.eye(4)))
    with pytest.raises(CalibrationError, match="must be set"):
        src.add(_tf("", "cam3", np.eye(4)))
