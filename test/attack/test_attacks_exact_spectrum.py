"""Tests of the exact spectrum attack on (R, r, P) (eq:gen_trans_param, Lemma 1, Theorem 3).

Data are generated here: G̃ = P G R, ẽ_i = P(W + O x_i − G r) with R, r uniform in
[−1e3, 1e3], P a uniform random permutation and random states x_i (Assum: multiple_MPC).
Identification is checked on invariants only: the spectrum (up to the global sign the data
cannot fix), singular values of each Markov parameter, and the key up to a relabelling.

Tolerances: the attack's Markov parameters carry the rounding of one solve with R̂,
≈ κ(R)·eps ≈ 1e-13 relative (κ(R) ≲ 1e4 for these uniform keys); Ho–Kalman amplifies it by
about s₁/s_n of the Hankel matrix times the eigenvalue condition (random_stable_model keeps
cond(V) ≤ 4). Random systems are drawn with s_n/s₁ ≥ 1e-5, so the expected error is below
~1e-8 · 1e-1; 1e-8 is the bound the issue requires (measured worst ≈ 6e-10 over 877 cases).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mpc_privacy_attack.attacks import AttackRefused
from mpc_privacy_attack.attacks.exact_spectrum import (
    ExactSpectrumError,
    exact_spectrum_attack,
    signed_permutations,
)
from mpc_privacy_attack.attacks.ho_kalman import block_hankel
from mpc_privacy_attack.studies.rekey import rekey_study
from mpc_privacy_cloud.mpc.dense import build_dense_mpc, markov_blocks
from mpc_privacy_plant.mechanisms import make_mechanism
from mpc_privacy_plant.models import load_model, quadruple_tank_continuous, random_stable_model

SPEC_TOL = 1e-8  # the bound; see the module docstring for the conditioning argument
MIN_HANKEL_RATIO = 1e-5  # s_n/s_1 of the exact Hankel matrix for which SPEC_TOL is attainable


def transformed(A, B, C, N, rng, *, u_max=None, y_max=None, instances=3, key=True, states=None):
    """Cloud data (G̃, [ẽ_i]) of eq:gen_trans_param plus the secrets (R, r, P) for checks."""
    n, m = B.shape
    p = C.shape[0]
    u_max = np.ones(m) if u_max is None else np.asarray(u_max, float)
    y_max = 5.0 * np.ones(p) if y_max is None else np.asarray(y_max, float)
    d = build_dense_mpc(A, B, C, np.eye(n), np.eye(m), np.zeros((n, n)), N,
                        u_min=-u_max, u_max=u_max, y_min=-y_max, y_max=y_max)
    Nm = N * m
    R = rng.uniform(-1e3, 1e3, (Nm, Nm)) if key else np.eye(Nm)
    r = rng.uniform(-1e3, 1e3, Nm) if key else np.zeros(Nm)
    P = np.eye(d.G.shape[0])[rng.permutation(d.G.shape[0])]
    X = rng.standard_normal((instances, n)) if states is None else np.asarray(states, float)
    e_list = [P @ (d.W + d.O @ x - d.G @ r) for x in X]
    return P @ d.G @ R, e_list, (R, r, P)


def spectrum_error(true, est) -> float:
    """max_i |λ̂ − λ| / |λ| after optimal matching, minimised over the global sign."""
    true = np.asarray(true, complex)

    def err(e):
        cost = np.abs(true[:, None] - e[None, :]) / np.abs(true)[:, None]
        r, c = linear_sum_assignment(cost)
        return cost[r, c].max()

    est = np.asarray(est, complex)
    return float(min(err(est), err(-est)))


def hankel_ratio(A, B, C, N, n) -> float:
    """s_n / s_1 of the Hankel matrix Ho–Kalman builds from h(1 … N) (exact data)."""
    h = markov_blocks(A, B, C, N)
    s = np.linalg.svd(block_hankel(h, N - N // 2, N // 2), compute_uv=False)
    return float(s[n - 1] / s[0]) if s.size >= n else 0.0


@pytest.fixture(scope="module")
def tank():
    return load_model()


@pytest.mark.parametrize("N", [9, 20, 50])
def test_quadruple_tank_spectrum_from_three_instances(tank, N):
    rng = np.random.default_rng(100 + N)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, N, rng, u_max=tank.u_max, y_max=tank.y_max)
    res = exact_spectrum_attack(Gt, es, N=N, n=4)
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    assert all(res.preconditions.values())
    assert res.preconditions["N >= 2n+1"]


def test_quadruple_tank_below_lemma1_horizon(tank):
    # N = 5 < 2n+1 = 9: the 3x2-block Hankel (6x4) of the 2x2 system still has rank n = 4, so the
    # known order is confirmed by the Hankel rank and shift equation instead of Lemma 1.
    rng = np.random.default_rng(5)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 5, rng, u_max=tank.u_max, y_max=tank.y_max)
    res = exact_spectrum_attack(Gt, es, N=5, n=4)
    assert res.preconditions["hankel_rank == n"]
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    # Without the order, N = 5 cannot show it (the Hankel matrix is full rank): refuse.
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack(Gt, es, N=5)
    assert exc.value.condition == "N >= 2n+1"


def test_quadruple_tank_order_unknown(tank):
    # From N = 6 the 3x3-block Hankel (6x6) shows the order 4 by its singular-value gap.
    rng = np.random.default_rng(6)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 6, rng, u_max=tank.u_max, y_max=tank.y_max)
    res = exact_spectrum_attack(Gt, es, N=6)
    assert res.diagnostics["order"] == 4
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL


@pytest.mark.parametrize(("m", "p"), [(1, 1), (1, 2), (1, 3), (2, 1), (2, 2), (2, 3), (3, 1), (3, 2), (3, 3)])
def test_random_mimo_spectrum(m, p):
    rng = np.random.default_rng(1000 + 10 * m + p)
    tested = 0
    for n in (int(rng.integers(1, 4)), int(rng.integers(4, 7))):
        model = random_stable_model(n, m, p, rng=rng)
        lam = np.linalg.eigvals(model.A)
        for N in sorted({2 * n + 1, 2 * n + 2, 2 * n + 3, 20, 33, 50}):
            if hankel_ratio(model.A, model.B, model.C, N, n) < MIN_HANKEL_RATIO:
                continue  # identification itself is ill-conditioned; not the attack's concern
            Gt, es, _ = transformed(model.A, model.B, model.C, N, rng)
            res = exact_spectrum_attack(Gt, es, N=N, n=n)
            err = spectrum_error(lam, res.estimates["eigenvalues"])
            assert err < SPEC_TOL, (n, m, p, N, err)
            tested += 1
    assert tested >= 8  # the conditioning filter must not empty the test


def test_markov_parameters_up_to_relabelling():
    # Singular values of every h(k) are invariant under signed input/output permutations and
    # the global sign, so they must match the truth (to rounding, relative to max ‖h‖ ≈ 1e-13).
    rng = np.random.default_rng(7)
    model = random_stable_model(4, 2, 3, rng=rng)
    N = 12
    Gt, es, _ = transformed(model.A, model.B, model.C, N, rng)
    res = exact_spectrum_attack(Gt, es, N=N, n=4)
    h_true = markov_blocks(model.A, model.B, model.C, N)
    sv_true = np.linalg.svd(h_true, compute_uv=False)
    sv_est = np.linalg.svd(res.estimates["markov"], compute_uv=False)
    assert np.abs(sv_est - sv_true).max() < 1e-9 * sv_true.max()


def _block_signed_permutation(Q: np.ndarray, N: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Check Q = diag(s) ⊗ S_u; return (s, S_u)."""
    blocks = Q.reshape(N, m, N, m).transpose(0, 2, 1, 3)
    off = blocks.copy()
    off[np.arange(N), np.arange(N)] = 0.0
    assert np.abs(off).max() < 1e-8
    S_u = blocks[0, 0]
    s = np.array([np.sign(np.sum(blocks[j, j] * S_u)) for j in range(N)])
    for j in range(N):
        assert np.abs(blocks[j, j] - s[j] * S_u).max() < 1e-8
    assert np.allclose(np.abs(S_u).sum(axis=0), 1.0) and np.allclose(np.abs(S_u).sum(axis=1), 1.0)
    return s, S_u


