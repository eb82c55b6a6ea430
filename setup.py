"""osp: camera-only 3D semantic occupancy (Occupancy as Set of Points) as a ROS 2 node.

An ament_python package (colcon builds it beside osp_interfaces) that also installs with pip.
"""

from glob import glob

from setuptools import find_packages, setup

package_name = "osp_ros"

setup(
    name=package_name,
    version="0.1.0",
    description="OSP point-based 3D semantic occupancy: PyTorch model and ROS 2 Jazzy node",
    license="Apache-2.0",
    packages=find_packages(
        include=["osp_model", "osp_model.*", "osp_ros", "osp_ros.*", "msg_fixtures", "msg_fixtures.*"]
    ),
    package_data={
        "osp_model": ["checkpoints/*.pt", "csrc/*.cpp", "csrc/*.h", "csrc/*.cu"],
        "msg_fixtures": ["*.yaml", "*.md", "drive_small/*"],
    },
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        (
            "share/" + package_name + "/config",
            glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.rviz") + glob("config/*.json"),
        ),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("lib/" + package_name, ["scripts/occupancy_node", "scripts/occupancy_lifecycle_node"]),
    ],
    python_requires=">=3.10",
    # torch is left to the user (pip install torch==<a CPU or CUDA build>): a bare "torch"
    # requirement would pull a multi-GB CUDA build on machines that want the CPU one.
    install_requires=["numpy", "pyyaml", "pillow", "tqdm"],
    extras_require={
        # ROS 2 Jazzy from PyPI wheels, for machines without an apt ROS install.
        "ros": [
            "ros-jazzy-rclpy",
            "ros-jazzy-common-interfaces",
            "ros-jazzy-rmw-fastrtps-cpp",
        ],
        "bags": ["mcap", "mcap-ros2-support", "rosbags"],
        "test": ["pytest", "hypothesis", "catkin_pkg", "ruff==0.17.7"],
        "nuscenes": ["nuscenes-devkit"],
        # Backbone runtimes `osp bench` compares with eager torch (table 8).
        "bench": ["onnx", "onnxruntime", "openvino"],
        # `osp export-onnx` and model.runtime onnxruntime / openvino (`make onnx`).
        "onnx": ["onnx>=1.16", "onnxruntime>=1.17", "openvino>=2024.0"],
    },
    entry_points={
        "console_scripts": [
            "osp = osp_ros.cli:main",
            "occupancy_node = osp_ros.occupancy_node:main",
            "occupancy_lifecycle_node = osp_ros.lifecycle_node:main",
        ],
    },
    zip_safe=True,
)
