"""Sparse form of the MPC problem eq:classic_mpc_cons, posed over ``(x, u)`` jointly.

Decision variable ``w = col(x_0, …, x_N, u_0, …, u_{N−1})`` (size
``(N+1)n + Nm``)::

    min_w  ½ wᵀ H_s w                       (= J(x, u) of eq:LQR_cost)
    s.t.   x_0 = x(0),  x_{k+1} − A x_k − B u_k = 0         (eq:lin_sys, equalities)
           u_min ≤ u_k ≤ u_max,  k = 0 … N−1              (eq:classic_u_cons)
           y_min ≤ C x_k ≤ y_max, k = 1 … N                (eq:classic_y_cons)

with ``H_s = 2 bdiag(Q, …, Q, P, R, …, R)``. Solved with Clarabel through
:mod:`mpc_privacy_cloud.qp` (equalities in the zero cone). It is the reference
that the dense form eq:LQ_merged must reproduce: the ``u`` part of the optimum
equals the dense ``z*``, and the optimal value equals the dense objective plus
``x0ᵀ Y x0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import MPCError
from mpc_privacy_cloud.qp import DEFAULT_EPS, ClarabelQPSolver, QPResult

__all__ = ["SparseMPC", "SparseMPCSolution", "build_sparse_mpc"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SparseMPCSolution:
    """Optimum of the sparse problem: ``x (N+1, n)``, ``u (N, m)``, the QP result ``qp``."""

    x: Array
    u: Array
    qp: QPResult

    @property
    def z(self) -> Array:
        """``col(u_0, …, u_{N−1})``, shape ``(Nm,)`` — comparable with the dense ``z*``."""
        return self.u.reshape(-1)


class SparseMPC:
    """The sparse QP of eq:classic_mpc_cons for fixed ``(A, B, C, Q, R, P, N, bounds)``.

    One :class:`~mpc_privacy_cloud.qp.ClarabelQPSolver` is built; :meth:`solve`
    changes only the equality right-hand side (the initial state).

    Raises
    ------
    MPCError
        Inconsistent shapes, ``N < 1`` or an initial state of the wrong size.
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, C: ArrayLike, Q: ArrayLike, R: ArrayLike,
                 P: ArrayLike, N: int, *, u_min: ArrayLike | None = None, u_max: ArrayLike | None = None,
                 y_min: ArrayLike | None = None, y_max: ArrayLike | None = None, eps: float = DEFAULT_EPS) -> None:
        A_, B_, C_ = (np.atleast_2d(np.asarray(M, dtype=np.float64)) for M in (A, B, C))
        Q_, R_, P_ = (np.atleast_2d(np.asarray(M, dtype=np.float64)) for M in (Q, R, P))
        if N < 1:
            raise MPCError(f"horizon N must be >= 1, got {N}")
        n, m, p = A_.shape[0], B_.shape[1], C_.shape[0]
        for name, M, shape in (("A", A_, (n, n)), ("B", B_, (n, m)), ("C", C_, (p, n)),
                               ("Q", Q_, (n, n)), ("R", R_, (m, m)), ("P", P_, (n, n))):
            if M.shape != shape:
                raise MPCError(f"{name} must have shape {shape}, got {M.shape}")
        self.N, self.n, self.m, self.p = N, n, m, p
        nx = (N + 1) * n
        Qx = sp.block_diag([sp.kron(sp.identity(N), Q_), sp.csr_matrix(P_)])
        self.H = 2.0 * sp.block_diag([Qx, sp.kron(sp.identity(N), R_)], format="csc")

        # Equalities: x_0 = x(0); −A x_k + x_{k+1} − B u_k = 0.
        Ex = sp.vstack([
            sp.hstack([sp.identity(n), sp.csr_matrix((n, N * n))]),
            sp.kron(sp.eye(N, N + 1, k=1), sp.identity(n)) - sp.kron(sp.eye(N, N + 1), A_),
        ])
        Eu = sp.vstack([sp.csr_matrix((n, N * m)), -sp.kron(sp.identity(N), B_)])
        self.A_eq = sp.hstack([Ex, Eu], format="csc")

        # Inequalities on u_k (k = 0 … N−1) and C x_k (k = 1 … N); infinite bounds dropped.
        Su = sp.hstack([sp.csr_matrix((N * m, nx)), sp.identity(N * m)])
        Sy = sp.hstack([sp.csr_matrix((N * p, n)), sp.kron(sp.identity(N), C_),
                        sp.csr_matrix((N * p, N * m))])

        def vec(v: ArrayLike | None, size: int, default: float) -> Array:
            if v is None:
                return np.full(size, default)
            out = np.asarray(v, dtype=np.float64).reshape(-1)
            return np.full(size, out[0]) if out.size == 1 else out

        hi_u, lo_u = np.tile(vec(u_max, m, np.inf), N), np.tile(vec(u_min, m, -np.inf), N)
        hi_y, lo_y = np.tile(vec(y_max, p, np.inf), N), np.tile(vec(y_min, p, -np.inf), N)
        G = sp.vstack([Su, -Su, Sy, -Sy], format="csr")
        b = np.concatenate([hi_u, -lo_u, hi_y, -lo_y])
        keep = np.isfinite(b)
        self.G = G[keep].tocsc()
        self.b = b[keep]
        # Clarabel directly: the only registered back-end with equality constraints (BackendInfo.equalities)
        self._solver = ClarabelQPSolver(self.H, self.G, A_eq=self.A_eq, eps=eps)

    def solve(self, x0: ArrayLike) -> SparseMPCSolution:
        """Solve eq:classic_mpc_cons for the initial state ``x0`` (shape ``(n,)``)."""
        x0_ = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x0_.size != self.n:
            raise MPCError(f"x0 must have {self.n} entries, got {x0_.size}")
        b_eq = np.concatenate([x0_, np.zeros(self.N * self.n)])
        res = self._solver.solve(np.zeros(self.H.shape[0]), self.b, b_eq)
        nx = (self.N + 1) * self.n
        return SparseMPCSolution(x=res.x[:nx].reshape(self.N + 1, self.n),
                                 u=res.x[nx:].reshape(self.N, self.m), qp=res)


def build_sparse_mpc(A: ArrayLike, B: ArrayLike, C: ArrayLike, Q: ArrayLike, R: ArrayLike, P: ArrayLike,
                     N: int, *, u_min: ArrayLike | None = None, u_max: ArrayLike | None = None,
                     y_min: ArrayLike | None = None, y_max: ArrayLike | None = None) -> SparseMPC:
    """Build :class:`SparseMPC` (keyword bounds ``u_min, u_max, y_min, y_max`` as in build_dense_mpc)."""
    return SparseMPC(A, B, C, Q, R, P, N, u_min=u_min, u_max=u_max, y_min=y_min, y_max=y_max)
