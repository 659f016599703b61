"""The ``plant`` node (placeholder until the ROS-system issue fills it)."""

from __future__ import annotations

import sys

from rclpy.node import Node

from mpc_privacy_cloud.ros_main import run_node


class PlantNode(Node):
    """Declares its parameters, logs them, and spins."""

    def __init__(self) -> None:
        super().__init__("plant")
        self.get_logger().info("plant node up")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_plant plant``."""
    return run_node(PlantNode, args)


if __name__ == "__main__":
    sys.exit(main())
