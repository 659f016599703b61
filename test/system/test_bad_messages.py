"""Bad input at the receivers, category by category (issue 7): each is refused with a status or a
reason, and nothing the plant relies on changes."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_cloud.protocol import AnswerStatus
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.plant_sim import PlantSimulator
from mpc_privacy_plant.proxy_core import SOURCE_FALLBACK, SOURCE_MPC, ProxyCore


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_unbounded_qp_is_reported_not_solved():
    service = CloudService()
    service.set_structure(0, np.diag([1.0, 0.0]), np.zeros((0, 2)))  # PSD, flat along e2
    answer = service.solve(1, 0, np.array([0.0, 1.0]), np.zeros(0))
    assert answer.status is AnswerStatus.DUAL_INFEASIBLE and answer.zeta.size == 0


def test_structure_with_nan_or_wrong_shapes_is_refused():
    service = CloudService()
    with pytest.raises(StructureError, match="NaN"):
        service.set_structure(0, np.array([[1.0, np.nan], [np.nan, 1.0]]), np.zeros((0, 2)))
    with pytest.raises(StructureError, match="square"):
        service.set_structure(0, np.ones((2, 3)), np.zeros((0, 3)))
    with pytest.raises(StructureError, match="W and O"):
        service.set_structure(0, np.eye(2), np.eye(2), W=np.ones(2))
    assert not service.ready


def test_proxy_answers_stale_duplicate_and_reordered_solutions_safely(model):
    proxy = ProxyCore(model, 5, "affine_permuted", seed=4)
    x = np.array([1.0, -1.0, 0.5, 0.2])
    structure, inst = proxy.request(0, x)
    assert structure is not None
    from mpc_privacy_cloud.service import CloudService

    cloud = CloudService()
    cloud.set_structure(structure.epoch, structure.H, structure.G)
    good = cloud.solve(0, inst.epoch, inst.f, inst.e)
    assert good.ok
    # an answer for an instance that was never issued
    assert good.certified and good.duals.size == structure.n_constraints
    unknown = proxy.answer(7, good.zeta, duals=good.duals)
    assert unknown.source == SOURCE_FALLBACK and "unknown" in unknown.reason
    # the real answer, then the same answer again (duplicated) and an old one (reordered)
    first = proxy.answer(0, good.zeta, duals=good.duals)
    assert first.source == SOURCE_MPC and first.certified
    again = proxy.answer(0, good.zeta, duals=good.duals)
    assert again.source == SOURCE_FALLBACK
    # a wrongly sized and a non-finite answer
    proxy.request(1, x)
    assert proxy.answer(1, good.zeta[:-1], duals=good.duals).source == SOURCE_FALLBACK
    bad = good.zeta.copy()
    bad[3] = np.inf
    assert proxy.answer(1, bad, duals=good.duals).source == SOURCE_FALLBACK
    # an answer that is finite but wrong is refused by the certificate (issue 15: the proxy no
    # longer repairs answers by a local re-solve), and so is a right answer without its duals
    wrong = proxy.answer(1, good.zeta * 1e3, duals=good.duals)
    assert wrong.source == SOURCE_FALLBACK and wrong.reason.startswith("uncertified_")
    no_duals = proxy.answer(1, good.zeta)
    assert no_duals.source == SOURCE_FALLBACK and no_duals.reason == "uncertified_no_duals"
    assert proxy.counters.rejections["uncertified_no_duals"] == 1
    for d in (unknown, first, again, wrong, no_duals):
        assert np.all(d.u >= model.u_min) and np.all(d.u <= model.u_max) and np.isfinite(d.u).all()
    assert proxy.counters.decisions[SOURCE_FALLBACK] == 6


def test_cloud_instance_of_a_stale_epoch_is_refused(model):
    proxy = ProxyCore(model, 5, "affine_permuted_rekeyed", rekey_every=1, seed=2)
    x = np.zeros(4)
    s0, i0 = proxy.request(0, x)
    cloud = CloudService()
    cloud.set_structure(s0.epoch, s0.H, s0.G)
    s1, i1 = proxy.request(1, x)
    assert s1 is not None and s1.epoch != s0.epoch
    answer = cloud.solve(1, i1.epoch, i1.f, i1.e)  # the cloud still has epoch 0
    assert answer.status is AnswerStatus.NO_STRUCTURE
    cloud.set_structure(s1.epoch, s1.H, s1.G)
    stale = cloud.solve(0, i0.epoch, i0.f, i0.e)  # an instance of the old epoch, late
    assert stale.status is AnswerStatus.NO_STRUCTURE


def test_plant_never_applies_nan_or_out_of_bounds(model):
    sim = PlantSimulator(model)
    for u in ([np.nan, 0.0], [0.0, np.inf], [1.5, 0.0], [0.0], [0.0, 0.0, 0.0]):
        applied, reason = sim.admissible(u)
        assert applied is None and reason
    applied, _ = sim.admissible([1.0 + 1e-9, -1.0 - 1e-9])  # rounding at the bound is clipped
    assert np.array_equal(applied, [1.0, -1.0])


@pytest.mark.ros
def test_malformed_messages_do_not_stop_the_nodes(ros_context, tmp_path):
    """Garbage on the cloud topics reaches the cloud and the eavesdropper: both keep running."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from ros_helpers import spin_until

    from mpc_privacy_attack.eavesdropper_node import EavesdropperNode
    from mpc_privacy_cloud.cloud_node import CloudNode
    from mpc_privacy_cloud.ros import topics
    from mpc_privacy_msgs.msg import Matrix, QPInstance, QPSolution, QPStructure

    cloud = CloudNode(context=ros_context)
    spy = EavesdropperNode(context=ros_context)
    src = Node("garbage", context=ros_context)
    answers: list[QPSolution] = []
    src.create_subscription(QPSolution, topics.QP_SOLUTION, answers.append, topics.stream_qos())
    pub_s = src.create_publisher(QPStructure, topics.QP_STRUCTURE, topics.structure_qos())
    pub_i = src.create_publisher(QPInstance, topics.QP_INSTANCE, topics.stream_qos())
    executor = SingleThreadedExecutor(context=ros_context)
    for n in (cloud, spy, src):
        executor.add_node(n)
    try:
        assert spin_until(executor, lambda: pub_i.get_subscription_count() >= 2 and pub_s.get_subscription_count() >= 2)
        bad = Matrix(rows=3, cols=3, data=[1.0, 2.0])  # rows·cols ≠ len(data)
        pub_s.publish(QPStructure(key_epoch=1, mechanism="affine_permuted", horizon=0, n_vars=3, n_constraints=0,
                                  h=bad, g=Matrix(), f=Matrix(), o=Matrix(), w=[]))
        pub_i.publish(QPInstance(instance=1, key_epoch=1, f=[float("nan")] * 3, e=[], x0=[]))
        pub_i.publish(QPInstance(instance=2, key_epoch=7, f=[1.0], e=[1.0, 2.0], x0=[]))
        assert spin_until(executor, lambda: len(answers) >= 2, timeout=10.0)
        assert all(a.status in (QPSolution.STATUS_INVALID_INPUT, QPSolution.STATUS_NO_STRUCTURE) for a in answers)
        assert all(len(a.zeta) == 0 for a in answers)
        assert cloud.rejected >= 1
        assert sum(getattr(spy, "callback_errors", {}).values()) + len(spy.core.refusals) >= 1
        assert not spy.published
    finally:
        executor.shutdown()
        for n in (cloud, spy, src):
            n.destroy_node()


@pytest.mark.ros
def test_proxy_with_a_bad_model_file_stays_unconfigured(ros_context, tmp_path):
    from mpc_privacy_plant.proxy_node import ProxyNode

    bad = tmp_path / "model.yaml"
    bad.write_text("discrete: {A: [[1, 2]], B: [[1]], C: [[1]]}\n")
    from rclpy.parameter import Parameter

    node = ProxyNode(context=ros_context, parameter_overrides=[Parameter("model_file", value=str(bad))])
    try:
        assert node.core is None  # configure failed with a logged reason; nothing was activated
    finally:
        node.destroy_node()
