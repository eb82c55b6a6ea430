"""The `osp` command line: one tool, one subcommand per job.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args)`.
Modules import their optional dependencies (rclpy, bag libraries) inside `run`, so the
pure subcommands work without ROS.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "world": ("osp_model.data.world", "generate a synthetic Occ3D-format driving data set"),
    "train": ("osp_model.train", "train an OSP model"),
    "eval": ("osp_model.evaluate", "Occ3D mIoU of a checkpoint on a data set"),
    "eval-table": ("osp_model.eval_table", "side-by-side per-class table of `osp eval --json` results (Markdown)"),
    "export": ("osp_model.checkpoint", "write a slim (float16) copy of a checkpoint for shipping"),
    "export-onnx": ("osp_model.onnx_export", "the model as ONNX (backbone.onnx, decoder.onnx, a JSON sidecar)"),
    "bench": ("osp_ros.tools.bench", "measure how osp's cost grows with its work"),
    "load": ("osp_ros.tools.load_test", "six camera streams into a node process for a while: RSS, drops, latency"),
    "fixtures": ("msg_fixtures.make_fixtures", "render a synthetic drive into a rosbag2 MCAP bag (reproducible)"),
    "replay": (
        "osp_ros.tools.replay",
        "run the node's sync and inference offline over a bag, write the clouds to a bag",
    ),
    "play": ("osp_ros.tools.play", "publish a bag's messages at their recorded rate, with /clock"),
    "remaps": ("osp_ros.topics", "the node's input remap rules of a preset (nuscenes, autoware), as --ros-args"),
    "render": ("osp_ros.tools.render", "pictures (bird's-eye map, cameras) of a bag's clouds"),
    "demo": ("osp_ros.tools.demo", "the main job on the embedded default: replay the fixture drive, score it, draw it"),
    "nuscenes-to-bag": (
        "osp_ros.tools.nuscenes_to_bag",
        "convert one nuScenes scene (JSON tables) to a rosbag2 MCAP bag",
    ),
    "nuscenes-infos": (
        "osp_model.data.nuscenes_infos",
        "Occ3D-nuScenes info files for the loader from the nuScenes tables",
    ),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `osp` parser; with `only`, the options of that subcommand alone are added (the
    others are listed with their help, and their modules, torch's among them, not imported)."""
    parser = argparse.ArgumentParser(prog="osp", description="Occupancy as Set of Points")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if only is not None and name != only:
            continue
        try:
            importlib.import_module(module).add_arguments(p)
        except ImportError as exc:  # a subcommand whose optional deps are missing
            p.set_defaults(_import_error=str(exc))
    return parser


def _command_of(argv: list[str]) -> str:
    """The subcommand argv names: its first word that is not an option ('' for none)."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command_of(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "_import_error", None):
        print(f"osp {args.command}: cannot run: {args._import_error}", file=sys.stderr)
        return 2
    rc = importlib.import_module(args._module).run(args)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
