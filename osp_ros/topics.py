"""The node's input topics and their remapping: one rule for the node, replay and the tools.

Pure Python (no rclpy): the node passes rclpy's own name resolution in, replay and the tests
use `Remapper`, which applies ROS 2 remap rules the way rcl does.

Inputs, per camera (private names: a namespace and the node name apply; every one remappable):

    ~/input/<camera>/image              sensor_msgs/Image            (image_transport: raw)
    ~/input/<camera>/image/compressed   sensor_msgs/CompressedImage  (image_transport: compressed)
    ~/input/<camera>/camera_info        sensor_msgs/CameraInfo

and one for the ego's motion (osp_ros/ego_motion.py; /tf is read as it is, like /tf_static):

    ~/input/odometry                    nav_msgs/Odometry

`camera_topics` resolves them as image_transport's camera subscriber lays them out: remapping
the base `.../image` is enough, `/compressed` is then `<base>/compressed` and `camera_info`
the sibling `<base's parent>/camera_info`; a remap of `.../image/compressed` or
`.../camera_info` itself wins over that.

Remap presets (`preset_remaps`, `osp remaps PRESET` prints them as `--ros-args` arguments,
the launch file takes `inputs:=PRESET`):

    nuscenes   /<camera>/image_rect_compressed, /<camera>/camera_info   (the Foxglove nuScenes
               converter's names; osp's fixture bag and `osp nuscenes-to-bag` use them), /odom
    autoware   /sensing/camera/camera<N>/image_rect_color[/compressed],
               /sensing/camera/camera<N>/camera_info, N = the camera's index in `cameras`,
               /localization/kinematic_state
    none       the private names as they are
"""

from __future__ import annotations

import posixpath
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "NODE_NAME",
    "CameraTopics",
    "DEFAULT_CAMERAS",
    "PRESETS",
    "Remapper",
    "camera_topics",
    "input_names",
    "nuscenes_image_topic",
    "nuscenes_info_topic",
    "NUSCENES_ODOMETRY_TOPIC",
    "ODOMETRY_NAME",
    "parse_remap",
    "preset_remaps",
    "remap_args",
]

# The node's default name (`occupancy_node`, the entry point's too): `~` expands under it.
NODE_NAME = "occupancy_node"
# The default `cameras` (osp_model.rig.CAMERA_NAMES; a test keeps them equal), here so that the
# launch file and `osp remaps` need neither torch nor osp_model.
DEFAULT_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")

PRESETS = ("none", "nuscenes", "autoware")
CLOUD_NAME = "~/occupancy"
QUERY_NAME = "~/query_points"
ODOMETRY_NAME = "~/input/odometry"
NUSCENES_ODOMETRY_TOPIC = "/odom"  # where osp's fixture and `osp nuscenes-to-bag` put nav_msgs/Odometry
AUTOWARE_ODOMETRY_TOPIC = "/localization/kinematic_state"


@dataclass(frozen=True)
class CameraTopics:
    """The resolved topics of one camera."""

    camera: str
    image: str  # the topic subscribed for images (raw or compressed, by the transport)
    info: str


@dataclass(frozen=True)
class InputNames:
    """The private (unresolved) input names of one camera."""

    image: str
    compressed: str
    info: str


def input_names(camera: str) -> InputNames:
    """`~/input/<camera>/image`, `.../image/compressed` and `.../camera_info`."""
    base = f"~/input/{camera}"
    return InputNames(f"{base}/image", f"{base}/image/compressed", f"{base}/camera_info")


def camera_topics(
    camera: str, transport: str, resolve: Callable[[str], str], expand: Callable[[str], str]
) -> CameraTopics:
    """The topics one camera is subscribed on (rules in the module doc).

    `resolve` expands and remaps a name, `expand` only expands it (rclpy:
    `node.resolve_topic_name(name)` and `node.resolve_topic_name(name, only_expand=True)`).
    """
    if transport not in ("raw", "compressed"):
        raise ValueError(f"image transport must be raw or compressed, got {transport!r}")
    names = input_names(camera)
    base = resolve(names.image)
    base_remapped = base != expand(names.image)
    image = base
    if transport == "compressed":
        image = resolve(names.compressed)
        if image == expand(names.compressed):  # not remapped itself: it follows the base
            image = base + "/compressed"
    info = resolve(names.info)
    if info == expand(names.info) and base_remapped:
        info = posixpath.join(posixpath.dirname(base), "camera_info")
    return CameraTopics(camera, image, info)


