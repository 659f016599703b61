"""Issue 15 wired in: the cloud returns certified answers with duals, the proxy verifies and never solves.

Cloud: :class:`CloudService` refines every answer (both back-ends, dense and separate forms) and
returns the multipliers; ``answer_to_msg`` carries them. Proxy: :class:`ProxyCore` certifies the
mapped-back pair (dense: :meth:`DenseMechanism.certify`; separate: the cloud's own QP,
:meth:`SeparateMechanism.certify`), falls back on anything else counted as ``uncertified_<reason>``,
does no factorisation or solve per step, and keeps the local polish as an option.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from mpc_privacy_cloud.mpc.separate import SeparateHandshake
from mpc_privacy_cloud.ros.msg_convert import answer_to_msg
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.certificate_study import reference_solution
from mpc_privacy_plant.mechanisms import relative_error
from mpc_privacy_plant.mechanisms.separate import UNCERTIFIABLE
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import SOURCE_FALLBACK, SOURCE_MPC, ProxyCore

MODEL = load_model()
N = 10
X0 = np.array([2.0, -2.0, -1.0, 2.0])
#: Mapped-back accuracy of a certified answer at N = 10 with the paper's keys: the conditioning
#: floor 2.2e−16·κ(R)²·κ(H) is ≈ 1e−12 … 1e−10 here (test_cloud_refine.py); 1e−8 is the issue's goal.
GOAL = 1e-8


def _adopt(service: CloudService, core: ProxyCore) -> None:
    st = core.current_structure()
    if isinstance(st, SeparateHandshake):
        service.set_handshake(st, core.N)
    else:
        service.set_structure(st.epoch, st.H, st.G, F=st.F, W=st.W, O=st.O, key_id=st.key_id)


def _ask(service: CloudService, inst: Any) -> Any:
    if hasattr(inst, "x_tilde"):
        return service.solve(inst.index, inst.epoch, None, None, inst.x_tilde, key_id=inst.key_id)
    return service.solve(inst.index, inst.epoch, inst.f, inst.e, inst.x0, key_id=inst.key_id)


def _loop(mechanism: str, backend: str, steps: int = 12, **core_options: Any) -> tuple[ProxyCore, list, list]:
    """A closed loop proxy ↔ cloud service (no ROS): decisions and the states they were made for."""
    core = ProxyCore(MODEL, N, mechanism, seed=2, **core_options)
    service = CloudService(backend=backend)
    x, decisions, states = X0.copy(), [], []
    for k in range(steps):
        structure, inst = core.request(k, x)
        if structure is not None or k == 0:
            _adopt(service, core)
        a = _ask(service, inst)
        d = core.answer(k, a.zeta if a.ok else None, ok=a.ok, states=a.states if a.states.size else None,
                        duals=a.duals)
        decisions.append(d)
        states.append(x.copy())
        x = MODEL.A @ x + MODEL.B @ d.u
    return core, decisions, states


@pytest.mark.parametrize("backend", ["clarabel", "daqp"])
def test_cloud_answers_carry_certified_duals(backend: str) -> None:
    core = ProxyCore(MODEL, N, "affine_permuted_scaled", seed=1)
    service = CloudService(backend=backend)
    _adopt(service, core)
    _, inst = core.request(0, X0)
    a = _ask(service, inst)
    assert a.ok and a.certified and a.refine_time > 0
    assert a.duals.size == core.current_structure().n_constraints and np.all(a.duals >= 0)
    assert a.dual_residual <= 1e-6 * float(np.abs(inst.f).max())  # absolute ‖H̃ζ + f̃ + G̃ᵀλ̃‖∞ of the pair
    msg = answer_to_msg(a)
    assert np.array_equal(np.asarray(msg.duals), a.duals)
    # refine=False: the back-end's own answer and duals, not certified (Clarabel's are not a KKT
    # pair to the certificate's accuracy: the proxy refuses them)
    raw = CloudService(backend=backend, refine=False)
    _adopt(raw, core)
    r = _ask(raw, inst)
    assert r.ok and not r.certified and r.duals.size == a.duals.size


@pytest.mark.parametrize("backend", ["clarabel", "daqp"])
@pytest.mark.parametrize("mechanism", ["dense", "dense_full", "dense_permuted", "affine", "affine_permuted",
                                       "affine_permuted_rekeyed", "affine_permuted_scaled",
                                       "separate", "separate_affine", "separate_rekeyed", "polynomial"])
def test_proxy_applies_only_certified_answers_and_they_are_exact(mechanism: str, backend: str) -> None:
    core, decisions, states = _loop(mechanism, backend)
    assert not core.local_polish and core.local_seconds == []
    assert all(d.source == SOURCE_MPC and d.certified for d in decisions), core.counters.rejections
    assert core.certified == len(decisions) and len(core.proxy_seconds) == len(decisions)
    mpc = MODEL.dense(N)
    refs, _ = reference_solution(mpc.H, mpc.G, [(mpc.linear_term(x), mpc.rhs(x)) for x in states])
    worst = max(relative_error(d.z, z) for d, z in zip(decisions, refs, strict=True))
    assert worst <= GOAL


@pytest.mark.parametrize("mechanism", sorted(UNCERTIFIABLE))
def test_lifted_forms_keep_the_local_polish(mechanism: str) -> None:
    core, decisions, _ = _loop(mechanism, "clarabel", steps=4)
    assert core.local_polish  # their cloud QP has a singular Hessian: no certificate (stated reason)
    assert all(d.source == SOURCE_MPC for d in decisions)
    assert len(core.local_seconds) == len(decisions) and core.certified == 0


def test_local_polish_is_an_option_and_its_time_is_local() -> None:
    core, decisions, _ = _loop("affine_permuted", "clarabel", steps=4, local_polish=True)
    assert core.local_polish and len(core.local_seconds) == 4 and all(t > 0 for t in core.local_seconds)
    assert all(d.source == SOURCE_MPC and not d.certified for d in decisions)


def test_raw_backend_answers_without_refinement_are_refused() -> None:
    """A cloud that does not refine sends Clarabel's answer: not certified, counted by reason."""
    core = ProxyCore(MODEL, N, "affine_permuted", seed=2)
    service = CloudService(backend="clarabel", refine=False)
    _adopt(service, core)
    _, inst = core.request(0, X0)
    a = _ask(service, inst)
    d = core.answer(0, a.zeta, duals=a.duals)
    assert d.source == SOURCE_FALLBACK and d.reason.startswith("uncertified_")
    assert d.z_raw is not None  # the cloud's answer mapped back is kept for cloud_error
    assert sum(v for k, v in core.counters.rejections.items() if k.startswith("uncertified_")) == 1


