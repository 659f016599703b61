"""One test per remaining refusal: each attack names the precondition that failed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpc_privacy_attack.attacks import (
    AttackRefused,
    corollary2_lifted,
    ho_kalman,
    polynomial_input_remark,
    proposition1_key,
    structured_noise_remark,
    theorem2_full,
    theorem3_instances,
    theorem4_HF,
    theorem5_instances,
)
from mpc_privacy_cloud.mpc.dense import build_dense_mpc
from mpc_privacy_plant.models import load_model


def _refused(fn, *args, **kw) -> AttackRefused:
    with pytest.raises(AttackRefused) as err:
        fn(*args, **kw)
    text = str(err.value)
    assert err.value.condition in text and "[[" not in text  # names the condition, no matrices
    return err.value


def test_ho_kalman_zero_markov():
    assert _refused(ho_kalman, np.zeros((9, 2, 2))).condition == "nonzero Markov parameters"


def test_ho_kalman_order_above_rank():
    mdl = load_model()
    h = np.einsum("pi,kij,jm->kpm", mdl.C, np.stack([np.linalg.matrix_power(mdl.A, k) for k in range(13)]), mdl.B)
    assert _refused(ho_kalman, h, n=6).condition == "rank(Hankel) >= n"


def test_theorem2_singular_A():
    mdl = load_model()
    A = mdl.A.copy()
    A[:, 0] = 0.0  # singular (violates Assumption Assum: A_inv)
    N = 10
    d = build_dense_mpc(A, mdl.B, mdl.C, mdl.Q, mdl.R, mdl.P, N, u_min=mdl.u_min, u_max=mdl.u_max,
                        y_min=mdl.y_min, y_max=mdl.y_max)
    err = _refused(theorem2_full, d.H, d.F, d.G, d.W, d.O, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.condition == "N > n" and "singular" in err.reason


def test_theorem2_and_3_need_output_constraints():
    mdl = dataclasses.replace(load_model(), y_min=np.full(2, -np.inf), y_max=np.full(2, np.inf))
    N = 10
    d = mdl.dense(N)
    err = _refused(theorem2_full, d.H, d.F, d.G, d.W, d.O, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.condition == "y_max constraints present"
    X0 = np.random.default_rng(0).standard_normal((8, mdl.n))
    err = _refused(theorem3_instances, d.H, d.G, X0 @ d.F, X0 @ d.O.T + d.W, N, mdl.m, mdl.p,
                   row_blocks=d.row_blocks)
    assert err.condition == "y_max constraints present"  # Lemma 1 reads 𝓖 first


def test_theorem4_unobservable_pair():
    # A diagonal, B exciting one state only: ȲB ∝ e₁, so (A, BᵀȲ) is not observable.
    n, m, N = 4, 1, 20
    A = np.diag([0.9, 0.8, 0.7, 0.6])
    B = np.eye(n)[:, :1]
    d = build_dense_mpc(A, B, np.ones((1, n)), np.eye(n), np.eye(m), np.zeros((n, n)), N)
    assert _refused(theorem4_HF, d.H, d.F, N, m, method="paper").condition == "(A, B^T Ybar) observable"
    assert "N long enough" in _refused(theorem4_HF, d.H, d.F, N, m, method="exact").condition


def test_theorem5_rank_deficient_states():
    mdl = load_model()
    N = 12
    d = mdl.dense(N)
    rng = np.random.default_rng(1)
    X0 = rng.standard_normal((10, 3)) @ rng.standard_normal((3, mdl.n))  # rank 3 < n, I = 10 > 3
    assert _refused(theorem5_instances, d.H, X0 @ d.F, N, mdl.m).condition == "rank X0 = n"


def test_proposition1_without_input_bounds():
    mdl = dataclasses.replace(load_model(), u_min=np.full(2, -np.inf), u_max=np.full(2, np.inf))
    N = 5
    d = mdl.dense(N)
    err = _refused(proposition1_key, d.G, d.W, N, mdl.m, mdl.p, row_blocks=d.row_blocks)
    assert err.condition == "input bounds present"


def test_lifted_zero_R_block():
    err = _refused(corollary2_lifted, np.eye(5), np.ones((5, 3)), np.zeros((8, 8)))
    assert err.condition == "M22 nonzero (R > 0)"


def test_polynomial_singular_R():
    def dyn(x, u):
        return 0.5 * x + u

    def cost(x, u):
        return float(x @ x + (u[0] - u[1]) ** 2)  # R̂ singular

    assert _refused(polynomial_input_remark, dyn, cost, 2, 2, degree=2).condition == "M22 nonsingular (R > 0)"


def test_structured_noise_zero_B():
    assert _refused(structured_noise_remark, np.zeros((4, 3)), np.ones((5, 3))).condition == "B_h nonzero"
