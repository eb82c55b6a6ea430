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


def _full_imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, full dotted name) of every import in one file, relative ones resolved against the
    file's package; `from a import b` gives both `a` and `a.b` (b may be a module)."""
    package = list(path.relative_to(root).with_suffix("").parts[:-1])
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            parts = package[: len(package) - node.level + 1] if node.level else []
            base = ".".join(parts + ([node.module] if node.module else []))
            out += [(node.lineno, base)] + [(node.lineno, f"{base}.{a.name}") for a in node.names]
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((node.lineno, node.args[0].value))
    return out


def _importers(paths: list[Path], forbidden: tuple[str, ...], root: Path = ROOT) -> list[str]:
    """'file:line imports name' for each import of a forbidden package (or a module inside it)."""
    bad = []
    for path in paths:
        for line, name in _full_imports(path, root):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                bad.append(f"{path.relative_to(root)}:{line} imports {name}")
    return sorted(set(bad))


def _core_modules(root: Path = ROOT) -> list[Path]:
    """osp_ros' own modules: everything under osp_ros/ outside osp_ros/tools/."""
    tools = root / "osp_ros" / "tools"
    return sorted(p for p in (root / "osp_ros").rglob("*.py") if tools not in p.parents)


def test_the_node_never_imports_the_offline_tools_or_the_fixtures() -> None:
    """osp_ros/tools/ holds the offline `osp` commands and msg_fixtures/ the recorded bags and
    their generator; the node's own modules stay free of both (cli.py names them only as
    strings, imported when `osp` runs), so bag reading and writing lives in osp_ros/bag_io.py."""
    assert (ROOT / "osp_ros" / "bag_io.py").exists() and not (ROOT / "osp_ros" / "tools" / "bag_io.py").exists()
    assert _importers(_core_modules(), ("osp_ros.tools", "msg_fixtures")) == []


def test_the_fixtures_never_import_the_offline_tools() -> None:
    """msg_fixtures builds on osp_model and osp_ros' core only: the tools (demo, bench) import
    the fixtures, so the other way round would be a loop."""
    assert _importers(sorted((ROOT / "msg_fixtures").rglob("*.py")), ("osp_ros.tools",)) == []


def test_the_loop_check_resolves_relative_and_dynamic_imports(tmp_path: Path) -> None:
    (tmp_path / "osp_ros" / "tools").mkdir(parents=True)
    (tmp_path / "msg_fixtures").mkdir()
    (tmp_path / "osp_ros" / "a.py").write_text("from .tools import replay\nfrom . import bag_io\n")
    (tmp_path / "osp_ros" / "b.py").write_text("def f():\n    from msg_fixtures.make_fixtures import x\n")
    (tmp_path / "osp_ros" / "tools" / "c.py").write_text("from msg_fixtures import DRIVE_SMALL\n")
    (tmp_path / "msg_fixtures" / "d.py").write_text(
        "import importlib\nimportlib.import_module('osp_ros.tools.bench')\nfrom osp_ros.bag_io import x\n"
    )
    (tmp_path / "msg_fixtures" / "e.py").write_text("from osp_ros import tools\n")
    core = _importers(_core_modules(tmp_path), ("osp_ros.tools", "msg_fixtures"), tmp_path)
    assert core == [
        "osp_ros/a.py:1 imports osp_ros.tools",
        "osp_ros/a.py:1 imports osp_ros.tools.replay",
        "osp_ros/b.py:2 imports msg_fixtures.make_fixtures",
        "osp_ros/b.py:2 imports msg_fixtures.make_fixtures.x",
    ]
    fixtures = _importers(sorted((tmp_path / "msg_fixtures").rglob("*.py")), ("osp_ros.tools",), tmp_path)
    assert fixtures == ["msg_fixtures/d.py:2 imports osp_ros.tools.bench", "msg_fixtures/e.py:1 imports osp_ros.tools"]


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
