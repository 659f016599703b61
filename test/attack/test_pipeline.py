"""The one in-process pipeline (issue 13 item 3): proxy core → cloud service → taps, without ROS."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_attack.system.pipeline import (
    ANSWER,
    INSTANCE,
    STRUCTURE,
    CloudTraffic,
    EavesdropperTap,
    PayloadCounter,
    Pipeline,
)
from mpc_privacy_cloud.protocol import AnswerStatus, CloudAnswer, QPInstance, QPStructure
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import SOURCE_FALLBACK, SOURCE_MPC, ProxyCore

MODEL = load_model()
N = 5
K = 60


def test_the_pipeline_is_a_closed_loop_controller_equal_to_the_plain_loop() -> None:
    pipe = Pipeline(ProxyCore(MODEL, N, "affine_permuted", seed=5))
    out = run_closed_loop(MODEL, N, K, controller=pipe)
    plain = run_closed_loop(MODEL, N, K)
    assert pipe.fallbacks == 0 and not out.fallback.any()
    assert pipe.proxy.certified == K  # every plan passed the KKT certificate (issue 15)
    # The certified plan is the plain optimum to the certificate's tolerance (~1e-9 relative);
    # the plain loop's Clarabel answer is good to its eps 1e-9: outputs of order 1 agree to 1e-6.
    assert np.abs(out.y - plain.y).max() <= 1e-6
    assert all(len(v) == K for v in pipe.stages.values())
    assert all(s > 0 for s in pipe.stages["solve"])
    assert sum(1 for s in pipe.stages["adopt"] if s > 0) == 1  # one key, one structure adopted


def test_taps_see_exactly_the_cloud_traffic_in_order() -> None:
    seen: list[CloudTraffic] = []
    counter = PayloadCounter()
    pipe = Pipeline(ProxyCore(MODEL, N, "affine_permuted", seed=6, rekey_every=3), taps=[seen.append, counter])
    x = MODEL.x0.copy()
    for k in range(7):
        pipe.step(k, x)
    kinds = [t.kind for t in seen]
    # a structure at steps 0, 3, 6 (one per key epoch), then per step the instance and its answer
    expected = []
    for k in range(7):
        expected += ([STRUCTURE] if k % 3 == 0 else []) + [INSTANCE, ANSWER]
    assert kinds == expected
    assert all(isinstance(t.message, QPStructure) for t in seen if t.kind == STRUCTURE)
    assert all(isinstance(t.message, QPInstance) for t in seen if t.kind == INSTANCE)
    assert all(isinstance(t.message, CloudAnswer) and t.message.ok for t in seen if t.kind == ANSWER)
    assert {t.horizon for t in seen} == {N}
    # nothing of the key travels: the taps get only the protocol dataclasses, which hold no key
    nv, c = N * MODEL.m, 2 * N * (MODEL.m + MODEL.p)
    assert counter.messages == {STRUCTURE: 3, INSTANCE: 7, ANSWER: 7}
    assert counter.payload_bytes[INSTANCE] == 7 * 8 * (nv + c)  # f̃ and ẽ of every instance
    assert counter.payload_bytes[STRUCTURE] == 3 * 8 * (nv * nv + c * nv)  # H̃ and G̃ per epoch


def test_the_eavesdropper_tap_breaks_a_fixed_key() -> None:
    tap = EavesdropperTap()
    pipe = Pipeline(ProxyCore(MODEL, 10, "affine_permuted", seed=7), taps=[tap])  # Ho–Kalman: N ≥ 2n + 1
    run_closed_loop(MODEL, 10, 4, controller=pipe)
    exact = [est for _, est in tap.estimates if est.attack == "exact_spectrum"]
    assert exact, tap.core.refusals
    lam = np.sort_complex(np.linalg.eigvals(MODEL.A))
    est = np.sort_complex(exact[0].eigenvalues)
    # the exact-spectrum attack is exact up to rounding (quadruple tank: well separated poles)
    assert min(np.abs(est - lam).max(), np.abs(np.sort_complex(-est) - lam).max()) < 1e-8


class _RefusingCloud(CloudService):
    """A cloud that refuses every structure (as a cloud node does a malformed one)."""

    def set_structure(self, *args: object, **kwargs: object) -> None:
        raise StructureError("H is not positive semidefinite (test)")


def test_a_refused_structure_is_resent_once_then_the_proxy_falls_back() -> None:
    pipe = Pipeline(ProxyCore(MODEL, N, "affine_permuted", seed=8), cloud=_RefusingCloud())
    rec = pipe.step(0, MODEL.x0)
    assert rec.resent
    assert rec.answer.status is AnswerStatus.NO_STRUCTURE
    assert rec.decision.source == SOURCE_FALLBACK
    assert pipe.refused_structures == {"H is not positive semidefinite (test)": 2}
    assert pipe.proxy.counters.republished == 1
    assert [t.kind for t in rec.traffic] == [STRUCTURE, INSTANCE, ANSWER, STRUCTURE, INSTANCE, ANSWER]


@pytest.mark.parametrize("mechanism", ["plain", "separate"])
def test_other_mechanisms_run_through_the_same_pipeline(mechanism: str) -> None:
    pipe = Pipeline(ProxyCore(MODEL, N, mechanism, seed=9))
    out = run_closed_loop(MODEL, N, 20, controller=pipe)
    plain = run_closed_loop(MODEL, N, 20)
    assert pipe.fallbacks == 0
    assert pipe.last is not None and pipe.last.decision.source == SOURCE_MPC
    assert np.abs(out.y - plain.y).max() <= 1e-6  # as above: both at the solvers' 1e-9
