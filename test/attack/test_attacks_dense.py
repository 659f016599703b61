"""Dense-form attacks: Lemma 1 and Theorems 2–5 (Section 4), with their streams and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_attack.attacks import (
    AttackRefused,
    Theorem3Stream,
    Theorem5Stream,
    eig_error,
    epsilon_Y,
    ho_kalman,
    lemma1_markov,
    markov_error,
    relative_error,
    similarity_residual,
    theorem2_full,
    theorem3_instances,
    theorem4_HF,
    theorem5_instances,
    transmission_zeros_of,
    zero_error,
)
from mpc_privacy_cloud.mpc.dense import markov_blocks
from mpc_privacy_plant.models import load_model, random_stable_model

# Exact attacks: the data are products of ≤ N matrix powers of a Schur-stable A (norms ≤ ~1e2)
# and the solves involve observability/controllability matrices of condition ≤ ~1e4, so
# errors are ≲ 1e4·1e2·eps ≈ 1e-10; 1e-8 is the bar.
TOL = 1e-8


def _random_models():
    rng = np.random.default_rng(11)
    return [random_stable_model(n, 1 + (n % 2), 1 + (n + 1) % 2, rng=rng) for n in range(2, 7)]


def _truth(mdl):
    return (mdl.A, mdl.B, mdl.C)


@pytest.mark.parametrize("n", range(2, 7))
def test_ho_kalman_random(n):
    mdl = random_stable_model(n, 2, 2, rng=np.random.default_rng(n))
    h = markov_blocks(mdl.A, mdl.B, mdl.C, 2 * n + 1)
    hk = ho_kalman(h)
    assert hk.n == n and hk.gap > 1e6
    assert markov_error(_truth(mdl), (hk.A, hk.B, hk.C), 40) < TOL


def test_ho_kalman_refuses_short_sequence():
    mdl = load_model()
    with pytest.raises(AttackRefused) as err:
        ho_kalman(markov_blocks(mdl.A, mdl.B, mdl.C, 8), n=4)
    assert err.value.condition == "N >= 2n+1"


@pytest.mark.parametrize("mdl", [load_model(), *_random_models()], ids=lambda m: m.name)
def test_lemma1_theorem2_exact(mdl):
    N = 2 * mdl.n + 3
    d = mdl.dense(N)
    l1 = lemma1_markov(d.G, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert l1.estimates["n"] == mdl.n
    assert markov_error(_truth(mdl), (l1.estimates["A_t"], l1.estimates["B_t"], l1.estimates["C_t"]), 60) < TOL
    t2 = theorem2_full(d.H, d.F, d.G, d.W, d.O, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    for key, true in (("A", mdl.A), ("B", mdl.B), ("C", mdl.C), ("R", mdl.R)):
        assert relative_error(true, t2.estimates[key]) < TOL, key
    assert np.allclose(t2.estimates["bounds"]["u_max"], mdl.u_max)
    cs = t2.diagnostics["cost_set"]
    assert cs["dimension"] == cs["dimension_predicted_XB0"]


def test_theorem2_refuses_short_horizon():
    mdl = load_model()
    d = mdl.dense(2)  # 𝒪⁻ = CA only: rank p = 2 < n = 4
    with pytest.raises(AttackRefused) as err:
        theorem2_full(d.H, d.F, d.G, d.W, d.O, 2, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.value.condition == "N > n"


@pytest.mark.parametrize("mdl", [load_model(), *_random_models()], ids=lambda m: m.name)
def test_theorem3_exact_and_stream(mdl):
    N = 2 * mdl.n + 2
    d = mdl.dense(N)
    rng = np.random.default_rng(5)
    X0 = rng.standard_normal((mdl.n + 3, mdl.n))
    q = X0 @ d.F
    rhs = X0 @ d.O.T + d.W
    res = theorem3_instances(d.H, d.G, q, rhs, N, mdl.m, mdl.p, row_blocks=d.row_blocks, with_cost_set=False)
    assert relative_error(mdl.R, res.estimates["R"]) < TOL
    est = (res.estimates["A_t"], res.estimates["B_t"], res.estimates["C_t"])
    assert markov_error(_truth(mdl), est, 60) < TOL
    # F_t = TᵀF with T the similarity of Lemma 1 (A_t = T⁻¹AT, B_t = T⁻¹B): recover T from
    # the controllability matrices (the test knows A, B) and compare.
    K = np.hstack([np.linalg.matrix_power(mdl.A, k) @ mdl.B for k in range(mdl.n)])
    Kt = np.hstack([np.linalg.matrix_power(est[0], k) @ est[1] for k in range(mdl.n)])
    T = K @ np.linalg.pinv(Kt)
    assert relative_error(T.T @ d.F, res.estimates["F_t"]) < 1e-7  # cond(K)·cond(Kt) amplification
    stream = Theorem3Stream(d.H, d.G, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    for qi, ri in zip(q, rhs):
        stream.update(qi, ri)
    again = stream.estimate(with_cost_set=False)
    assert relative_error(res.estimates["F_t"], again.estimates["F_t"]) < 1e-12


def test_theorem3_cost_set_contains_truth():
    mdl = load_model()
    N = 10
    d = mdl.dense(N)
    X0 = np.random.default_rng(6).standard_normal((8, mdl.n))
    res = theorem3_instances(d.H, d.G, X0 @ d.F, X0 @ d.O.T + d.W, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert res.diagnostics["cost_set"]["dimension"] == 3  # (n − m)(n − m + 1)/2 for n = 4, m = 2
    assert res.preconditions["J_t singleton"] is False


def test_theorem3_refuses_too_few_instances():
    mdl = load_model()
    N = 10
    d = mdl.dense(N)
    X0 = np.random.default_rng(7).standard_normal((4, mdl.n))  # I = n < n + 1
    with pytest.raises(AttackRefused) as err:
        theorem3_instances(d.H, d.G, X0 @ d.F, X0 @ d.O.T + d.W, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.value.condition == "I >= n+1"


def test_theorem3_refuses_rank_deficient_states():
    mdl = load_model()
    N = 10
    d = mdl.dense(N)
    rng = np.random.default_rng(8)
    X0 = rng.standard_normal((9, 2)) @ rng.standard_normal((2, mdl.n))  # rank 2 < n
    with pytest.raises(AttackRefused) as err:
        theorem3_instances(d.H, d.G, X0 @ d.F, X0 @ d.O.T + d.W, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.value.condition == "rank X0 L = n"


def test_lemma1_refuses_short_horizon():
    mdl = load_model()
    d = mdl.dense(5)
    with pytest.raises(AttackRefused) as err:
        lemma1_markov(d.G, 5, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.value.condition == "N >= 2n+1"


def test_theorem4_paper_matches_figure2_at_N50():
    mdl = load_model()
    N = 50
    d = mdl.dense(N)
    res = theorem4_HF(d.H, d.F, N, mdl.m, method="paper")
    # Section 6 reports ε_A, ε_B < 5 % at N = 50 (Figure 2).
    assert relative_error(mdl.A, res.estimates["A"]) < 0.05
    assert relative_error(mdl.B, res.estimates["B"]) < 0.05
    # Sharper than the paper: R is exact at finite N (B̂ᵀÂ⁻ᵀ = (A⁻¹B)ᵀ holds identically).
    assert relative_error(mdl.R, res.estimates["R"]) < TOL
    eps20 = relative_error(mdl.A, theorem4_HF(mdl.dense(20).H, mdl.dense(20).F, 20, mdl.m,
                                              method="paper").estimates["A"])
    assert relative_error(mdl.A, res.estimates["A"]) < eps20  # the error shrinks with N
    assert epsilon_Y(mdl.A, mdl.Q, mdl.P, 50) < epsilon_Y(mdl.A, mdl.Q, mdl.P, 20)


@pytest.mark.parametrize("mdl", [load_model(), *_random_models()], ids=lambda m: m.name)
def test_theorem4_exact_at_finite_N(mdl):
    N = 2 * mdl.n + 3
    d = mdl.dense(N)
    res = theorem4_HF(d.H, d.F, N, mdl.m, method="exact")
    for key, true in (("A", mdl.A), ("B", mdl.B), ("R", mdl.R)):
        assert relative_error(true, res.estimates[key]) < TOL, key
    if mdl.m == mdl.p:
        z_true = transmission_zeros_of(mdl.A, mdl.B, mdl.C)
        z_est = transmission_zeros_of(res.estimates["A"], res.estimates["B"], mdl.C)
        assert zero_error(z_true, z_est) < 1e-6  # zeros are roots: sensitivity ~ sqrt of data error


def test_theorem4_refuses_short_horizon():
    mdl = load_model()
    d = mdl.dense(3)
    with pytest.raises(AttackRefused):
        theorem4_HF(d.H, d.F, 3, mdl.m, method="paper")
    with pytest.raises(AttackRefused) as err:
        theorem4_HF(d.H, d.F, 3, mdl.m, method="exact")
    assert "N long enough" in err.value.condition


@pytest.mark.parametrize("mdl", [load_model(), *_random_models()], ids=lambda m: m.name)
def test_theorem5_exact_and_stream(mdl):
    N = 2 * mdl.n + 3
    d = mdl.dense(N)
    X0 = np.random.default_rng(9).standard_normal((mdl.n + 4, mdl.n))
    res = theorem5_instances(d.H, X0 @ d.F, N, mdl.m)
    assert res.estimates["n"] == mdl.n
    assert eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues"]) < 1e-7  # eigenvalue sensitivity
    assert similarity_residual(mdl.A, mdl.B, res.estimates["A_t"], res.estimates["B_t"]) < TOL
    assert relative_error(mdl.R, res.estimates["R"]) < TOL


def test_theorem5_paper_error_decreases_with_N():
    mdl = load_model()
    X0 = np.random.default_rng(10).standard_normal((12, mdl.n))
    errs = []
    for N in (20, 50):
        d = mdl.dense(N)
        res = theorem5_instances(d.H, X0 @ d.F, N, mdl.m, method="paper")
        errs.append(eig_error(np.linalg.eigvals(mdl.A), res.estimates["eigenvalues"]))
    assert errs[1] < errs[0] < 0.2


def test_theorem5_refuses_too_few_instances():
    mdl = load_model()
    N = 12
    d = mdl.dense(N)
    X0 = np.random.default_rng(11).standard_normal((3, mdl.n))  # I = 3 < n: rank 3 = I
    with pytest.raises(AttackRefused) as err:
        theorem5_instances(d.H, X0 @ d.F, N, mdl.m)
    assert err.value.condition == "I > n"


def test_theorem5_stream_compresses_and_matches():
    mdl = load_model()
    N = 6
    d = mdl.dense(N)
    X0 = np.random.default_rng(12).standard_normal((60, mdl.n))  # > 2Nm rows: the QR compression runs
    stream = Theorem5Stream(d.H, N, mdl.m)
    for x in X0:
        stream.update(d.F.T @ x)
    res = stream.estimate()
    assert res.diagnostics["instances"] == 60
    assert similarity_residual(mdl.A, mdl.B, res.estimates["A_t"], res.estimates["B_t"]) < TOL


def _with_terminal_weight(mdl, seed):
    """A copy with a random P ≻ 0 (the models' default P = 0 would hide a factor-2 slip in F_{1,N})."""
    import dataclasses

    M = np.random.default_rng(seed).standard_normal((mdl.n, mdl.n))
    return dataclasses.replace(mdl, P=M @ M.T + np.eye(mdl.n), Q=mdl.Q + 0.5 * np.eye(mdl.n))


@pytest.mark.parametrize("mdl", [_with_terminal_weight(load_model(), 1),
                                 _with_terminal_weight(_random_models()[2], 2)], ids=lambda m: m.name)
def test_full_matrix_convention_with_terminal_weight(mdl):
    """H, F are the full matrices (H_{N,N} = 2(R + BᵀPB), F_{1,N} = 2(A^N)ᵀPB), not the appendix's ½H, ½F."""
    N = 2 * mdl.n + 2
    d = mdl.dense(N)
    m = mdl.m
    assert np.allclose(d.H[-m:, -m:], 2 * (mdl.R + mdl.B.T @ mdl.P @ mdl.B))
    assert np.allclose(d.F[:, -m:], 2 * np.linalg.matrix_power(mdl.A, N).T @ mdl.P @ mdl.B)
    t2 = theorem2_full(d.H, d.F, d.G, d.W, d.O, N, m, mdl.p, row_blocks=d.row_blocks)
    assert relative_error(mdl.R, t2.estimates["R"]) < TOL
    assert relative_error(mdl.P @ mdl.B, t2.estimates["PB"]) < TOL
    X0 = np.random.default_rng(3).standard_normal((mdl.n + 3, mdl.n))
    t3 = theorem3_instances(d.H, d.G, X0 @ d.F, X0 @ d.O.T + d.W, N, m, mdl.p, row_blocks=d.row_blocks,
                            with_cost_set=False)
    assert relative_error(mdl.R, t3.estimates["R"]) < TOL
    for method in ("paper", "exact"):
        assert relative_error(mdl.R, theorem4_HF(d.H, d.F, N, m, method=method).estimates["R"]) < TOL
    assert relative_error(mdl.R, theorem5_instances(d.H, X0 @ d.F, N, m).estimates["R"]) < TOL
    # The true (Q, P) is in the consistency set of Theorem 2.
    cs = t2.diagnostics["cost_set"]
    assert cs["equation_residual"] < 1e-8


def test_lemma1_sharper_than_2n_plus_1():
    """With p = m = 2 a 7-step horizon already certifies n = 4 (paper: N >= 9); flagged, not refused."""
    mdl = load_model()
    N = 7
    d = mdl.dense(N)
    res = lemma1_markov(d.G, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert res.estimates["n"] == 4 and res.preconditions["N >= 2n+1"] is False
    est = (res.estimates["A_t"], res.estimates["B_t"], res.estimates["C_t"])
    assert markov_error(_truth(mdl), est, 60) < TOL


def test_theorem4_exact_at_N5_quadruple_tank():
    mdl = load_model()
    d = mdl.dense(5)
    res = theorem4_HF(d.H, d.F, 5, mdl.m, method="exact")
    # Uses A^{-3}B from F_(1,3..5) with P = 0 (F_(1,5) = 0): conditioning ~1e3 → ~1e-12 observed.
    assert relative_error(mdl.A, res.estimates["A"]) < TOL
    assert relative_error(mdl.B, res.estimates["B"]) < TOL
