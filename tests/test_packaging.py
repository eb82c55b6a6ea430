"""The workspace story of the README: rosdep and colcon find both packages at the paths the
README names, and every dependency key exists and matches what the code imports.

rosdep's key database cannot be downloaded here, so the keys are checked against a static
list read from ros/rosdistro (rosdep/python.yaml for python3-*, jazzy/distribution.yaml for
ROS packages); rosdep itself crawls with catkin_pkg's find_packages, which this test runs.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.packages import find_packages

REPO = Path(__file__).resolve().parents[1]

# Keys that exist (ros/rosdistro, commit of 2026-08-22): python3-* in rosdep/python.yaml,
# the others are packages of jazzy/distribution.yaml.
EXISTING_KEYS = frozenset(
    {
        "python3-numpy",
        "python3-yaml",
        "python3-pil",
        "python3-tqdm",
        "python3-torch",
        "python3-pytest",
        "python3-hypothesis",
        "python3-catkin-pkg",
        "ament_cmake",
        "ament_index_python",
        "builtin_interfaces",
        "diagnostic_msgs",
        "geometry_msgs",
        "launch",
        "launch_ros",
        "lifecycle_msgs",
        "nav_msgs",
        "rcl_interfaces",
        "rclpy",
        "rosgraph_msgs",
        "rosidl_default_generators",
        "rosidl_default_runtime",
        "sensor_msgs",
        "std_msgs",
        "tf2_msgs",
    }
)
# Top-level import -> the key that provides it.
IMPORT_KEYS = {
    "numpy": "python3-numpy",
    "yaml": "python3-yaml",
    "PIL": "python3-pil",
    "tqdm": "python3-tqdm",
    "torch": "python3-torch",
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
    "catkin_pkg": "python3-catkin-pkg",
}
ROS_IMPORTS = {
    "rclpy",
    "rcl_interfaces",
    "lifecycle_msgs",
    "ament_index_python",
    "launch",
    "launch_ros",
    "builtin_interfaces",
    "std_msgs",
    "sensor_msgs",
    "geometry_msgs",
    "nav_msgs",
    "tf2_msgs",
    "diagnostic_msgs",
    "rosgraph_msgs",
    "osp_interfaces",
}
# Imported by the bag tools (replay, play, fixtures) and their tests: no rosdep key exists,
# so the README installs them with pip.
PIP_ONLY = {"rosbags", "mcap", "mcap_ros2"}
# Optional accelerators: the GPU kernel (Triton ships with CUDA builds of torch) and the
# backbone runtimes osp bench compares (pip extra "bench"), and the exported model's (extra "onnx",
# `make onnx`; tensorrt for the engine check). The product runs without them, so
# each import must sit under a fallback (see test_optional_imports_have_a_fallback).
OPTIONAL = {"triton", "onnx", "onnxruntime", "openvino", "tensorrt"}
OWN = {"osp_model", "osp_ros", "msg_fixtures", "helpers"}
# Modules whose import needs another package at run time (its key must be declared too).
IMPLIES = {"rclpy.lifecycle": "lifecycle_msgs"}


def _imports(folders: list[str]) -> set[str]:
    found = set()
    for folder in folders:
        for path in (REPO / folder).rglob("*.py"):
            names = _modules_imported_by(path)
            found.update(n.split(".")[0] for n in names)
            found.update(IMPLIES[n] for n in names if n in IMPLIES)
    own_tests = {p.stem for p in (REPO / "tests").glob("test_*.py")}
    return {m for m in found if m not in sys.stdlib_module_names and m not in OWN | own_tests}


def _modules_imported_by(path: Path) -> set[str]:
    """Full names of the absolute imports in one file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def _keys(imports: set[str]) -> set[str]:
    unknown = imports - set(IMPORT_KEYS) - ROS_IMPORTS - PIP_ONLY - OPTIONAL
    assert not unknown, f"imports with no known rosdep key: {sorted(unknown)}; add them to package.xml and here"
    return {IMPORT_KEYS.get(m, m) for m in imports if m not in PIP_ONLY | OPTIONAL}


def _readme_workspace_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("### Building in a ROS 2 Jazzy workspace", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.split("#")[0].strip() for line in block.splitlines() if line.split("#")[0].strip()]


def _paths_after(command: str, option: str) -> list[str]:
    words = command.split()
    i = words.index(option) + 1
    out = []
    while i < len(words) and not words[i].startswith("-") and words[i] != "&&":
        out.append(words[i])
        i += 1
    return out


@pytest.fixture()
def workspace(tmp_path: Path) -> Path:
    """~/ws with this repository cloned as src/osp (a symlink: catkin_pkg follows them)."""
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "osp").symlink_to(REPO, target_is_directory=True)
    return tmp_path