def test_key_recovered_up_to_input_relabelling(tank):
    # R_true · key_R⁻¹ must be diag(s) ⊗ S_u with S_u a signed permutation and s constant or
    # alternating ((−1)^j: the global sign). Entries are O(1); rounding ≈ κ(R)·eps ≈ 1e-13.
    rng = np.random.default_rng(8)
    N = 10
    u_max = np.array([1.0, 3.0])
    Gt, es, (R, _, _) = transformed(tank.A, tank.B, tank.C, N, rng, u_max=u_max, y_max=[2.0, 7.0])
    H = tank.dense(N).H
    res = exact_spectrum_attack(Gt, es, N=N, n=4, H_tilde=R.T @ H @ R)
    # The plain Hessian up to a signed-permutation congruence: same eigenvalues. Removing the
    # key costs about κ(R)²·eps ≈ 1e-11 relative to ‖H‖.
    eig_H = np.linalg.eigvalsh(0.5 * (res.estimates["H"] + res.estimates["H"].T))
    assert np.abs(eig_H - np.linalg.eigvalsh(H)).max() < 1e-8 * np.linalg.norm(H, 2)
    Q = R @ np.linalg.inv(res.estimates["key_R"])
    s, S_u = _block_signed_permutation(Q, N, 2)
    alternating = s * (-1.0) ** np.arange(N)
    assert np.all(s == s[0]) or np.all(alternating == alternating[0])
    # Bound widths per recovered input label: label l is true input b with S_u[b, l] ≠ 0.
    assert np.allclose(res.estimates["u_range"], np.abs(S_u).T @ (2 * u_max), rtol=1e-9)
    assert np.allclose(np.sort(res.estimates["y_range"]), [4.0, 14.0], rtol=1e-9)


