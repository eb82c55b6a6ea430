"""Launch the osp occupancy node with its parameters file (needs a full ROS 2 install:
launch and launch_ros are not on PyPI).

    ros2 launch osp_ros osp.launch.py
    ros2 launch osp_ros osp.launch.py params_file:=/path/my.params.yaml use_sim_time:=true shm:=true

The checkpoint, cameras, topics and PoIs are set in the params file.

`shm:=true` points Fast DDS at config/fastdds_shm.xml (shared memory for large images); the
camera drivers or the bag player need the same FASTDDS_DEFAULT_PROFILES_FILE to benefit.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("osp_ros")
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params_file",
                default_value=os.path.join(share, "config", "osp.params.yaml"),
                description="node parameters (ROS params file)",
            ),
            DeclareLaunchArgument(
                "use_sim_time", default_value="false", description="use /clock (bag playback, simulation)"
            ),
            DeclareLaunchArgument("shm", default_value="false", description="use the Fast DDS shared-memory profile"),
            SetEnvironmentVariable(
                "FASTDDS_DEFAULT_PROFILES_FILE",
                os.path.join(share, "config", "fastdds_shm.xml"),
                condition=IfCondition(LaunchConfiguration("shm")),
            ),
            Node(
                package="osp_ros",
                executable="occupancy_node",
                name="occupancy_node",
                output="screen",
                emulate_tty=True,
                parameters=[params_file, {"use_sim_time": LaunchConfiguration("use_sim_time")}],
            ),
        ]
    )
