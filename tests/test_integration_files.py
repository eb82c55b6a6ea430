"""What an integrator opens beside the node: the launch file (what it imports, the managed
node's autostart), config/osp.rviz and config/osp.foxglove.json (their topic names against
the node's own), and the QueryPoints definition (label is UINT32, as the cloud carries it)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import yaml
from lifecycle_msgs.msg import Transition
from rclpy.expand_topic_name import expand_topic_name

from osp_model.rig import CAMERA_NAMES
from osp_ros.params import DEFAULTS
from osp_ros.topics import CLOUD_NAME, DEFAULT_CAMERAS, NODE_NAME, nuscenes_image_topic

from helpers.launch_fakes import fake_launch_modules
from helpers.procs import REPO

LAUNCH = REPO / "launch" / "osp.launch.py"


def _cloud_topic() -> str:
    """The node's cloud topic without a namespace, as rcl expands `~/occupancy`."""
    return expand_topic_name(CLOUD_NAME, NODE_NAME, "/")


def test_default_cameras_are_the_models() -> None:
    assert DEFAULT_CAMERAS == tuple(CAMERA_NAMES) == tuple(DEFAULTS["cameras"])


def test_the_launch_file_imports_neither_torch_nor_osp_model() -> None:
    script = textwrap.dedent(
        f"""
        import importlib.util, sys
        from pathlib import Path
        from types import SimpleNamespace
        sys.path.insert(0, {str(REPO / "tests")!r})
        from helpers.launch_fakes import fake_launch_modules
        sys.modules.update(fake_launch_modules(Path({str(REPO)!r})))
        spec = importlib.util.spec_from_file_location("osp_launch", {str(LAUNCH)!r})
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        desc = mod.generate_launch_description()
        opaque = next(a for a in desc.args[0] if type(a).__name__ == "OpaqueFunction").kwargs["function"]
        config = dict(namespace="", node_name="occupancy_node", inputs="autoware", remaps_file="",
                      use_sim_time="false", lifecycle="true", autostart="true", shm="false")
        config["params_file"] = {str(REPO / "config" / "osp.params.yaml")!r}
        actions = opaque(SimpleNamespace(launch_configurations=config))
        assert len(actions) == 3, actions
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "osp_model"))
        print("HEAVY", heavy)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout, out.stdout


def _launch(monkeypatch, **config: str) -> list:
    for name, mod in fake_launch_modules(REPO).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("osp_launch", LAUNCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    desc = mod.generate_launch_description()
    opaque = next(a for a in desc.args[0] if type(a).__name__ == "OpaqueFunction").kwargs["function"]
    values = dict(namespace="perception", node_name="occupancy_node", inputs="none", remaps_file="")
    values.update(params_file=str(REPO / "config" / "osp.params.yaml"), use_sim_time="false", shm="false")
    values.update(config)
    return opaque(SimpleNamespace(launch_configurations=values))


def test_lifecycle_autostart_configures_then_activates(monkeypatch) -> None:
    node, handler, configure = _launch(monkeypatch, lifecycle="true", autostart="true")
    assert type(node).__name__ == "LifecycleNode" and node.kwargs["executable"] == "occupancy_lifecycle_node"
    event = configure.kwargs["event"]  # emitted at once: configure
    assert event.kwargs["transition_id"] == Transition.TRANSITION_CONFIGURE
    assert event.kwargs["lifecycle_node_matcher"] == ("matches", node)
    on = handler.args[0]  # once inactive (configure succeeded): activate
    assert on.kwargs["target_lifecycle_node"] is node and on.kwargs["goal_state"] == "inactive"
    (activate,) = on.kwargs["entities"]
    assert activate.kwargs["event"].kwargs["transition_id"] == Transition.TRANSITION_ACTIVATE
    # Without autostart the managed node waits for a manager; the plain node never gets events.
    assert len(_launch(monkeypatch, lifecycle="true", autostart="false")) == 1
    (plain,) = _launch(monkeypatch, lifecycle="false", autostart="true")
    assert type(plain).__name__ == "Node"


def test_rviz_config_topics_are_the_nodes() -> None:
    doc = yaml.safe_load((REPO / "config" / "osp.rviz").read_text())
    manager = doc["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == DEFAULTS["base_frame"]
    by_class: dict[str, list] = {}
    for d in manager["Displays"]:
        by_class.setdefault(d["Class"], []).append(d)
    (cloud,) = by_class["rviz_default_plugins/PointCloud2"]
    assert cloud["Topic"]["Value"] == _cloud_topic() == "/occupancy_node/occupancy"
    assert cloud["Color Transformer"] == "RGB8"  # the cloud's packed rgb field: Occ3D colours
    images = {d["Name"]: d["Topic"]["Value"] for d in by_class["rviz_default_plugins/Image"]}
    assert images == {c: nuscenes_image_topic(c) for c in CAMERA_NAMES}


def test_foxglove_layout_topics_are_the_nodes() -> None:
    doc = json.loads((REPO / "config" / "osp.foxglove.json").read_text())
    panels = doc["configById"]
    (three_d,) = [v for k, v in panels.items() if k.startswith("3D!")]
    assert list(three_d["topics"]) == [_cloud_topic()] and three_d["followTf"] == DEFAULTS["base_frame"]
    assert three_d["topics"][_cloud_topic()]["colorField"] == "rgb"
    images = sorted(v["imageMode"]["imageTopic"] for k, v in panels.items() if k.startswith("Image!"))
    assert images == sorted(nuscenes_image_topic(c) for c in CAMERA_NAMES)

    def leaves(node) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(panels)  # every panel is placed, none twice


def test_query_points_srv_documents_label_as_uint32() -> None:
    text = (REPO / "osp_interfaces" / "srv" / "QueryPoints.srv").read_text()
    assert "label (UINT32" in text and "UINT8" not in text