def test_permutation_alone_hides_nothing(tank):
    # R = I, r = 0: the cloud recovers G itself up to the input relabelling, hence the Markov
    # parameters, the spectrum and the bound widths.
    rng = np.random.default_rng(9)
    N = 20
    Gt, es, (_, _, P) = transformed(tank.A, tank.B, tank.C, N, rng, key=False,
                                    u_max=tank.u_max, y_max=tank.y_max)
    res = exact_spectrum_attack(Gt, es, N=N, n=4)
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    key = res.estimates["key_R"]
    _block_signed_permutation(key, N, 2)  # the "key" is itself a relabelling: nothing hidden
    d = tank.dense(N)
    G_rec = res.estimates["G"]
    # Rows of G_rec are the rows of P G with columns relabelled: compare row norms as multisets.
    assert np.allclose(np.sort(np.linalg.norm(G_rec, axis=1)), np.sort(np.linalg.norm(P @ d.G, axis=1)))
    assert np.allclose(np.sort(res.estimates["u_range"]), np.sort(tank.u_max - tank.u_min))


def test_global_sign_is_not_identifiable(tank):
    # (−A, B, C) with key (D_c R, D_c r), states −x_i and the same P gives the same data as
    # (A, B, C) up to the order of rows (symmetric bounds), D_c = diag((−1)^j) ⊗ I_m: the
    # Markov parameters (−1)^{k−1} h(k) are consistent with every observation.
    N, m = 8, tank.m
    rng = np.random.default_rng(10)
    d1 = tank.dense(N)
    d2 = build_dense_mpc(-tank.A, tank.B, tank.C, tank.Q, tank.R, tank.P, N, u_min=tank.u_min,
                         u_max=tank.u_max, y_min=tank.y_min, y_max=tank.y_max)
    R = rng.uniform(-1e3, 1e3, (N * m, N * m))
    r = rng.uniform(-1e3, 1e3, N * m)
    Dc = np.kron(np.diag((-1.0) ** np.arange(N)), np.eye(m))
    X = rng.standard_normal((3, tank.n))
    rows1 = np.column_stack([d1.G @ R] + [d1.W + d1.O @ x - d1.G @ r for x in X])
    rows2 = np.column_stack([d2.G @ (Dc @ R)] + [d2.W + d2.O @ (-x) - d2.G @ (Dc @ r) for x in X])
    s1 = rows1[np.lexsort(np.round(rows1, 6).T[::-1])]
    s2 = rows2[np.lexsort(np.round(rows2, 6).T[::-1])]
    assert np.allclose(s1, s2, rtol=1e-9, atol=1e-9 * np.abs(rows1).max())
    # The attack reports both signs; a reference spectrum (e.g. Theorem 6) resolves it.
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 12, rng, u_max=tank.u_max, y_max=tank.y_max)
    lam = np.linalg.eigvals(tank.A)
    res = exact_spectrum_attack(Gt, es, N=12, n=4, sign_reference=lam)
    assert res.diagnostics["global_sign_resolved"]
    assert np.abs(np.sort(res.estimates["eigenvalues"].real) - np.sort(lam.real)).max() < 1e-8
    assert np.allclose(res.estimates["eigenvalues_flipped"], -res.estimates["eigenvalues"])


def test_structural_zeros_in_cb():
    # Euler-discretised quadruple tank: h(1) = CB is diagonal (structural zeros), h(2) is full.
    Ac, Bc, Cc = quadruple_tank_continuous()
    A, B = np.eye(4) + 2.0 * Ac, 2.0 * Bc
    assert np.count_nonzero(Cc @ B) == 2
    rng = np.random.default_rng(11)
    for N in (9, 30):
        Gt, es, _ = transformed(A, B, Cc, N, rng)
        res = exact_spectrum_attack(Gt, es, N=N, n=4)
        assert spectrum_error(np.linalg.eigvals(A), res.estimates["eigenvalues"]) < SPEC_TOL


