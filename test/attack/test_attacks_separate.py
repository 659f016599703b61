"""Separate-form attacks: Theorem 1, Corollaries 1–2 and the two remarks of Section 3."""

from __future__ import annotations

import numpy as np
import pytest
from test_attacks_support import random_invertible, separate_key

from mpc_privacy_attack.attacks import (
    AttackRefused,
    corollary1_affine,
    corollary2_lifted,
    eig_error,
    polynomial_input_remark,
    relative_error,
    structured_noise_remark,
    theorem1_separate,
)
from mpc_privacy_plant.models import load_model, random_stable_model

# Keys have condition number ≤ 50 (random_invertible) and the models ≤ ~1e3, so the
# peeling of M̃ (one solve with R̂, a few products) loses at most ~cond² ≈ 1e6·eps ≈ 1e-10;
# 1e-8 is the bar and leaves two orders of margin.
TOL = 1e-8


def _models():
    yield load_model()
    rng = np.random.default_rng(7)
    for n in range(2, 7):
        yield random_stable_model(n, 1 + n % 3, 1 + n % 2, rng=rng)


@pytest.mark.parametrize("mdl", list(_models()), ids=lambda m: m.name)
def test_theorem1_recovers_similarity_invariants(mdl):
    rng = np.random.default_rng(1)
    key = separate_key(rng, mdl.A, mdl.B, mdl.Q, mdl.R)
    res = theorem1_separate(key.A_tilde, key.B_tilde, key.M_tilde)
    Ti = np.linalg.inv(key.T)
    Gi = np.linalg.inv(key.Gk)
    assert relative_error(key.T @ mdl.A @ Ti, res.estimates["A_hat"]) < TOL
    assert relative_error(Gi.T @ mdl.R @ Gi, res.estimates["R_hat"]) < TOL
    assert relative_error(Ti.T @ mdl.Q @ Ti, res.estimates["Q_hat"]) < TOL
    assert relative_error(key.Fk @ Ti, res.estimates["FT_inv"]) < TOL
    assert eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues"]) < TOL
    assert all(res.preconditions.values())


def test_corollary1_ignores_offsets():
    mdl = load_model()
    rng = np.random.default_rng(2)
    key = separate_key(rng, mdl.A, mdl.B, mdl.Q, mdl.R)
    res = corollary1_affine(key.A_tilde, key.B_tilde, key.M_tilde, offset=rng.standard_normal(mdl.n),
                            linear_term=rng.standard_normal(mdl.n + mdl.m))
    Ti = np.linalg.inv(key.T)
    assert relative_error(key.T @ mdl.A @ Ti, res.estimates["A_hat"]) < TOL
    assert relative_error(Ti.T @ mdl.Q @ Ti, res.estimates["Q_hat"]) < TOL
    assert res.diagnostics["offsets_ignored"] == ["offset", "linear_term"]


@pytest.mark.parametrize("mdl", list(_models()), ids=lambda m: m.name)
def test_corollary2_lifted(mdl):
    rng = np.random.default_rng(3)
    key = separate_key(rng, mdl.A, mdl.B, mdl.Q, mdl.R, n_bar=mdl.n + 3, m_bar=mdl.m + 2)
    res = corollary2_lifted(key.A_tilde, key.B_tilde, key.M_tilde)
    assert res.estimates["n"] == mdl.n and res.estimates["m"] == mdl.m
    assert relative_error(key.T @ mdl.A @ key.Tl, res.estimates["A_hat"]) < TOL
    assert relative_error(key.Tl.T @ mdl.Q @ key.Tl, res.estimates["Q_hat"]) < TOL
    assert relative_error(key.Gl.T @ mdl.R @ key.Gl, res.estimates["R_hat"]) < TOL
    assert eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues_nonzero"]) < TOL


