"""Launch the osp occupancy node (needs a full ROS 2 install: launch and launch_ros are not on PyPI).

    ros2 launch osp_ros osp.launch.py inputs:=nuscenes use_sim_time:=true
    ros2 launch osp_ros osp.launch.py namespace:=perception inputs:=autoware \
        params_file:=/path/my.params.yaml shm:=true
    ros2 launch osp_ros osp.launch.py lifecycle:=true     # then: ros2 lifecycle set ... configure
    ros2 launch osp_ros osp.launch.py lifecycle:=true autostart:=true   # configured and activated

Arguments:
    namespace     the node's namespace ('' = none); its private topics, services and the
                  cloud move under it, and the params file's `/**:` section still applies
    node_name     default occupancy_node
    params_file   default the installed config/osp.params.yaml
    inputs        remap preset of the camera inputs (osp_ros/topics.py): none (the private
                  ~/input/<camera>/... names), nuscenes, autoware; the cameras are the
                  params file's `cameras` (autoware: its `autoware.cameras` say which
                  cameraN each is; the preset also sets ego_motion.odom_frame map)
    remaps_file   optional YAML mapping {from: to} of further remap rules (they win over the
                  preset's), e.g. {"~/input/CAM_FRONT/image": /front/image_rect}
    use_sim_time  use /clock (bag playback, simulation)
    lifecycle     start the managed node (occupancy_lifecycle_node) instead of the plain one
    autostart     with lifecycle: drive it through configure and then activate (else it waits
                  unconfigured for `ros2 lifecycle set` or a lifecycle manager)
    shm           point Fast DDS at config/fastdds_shm.xml (shared memory for large images;
                  the camera drivers or the bag player need the same FASTDDS_DEFAULT_PROFILES_FILE)
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    OpaqueFunction,
    RegisterEventHandler,
    SetEnvironmentVariable,
)
from launch.conditions import IfCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState

from launch import LaunchDescription

ARGUMENTS = {
    "namespace": ("", "the node's namespace ('' = none)"),
    "node_name": ("occupancy_node", "the node's name"),
    "inputs": ("none", "remap preset of the camera inputs: none, nuscenes, autoware"),
    "remaps_file": ("", "YAML {from: to} of further remap rules (win over the preset)"),
    "use_sim_time": ("false", "use /clock (bag playback, simulation)"),
    "lifecycle": ("false", "start the managed (lifecycle) node"),
    "autostart": ("false", "with lifecycle: configure, then activate, the managed node"),
    "shm": ("false", "use the Fast DDS shared-memory profile"),
}


def _remaps(preset: str, remaps_file: str, params_file: str) -> list[tuple[str, str]]:
    # osp_ros.topics needs neither torch nor osp_model (osp_ros.params would import both).
    from osp_ros.topics import DEFAULT_CAMERAS, params_file_inputs, preset_remaps

    cameras, autoware = params_file_inputs(params_file)
    extra: list[tuple[str, str]] = []
    if remaps_file:
        with open(remaps_file, encoding="utf-8") as f:
            extra = [(str(a), str(b)) for a, b in (yaml.safe_load(f) or {}).items()]
    return extra + preset_remaps(preset, cameras or list(DEFAULT_CAMERAS), autoware)


def _preset_parameters(preset: str) -> list[dict]:
    from osp_ros.topics import preset_parameters

    params = preset_parameters(preset)
    return [params] if params else []


def _node(context, *_args, **_kwargs):
    def arg(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    def flag(name: str) -> bool:
        return arg(name).lower() in ("true", "1", "yes")

    params_file = arg("params_file")
    remaps = _remaps(arg("inputs"), arg("remaps_file"), params_file)
    lifecycle = flag("lifecycle")
    kind = LifecycleNode if lifecycle else Node
    node = kind(
        package="osp_ros",
        executable="occupancy_lifecycle_node" if lifecycle else "occupancy_node",
        name=arg("node_name"),
        namespace=arg("namespace"),
        output="screen",
        emulate_tty=True,
        # The preset's own parameters (autoware: ego_motion.odom_frame map) after the params file.
        parameters=[params_file, *_preset_parameters(arg("inputs")), {"use_sim_time": flag("use_sim_time")}],
        remappings=remaps,
    )
    if not (lifecycle and flag("autostart")):
        return [node]
    return [node, *_autostart(node)]


def _autostart(node):
    """Configure the managed node once it is up, and activate it once configure succeeded."""
    from lifecycle_msgs.msg import Transition

    def change(transition_id: int):
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node), transition_id=transition_id))

    activate = RegisterEventHandler(
        OnStateTransition(
            target_lifecycle_node=node, goal_state="inactive", entities=[change(Transition.TRANSITION_ACTIVATE)]
        )
    )
    return [activate, change(Transition.TRANSITION_CONFIGURE)]


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("osp_ros")
    declared = [
        DeclareLaunchArgument(
            "params_file",
            default_value=os.path.join(share, "config", "osp.params.yaml"),
            description="node parameters (ROS params file, `/**:` section)",
        )
    ]
    declared += [DeclareLaunchArgument(n, default_value=d, description=h) for n, (d, h) in ARGUMENTS.items()]
    return LaunchDescription(
        [
            *declared,
            SetEnvironmentVariable(
                "FASTDDS_DEFAULT_PROFILES_FILE",
                os.path.join(share, "config", "fastdds_shm.xml"),
                condition=IfCondition(LaunchConfiguration("shm")),
            ),
            OpaqueFunction(function=_node),
        ]
    )