@pytest.mark.parametrize("N", [5, 20, 50])
def test_quadruple_tank_spectrum_from_one_instance(tank, N):
    # Per-instance keys do not help: ẽ_a + ẽ_b of a ± pair is the box width (u: 2, y: 4 for the
    # tank), so one instance splits inputs from outputs. With m = p the count N·m fits both width
    # classes; the swapped split reads 𝓖⁻¹ and is realised only at order n + m (or not exactly).
    rng = np.random.default_rng(200 + N)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, N, rng, u_max=tank.u_max, y_max=tank.y_max, instances=1)
    res = exact_spectrum_attack(Gt, es, N=N, n=4)
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    assert res.diagnostics["instances"] == 1
    assert res.diagnostics["separated_by"].startswith("bound_width+structure")
    # width classes of two channels each (u: 2, 2; y: 4, 4) may mix inputs and outputs: the structure
    # gives every candidate split; the true one is the only one of least order
    orders = res.diagnostics["fitting_split_orders"]
    assert res.diagnostics["width_splits"] == 2 and orders[0] == 4 and orders.count(4) == 1
    assert np.allclose(np.sort(res.estimates["u_range"]), 2.0) and np.allclose(res.estimates["y_range"], 4.0)


def test_quadruple_tank_one_instance_order_unknown(tank):
    # Without n both splits realise exactly; the true one has the least order (n = 4 < n + m = 6).
    rng = np.random.default_rng(21)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 20, rng, u_max=tank.u_max, y_max=tank.y_max, instances=1)
    res = exact_spectrum_attack(Gt, es, N=20)
    orders = res.diagnostics["fitting_split_orders"]
    assert orders[0] == 4 and orders.count(4) == 1 and 6 in orders
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL


@pytest.mark.parametrize(("m", "p"), [(1, 1), (1, 2), (2, 1), (2, 2), (2, 3), (3, 2)])
def test_random_mimo_spectrum_from_one_instance(m, p):
    # Channel widths all distinct (inputs in [1, 3], outputs in [4, 10]): each width class holds
    # exactly N pairs; the splits with m input channels are checked by structure.
    rng = np.random.default_rng(3000 + 10 * m + p)
    tested = 0
    for n in (int(rng.integers(1, 4)), int(rng.integers(4, 7))):
        model = random_stable_model(n, m, p, rng=rng)
        lam = np.linalg.eigvals(model.A)
        for N in sorted({2 * n + 1, 20, 40}):
            if hankel_ratio(model.A, model.B, model.C, N, n) < MIN_HANKEL_RATIO:
                continue  # identification itself is ill-conditioned; not the attack's concern
            u_max = 0.5 + rng.permutation(m) + rng.uniform(0.0, 0.5, m)
            y_max = 2.0 + rng.permutation(p) + rng.uniform(0.0, 0.5, p)
            Gt, es, _ = transformed(model.A, model.B, model.C, N, rng, u_max=u_max, y_max=y_max, instances=1)
            res = exact_spectrum_attack(Gt, es, N=N, n=n)
            err = spectrum_error(lam, res.estimates["eigenvalues"])
            assert err < SPEC_TOL, (n, m, p, N, err)
            assert res.diagnostics["separated_by"].startswith("bound_width")
            assert np.allclose(np.sort(res.estimates["y_range"]), np.sort(2 * y_max), rtol=1e-9)
            tested += 1
    assert tested >= 2  # the conditioning filter must not empty the test


def test_one_instance_with_repeated_widths():
    # Two inputs of width 2, one of width 6, outputs of width 10: classes of 2N, N and 2N pairs;
    # the unions with m = 3 input channels are {2, 6} and {6, 10}; the structure picks the first.
    rng = np.random.default_rng(22)
    model = random_stable_model(3, 3, 2, rng=rng)
    Gt, es, _ = transformed(model.A, model.B, model.C, 12, rng, u_max=[1.0, 3.0, 1.0], y_max=[5.0, 5.0],
                            instances=1)
    res = exact_spectrum_attack(Gt, es, N=12, n=3)
    assert res.diagnostics["width_classes"] == 3 and res.diagnostics["width_splits"] == 2
    assert res.diagnostics["separated_by"].startswith("bound_width+structure")
    assert spectrum_error(np.linalg.eigvals(model.A), res.estimates["eigenvalues"]) < SPEC_TOL
    assert np.allclose(np.sort(res.estimates["u_range"]), [2.0, 2.0, 6.0])
    # m = 1, p = 2 with equal output widths: classes of N (input) and 2N pairs. The count fits one
    # union of classes, but the 2N class might hold the input and one output (issue 16): the
    # structure decides.
    model = random_stable_model(3, 1, 2, rng=rng)
    Gt, es, _ = transformed(model.A, model.B, model.C, 12, rng, instances=1)
    res = exact_spectrum_attack(Gt, es, N=12, n=3)
    assert res.diagnostics["separated_by"] == "bound_width+structure:span_flag"
    assert res.diagnostics["width_splits"] == 1
    assert spectrum_error(np.linalg.eigvals(model.A), res.estimates["eigenvalues"]) < SPEC_TOL


