"""Theorem 6: eigenvalues of A under (R, r, P) from the stream of f̃_i and ζ*_i."""

from __future__ import annotations

import numpy as np
import pytest
from test_attacks_support import affine_closed_loop, random_invertible

from mpc_privacy_attack.attacks import AttackRefused, Theorem6Stream, eig_error, theorem6_eigenvalues
from mpc_privacy_plant.models import load_model, random_stable_model


def _excited_stream(mdl, N, I, rng):
    """Open-loop stream with independent ζ_i: the exact condition (E₀Θ = I, ΔZ*Θ = 0) holds."""
    d = mdl.dense(N)
    Nm = N * mdl.m
    R = random_invertible(rng, Nm, scale=1e3, max_cond=1e4)
    r = rng.uniform(-1e3, 1e3, Nm)
    x = rng.standard_normal(mdl.n)
    fs, zs = [], []
    for _ in range(I):
        z = rng.standard_normal(Nm)
        fs.append(R.T @ (d.F.T @ x + d.H @ r))
        zs.append(z)
        x = mdl.A @ x + mdl.B @ (R @ z + r)[: mdl.m]
    return np.array(fs), np.array(zs)


@pytest.mark.parametrize("mdl", [load_model(), *[random_stable_model(n, 1 + n % 2, 1, rng=np.random.default_rng(n))
                                                 for n in range(2, 7)]], ids=lambda m: m.name)
def test_exact_condition_gives_spectrum(mdl):
    N = -(-mdl.n // mdl.m) + 2  # rank F = n needs Nm >= n, and with P = 0 the last block of F is 0
    f, z = _excited_stream(mdl, N, 4 * N * mdl.m + 10, np.random.default_rng(1))
    res = theorem6_eigenvalues(f, z, reg=1e-10)
    assert res.estimates["n"] == mdl.n
    # The Tikhonov term biases Θ by O(reg·‖Θ‖²) relative; with reg = 1e-10, ‖Θ‖ = O(1) and
    # eigenvalue condition numbers ≤ ~1e2 the error stays below 1e-6.
    assert eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues"]) < 1e-6
    assert res.diagnostics["norm_dZTheta"] < 1e-6


def test_stream_matches_batch():
    mdl = load_model()
    f, z = _excited_stream(mdl, 3, 30, np.random.default_rng(2))
    stream = Theorem6Stream(reg=1e-6)
    for fi, zi in zip(f, z):
        stream.update(fi, zi)
    a = stream.estimate().estimates["A_hat"]
    b = theorem6_eigenvalues(f, z, reg=1e-6).estimates["A_hat"]
    assert np.allclose(a, b, rtol=1e-12, atol=0)


def test_refuses_too_few_instances():
    mdl = load_model()
    f, z = _excited_stream(mdl, 3, 6, np.random.default_rng(3))  # 4 columns < n + 1
    with pytest.raises(AttackRefused) as err:
        theorem6_eigenvalues(f, z, n=4)
    assert err.value.condition == "I >= n+3"


def test_refuses_rank_deficient_F():
    mdl = random_stable_model(6, 1, 1, rng=np.random.default_rng(6))
    f, z = _excited_stream(mdl, 4, 40, np.random.default_rng(4))  # Nm = 4 < n = 6: rank F < n
    with pytest.raises(AttackRefused) as err:
        theorem6_eigenvalues(f, z, n=6)
    assert err.value.condition == "rank dF0 = n"


def test_rejects_bad_regularisation():
    with pytest.raises(ValueError, match="reg"):
        Theorem6Stream(reg=0.0)


@pytest.mark.slow
def test_quadruple_tank_closed_loop_N20():
    mdl = load_model()
    s = affine_closed_loop(mdl, 20, 300, np.random.default_rng(20))
    assert s.ok.all()
    res = theorem6_eigenvalues(s.f_tilde, s.zeta, reg=1e-6, active=s.active)
    dg = res.diagnostics
    assert res.estimates["n"] == 4 and dg["active_instances"] > 0
    # Section 6 only claims an approximate spectrum (relaxed condition). Measured ≈ 4–6 %
    # relative error for N = 5, 20, 50 with reg = 1e-6; 15 % flags a real regression.
    assert eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues"]) < 0.15
    assert dg["norm_E0Theta_minus_I"] < 1e-8


def test_theta_bound_selects_regularisation():
    mdl = load_model()
    s = affine_closed_loop(mdl, 5, 200, np.random.default_rng(5))
    loose = theorem6_eigenvalues(s.f_tilde, s.zeta, reg=1e-10)
    # E₀ has orthonormal rows, so ‖Θ‖_F ≥ ‖E₀ᵀ‖_F = √n = 2 for any feasible Θ; the nearly
    # unregularised minimiser is far larger (ΔZ* nearly spans E₀'s rows in closed loop).
    bound = 10.0
    assert loose.diagnostics["norm_Theta"] > 10 * bound
    res = theorem6_eigenvalues(s.f_tilde, s.zeta, theta_bound=bound)
    assert res.diagnostics["theta_bound_met"]
    assert res.diagnostics["norm_Theta"] <= bound * (1 + 1e-9)
    assert res.diagnostics["reg"] > 1e-10
