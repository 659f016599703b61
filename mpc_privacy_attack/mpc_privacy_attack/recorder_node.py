"""The ``recorder`` node: every session topic into a rosbag2 bag (MCAP) written with rosbags.

Subscriptions are raw (the CDR bytes are written as received, no decode/encode) and use each
topic's own QoS, transient_local for the structure topics, so a recorder started late still
records the structure of the current key epoch. The bag is closed cleanly on shutdown (SIGINT or
SIGTERM, through :meth:`close`).
"""

from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path

from rclpy.node import Node

from mpc_privacy_attack.bag import SessionBagWriter
from mpc_privacy_cloud import topics
from mpc_privacy_cloud.ros_main import guarded, run_node
from mpc_privacy_cloud.ros_params import ParameterSet


def message_class(msgtype: str):
    """The Python class of ``package/msg/Type``."""
    import importlib

    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class RecorderNode(Node):
    """Records the session topics to ``bag_path`` (parameter ``bag_path``; '' = ./runs/bag-<time>)."""

    def __init__(self, name: str = "recorder", *, bag_path: Path | str | None = None, **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.params = ParameterSet(self, {
            "bag_path": ("", "output bag directory ('' = runs/bag-<timestamp>)", None),
        })
        path = Path(bag_path or self.params["bag_path"] or f"runs/bag-{datetime.now():%Y%m%d-%H%M%S}")
        self.writer = SessionBagWriter(path)
        for topic, msgtype in topics.SESSION_TOPICS.items():
            self.create_subscription(message_class(msgtype), topic,
                                     guarded(self, topic, lambda data, topic=topic: self._on_message(topic, data)),
                                     topics.qos_for(topic), raw=True)
        self.get_logger().info(f"recorder node up: writing {path}")

    def _on_message(self, topic: str, data: bytes) -> None:
        self.writer.write(topic, self.get_clock().now().nanoseconds, data)

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if not self.writer.closed:
            self.writer.close()
            text = f"bag closed: {dict(self.writer.counts)}"
            if self.context.ok():
                self.get_logger().info(text)
            else:  # after a signal the context is gone, and so is /rosout
                print(f"[recorder] {text}", file=sys.stderr)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run mpc_privacy_attack recorder``."""
    return run_node(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