@pytest.mark.parametrize(("u_max", "y_max"), [([1.0, 1.0], [1.0, 1.0]), ([1.0, 1.0], [1.0, 3.0]),
                                              ([1.0, 2.0], [2.0, 1.0])])
def test_refuses_single_instance_when_widths_coincide(tank, u_max, y_max):
    # An input width equals an output width: no union of width classes is the true split, and a
    # single instance has no bound variation either. The structure of G̃ (span groups and
    # block-Toeplitz alignment per time step) still splits the rows (issue 16): the answer is
    # the true spectrum, or a named refusal, never a wrong one.
    rng = np.random.default_rng(12)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 10, rng, u_max=u_max, y_max=y_max, instances=1)
    try:
        res = exact_spectrum_attack(Gt, es, N=10, n=4)
    except AttackRefused as exc:
        assert exc.condition in ("rows_separable", "span_flag", "alignment_unique")
    else:
        assert res.diagnostics["separated_by"] == "bound_width+structure:span_flag"
        assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    # Two instances with different states fall back to the bound variation.
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 10, rng, u_max=u_max, y_max=y_max, instances=2)
    res = exact_spectrum_attack(Gt, es, N=10, n=4)
    assert res.diagnostics["separated_by"] == "instances:bound_variation"
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL


def test_identical_instances(tank):
    # Identical states add nothing to one instance: refused when the widths coincide, broken
    # by the widths when they differ.
    rng = np.random.default_rng(13)
    x = rng.standard_normal(4)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 10, rng, states=[x, x, x], y_max=np.ones(2))
    # identical instances carry no bound variation: like one instance, the structure decides
    try:
        res = exact_spectrum_attack(Gt, es, N=10, n=4)
    except AttackRefused as exc:
        assert exc.condition in ("rows_separable", "span_flag", "alignment_unique")
    else:
        assert res.diagnostics["separated_by"] == "bound_width+structure:span_flag"
        assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 10, rng, states=[x, x, x])
    res = exact_spectrum_attack(Gt, es, N=10, n=4)
    assert res.diagnostics["separated_by"].startswith("bound_width+structure")
    assert spectrum_error(np.linalg.eigvals(tank.A), res.estimates["eigenvalues"]) < SPEC_TOL


def test_refuses_changing_key(tank):
    rng = np.random.default_rng(14)
    G1, e1, _ = transformed(tank.A, tank.B, tank.C, 10, rng, instances=2)
    G2, e2, _ = transformed(tank.A, tank.B, tank.C, 10, rng, instances=1)
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack([G1, G1, G2], [*e1, *e2], N=10, n=4)
    assert exc.value.condition == "fixed_key"


def test_fast_decay_separation_by_bound_width():
    # Eigenvalues ≤ 0.4: at N = 50 late output rows have 𝓞-rows below the rounding of ẽ and
    # look constant; distinct bound widths (u: 2, y: 10) still separate them ...
    rng = np.random.default_rng(15)
    model = random_stable_model(2, 2, 2, rng=rng, radius=(0.3, 0.4))
    Gt, es, _ = transformed(model.A, model.B, model.C, 50, rng)
    res = exact_spectrum_attack(Gt, es, N=50, n=2)
    # m = p: both width classes have N·m pairs; the varying output pairs rule out the swapped split.
    assert res.diagnostics["separated_by"] == "bound_width+bound_variation"
    assert spectrum_error(np.linalg.eigvals(model.A), res.estimates["eigenvalues"]) < SPEC_TOL
    # ... equal widths cannot, and the attack says so.
    Gt, es, _ = transformed(model.A, model.B, model.C, 50, rng, y_max=np.ones(2))
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack(Gt, es, N=50, n=2)
    assert exc.value.condition == "rows_separable"


