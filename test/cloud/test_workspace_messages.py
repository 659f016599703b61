"""Every interface of mpc_privacy_msgs crosses a topic in-process and arrives unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import spin_until

pytestmark = pytest.mark.ros


def _matrix(rows: int, cols: int, rng: np.random.Generator):
    from mpc_privacy_msgs.msg import Matrix

    return Matrix(rows=rows, cols=cols, data=rng.normal(size=rows * cols).tolist())


def _samples():
    """One filled instance of every message type (large and empty arrays included)."""
    from mpc_privacy_msgs import msg

    rng = np.random.default_rng(1)
    big = _matrix(400, 100, rng)  # the size of G̃ at N = 50 for the quadruple tank
    empty = _matrix(0, 0, rng)
    return [
        big,
        empty,
        msg.QPStructure(key_epoch=3, mechanism="affine_permuted", horizon=50, n_vars=100, n_constraints=400,
                        h=_matrix(100, 100, rng), g=big, f=empty, o=empty, w=[]),
        msg.QPInstance(instance=2**40, key_epoch=3, f=rng.normal(size=100).tolist(),
                       e=rng.normal(size=400).tolist(), x0=[]),
        msg.QPSolution(instance=7, key_epoch=1, zeta=rng.normal(size=40).tolist(),
                       status=msg.QPSolution.STATUS_PRIMAL_INFEASIBLE, message="infeasible",
                       objective=-1.5e7, iterations=12, solve_time=1.25e-3, primal_residual=1e-12,
                       dual_residual=2e-11, solver="clarabel", states=rng.normal(size=21 * 4).tolist()),
        msg.SeparateHandshake(key_epoch=0, mechanism="separate", horizon=20, degree=1, a=_matrix(4, 4, rng),
                              b=_matrix(4, 2, rng), c=_matrix(2, 4, rng), c_x=[0.5] * 4, c_y=[], e_z=empty,
                              m=_matrix(7, 7, rng), p=_matrix(5, 5, rng), ex=_matrix(2, 4, rng),
                              eu=_matrix(2, 2, rng), ez=empty, e0=[0.0, 1.0],
                              lo=[-float("inf"), -1.0], hi=[1.0, float("inf")], cy=_matrix(2, 4, rng),
                              cy0=[0.0, 0.0], y_lo=[-2.0, -2.0], y_hi=[2.0, 2.0]),
        msg.PlantState(step=499, x=[2.0, -2.0, -1.0, 2.0], y=[1.0, -1.0]),
        msg.ControlInput(step=499, u=[0.5, -1.0], source=msg.ControlInput.SOURCE_FALLBACK),
        msg.AttackEstimate(attack="theorem6", mechanism="affine_permuted", instances_used=40,
                           last_instance=41,
                           a_hat=_matrix(4, 4, rng), b_hat=empty, eig_real=[0.968, 0.978],
                           eig_imag=[0.0, 0.0], residual_names=["theta_norm"], residuals=[12.5],
                           has_ground_truth=False, eig_rel_error=float("nan"), eps_a=float("nan"),
                           eps_b=float("nan")),
    ]


def _fields_equal(a, b) -> bool:
    """Compare two messages field by field (NaN equals NaN; nested messages recursively)."""
    for name in a.get_fields_and_field_types():
        va, vb = getattr(a, name), getattr(b, name)
        if hasattr(va, "get_fields_and_field_types"):
            if not _fields_equal(va, vb):
                return False
        elif isinstance(va, float | int | str | bool):
            if va != vb and not (isinstance(va, float) and np.isnan(va) and np.isnan(vb)):
                return False
        else:
            if list(va) != list(vb):
                xa, xb = np.asarray(va, dtype=object), np.asarray(vb, dtype=object)
                if xa.shape != xb.shape or not all(
                    (x == y) or (isinstance(x, float) and np.isnan(x) and np.isnan(y))
                    for x, y in zip(xa.ravel(), xb.ravel())
                ):
                    return False
    return True


def test_every_message_type_round_trips_in_process(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    node = Node("roundtrip", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    received: dict[int, object] = {}
    publishers = []
    samples = _samples()
    for i, sample in enumerate(samples):
        topic = f"roundtrip/t{i}"
        node.create_subscription(type(sample), topic, lambda m, i=i: received.setdefault(i, m), qos)
        publishers.append(node.create_publisher(type(sample), topic, qos))
    try:
        # Publish until each subscription has matched and received its sample.
        def all_received() -> bool:
            for i, (pub, sample) in enumerate(zip(publishers, samples)):
                if i not in received:
                    pub.publish(sample)
            return len(received) == len(samples)

        assert spin_until(executor, all_received, timeout=15.0)
        for i, sample in enumerate(samples):
            assert type(received[i]) is type(sample)
            assert _fields_equal(sample, received[i]), type(sample).__name__
        big = received[0]
        assert (big.rows, big.cols, len(big.data)) == (400, 100, 40_000)
        assert np.array_equal(np.asarray(big.data), np.asarray(samples[0].data))
        assert len(received[1].data) == 0
    finally:
        executor.shutdown()
        node.destroy_node()
