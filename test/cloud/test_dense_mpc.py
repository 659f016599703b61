"""dense_mpc.py against the appendix "Dense MPC matrices" (app:HFY), block by block.

The reference blocks are built here with explicit loops over matrix powers, from
the appendix formulas (which give ½H and ½F)::

    Σ_k       = Σ_{i=0}^{k−1} (Aᵀ)^i Q A^i + (Aᵀ)^k P A^k          (cost to go over k steps)
    ½H_{i,i}  = R + Bᵀ Σ_{N−i} B
    ½H_{i,j}  = Bᵀ Σ_{N−i} A^{i−j} B          (i > j; ½H_{j,i} = ½H_{i,j}ᵀ)
    ½F_{1,j}  = (A^j)ᵀ Σ_{N−j} B
    Y         = Σ_N

(i, j = 1 … N), and G, W, O from eq:constraint_all_block_matrices.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.linalg import matrix_power as mpow

from mpc_privacy_cloud.mpc.dense import build_dense_mpc


def _random_system(rng: np.random.Generator, n: int, m: int, p: int):
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))        # spectral radius 0.95: powers stay O(1)
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((p, n))
    L = rng.standard_normal((n, n))
    Q = L @ L.T                                       # Q ⪰ 0 (generic, not diagonal)
    M = rng.standard_normal((m, m))
    R = M @ M.T + np.eye(m)                           # R ≻ 0
    K = rng.standard_normal((n, 2))
    P = K @ K.T                                       # P ⪰ 0 of rank 2 (exercises the P terms)
    return A, B, C, Q, R, P


def _sigma(A: np.ndarray, Q: np.ndarray, P: np.ndarray, k: int) -> np.ndarray:
    out = sum((mpow(A.T, i) @ Q @ mpow(A, i) for i in range(k)), np.zeros_like(Q))
    return out + mpow(A.T, k) @ P @ mpow(A, k)


def _appendix_blocks(A, B, Q, R, P, N):
    n, m = B.shape
    half_H = np.zeros((N * m, N * m))
    half_F = np.zeros((n, N * m))
    for i in range(1, N + 1):
        Si = _sigma(A, Q, P, N - i)
        for j in range(1, i + 1):
            blk = B.T @ Si @ mpow(A, i - j) @ B + (R if i == j else 0.0)
            half_H[(i - 1) * m:i * m, (j - 1) * m:j * m] = blk
            half_H[(j - 1) * m:j * m, (i - 1) * m:i * m] = blk.T
        half_F[:, (i - 1) * m:i * m] = mpow(A, i).T @ Si @ B
    return half_H, half_F, _sigma(A, Q, P, N)


def _constraint_blocks(A, B, C, N, u_min, u_max, y_min, y_max):
    n, m = B.shape
    p = C.shape[0]
    calG = np.zeros((N * p, N * m))
    calO = np.zeros((N * p, n))
    for i in range(1, N + 1):
        calO[(i - 1) * p:i * p] = C @ mpow(A, i)
        for j in range(1, i + 1):
            calG[(i - 1) * p:i * p, (j - 1) * m:j * m] = C @ mpow(A, i - j) @ B
    eye = np.eye(N * m)
    G = np.vstack([eye, -eye, calG, -calG])
    W = np.concatenate([np.tile(u_max, N), -np.tile(u_min, N), np.tile(y_max, N), -np.tile(y_min, N)])
    O = np.vstack([np.zeros((N * m, n)), np.zeros((N * m, n)), -calO, calO])
    return G, W, O


@pytest.mark.parametrize("N", [2, 3, 7])
@pytest.mark.parametrize(("n", "m", "p", "seed"), [(4, 2, 2, 0), (3, 1, 2, 1), (5, 3, 1, 2)])
def test_cost_matrices_match_appendix(N: int, n: int, m: int, p: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    A, B, C, Q, R, P = _random_system(rng, n, m, p)
    dense = build_dense_mpc(A, B, C, Q, R, P, N)
    half_H, half_F, Y = _appendix_blocks(A, B, Q, R, P, N)
    assert dense.H.shape == (N * m, N * m) and dense.F.shape == (n, N * m) and dense.Y.shape == (n, n)
    # Both sides are sums of ≤ N products of O(1) matrices (ρ(A) = 0.95): rounding
    # ~1e-14·‖H‖, so entry-wise agreement to 1e-10·max|H| is a strict check.
    for got, ref in ((dense.H, 2 * half_H), (dense.F, 2 * half_F), (dense.Y, Y)):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("N", [2, 3, 7])
def test_constraint_matrices_match_paper(N: int) -> None:
    rng = np.random.default_rng(10 + N)
    A, B, C, Q, R, P = _random_system(rng, 4, 2, 3)
    u_min, u_max = -rng.uniform(0.5, 1, 2), rng.uniform(0.5, 1, 2)
    y_min, y_max = -rng.uniform(1, 2, 3), rng.uniform(1, 2, 3)
    dense = build_dense_mpc(A, B, C, Q, R, P, N, u_min=u_min, u_max=u_max, y_min=y_min, y_max=y_max)
    G, W, O = _constraint_blocks(A, B, C, N, u_min, u_max, y_min, y_max)
    scale = max(1.0, np.abs(G).max())
    np.testing.assert_allclose(dense.G, G, rtol=0, atol=1e-12 * scale)   # pure products of O(1) matrices
    np.testing.assert_allclose(dense.W, W, rtol=0, atol=0)               # copied bounds: exact
    np.testing.assert_allclose(dense.O, O, rtol=0, atol=1e-12 * scale)
    assert [b[0] for b in dense.row_blocks] == ["u_max", "u_min", "y_max", "y_min"]


@pytest.mark.parametrize("N", [2, 3, 7])
def test_dense_cost_equals_simulated_lq_cost(N: int) -> None:
    """½zᵀHz + x0ᵀFz + x0ᵀYx0 equals eq:LQR_cost evaluated on the simulated trajectory."""
    rng = np.random.default_rng(20 + N)
    A, B, C, Q, R, P = _random_system(rng, 3, 2, 2)
    dense = build_dense_mpc(A, B, C, Q, R, P, N)
    x0 = rng.standard_normal(3)
    z = rng.standard_normal(N * 2)
    x, J = x0.copy(), 0.0
    for k in range(N):
        u = z[2 * k:2 * k + 2]
        J += x @ Q @ x + u @ R @ u
        x = A @ x + B @ u
    J += x @ P @ x
    assert dense.cost(z, x0) == pytest.approx(J, rel=1e-10)   # same sums, different order
    # The QP's data are exactly q = Fᵀx0 and b = W + O x0.
    np.testing.assert_allclose(dense.linear_term(x0), dense.F.T @ x0, rtol=0, atol=0)


def test_infinite_bounds_drop_rows() -> None:
    rng = np.random.default_rng(30)
    A, B, C, Q, R, P = _random_system(rng, 3, 2, 2)
    dense = build_dense_mpc(A, B, C, Q, R, P, 4, u_min=[-1, -np.inf], u_max=1.0)
    # u_max: 2·4 rows, u_min: only the first input (4 rows), no output rows.
    assert dense.G.shape == (12, 8)
    assert dict((name, stop - start) for name, start, stop in dense.row_blocks) == {
        "u_max": 8, "u_min": 4, "y_max": 0, "y_min": 0}
    assert build_dense_mpc(A, B, C, Q, R, P, 4).G.shape == (0, 8)