def test_relative_degree_two_from_rounded_zero_rows():
    # CB = 0 up to rounding (C projected off B: CB ≈ 1e-17): the rows of output time 1 carry
    # no decision variable; they are dropped and the spectrum comes from h(2 … N) (issue 12;
    # more cases in test_attacks_relative_degree.py).
    rng = np.random.default_rng(16)
    model = random_stable_model(3, 1, 1, rng=rng)
    B = model.B
    C = model.C - (model.C @ B) @ B.T / float(np.sum(B * B))
    Gt, es, _ = transformed(model.A, B, C, 10, rng)
    res = exact_spectrum_attack(Gt, es, N=10, n=3)
    assert res.diagnostics["dropped_zero_rows"] == 2 and res.diagnostics["relative_degree"] == [2]
    assert spectrum_error(np.linalg.eigvals(model.A), res.estimates["eigenvalues"]) < SPEC_TOL


def test_refuses_decoupled_channels():
    # Two independent channels: each channel's sign (−1)^{k−1} is free, so the spectrum is
    # only known up to a sign per channel ({0.9, 0.5} vs {0.9, −0.5}): refuse.
    rng = np.random.default_rng(17)
    Gt, es, _ = transformed(np.diag([0.9, 0.5]), np.eye(2), np.eye(2), 12, rng)
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack(Gt, es, N=12, n=2)
    assert exc.value.condition == "alignment_unique"


def test_refuses_siso_below_lemma1():
    # SISO, n = 4, N = 7: the 4x3 Hankel has rank ≤ 3 < n.
    rng = np.random.default_rng(18)
    model = random_stable_model(4, 1, 1, rng=rng)
    Gt, es, _ = transformed(model.A, model.B, model.C, 7, rng)
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack(Gt, es, N=7, n=4)
    assert exc.value.condition == "N >= 2n+1"


def test_dimensions_from_box_structure_and_bad_input(tank):
    rng = np.random.default_rng(19)
    Gt, es, _ = transformed(tank.A, tank.B, tank.C, 10, rng)
    res = exact_spectrum_attack(Gt, es, N=10, n=4)
    assert (res.diagnostics["m"], res.diagnostics["p"]) == (2, 2)
    with pytest.raises(ExactSpectrumError, match="m = 3"):
        exact_spectrum_attack(Gt, es, N=10, m=3)
    with pytest.raises(ExactSpectrumError, match="multiple of N"):
        exact_spectrum_attack(Gt, es, N=7)
    with pytest.raises(ExactSpectrumError, match="entries"):
        exact_spectrum_attack(Gt, [e[:-1] for e in es], N=10)
    bad = [e.copy() for e in es]
    bad[0][0] = np.nan
    with pytest.raises(ExactSpectrumError, match="non-finite"):
        exact_spectrum_attack(Gt, bad, N=10)


def test_no_key_material_in_text(tank):
    rng = np.random.default_rng(20)
    Gt, es, (R, _, _) = transformed(tank.A, tank.B, tank.C, 10, rng)
    res = exact_spectrum_attack(Gt, es, N=10, n=4)
    text = repr(res) + str(res)
    for value in (R[0, 0], res.estimates["key_R"][0, 0]):
        assert f"{value:.4f}"[:7] not in text
    Gt, es, (R, _, _) = transformed(tank.A, tank.B, tank.C, 10, rng, y_max=np.ones(2), instances=1)
    with pytest.raises(AttackRefused) as exc:
        exact_spectrum_attack(Gt, es, N=10, n=3)  # the data show order 4: order_consistent
    assert f"{R[0, 0]:.4f}"[:7] not in str(exc.value)


def test_signed_permutations_group():
    S = signed_permutations(3)
    assert S.shape == (48, 3, 3)
    assert np.allclose(np.einsum("sij,skj->sik", S, S), np.eye(3))  # orthogonal
    assert len({s.tobytes() for s in S}) == 48  # all distinct


def test_rekey_study_with_the_proxy_mechanism(tank):
    # The proxy's own affine_permuted mechanism ("paper" keys): a fresh key per instance leaves
    # one instance per epoch, and the tank's bound widths (u: 2, y: 4) break every one of them.
    rows = rekey_study(tank, 8, periods=(1, 2), steps=6, seed=3)
    by_period = {row["period"]: row for row in rows}
    assert by_period[1]["broken"] == 6 and by_period[1]["refusals"] == {}
    assert by_period[1]["max_eig_rel_error"] < SPEC_TOL
    assert by_period[2]["epochs"] == 3 and by_period[2]["broken"] == 3
    assert by_period[2]["max_eig_rel_error"] < SPEC_TOL