@pytest.mark.parametrize("mechanism", ["affine_permuted_scaled", "separate_affine", "polynomial"])
def test_proxy_per_step_work_has_no_factorisation_or_solve(mechanism: str, monkeypatch) -> None:
    core = ProxyCore(MODEL, N, mechanism, seed=2)
    service = CloudService(backend="daqp")
    _adopt(service, core)
    for k in range(2):  # step 0 builds the epoch's certifier (once per key), step 1 is a plain step
        _, inst = core.request(k, X0)
        a = _ask(service, inst)
        if k == 1:
            import scipy.linalg

            def forbidden(*args: object, **kwargs: object) -> None:
                raise AssertionError("the proxy's per-step work must not factorise or solve")

            for mod, names in ((np.linalg, ("solve", "inv", "cholesky", "qr", "svd", "eigvalsh", "eigh", "lstsq",
                                            "cond", "pinv")),
                               (scipy.linalg, ("solve", "lu_factor", "cho_factor", "lstsq", "inv", "ldl", "qr",
                                               "svd"))):
                for fn in names:
                    monkeypatch.setattr(mod, fn, forbidden)
        d = core.answer(k, a.zeta, states=a.states if a.states.size else None, duals=a.duals)
        assert d.source == SOURCE_MPC and d.certified


def test_separate_answer_for_another_state_is_refused() -> None:
    core = ProxyCore(MODEL, N, "separate_affine", seed=2)
    service = CloudService()
    _adopt(service, core)
    _, inst0 = core.request(0, X0)
    _, inst1 = core.request(1, 0.5 * X0)
    a0 = _ask(service, inst0)
    d = core.answer(1, a0.zeta, states=a0.states, duals=a0.duals)  # the optimum of instance 0 as answer 1
    assert d.source == SOURCE_FALLBACK and d.reason.startswith("uncertified_")
    a1 = _ask(service, inst1)
    assert core.answer(1, a1.zeta, states=a1.states, duals=a1.duals).source == SOURCE_MPC


@pytest.mark.ros
def test_cloud_node_refine_parameter(ros_context) -> None:
    """The cloud node declares ``refine`` (default true, described) and hands it to its service."""
    from rclpy.parameter import Parameter

    from mpc_privacy_cloud.cloud_node import CloudNode

    on = CloudNode(context=ros_context)
    off = CloudNode("cloud_raw", context=ros_context, parameter_overrides=[Parameter("refine", value=False)])
    try:
        assert on.params["refine"] is True and on.service.refine
        assert off.params["refine"] is False and not off.service.refine
        (descriptor,) = on.describe_parameters(["refine"])
        assert "certified" in descriptor.description
    finally:
        on.destroy_node()
        off.destroy_node()