def nuscenes_image_topic(camera: str) -> str:
    """The compressed image topic of a camera in a nuScenes bag (the Foxglove converter's)."""
    return f"/{camera}/image_rect_compressed"


def nuscenes_info_topic(camera: str) -> str:
    """The CameraInfo topic of a camera in a nuScenes bag."""
    return f"/{camera}/camera_info"


def preset_remaps(preset: str, cameras: Sequence[str]) -> list[tuple[str, str]]:
    """Remap rules (from, to) of a preset for these cameras, in camera order, then odometry's."""
    if preset not in PRESETS:
        raise ValueError(f"unknown remap preset {preset!r}; known: {', '.join(PRESETS)}")
    rules: list[tuple[str, str]] = []
    for index, cam in enumerate(cameras):
        names = input_names(str(cam))
        if preset == "nuscenes":
            rules += [
                (names.image, f"/{cam}/image_rect"),
                (names.compressed, nuscenes_image_topic(str(cam))),
                (names.info, nuscenes_info_topic(str(cam))),
            ]
        elif preset == "autoware":
            base = f"/sensing/camera/camera{index}"
            rules += [
                (names.image, f"{base}/image_rect_color"),
                (names.compressed, f"{base}/image_rect_color/compressed"),
                (names.info, f"{base}/camera_info"),
            ]
    odometry = {"nuscenes": NUSCENES_ODOMETRY_TOPIC, "autoware": AUTOWARE_ODOMETRY_TOPIC}.get(preset)
    if odometry:
        rules.append((ODOMETRY_NAME, odometry))
    return rules


def remap_args(rules: Iterable[tuple[str, str]]) -> list[str]:
    """`-r from:=to` arguments (for after `--ros-args`) of remap rules."""
    out: list[str] = []
    for src, dst in rules:
        out += ["-r", f"{src}:={dst}"]
    return out


def parse_remap(text: str) -> tuple[str, str]:
    """(from, to) of a `from:=to` remap rule; ValueError for anything else."""
    src, sep, dst = str(text).partition(":=")
    if not sep or not src.strip() or not dst.strip():
        raise ValueError(f"a remap rule is FROM:=TO, got {text!r}")
    return src.strip(), dst.strip()


class Remapper:
    """ROS 2 name expansion and topic remapping without a node (rcl's rules for topic names).

    Names expand as in rcl: `~` is the node's fully qualified name, a relative name goes under
    the namespace, an absolute one stays. Rules compare expanded names; the first rule whose
    `from` matches a name replaces it. Node-specific rules (`node:from:=to`) and substitutions
    other than `~` are not supported here (the node itself, under rcl, supports them all).
    """

    def __init__(self, rules: Iterable[tuple[str, str]] = (), node_name: str = NODE_NAME, namespace: str = "/") -> None:
        self.node_name = node_name
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.rules = [(self.expand(a), self.expand(b)) for a, b in rules]

    def expand(self, name: str) -> str:
        """The fully qualified form of a topic name."""
        name = str(name).strip()
        if not name:
            raise ValueError("a topic name cannot be empty")
        fqn = posixpath.join(self.namespace, self.node_name)
        if name == "~":
            return fqn
        if name.startswith("~/"):
            return posixpath.join(fqn, name[2:])
        if name.startswith("/"):
            return name
        return posixpath.join(self.namespace, name)

    def resolve(self, name: str) -> str:
        """The expanded name after the first matching remap rule."""
        full = self.expand(name)
        for src, dst in self.rules:
            if src == full:
                return dst
        return full


def add_arguments(parser: Any) -> None:
    """Options of `osp remaps`."""
    parser.add_argument("preset", choices=PRESETS, help="remap preset")
    parser.add_argument(
        "--cameras",
        default=",".join(DEFAULT_CAMERAS),
        help="comma-separated camera names, in the node's `cameras` order",
    )
    parser.add_argument(
        "--format", choices=("args", "table"), default="args", help="args: `-r from:=to ...`; table: markdown"
    )


def run(args: Any) -> int:
    """`osp remaps PRESET`: print the preset's remap rules (for `occupancy_node --ros-args ...`)."""
    rules = preset_remaps(args.preset, [c for c in args.cameras.split(",") if c])
    if args.format == "table":
        print("| node input | topic |\n|---|---|")
        for src, dst in rules:
            print(f"| `{src}` | `{dst}` |")
    else:
        print(" ".join(remap_args(rules)))
    return 0