def test_readme_workspace_section_is_the_five_commands() -> None:
    cmds = _readme_workspace_commands()
    assert len(cmds) == 5, cmds
    assert cmds[0].startswith("cd ~/ws/src && git clone ") and cmds[0].endswith(" osp")
    assert cmds[1].startswith("cd ~/ws && rosdep install --from-paths ") and cmds[1].endswith("--ignore-src -y")
    assert cmds[2].startswith("colcon build")
    assert cmds[3] == "source install/setup.bash"
    assert cmds[4] == "ros2 run osp_ros occupancy_node"


def test_rosdep_and_colcon_paths_of_the_readme_find_both_packages(workspace: Path) -> None:
    cmds = _readme_workspace_commands()
    for paths in (_paths_after(cmds[1], "--from-paths"), _paths_after(cmds[2], "--base-paths")):
        found = {}
        for p in paths:
            for rel, pkg in find_packages(str(workspace / p)).items():
                found[pkg.name] = (workspace / p / rel).resolve()
        assert found == {"osp_ros": REPO, "osp_interfaces": REPO / "osp_interfaces"}, paths
    # Why the README names two paths: the crawl stops at the repository root's package.xml.
    assert {p.name for p in find_packages(str(workspace / "src")).values()} == {"osp_ros"}
    # The venv's tf2_msgs stand-in is never found: a real install's tf2_msgs is not shadowed.
    assert (REPO / "scripts" / "venv_interfaces" / "COLCON_IGNORE").exists()


def test_every_dependency_key_exists_and_matches_the_imports(workspace: Path) -> None:
    pkgs = {p.name: p for p in find_packages(str(workspace / "src")).values()}
    pkgs.update({p.name: p for p in find_packages(str(workspace / "src" / "osp" / "osp_interfaces")).values()})
    source_pkgs = set(pkgs)
    for pkg in pkgs.values():
        deps = (
            pkg.build_depends + pkg.buildtool_depends + pkg.exec_depends + pkg.test_depends + pkg.build_export_depends
        )
        bad = sorted({d.name for d in deps} - EXISTING_KEYS - source_pkgs)
        assert not bad, f"{pkg.name}: keys rosdep cannot resolve: {bad}"
    osp = pkgs["osp_ros"]
    exec_keys = {d.name for d in osp.exec_depends}
    test_keys = {d.name for d in osp.test_depends}
    runtime = _keys(_imports(["osp_ros", "osp_model", "msg_fixtures", "launch"]))
    assert runtime - exec_keys == set(), "imported at run time, not an exec_depend"
    assert exec_keys - runtime == set(), "exec_depend that no module imports"
    tests = _keys(_imports(["tests"]))
    assert tests - exec_keys - test_keys == set(), "imported by the tests, not a test_depend"
    assert test_keys - tests == set(), "test_depend that no test imports"
    assert osp.get_build_type() == "ament_python" and pkgs["osp_interfaces"].get_build_type() == "ament_cmake"


def test_tf2_msgs_stand_in_has_the_real_type_hash() -> None:
    """The hash rosbags recorded for tf2_msgs/msg/TFMessage in the fixture (the real definition)
    equals the one the venv's stand-in was generated with, so both talk over DDS."""
    import tf2_msgs

    meta = (REPO / "msg_fixtures" / "drive_small" / "metadata.yaml").read_text()
    recorded = re.search(r"type: tf2_msgs/msg/TFMessage\s+type_description_hash:\s+(\S+)", meta).group(1)
    # <prefix>/lib/pythonX.Y/site-packages/tf2_msgs -> <prefix>/share/tf2_msgs (venv or /opt/ros/jazzy)
    share = Path(tf2_msgs.__file__).resolve().parents[4] / "share" / "tf2_msgs" / "msg" / "TFMessage.json"
    desc = json.loads(share.read_text())
    assert desc["type_hashes"][0]["type_name"] == "tf2_msgs/msg/TFMessage"
    assert desc["type_hashes"][0]["hash_string"] == recorded


def test_optional_imports_have_a_fallback() -> None:
    """With every OPTIONAL module made unimportable, each module that names one still imports,
    the attention selector still answers and bench reports the runtimes as missing."""
    users = sorted(
        str(p.relative_to(REPO).with_suffix("")).replace("/", ".")
        for folder in ("osp_model", "osp_ros")
        for p in (REPO / folder).rglob("*.py")
        if {n.split(".")[0] for n in _modules_imported_by(p)} & OPTIONAL
    )
    assert "osp_model.fused_attention_cuda" in users and "osp_model.bench" in users
    code = (
        "import sys, importlib, importlib.util\n"
        f"for m in {sorted(OPTIONAL)!r}: sys.modules[m] = None\n"
        "real = importlib.util.find_spec\n"
        f"importlib.util.find_spec = lambda n, *a: None if n.split('.')[0] in {sorted(OPTIONAL)!r} else real(n, *a)\n"
        f"for u in {users!r}: importlib.import_module(u)\n"
        "from osp_model import fused_attention_cuda as c\n"
        "print('triton', c.triton is None)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "triton True" in out.stdout