@pytest.mark.parametrize("mdl", list(_models())[:4], ids=lambda m: m.name)
def test_polynomial_remark_recovers_R_FT_A(mdl):
    n, m = mdl.n, mdl.m
    rng = np.random.default_rng(4)
    T = random_invertible(rng, n, max_cond=20)
    Gk = random_invertible(rng, m, max_cond=20)
    Fk = rng.standard_normal((m, n))
    iu = np.triu_indices(n)
    F1 = rng.standard_normal((m, iu[0].size))
    r2 = rng.standard_normal(m)
    Ti, Gi = np.linalg.inv(T), np.linalg.inv(Gk)

    def decode(xt, ut):
        x = Ti @ xt
        Z = np.outer(x, x)[iu]  # all degree-2 monomials
        return x, Gi @ (ut - r2 - Fk @ x - F1 @ Z)

    def dynamics(xt, ut):
        x, u = decode(xt, ut)
        return T @ (mdl.A @ x + mdl.B @ u)

    def cost(xt, ut):
        x, u = decode(xt, ut)
        return float(x @ mdl.Q @ x + u @ mdl.R @ u)

    res = polynomial_input_remark(dynamics, cost, n, m, degree=4)
    # Chebyshev fit of a degree-4 polynomial on nodes in [−1, 1]: Vandermonde condition ~10,
    # entries O(1e2) → errors ~1e-13.
    assert relative_error(T @ mdl.A @ Ti, res.estimates["A_hat"]) < TOL
    assert relative_error(Gi.T @ mdl.R @ Gi, res.estimates["R_hat"]) < TOL
    assert relative_error(Fk @ Ti, res.estimates["FT_inv"]) < TOL
    assert res.diagnostics["Q_claimed"] is False


@pytest.mark.parametrize("mdl", [m for m in _models() if m.m <= m.n], ids=lambda m: m.name)
def test_structured_noise_removes_noise(mdl):
    rng = np.random.default_rng(5)
    nb, mb = mdl.n + 2, mdl.m + 3
    key = separate_key(rng, mdl.A, mdl.B, mdl.Q, mdl.R, n_bar=nb, m_bar=mb)
    B_h = key.T @ mdl.B @ key.Gl
    U = rng.standard_normal((40, mdl.m))
    kern = np.linalg.svd(key.Gl)[2][mdl.m:].T  # basis of ker Ḡˡ
    noise = rng.standard_normal((40, mb - mdl.m)) @ kern.T * 100.0
    u_tilde = U @ key.Gk.T + noise
    res = structured_noise_remark(B_h, u_tilde, m=mdl.m)
    assert res.estimates["m"] == mdl.m
    Qbar = res.estimates["G_rs"] @ key.Gk  # the unknown invertible Q̄ of eq:Quk
    assert np.linalg.cond(Qbar) < 1e6
    assert relative_error(U @ Qbar.T, res.estimates["Qu"]) < TOL


def test_refuses_singular_R_block():
    mdl = load_model()
    key = separate_key(np.random.default_rng(6), mdl.A, mdl.B, mdl.Q, mdl.R)
    M = key.M_tilde.copy()
    M[mdl.n:, mdl.n:] = 0.0
    with pytest.raises(AttackRefused) as err:
        theorem1_separate(key.A_tilde, key.B_tilde, M)
    assert err.value.condition == "M22 nonsingular (R > 0)"


def test_structured_noise_refuses_full_column_rank():
    rng = np.random.default_rng(8)
    with pytest.raises(AttackRefused) as err:
        structured_noise_remark(rng.standard_normal((6, 3)), rng.standard_normal((10, 3)))
    assert "full column rank" in err.value.condition


def test_result_repr_has_no_matrices():
    mdl = load_model()
    key = separate_key(np.random.default_rng(9), mdl.A, mdl.B, mdl.Q, mdl.R)
    res = theorem1_separate(key.A_tilde, key.B_tilde, key.M_tilde)
    text = repr(res) + str(res)
    assert "[[" not in text and "e-" not in text and "e+" not in text


def test_structured_noise_refuses_rank_deficient_B():
    mdl = next(m for m in _models() if m.m > m.n)  # B (n × m) with m > n: not of full column rank
    rng = np.random.default_rng(10)
    key = separate_key(rng, mdl.A, mdl.B, mdl.Q, mdl.R, n_bar=mdl.n + 2, m_bar=mdl.m + 2)
    B_h = key.T @ mdl.B @ key.Gl
    with pytest.raises(AttackRefused) as err:
        structured_noise_remark(B_h, rng.standard_normal((5, mdl.m + 2)), m=mdl.m)
    assert err.value.condition == "B full column rank"