def _single_split_tank():
    """Issue 16's example: the quadruple tank with one output y = 0.5 (x1 + x2), u1 in [-1, 1],
    u2 in [-2, 2], y in [0, 2]: u1 and y share the width 2, so the only union of width classes
    with m = 2 channels is {u1, y}, a wrong split (it reads the inverse system u2 <- (u1, y))."""
    tank = load_model()
    return dataclasses.replace(tank, C=0.5 * np.array([[1.0, 1.0, 0.0, 0.0]]), u_min=np.array([-1.0, -2.0]),
                               u_max=np.array([1.0, 2.0]), y_min=np.array([0.0]), y_max=np.array([2.0]))


@pytest.mark.parametrize("N", [10, 20])
def test_single_width_split_is_verified_not_trusted(N):
    # One instance: the single count-consistent split is wrong; its realisation reproduces G̃
    # only to 3e-9 (N = 10) / 2e-8 (N = 20) relative, above the rounding bound (≲ 1e-9), so the
    # attack refuses instead of answering {0, 0, 0.841, 0.974} labelled exact (issue 16).
    model = _single_split_tank()
    lam = np.linalg.eigvals(model.A)
    # One output of four clustered poles: s_4/s_1 of the Hankel matrix is ~1e-8, so the
    # Markov rounding κ(R)·eps ≲ 1e-12 may be amplified up to 1e-12/(s_4/s_1) (measured 5e-8).
    tol = 1e-12 / hankel_ratio(model.A, model.B, model.C, N, 4)
    for seed in range(4):
        mech = make_mechanism("affine_permuted", model, N, seed=seed)
        rng = np.random.default_rng(seed)
        X = [model.x0, *rng.uniform(-3.0, 3.0, (2, model.n))]
        es = [mech.instance(k, x).e for k, x in enumerate(X)]
        # One instance: the single count-consistent width split is wrong (its data show more than
        # n = 4 modes, or a weak one at the rounding level); the structure finds the true split.
        try:
            one = exact_spectrum_attack(mech.structure().G, es[:1], N=N, n=4)
        except AttackRefused as exc:
            assert exc.condition in ("data_reproduced", "order_consistent", "order_identifiable", "rows_separable")
        else:
            assert spectrum_error(lam, one.estimates["eigenvalues"]) < tol
        # More instances separate the rows by bound variation: the true split, verified.
        res = exact_spectrum_attack(mech.structure().G, es, N=N, n=4)
        assert res.diagnostics["separated_by"] == "instances:bound_variation"
        assert res.diagnostics["verification_residual"] <= res.diagnostics["verification_bound"]
        assert spectrum_error(lam, res.estimates["eigenvalues"]) < tol
        # Order unknown: the Hankel gap of this ill-conditioned plant (s_4/s_1 ≈ 1e-7) points at
        # order 3, which does not reproduce G̃: refused, never a wrong order labelled exact.
        try:
            res = exact_spectrum_attack(mech.structure().G, es, N=N)
        except AttackRefused as refusal:
            assert refusal.condition in ("data_reproduced", "N >= 2n+1", "order_identifiable")
        else:
            assert spectrum_error(lam, res.estimates["eigenvalues"]) < tol


def test_single_split_sweep_has_no_wrong_exact_answer():
    # m != p with u_1's width equal to y_1's, one instance: the shared-width class holds two
    # channels, so the only union of classes with m channels leaves u_1 or takes y_1, i.e. the
    # single count-consistent split is always wrong. It used to be answered (wrongly) without
    # the exactness test; now the structure of G̃ splits the rows instead (span groups and
    # block-Toeplitz alignment, issue 16): each trial gives the true spectrum or a named refusal.
    rng = np.random.default_rng(160)
    reasons: dict[str, int] = {}
    exact = 0
    for trial in range(12):
        m, p = (1, 2) if trial % 2 else (2, 1)
        n = int(rng.integers(2, 5))
        model = random_stable_model(n, m, p, rng=rng)
        N = 2 * n + 3
        if hankel_ratio(model.A, model.B, model.C, N, n) < MIN_HANKEL_RATIO:
            continue
        u_max = 1.0 + np.arange(m, dtype=float)
        y_max = np.concatenate([[1.0], 7.0 + np.arange(p - 1)])  # y_1 shares u_1's width 2
        Gt, es, _ = transformed(model.A, model.B, model.C, N, rng, u_max=u_max, y_max=y_max, instances=1)
        try:
            res = exact_spectrum_attack(Gt, es, N=N, n=n)
        except AttackRefused as exc:
            assert exc.condition in ("data_reproduced", "time_order", "block_lower_triangular",
                                     "block_toeplitz_alignment", "rows_separable", "N >= 2n+1",
                                     "order_consistent", "order_identifiable", "span_flag", "alignment_unique")
            reasons[exc.condition] = reasons.get(exc.condition, 0) + 1
        else:
            assert res.diagnostics["separated_by"] == "bound_width+structure:span_flag"
            assert spectrum_error(np.linalg.eigvals(model.A), res.estimates["eigenvalues"]) < SPEC_TOL
            exact += 1
    assert sum(reasons.values()) + exact >= 8  # the conditioning filter must leave trials


