"""Shared test set-up: DDS confined to loopback on a domain of this test process's own.

The environment is set before anything imports rclpy, so every node created by a test (in this
process or in a subprocess that inherits the environment) discovers peers on localhost only.
"""

from __future__ import annotations

import os

import pytest

from mpc_privacy_cloud.ros.domains import claim_domain, held_domains, pick_free_domain, resolve_domain_id

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


_INHERITED_MARK = "MPC_PRIVACY_TEST_CONTROLLER_DOMAIN"


def _test_domain() -> int:
    """The domain of this pytest process: ``MPC_PRIVACY_TEST_DOMAIN``, else ``ROS_DOMAIN_ID``, else a free one.

    A free domain is one no DDS participant of this host uses, claimed (``flock``) for the whole
    pytest process (:mod:`mpc_privacy_cloud.ros.domains`), so two test runs on one host at the same
    time never share a domain and never see each other's messages.

    Under pytest-xdist (``make test`` runs ``-n 2``) every worker is a process of its own and takes
    a free domain of its own: the domain its controller exported (marked by
    ``MPC_PRIVACY_TEST_CONTROLLER_DOMAIN``) and a pinned ``MPC_PRIVACY_TEST_DOMAIN`` are one domain
    for one process, so a worker never reuses them (two workers on one domain would receive each
    other's plant states and solutions).
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    inherited = os.environ.get(_INHERITED_MARK)
    if worker and inherited is not None and os.environ.get("ROS_DOMAIN_ID") == inherited:
        return pick_free_domain()
    pinned = (os.environ.get("MPC_PRIVACY_TEST_DOMAIN") or "").strip()
    if pinned and not worker:
        return resolve_domain_id(int(pinned))
    if (os.environ.get("ROS_DOMAIN_ID") or "").strip() and not worker:
        return resolve_domain_id(None)
    return pick_free_domain()


TEST_DOMAIN_ID = _test_domain()
if TEST_DOMAIN_ID not in held_domains():
    claim_domain(TEST_DOMAIN_ID)  # a pinned domain too: best effort, so that no picker of this host takes it
os.environ[_INHERITED_MARK] = str(TEST_DOMAIN_ID)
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
