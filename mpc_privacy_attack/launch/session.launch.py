"""Launch the whole system as separate processes on a real ROS 2 Jazzy install.

    ros2 launch mpc_privacy_attack session.launch.py

Each node reads its YAML file from its package's share/config directory. (launch and launch_ros
are not available from PyPI; this file is written against the Jazzy launch_ros API.)
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import SetEnvironmentVariable
from launch_ros.actions import LifecycleNode, Node


def _config(package: str, name: str) -> str:
    return os.path.join(get_package_share_directory(package), "config", f"{name}.yaml")


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        # DDS discovery stays on this host unless the user exported another range.
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE",
                               os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")),
        Node(package="mpc_privacy_cloud", executable="cloud", name="cloud",
             parameters=[_config("mpc_privacy_cloud", "cloud")], output="screen"),
        # The proxy configures and activates itself on start (its key lives from configure to cleanup).
        LifecycleNode(package="mpc_privacy_plant", executable="proxy", name="proxy", namespace="",
                      parameters=[_config("mpc_privacy_plant", "proxy")], output="screen"),
        Node(package="mpc_privacy_plant", executable="plant", name="plant",
             parameters=[_config("mpc_privacy_plant", "plant")], output="screen"),
        Node(package="mpc_privacy_attack", executable="eavesdropper", name="eavesdropper",
             parameters=[_config("mpc_privacy_attack", "eavesdropper")], output="screen"),
        Node(package="mpc_privacy_attack", executable="recorder", name="recorder",
             parameters=[_config("mpc_privacy_attack", "recorder")], output="screen"),
    ])
