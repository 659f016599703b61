"""The cost uncertainty set 𝒥 (eq:J_theorem) and its Clarabel SDP."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_attack.attacks import AttackRefused, cost_uncertainty_set, relative_error
from mpc_privacy_attack.attacks.cost_set import smat, svec
from mpc_privacy_cloud.mpc.dense import build_dense_mpc
from mpc_privacy_plant.models import load_model, random_stable_model


def test_svec_roundtrip():
    X = np.random.default_rng(0).standard_normal((4, 4))
    X = X + X.T
    assert np.allclose(smat(svec(X), 4), X)
    assert np.isclose(np.linalg.norm(svec(X)), np.linalg.norm(X))  # isometry for the PSD cone


def test_quadruple_tank_set_is_not_singleton_and_contains_truth():
    mdl = load_model()
    N = 8
    d = mdl.dense(N)
    res = cost_uncertainty_set(mdl.A, mdl.B, mdl.R, d.H, d.F, N)
    dg = res.diagnostics
    assert dg["dimension"] == dg["dimension_predicted_XB0"] == 3  # Remark rem:P_Q_unique
    assert dg["equation_residual"] < 1e-8
    assert not dg["singleton"]
    # The true pair is consistent: its offset from the estimate lies in the null space,
    # and its coordinates lie inside the measured extent.
    basis = res.estimates["null_basis"]
    off = np.concatenate([svec(mdl.Q - res.estimates["Q_hat"]), svec(mdl.P - res.estimates["P_hat"])])
    Bm = np.array([np.concatenate([svec(dq), svec(dp)]) for dq, dp in basis]).T
    coef, *_ = np.linalg.lstsq(Bm, off, rcond=None)
    assert np.linalg.norm(Bm @ coef - off) < 1e-7 * max(1.0, np.linalg.norm(off))
    for c, (lo, hi) in zip(coef, dg["extent"]):
        assert lo - 1e-6 <= c <= hi + 1e-6
    assert np.linalg.eigvalsh(res.estimates["Q_hat"])[0] >= -1e-8
    assert np.linalg.eigvalsh(res.estimates["P_hat"])[0] >= -1e-8


def test_square_B_gives_singleton():
    mdl = random_stable_model(3, 3, 1, rng=np.random.default_rng(4))
    N = 5
    d = mdl.dense(N)
    res = cost_uncertainty_set(mdl.A, mdl.B, mdl.R, d.H, d.F, N)
    assert res.diagnostics["dimension"] == 0 and res.preconditions["J singleton"]
    assert relative_error(mdl.Q, res.estimates["Q_hat"]) < 1e-8


def test_refuses_inconsistent_data():
    mdl = load_model()
    N = 6
    d = mdl.dense(N)
    # A wrong R: ½H − 𝓡 leaves the range of (Q, P) ↦ 𝒮ᵀ𝒬𝒮, so no symmetric pair fits.
    with pytest.raises(AttackRefused) as err:
        cost_uncertainty_set(mdl.A, mdl.B, 1e3 * mdl.R, d.H, d.F, N)
    assert err.value.condition == "H, F consistent with (A, B, R)"


def test_refuses_when_no_psd_pair_fits():
    mdl = load_model()
    N = 6
    # Q = −I: every consistent pair is (−I + X − AᵀXA, X) with XB = 0, and for Schur-stable A
    # X − AᵀXA ⪰ I forces X ≻ 0, contradicting XB = 0: the PSD part of the set is empty.
    d = build_dense_mpc(mdl.A, mdl.B, mdl.C, -np.eye(mdl.n), mdl.R, mdl.P, N)
    with pytest.raises(AttackRefused) as err:
        cost_uncertainty_set(mdl.A, mdl.B, mdl.R, d.H, d.F, N)
    assert err.value.condition == "consistent PSD (Q, P) exists"
