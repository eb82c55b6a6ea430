"""The layering rule, read from the source: osp_model is pure PyTorch + numpy, never ROS."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# What a file under osp_model may not import: the ROS side of the project and ROS itself.
FORBIDDEN = ("osp_ros", "osp_interfaces", "rclpy", "rosbags", "mcap", "mcap_ros2", "launch", "launch_ros")
FORBIDDEN_SUFFIX = ("_msgs", "_srvs")  # sensor_msgs, std_msgs, tf2_msgs, ..., std_srvs


def _imported(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, top-level module) of every import, including importlib.import_module("...")."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value.split(".")[0]))
    return out


def _violations(folder: Path, root: Path = ROOT) -> list[str]:
    bad = []
    for path in sorted(folder.rglob("*.py")):
        for line, mod in _imported(ast.parse(path.read_text(), str(path))):
            if mod in FORBIDDEN or mod.endswith(FORBIDDEN_SUFFIX):
                bad.append(f"{path.relative_to(root)}:{line} imports {mod}")
    return bad


def test_osp_model_never_imports_ros() -> None:
    assert _violations(ROOT / "osp_model") == []


def test_the_check_sees_every_form_of_import(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("import rclpy\nfrom osp_ros.sync import Frame\n")
    (pkg / "b.py").write_text("def f():\n    from sensor_msgs.msg import Image\n    return Image\n")
    (pkg / "c.py").write_text("import importlib\nm = importlib.import_module('osp_ros.tools.replay')\n")
    (pkg / "d.py").write_text("import numpy, torch\nfrom . import a\n# osp_ros in a comment is fine\n")
    assert _violations(pkg, tmp_path) == [
        "pkg/a.py:1 imports rclpy",
        "pkg/a.py:2 imports osp_ros",
        "pkg/b.py:2 imports sensor_msgs",
        "pkg/c.py:2 imports osp_ros",
    ]


def test_the_node_never_imports_the_offline_tools() -> None:
    """osp_ros/tools/ holds the offline `osp` commands; the node's own modules stay free of them
    (cli.py names them only as strings, imported when `osp` runs)."""
    bad = []
    for path in sorted((ROOT / "osp_ros").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(p for p in ("osp_ros" if node.level else "", node.module or "") if p)
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            if any(n == "osp_ros.tools" or n.startswith("osp_ros.tools.") for n in names):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert bad == []


def test_osp_imports_only_the_subcommand_it_runs() -> None:
    """`osp --help` lists every subcommand without importing one; `osp remaps ...` imports
    only its own module (torch and the tools stay out)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from osp_ros import cli\n"
        "for argv in (['--help'], ['remaps', '--help']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "    print(sorted(m for m in ('torch', 'osp_ros.tools.replay', 'osp_model.train', 'osp_ros.topics')"
        " if m in sys.modules))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()
    assert "replay" in res.stdout and "nuscenes-to-bag" in res.stdout  # the listing names them all
    marks = [line for line in lines if line.startswith("[")]
    assert marks == ["[]", "['osp_ros.topics']"]


def test_no_product_function_is_over_80_lines() -> None:
    """The developers' guide: no product function over 80 lines (decorators not counted)."""
    long = []
    for path in sorted([*(ROOT / "osp_model").rglob("*.py"), *(ROOT / "osp_ros").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > 80:
                    long.append(f"{path.relative_to(ROOT)}::{node.name} ({lines} lines)")
    assert not long, long
