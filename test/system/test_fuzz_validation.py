"""Fuzz (hypothesis): random malformed messages through every node's conversion and validation code.

Each receiver must either accept a message (and then produce well-formed output) or reject it
with its own error/status; no other exception escapes, and the plant never gets a NaN or an
input outside its bounds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer, QPInstance, QPStructure
from mpc_privacy_cloud.ros.msg_convert import MessageError, matrix_from_msg, vector_from_msg
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.plant_sim import PlantSimulator
from mpc_privacy_plant.proxy_core import ProxyCore

EXAMPLES = 300
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])

nasty = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                  st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf]))
vectors = st.lists(nasty, min_size=0, max_size=60)


class FakeMatrix:
    """Duck-typed Matrix message (any rows/cols/data, consistent or not)."""

    def __init__(self, rows: int, cols: int, data: list[float]) -> None:
        self.rows, self.cols, self.data = rows, cols, data


matrices = st.builds(FakeMatrix, st.integers(0, 12), st.integers(0, 12), vectors) | st.builds(
    FakeMatrix, st.integers(0, 2**31), st.integers(0, 2**31), st.just([1.0]))  # absurd sizes


@FUZZ
@given(matrices, st.booleans())
def test_matrix_conversion_accepts_or_rejects_cleanly(msg, allow_empty):
    try:
        out = matrix_from_msg(msg, "m", allow_empty=allow_empty)
    except MessageError as exc:
        assert "m:" in str(exc)
        return
    assert out.shape == (msg.rows, msg.cols)
    assert np.isfinite(out).all()


@FUZZ
@given(vectors, st.one_of(st.none(), st.integers(0, 60)), st.booleans())
def test_vector_conversion_accepts_or_rejects_cleanly(data, size, allow_inf):
    try:
        out = vector_from_msg(data, "v", size=size, allow_inf=allow_inf)
    except MessageError:
        return
    assert not np.isnan(out).any()
    assert allow_inf or np.isfinite(out).all()
    assert size is None or out.size == size


@pytest.fixture(scope="module")
def model():
    return load_model()


@FUZZ
@given(st.integers(0, 6), st.integers(0, 8), vectors, vectors, vectors, vectors)
def test_cloud_service_never_raises_on_instances(nv, nc, hdata, gdata, f, e):
    service = CloudService()
    rng = np.random.default_rng(len(hdata))
    H = np.resize(np.asarray(hdata or [1.0], dtype=float), (nv, nv)) if nv else np.zeros((0, 0))
    G = np.resize(np.asarray(gdata or [1.0], dtype=float), (nc, nv)) if nv else np.zeros((0, 0))
    try:
        service.set_structure(1, H, G)
    except StructureError:
        # an unusable structure is refused; a valid one must then work
        M = rng.normal(size=(max(nv, 1), max(nv, 1)))
        service.set_structure(1, M @ M.T + np.eye(max(nv, 1)), rng.normal(size=(nc, max(nv, 1))))
    for epoch in (0, 1):
        answer = service.solve(7, epoch, np.asarray(f), np.asarray(e))
        assert answer.instance == 7
        if answer.ok:
            assert np.isfinite(answer.zeta).all() and answer.zeta.size == service.n_vars
        else:
            assert answer.zeta.size == 0 and answer.message


@FUZZ
@given(st.integers(-3, 12), st.one_of(st.none(), vectors), st.booleans())
def test_proxy_decisions_are_always_admissible(model, k, zeta, ok):
    proxy = _PROXY.setdefault("p", ProxyCore(model, 5, "affine_permuted", seed=1))
    x = np.array([0.5, -0.3, 0.2, 0.1])
    proxy.request(3, x)
    decision = proxy.answer(k, None if zeta is None else np.asarray(zeta), ok=ok)
    assert decision.u.shape == (model.m,)
    assert np.isfinite(decision.u).all()
    assert np.all(decision.u >= model.u_min) and np.all(decision.u <= model.u_max)
    if decision.source == "mpc":
        assert k == 3 and ok and zeta is not None


_PROXY: dict[str, ProxyCore] = {}


@FUZZ
@given(vectors)
def test_plant_applies_only_admissible_inputs(model, u):
    sim = PlantSimulator(model)
    applied, reason = sim.admissible(u)
    if applied is None:
        assert reason
        with pytest.raises(ValueError):
            sim.step(np.asarray(u, dtype=float))
        return
    assert np.isfinite(applied).all()
    assert np.all(applied >= model.u_min) and np.all(applied <= model.u_max)
    sim.step(applied)
    assert np.isfinite(sim.x).all()


@FUZZ
@given(st.integers(0, 3), vectors, vectors, vectors, st.sampled_from(list(AnswerStatus)))
def test_eavesdropper_core_survives_garbage(epoch, f, e, zeta, status):
    from mpc_privacy_attack.eavesdropper_core import EavesdropperCore

    core = _CORE.setdefault("c", EavesdropperCore())
    if not core._epochs:
        rng = np.random.default_rng(0)
        M = rng.normal(size=(10, 10))
        core.on_structure(QPStructure(mechanism="affine_permuted", epoch=0, horizon=5, H=M @ M.T,
                                      G=rng.normal(size=(40, 10))))
    k = len(f) + 100 * epoch
    out = core.on_instance(QPInstance(index=k, epoch=epoch, f=np.asarray(f), e=np.asarray(e)))
    out += core.on_solution(CloudAnswer(instance=k, key_epoch=epoch, zeta=np.asarray(zeta), status=status))
    for est in out:
        assert np.all(np.isfinite(est.eigenvalues))


_CORE: dict[str, object] = {}


def test_status_of_a_rejected_instance_names_the_problem():
    service = CloudService()
    service.set_structure(0, np.eye(2), np.vstack([np.eye(2), -np.eye(2)]))
    bad = service.solve(1, 0, np.array([np.nan, 0.0]), np.ones(4))
    assert bad.status is AnswerStatus.INVALID_INPUT and "NaN" in bad.message
    short = service.solve(2, 0, np.zeros(2), np.ones(3))
    assert short.status is AnswerStatus.INVALID_INPUT and "entries" in short.message
    infeasible = service.solve(3, 0, np.zeros(2), np.array([-1.0, -1.0, -1.0, -1.0]))
    assert infeasible.status is AnswerStatus.PRIMAL_INFEASIBLE
    stale = service.solve(4, 9, np.zeros(2), np.ones(4))
    assert stale.status is AnswerStatus.NO_STRUCTURE and "epoch 9" in stale.message
    with pytest.raises(StructureError, match="symmetric"):
        service.set_structure(1, np.array([[1.0, 2.0], [0.0, 1.0]]), np.zeros((0, 2)))
    with pytest.raises(StructureError, match="semidefinite"):
        service.set_structure(1, np.diag([1.0, -1.0]), np.zeros((0, 2)))
