"""Shared test set-up: DDS confined to loopback on a domain of this test process's own.

The environment is set before anything imports rclpy, so every node created by a test (in this
process or in a subprocess that inherits the environment) discovers peers on localhost only.
"""

from __future__ import annotations

import os

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# One domain per pytest process (so concurrent test runs on one host do not see each other);
# MPC_PRIVACY_TEST_DOMAIN pins it. Domain ids 0–101 are valid on every platform.
TEST_DOMAIN_ID = int(os.environ.get("MPC_PRIVACY_TEST_DOMAIN", 10 + os.getpid() % 90))
os.environ["ROS_DOMAIN_ID"] = str(TEST_DOMAIN_ID)


@pytest.fixture
def ros_context():
    """A fresh rclpy context on this process's test domain, shut down after the test."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=TEST_DOMAIN_ID)
    try:
        yield ctx
    finally:
        rclpy.shutdown(context=ctx)
