"""`osp eval-table`: per-class columns from `osp eval --json` files, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from osp_model.classes import CLASS_NAMES, FREE
from osp_ros.cli import main as osp_main


def _result(path: Path, base: float, frames: int) -> Path:
    per_class = {n: base + i for i, n in enumerate(CLASS_NAMES) if i != FREE}
    model = {"mIoU": sum(per_class.values()) / len(per_class), "geometric_IoU": 50.0 + base, "per_class": per_class}
    path.write_text(json.dumps({"frames": frames, "model": model}))
    return path


def test_columns_follow_the_arguments_and_hold_each_files_numbers(tmp_path: Path, capsys) -> None:
    a, b = _result(tmp_path / "a.json", 1.0, 120), _result(tmp_path / "b.json", 10.0, 30)
    assert osp_main(["eval-table", f"old={a}", f"new={b}"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| class | old | new |" and len(lines) == 2 + 17 + 3
    assert lines[2] == "| others | 1.00 | 10.00 |"  # class 0
    assert lines[2 + 16] == "| vegetation | 17.00 | 26.00 |"  # class 16
    assert lines[-3] == "| **mIoU** | **9.00** | **18.00** |"
    assert lines[-2:] == ["| geometric IoU | 51.00 | 60.00 |", "| keyframes | 120 | 30 |"]
    assert osp_main(["eval-table", "--summary", f"x={a}"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 5


@pytest.mark.parametrize("spec", ["nolabel", "x=", "=a.json", "x={missing}", "x={bad}"])
def test_bad_arguments_are_refused_with_the_reason(tmp_path: Path, capsys, spec: str) -> None:
    (tmp_path / "bad.json").write_text(json.dumps({"frames": 1}))
    spec = spec.format(missing=tmp_path / "none.json", bad=tmp_path / "bad.json")
    assert osp_main(["eval-table", spec]) == 2
    err = capsys.readouterr().err
    assert err.startswith("osp eval-table: ") and ("LABEL=PATH" in err or "cannot read" in err or "per_class" in err)
