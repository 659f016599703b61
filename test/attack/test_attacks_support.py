"""Shared builders for the attack tests: what the cloud sees, built from a model and a key.

No tests here (pytest collects nothing); the key material stays inside the helpers and is
returned only to the test that checks the attack against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_privacy_cloud.mpc.dense import DenseMPC
from mpc_privacy_cloud.qp import ClarabelQPSolver
from mpc_privacy_plant.closed_loop import ControlStep, run_closed_loop
from mpc_privacy_plant.models import PlantModel


def random_invertible(rng: np.random.Generator, k: int, *, scale: float = 1.0, max_cond: float = 1e3) -> np.ndarray:
    """A random ``k×k`` matrix with entries uniform in ``[−scale, scale]`` and condition ≤ ``max_cond``."""
    while True:
        M = rng.uniform(-scale, scale, (k, k))
        if np.linalg.cond(M) < max_cond:
            return M


@dataclass
class AffineStream:
    """Recorded stream of the affine(+permutation) mechanism of eq:gen_trans_param."""

    f_tilde: np.ndarray  # (K, Nm)
    zeta: np.ndarray  # (K, Nm)
    active: np.ndarray  # (K,) number of active constraints at the solution
    x: np.ndarray  # (K+1, n)
    G_tilde: np.ndarray
    e_tilde: np.ndarray  # (K, c)
    ok: np.ndarray  # (K,) QP solved


class AffinePermutedController:
    """Proxy + cloud of eq:gen_trans_param in one callable for ``run_closed_loop``.

    Applies ``u = (Rζ* + r)[:m]`` — exactly the first block of the decoded optimiser, so the
    applied input is what the cloud's ζ* implies (Theorem 6's pairing).
    """

    def __init__(self, dense: DenseMPC, R: np.ndarray, r: np.ndarray, perm: np.ndarray | None) -> None:
        self.d, self.R, self.r = dense, R, r
        c = dense.G.shape[0]
        self.perm = np.arange(c) if perm is None else perm
        self.Ht = R.T @ dense.H @ R
        self.Ht = 0.5 * (self.Ht + self.Ht.T)
        self.Gt = (dense.G @ R)[self.perm]
        self.solver = ClarabelQPSolver(self.Ht, self.Gt, eps=1e-10, max_iter=400)
        self.f, self.z, self.act, self.e, self.ok = [], [], [], [], []

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        d = self.d
        f = self.R.T @ (d.F.T @ x + d.H @ self.r)
        e = (d.W + d.O @ x - d.G @ self.r)[self.perm]
        res = self.solver.solve(f, e)
        zeta = np.asarray(res.x)
        slack = e - self.Gt @ zeta
        self.f.append(f)
        self.z.append(zeta)
        self.e.append(e)
        self.ok.append(res.ok)
        self.act.append(int(np.sum(np.abs(slack) <= 1e-6 * (1.0 + np.abs(e)))))
        u = (self.R @ zeta + self.r)[: d.m]
        return ControlStep(u=u, status=res.status, solve_time=res.solve_time)


def affine_closed_loop(model: PlantModel, N: int, K: int, rng: np.random.Generator, *, permute: bool = True,
                       key_scale: float = 1e3) -> AffineStream:
    """Run ``K`` steps of the closed loop under a random key ``(R, r, P)`` (Section 6: entries in ±1e3)."""
    d = model.dense(N)
    Nm = N * model.m
    R = random_invertible(rng, Nm, scale=key_scale, max_cond=1e4)
    r = rng.uniform(-key_scale, key_scale, Nm)
    perm = rng.permutation(d.G.shape[0]) if permute else None
    ctrl = AffinePermutedController(d, R, r, perm)
    out = run_closed_loop(model, N, K, controller=ctrl)
    return AffineStream(np.array(ctrl.f), np.array(ctrl.z), np.array(ctrl.act), out.x, ctrl.Gt,
                        np.array(ctrl.e), np.array(ctrl.ok))


def plain_instances(model: PlantModel, N: int, I: int, rng: np.random.Generator) -> tuple[DenseMPC, np.ndarray]:
    """Dense matrices and ``I`` random initial states (Assumption Assum: multiple_MPC), ``X0 (I, n)``."""
    return model.dense(N), rng.standard_normal((I, model.n))


def left_inverse(rng: np.random.Generator, M: np.ndarray) -> np.ndarray:
    """A random (non-Moore–Penrose) left inverse of a full-column-rank ``M``: ``pinv(M) + W(I − M pinv(M))``."""
    Mp = np.linalg.pinv(M)
    W = rng.standard_normal((M.shape[1], M.shape[0]))
    return Mp + W @ (np.eye(M.shape[0]) - M @ Mp)


@dataclass
class SeparateKey:
    """Key and what the cloud sees for eq:iso / eq:T_high (lifted when n̄ > n)."""

    T: np.ndarray
    Tl: np.ndarray
    Fk: np.ndarray
    Gk: np.ndarray
    Gl: np.ndarray
    A_tilde: np.ndarray
    B_tilde: np.ndarray
    M_tilde: np.ndarray


def separate_key(rng: np.random.Generator, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray,
                 *, n_bar: int | None = None, m_bar: int | None = None) -> SeparateKey:
    """Random ``(T, F, G)`` (square when ``n_bar``/``m_bar`` are None) and Ã, B̃, M̃ of eq:lin_transformed /
    eq:sys_T_high with M̃ = 𝐋ᵀbdiag(Q, R)𝐋 (eq:L_form_tr, eq:M_tilde_high)."""
    n, m = B.shape
    nb = n if n_bar is None else n_bar
    mb = m if m_bar is None else m_bar
    if nb == n:
        T = random_invertible(rng, n, max_cond=50)
        Tl = np.linalg.inv(T)
    else:
        T = rng.standard_normal((nb, n))
        Tl = left_inverse(rng, T)
    if mb == m:
        Gk = random_invertible(rng, m, max_cond=50)
        Gl = np.linalg.inv(Gk)
    else:
        Gk = rng.standard_normal((mb, m))
        Gl = left_inverse(rng, Gk)
    Fk = rng.standard_normal((mb, n))
    A_t = T @ (A - B @ Gl @ Fk) @ Tl
    B_t = T @ B @ Gl
    L = np.block([[Tl, np.zeros((n, mb))], [-Gl @ Fk @ Tl, Gl]])
    M = np.block([[Q, np.zeros((n, m))], [np.zeros((m, n)), R]])
    return SeparateKey(T, Tl, Fk, Gk, Gl, A_t, B_t, L.T @ M @ L)
