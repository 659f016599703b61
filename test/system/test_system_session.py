"""Full sessions over ROS 2 topics in one process (issue 6): the loop, the eavesdropper, the bag."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.bag import read_session
from mpc_privacy_attack.eavesdropper_core import EXACT_SPECTRUM_INSTANCES
from mpc_privacy_attack.studies.analyze import analyze_bag
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros import topics
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import load_model

pytestmark = pytest.mark.ros

STEPS = 60
HORIZON = 10


@pytest.fixture(scope="module")
def model():
    return load_model()


def _session(mechanism: str, tmp_path, sent: dict | None = None, **kw):
    config = SessionConfig(mechanism=mechanism, horizon=HORIZON, steps=STEPS, seed=11,
                           domain_id=TEST_DOMAIN_ID, progress=False, **kw)

    def keep(nodes):  # what the nodes sent, to compare with what the bag decodes to
        if sent is not None:
            sent["x"] = [x.copy() for x in nodes["plant"].log.x]
            sent["u"] = [d.u.copy() for d in nodes["proxy"].decisions]
            sent["structure"] = nodes["proxy"].core.current_structure()

    summary = run_session(config, tmp_path, observer=keep)
    assert summary["callback_errors"] == {}  # no callback raised (issue 12: guarded() counts what it catches)
    return summary, read_session(tmp_path / "bag")


@pytest.mark.parametrize("mechanism", ["dense", "affine", "affine_permuted", "separate", "separate_lifted",
                                       "polynomial"])
def test_session_matches_the_plain_closed_loop_and_records_everything(mechanism, tmp_path, model):
    sent: dict = {}
    summary, data = _session(mechanism, tmp_path, sent)
    assert summary["steps"] == STEPS
    assert summary["fallbacks"] == 0
    assert summary["constraint_violations"] == 0

    # Issue 15: the proxy verifies, it does not solve. Every answer is certified (the lifted forms,
    # whose cloud QP has a singular Hessian, keep the local polish and certify nothing); the applied
    # plans and the cloud's own mapped-back answers match an independent reference (DAQP and
    # Clarabel at eps 1e-12 agreeing) to the accuracy the conditioning allows at N = 10 (≤ 1e-8).
    # The lifted form's cloud answer is Clarabel's, unrefined (eps 1e-9 relative to transformed data
    # of size ~1e3: ≲ 1e-6 after the map back; measured 7e-8): its bound is that of the back-end.
    lifted = mechanism == "separate_lifted"
    assert summary["local_polish"] is lifted
    assert summary["certified_fraction"] == (0.0 if lifted else 1.0)
    assert summary["solution_error"] <= 1e-8 and summary["cloud_error"] <= (1e-5 if lifted else 1e-8)
    for key in ("proxy_ms", "local_solve_ms"):
        assert 0 < summary[key]["median"] <= summary[key]["p95"]
    assert (summary["local_polish_ms"]["median"] is not None) is lifted

    # The closed loop over ROS equals the core's plain closed loop step by step. The plain loop
    # solves with Clarabel at eps = 1e-9 (accurate to ~1e-9 on the plain QP, cond H ≈ 10); the
    # applied plans are certified to ≤ 1e-8 (above), so inputs and outputs agree to ~1e-8 (x ≤ 10).
    plain = run_closed_loop(model, HORIZON, STEPS)
    y_bag = np.array([s["y"] for s in data.states])
    u_bag = np.array([i["u"] for i in data.inputs])
    assert y_bag.shape == (STEPS, model.p)
    assert np.max(np.abs(y_bag - plain.y[:STEPS])) < 1e-6
    assert np.max(np.abs(u_bag - plain.u[:STEPS])) < 1e-6

    # The bag holds every message sent, per topic.
    assert data.counts[topics.PLANT_STATE] == STEPS
    assert data.counts[topics.PLANT_CONTROL] == STEPS
    assert data.counts[topics.QP_INSTANCE] == STEPS
    assert data.counts[topics.QP_SOLUTION] == STEPS
    separate = mechanism.startswith("separate") or mechanism == "polynomial"
    assert data.counts.get(topics.SEPARATE_HANDSHAKE if separate else topics.QP_STRUCTURE, 0) == 1
    assert topics.QP_STRUCTURE not in data.counts if separate else topics.SEPARATE_HANDSHAKE not in data.counts
    assert data.counts.get(topics.ATTACK_ESTIMATE, 0) >= 1
    # ... and decodes to exactly the arrays that were sent (bit for bit: CDR stores float64 as is).
    assert np.array_equal(np.array([s["x"] for s in data.states]), np.array(sent["x"][:STEPS]))
    assert np.array_equal(u_bag, np.array(sent["u"]))
    if separate:
        hs = data.handshakes[0]
        assert hs.mechanism == mechanism
        for name in ("A", "B", "C", "M", "P", "Ex", "Eu", "lo", "hi", "Cy", "y_lo", "y_hi"):
            assert np.array_equal(getattr(hs, name), getattr(sent["structure"], name)), name
    else:
        assert np.array_equal(data.structures[0].H, sent["structure"].H)
        assert np.array_equal(data.structures[0].G, sent["structure"].G)
    steps = [s["step"] for s in data.states]
    assert steps == list(range(STEPS))

    # The analysis of the bag reproduces the live eavesdropper exactly.
    report = analyze_bag(tmp_path / "bag", tmp_path / "analysis", truth=model, figures=False)
    assert report["live_comparison"]["matches_live"], report["live_comparison"]


def test_eavesdropper_equals_the_library_attack_on_the_same_data(tmp_path, model):
    from mpc_privacy_attack.attacks import theorem6_eigenvalues
    from mpc_privacy_attack.attacks.exact_spectrum import exact_spectrum_attack

    summary, data = _session("affine_permuted", tmp_path)
    live = {}
    for rec in data.estimates:
        live.setdefault(rec["attack"], []).append(rec)
    # Exact spectrum (issue 9) from the first instances of the epoch.
    s = data.structures[0]
    N = s.horizon
    m = s.n_variables // N
    p = s.n_constraints // (2 * N) - m
    live_exact = live["exact_spectrum"][0]  # the first estimate (the later one only fixes the global sign)
    used = live_exact["instances_used"]
    assert used <= EXACT_SPECTRUM_INSTANCES
    lib = exact_spectrum_attack(s.G, [i.e for i in data.instances[:used]], m=m, p=p, N=N)
    assert np.array_equal(np.sort_complex(live_exact["eig"]), np.sort_complex(lib.estimates["eigenvalues"]))
    assert all(e["instances_used"] == used for e in live["exact_spectrum"])
    # The spectrum it claims is the plant's, up to the global sign (relative error ~1e-12 here).
    true = np.linalg.eigvals(model.A)
    assert summary["attack"]["name"] == "exact_spectrum"
    assert summary["attack"]["eig_rel_error"] < 1e-8
    assert min(np.max(np.abs(np.sort_complex(true) - np.sort_complex(sign * lib.estimates["eigenvalues"])))
               for sign in (1, -1)) < 1e-8
    # Theorem 6 on the whole recorded stream equals the last live estimate.
    f = np.array([i.f for i in data.instances])
    z = np.array([x.zeta for x in data.solutions])
    batch = theorem6_eigenvalues(f, z)
    last = live["theorem6"][-1]
    assert last["instances_used"] == STEPS
    assert np.allclose(np.sort_complex(last["eig"]), np.sort_complex(batch.estimates["eigenvalues"]),
                       rtol=0, atol=1e-12)


def test_separate_form_eavesdropper_equals_theorem1_on_the_handshake(tmp_path, model):
    from mpc_privacy_attack.attacks import theorem1_separate
    from mpc_privacy_attack.attacks.metrics import eig_error

    summary, data = _session("separate", tmp_path)
    hs = data.handshakes[0]
    lib = theorem1_separate(hs.A, hs.B, hs.M[: hs.n + hs.m, : hs.n + hs.m])
    live = [e for e in data.estimates if e["attack"] == "theorem1"]
    assert len(live) == 1
    assert np.array_equal(np.sort_complex(live[0]["eig"]), np.sort_complex(lib.estimates["eigenvalues"]))
    # Theorem 1 gives TAT⁻¹ exactly: its spectrum is the plant's to rounding (κ(T) ≲ 1e6 here).
    assert eig_error(np.linalg.eigvals(model.A), lib.estimates["eigenvalues"]) < 1e-8
    assert summary["attack"]["name"] == "theorem1"
