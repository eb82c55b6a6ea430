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
    autoware   /sensing/camera/<cameraN>/image_rect_color[/compressed],
               /sensing/camera/<cameraN>/camera_info, <cameraN> = the camera's entry in the
               parameter `autoware.cameras` (explicit: CAM_FRONT camera0, CAM_FRONT_RIGHT
               camera1, CAM_FRONT_LEFT camera2, CAM_BACK camera3, CAM_BACK_LEFT camera4,
               CAM_BACK_RIGHT camera5 by default; the model's camera embeddings make the order
               matter), /localization/kinematic_state; and the parameter
               ego_motion.odom_frame map (Autoware's localization publishes map -> base_link)
    none       the private names as they are

`preset_parameters(preset)` are the parameters a preset sets (`osp remaps` prints them as
`-p`, the launch file passes them after the params file).
"""

from __future__ import annotations

import posixpath
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "NODE_NAME",
    "CameraTopics",
    "AUTOWARE_CAMERAS",
    "DEFAULT_CAMERAS",
    "PRESETS",
    "Remapper",
    "camera_topics",
    "input_names",
    "nuscenes_image_topic",
    "nuscenes_info_topic",
    "NUSCENES_ODOMETRY_TOPIC",
    "ODOMETRY_NAME",
    "PATH_INPUT_NAME",
    "parse_remap",
    "autoware_sources",
    "params_file_inputs",
    "preset_parameters",
    "preset_remaps",
    "remap_args",
]

# The node's default name (`occupancy_node`, the entry point's too): `~` expands under it.
NODE_NAME = "occupancy_node"
# The default `cameras` (osp_model.rig.CAMERA_NAMES; a test keeps them equal), here so that the
# launch file and `osp remaps` need neither torch nor osp_model.
DEFAULT_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
AUTOWARE_CAMERAS = tuple(f"camera{i}" for i in range(len(DEFAULT_CAMERAS)))  # autoware.cameras' default
_PRESET_PARAMETERS = {"autoware": {"ego_motion.odom_frame": "map"}}

PRESETS = ("none", "nuscenes", "autoware")
CLOUD_NAME = "~/occupancy"
QUERY_NAME = "~/query_points"
PATH_QUERY_NAME = "~/query_path"
ODOMETRY_NAME = "~/input/odometry"
PATH_INPUT_NAME = "~/input/path"  # nav_msgs/Path for pois.mode path (Nav2: remap to /plan)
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


def autoware_sources(cameras: Sequence[str], autoware_cameras: Sequence[str] | None = None) -> dict[str, str]:
    """{camera: its Autoware cameraN} (`autoware.cameras`, in `cameras` order; None: the
    default, for the default cameras only). ValueError saying what to set."""
    cams = [str(c) for c in cameras]
    given = [str(a).strip() for a in (AUTOWARE_CAMERAS if autoware_cameras is None else autoware_cameras)]
    if len(given) != len(cams):
        raise ValueError(
            f"autoware.cameras has {len(given)} entries ({', '.join(given)}) for {len(cams)} cameras "
            f"({', '.join(cams)}): give each camera its /sensing/camera/<cameraN>, in `cameras` order"
        )
    bad = [a for a in given if not a or "/" in a or " " in a]
    if bad or len(set(given)) != len(given):
        raise ValueError(f"autoware.cameras must be distinct topic name tokens such as camera0, got {given}")
    return dict(zip(cams, given, strict=True))


def preset_parameters(preset: str) -> dict[str, str]:
    """The parameters a preset sets besides its remaps (autoware: ego_motion.odom_frame map)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown remap preset {preset!r}; known: {', '.join(PRESETS)}")
    return dict(_PRESET_PARAMETERS.get(preset, {}))


def preset_remaps(
    preset: str, cameras: Sequence[str], autoware_cameras: Sequence[str] | None = None
) -> list[tuple[str, str]]:
    """Remap rules (from, to) of a preset for these cameras, in camera order, then odometry's;
    `autoware_cameras` is the parameter autoware.cameras (`autoware_sources`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown remap preset {preset!r}; known: {', '.join(PRESETS)}")
    sources = autoware_sources(cameras, autoware_cameras) if preset == "autoware" else {}
    rules: list[tuple[str, str]] = []
    for cam in cameras:
        names = input_names(str(cam))
        if preset == "nuscenes":
            rules += [
                (names.image, f"/{cam}/image_rect"),
                (names.compressed, nuscenes_image_topic(str(cam))),
                (names.info, nuscenes_info_topic(str(cam))),
            ]
        elif preset == "autoware":
            base = f"/sensing/camera/{sources[str(cam)]}"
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


def params_file_inputs(path: str) -> tuple[list[str] | None, list[str] | None]:
    """(cameras, autoware.cameras) of a params file (its `/**:` section, else any node's; None
    where it does not set them): what the launch file and `osp remaps --params` read."""
    import yaml

    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f) or {}
    sections = sorted(doc.items(), key=lambda kv: kv[0] != "/**")
    cameras = autoware = None
    for _, section in sections:
        params = (section or {}).get("ros__parameters") or {}
        if cameras is None and params.get("cameras"):
            cameras = [str(c) for c in params["cameras"]]
        if autoware is None and (params.get("autoware") or {}).get("cameras"):
            autoware = [str(c) for c in params["autoware"]["cameras"]]
    return cameras, autoware


def add_arguments(parser: Any) -> None:
    """Options of `osp remaps`."""
    parser.add_argument("preset", choices=PRESETS, help="remap preset")
    parser.add_argument("--params", help="params file whose cameras and autoware.cameras to use")
    parser.add_argument(
        "--cameras",
        help="comma-separated camera names, in the node's `cameras` order (default: the params file's, else "
        + ",".join(DEFAULT_CAMERAS)
        + ")",
    )
    parser.add_argument(
        "--autoware-cameras",
        help="comma-separated cameraN of each camera, in `cameras` order (the parameter autoware.cameras; "
        "default: the params file's, else " + ",".join(AUTOWARE_CAMERAS) + ")",
    )
    parser.add_argument(
        "--format", choices=("args", "table"), default="args", help="args: `-r from:=to ...`; table: markdown"
    )


def run(args: Any) -> int:
    """`osp remaps PRESET`: print the preset's remap rules and parameters (for
    `occupancy_node --ros-args ...`); the camera mapping of autoware goes to stderr too."""
    import sys

    from_file: tuple[list[str] | None, list[str] | None] = (None, None)
    if args.params:
        from_file = params_file_inputs(args.params)
    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else from_file[0] or list(DEFAULT_CAMERAS)
    autoware = [c for c in args.autoware_cameras.split(",") if c] if args.autoware_cameras else from_file[1]
    try:
        rules = preset_remaps(args.preset, cameras, autoware)
    except ValueError as exc:
        print(f"osp remaps: {exc}", file=sys.stderr)
        return 2
    params = preset_parameters(args.preset)
    if args.preset == "autoware":
        pairs = ", ".join(f"{c} <- {a}" for c, a in autoware_sources(cameras, autoware).items())
        print(f"# autoware cameras: {pairs}; ego_motion.odom_frame map", file=sys.stderr)
    if args.format == "table":
        print("| node input | topic |\n|---|---|")
        for src, dst in rules:
            print(f"| `{src}` | `{dst}` |")
        for name, value in params.items():
            print(f"| parameter `{name}` | `{value}` |")
    else:
        print(" ".join(remap_args(rules) + [w for n, v in params.items() for w in ("-p", f"{n}:={v}")]))
    return 0
