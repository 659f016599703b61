"""The ``cloud`` node (placeholder until the ROS-system issue fills it)."""

from __future__ import annotations

import sys

from rclpy.node import Node

from mpc_privacy_cloud.ros_main import run_node


class CloudNode(Node):
    """Declares its parameters, logs them, and spins."""

    def __init__(self) -> None:
        super().__init__("cloud")
        self.get_logger().info("cloud node up")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_cloud cloud``."""
    return run_node(CloudNode, args)


if __name__ == "__main__":
    sys.exit(main())
