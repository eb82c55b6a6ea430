"""`osp eval-table`: a side-by-side per-class table of `osp eval --json` results (Markdown).

    osp eval-table old=docs/shipped_model_eval_old.json new=docs/shipped_model_eval.json

Each argument is LABEL=PATH; the columns follow the arguments' order. docs/shipped_model.md
and README's shipped-model table are made with it. `--summary` prints only the mIoU,
geometric IoU and keyframe rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .classes import CLASS_NAMES, FREE


def _load(spec: str) -> tuple[str, dict]:
    label, sep, path = spec.partition("=")
    if not sep or not label or not path:
        raise ValueError(f"expected LABEL=PATH, got {spec!r}")
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    if not isinstance(result, dict) or "per_class" not in result.get("model", {}):
        raise ValueError(f"{path} is not an `osp eval --json` result (no model.per_class)")
    return label, result


def table(results: list[tuple[str, dict]], summary: bool = False) -> str:
    """The Markdown table of these results (per class unless `summary`)."""
    head = "| class | " + " | ".join(label for label, _ in results) + " |"
    rule = "|---|" + "---:|" * len(results)
    rows = []
    if not summary:
        for c, name in enumerate(CLASS_NAMES):
            if c == FREE:
                continue
            rows.append(f"| {name} | " + " | ".join(f"{r['model']['per_class'][name]:.2f}" for _, r in results) + " |")
    rows.append("| **mIoU** | " + " | ".join(f"**{r['model']['mIoU']:.2f}**" for _, r in results) + " |")
    rows.append("| geometric IoU | " + " | ".join(f"{r['model']['geometric_IoU']:.2f}" for _, r in results) + " |")
    rows.append("| keyframes | " + " | ".join(str(r["frames"]) for _, r in results) + " |")
    return "\n".join([head, rule, *rows])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="+", metavar="LABEL=PATH", help="an `osp eval --json` file and its column label")
    p.add_argument("--summary", action="store_true", help="mIoU and geometric IoU only")


def run(args: argparse.Namespace) -> int:
    try:
        results = [_load(s) for s in args.results]
        print(table(results, args.summary))
    except (ValueError, KeyError) as exc:
        print(f"osp eval-table: {exc}", file=sys.stderr)
        return 2
    return 0