def test_the_global_sign_follows_a_reference_only_when_it_decides():
    """resolve_sign (eig ↦ ±eig from an approximate reference, e.g. Theorem 6's): a reference with
    an eigenvalue near 0 must not decide by itself (a relative distance would: the case that
    flipped 0.95 ± 0.25j, 0.8 to its negative with the reference {−0.0028, 0.845 ± 0.255j}), and a
    reference equally far from both signs leaves the sign open instead of labelling it resolved."""
    from mpc_privacy_attack.attacks.identification import realise, resolve_sign

    rng = np.random.default_rng(0)
    A = np.array([[0.8, 0.3], [0.0, 0.5]])
    B, C = rng.standard_normal((2, 1)), rng.standard_normal((1, 2))
    N, split = 6, 1e-8  # split: the relative shift residual Ho–Kalman may leave (exact data here)
    entry_tol = 1e-13  # rounding bound of these Markov parameters (entries ≲ 1, a few products each)
    markov = np.stack([C @ np.linalg.matrix_power(A, k) @ B for k in range(N)])
    hk = realise(markov, 2, split, entry_tol)[0]
    eig = np.sort_complex(np.linalg.eigvals(hk.A).astype(np.complex128))
    # a poor reference: one eigenvalue near 0, the other close to 0.8 -> keeps the sign
    out, _, _, resolved = resolve_sign(eig, markov, hk, split, N, [-0.003, 0.75])
    assert resolved and np.allclose(np.sort_complex(out), eig)
    # the same reference for the negated estimate -> flips it back
    neg = markov * ((-1.0) ** np.arange(N))[:, None, None]
    hk_neg = realise(neg, 2, split, entry_tol)[0]
    eig_neg = np.linalg.eigvals(hk_neg.A).astype(np.complex128)
    out, markov_out, _, resolved = resolve_sign(eig_neg, neg, hk_neg, split, N, [-0.003, 0.75])
    assert resolved and np.allclose(np.sort_complex(out), eig) and np.allclose(markov_out, markov)
    # a reference at the origin is as far from λ as from −λ: undecided
    assert not resolve_sign(eig, markov, hk, split, N, [0.0, 0.0])[3]
    assert not resolve_sign(eig, markov, hk, split, N, None)[3]
    assert not resolve_sign(eig, markov, hk, split, N, [0.5])[3]  # wrong size


def test_order_from_the_rounding_bound_refuses_a_weak_mode():
    # gap_rank with a rounding bound: values above it are signal; the next one must sit at the
    # rounding level (bound / band), else weak mode and rounding cannot be told apart (issue 16).
    from mpc_privacy_attack.attacks.result import gap_rank

    s = np.array([1.0, 1e-3, 1e-14, 1e-15])
    assert gap_rank(s, noise=1e-8, band=1e3)[0] == 2
    with pytest.raises(AttackRefused) as exc:
        gap_rank(np.array([1.0, 1e-3, 5e-9, 1e-15]), noise=1e-8, band=1e3)
    assert exc.value.condition == "order_identifiable"
    # the largest-gap rule would have answered 2 here without a word
    assert gap_rank(np.array([1.0, 1e-3, 5e-9, 1e-15]))[0] in (2, 3)


def test_a_given_order_above_the_minimal_one_reports_the_minimal_order():
    # Issue 16: with n given larger than the minimal order the true split was refused (or a wrong
    # one accepted); now the minimal order is detected, used and reported.
    from mpc_privacy_attack.studies.plant_classes import make_plant

    rng = np.random.default_rng(33)
    for _ in range(3):
        plant = make_plant("non_minimal", rng)
        N = 2 * plant.model.n + 2
        mech = make_mechanism("affine_permuted", plant.model, N, seed=int(rng.integers(2**31)))
        X = [plant.model.x0, *rng.standard_normal((2, plant.model.n))]
        es = [mech.instance(k, x).e for k, x in enumerate(X)]
        res = exact_spectrum_attack(mech.structure().G, es, N=N, n=plant.model.n)
        assert res.diagnostics["order_detected"] == plant.minimal_order == plant.model.n - 1
        assert res.diagnostics["order_given"] == plant.model.n
        assert res.preconditions["minimal_order_detected"]
        assert spectrum_error(plant.minimal_eigenvalues, res.estimates["eigenvalues"]) < SPEC_TOL
