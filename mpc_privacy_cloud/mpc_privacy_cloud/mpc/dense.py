"""Dense (condensed) form of the box-constrained linear MPC problem.

Implements eq:LQ_merged of the paper with the block matrices of
eq:cost_all_block_matrices and eq:constraint_all_block_matrices::

    min_z  ½ zᵀ H z + x0ᵀ F z + x0ᵀ Y x0     s.t.  G z ≤ W + O x0,

with ``z = col(u_0, …, u_{N-1}) ∈ R^{Nm}``. Conventions (kept everywhere in
the project, and tested against the appendix "Dense MPC matrices"):

* ``H = 2(𝓡 + 𝓢ᵀ𝓠𝓢)`` and ``F = 2 𝓣ᵀ𝓠𝓢`` — the *full* matrices, so the
  appendix blocks are those of ``H/2`` and ``F/2``;
* ``F`` has shape ``(n, Nm)`` (the paper's ``x0ᵀ F z``), so the QP's linear
  term is ``q = Fᵀ x0``;
* ``Y = Q + 𝓣ᵀ𝓠𝓣`` (``𝓠 = bdiag(Q, …, Q, P)``), so the objective equals the
  finite-horizon cost eq:LQR_cost exactly;
* ``G = col(I, −I, 𝓖, −𝓖)``, ``W = col(1⊗u_max, −1⊗u_min, 1⊗y_max, −1⊗y_min)``,
  ``O = col(0, 0, −𝓞, 𝓞)``.

The builder is slightly more general than the paper so that the cloud of the
separate form (which receives a transformed model whose cost has a cross
term and whose input bounds mix state and input) can use the same code:

* a stage cost ``[x; u]ᵀ [[Q, S], [Sᵀ, R]] [x; u]`` (``S = 0`` in the paper,
  Remark "General cost function" otherwise);
* input-type constraints ``lo_u ≤ Ex x_k + Eu u_k ≤ hi_u`` for
  ``k = 0 … N−1`` (``Ex = 0, Eu = I`` in the paper);
* output constraints ``lo_y ≤ Cy x_k ≤ hi_y`` for ``k = 1 … N``
  (``Cy = C`` in the paper).

Rows whose bound is infinite are dropped (the row layout is recorded in
``DenseMPC.row_blocks``), so a problem without bounds has ``G`` with zero rows.

No rclpy import: usable from a notebook.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.errors import MPCError

Array = NDArray[np.float64]

__all__ = [
    "DenseMPC",
    "build_dense_mpc",
    "markov_blocks",
    "prediction_matrices",
]


def _as2d(a: object, name: str) -> Array:
    out = np.atleast_2d(np.asarray(a, dtype=np.float64))
    if out.ndim != 2:
        raise MPCError(f"{name} must be a matrix, got an array of shape {out.shape}")
    return out


def matrix_powers(A: Array, count: int) -> Array:
    """Return ``[A⁰, A¹, …, A^{count−1}]`` stacked, shape ``(count, n, n)``."""
    n = A.shape[0]
    out = np.empty((count, n, n))
    if count == 0:
        return out
    out[0] = np.eye(n)
    for k in range(1, count):
        out[k] = out[k - 1] @ A
    return out


def markov_blocks(A: Array, B: Array, C: Array, count: int) -> Array:
    """Markov parameters ``h(k) = C A^{k−1} B`` (eq:markov), ``k = 1 … count``.

    Returns an array of shape ``(count, p, m)``.
    """
    powers = matrix_powers(A, count)
    return np.einsum("pi,kij,jm->kpm", C, powers, B)


def _block_toeplitz_lower(blocks: Array, N: int, shift: int) -> Array:
    """Block lower-triangular Toeplitz matrix with block (i, j) = blocks[i − j − shift].

    ``blocks`` has shape ``(K, r, c)``; entries with ``i − j − shift < 0`` are zero.
    Returns shape ``(N·r, N·c)``. Vectorised (no loop over the N² blocks).
    """
    _, r, c = blocks.shape
    i = np.arange(N)[:, None]
    j = np.arange(N)[None, :]
    idx = i - j - shift
    mask = idx >= 0
    full = np.where(mask[:, :, None, None], blocks[np.clip(idx, 0, None)], 0.0)
    return full.transpose(0, 2, 1, 3).reshape(N * r, N * c)


def prediction_matrices(A: Array, B: Array, N: int) -> tuple[Array, Array, Array, Array]:
    """Prediction matrices of eq:cost_all_block_matrices.

    Returns ``(𝓢, 𝓣, 𝓢₀, 𝓣₀)`` with ``col(x_1 … x_N) = 𝓣 x0 + 𝓢 z`` (the
    paper's 𝓢 of shape ``(Nn, Nm)`` and 𝓣 of shape ``(Nn, n)``) and
    ``col(x_0 … x_{N−1}) = 𝓣₀ x0 + 𝓢₀ z`` (the same shifted by one step, used
    for stage cross terms and mixed state–input constraints).
    """
    n = A.shape[0]
    powers = matrix_powers(A, N + 1)  # A^0 … A^N
    AkB = powers[:N] @ B  # A^k B, k = 0 … N−1
    S_cal = _block_toeplitz_lower(AkB, N, shift=0)
    T_cal = powers[1:].reshape(N * n, n)
    S0 = _block_toeplitz_lower(AkB, N, shift=1)
    T0 = powers[:N].reshape(N * n, n)
    return S_cal, T_cal, S0, T0


@dataclass(frozen=True)
class DenseMPC:
    """The dense MPC problem eq:LQ_merged for one model, horizon and bound set.

    Shapes: ``H (Nm, Nm)``, ``F (n, Nm)``, ``Y (n, n)``, ``G (c, Nm)``,
    ``W (c,)``, ``O (c, n)``; ``c`` is the number of finite bound rows
    (``2N(m + p)`` for the paper's problem with all bounds finite). The block
    matrices of eq:cost_all_block_matrices / eq:constraint_all_block_matrices
    are kept for tests and attacks: ``S_cal``, ``T_cal``, ``Q_cal``, ``R_cal``,
    ``G_cal`` (= 𝓖) and ``O_cal`` (= 𝓞).

    ``row_blocks`` names the row groups of ``G`` in order, as
    ``(name, start, stop)`` with names ``"u_max"``, ``"u_min"``, ``"y_max"``,
    ``"y_min"``; ``row_time`` gives, for each row, the prediction step it
    constrains (input rows: k = 0 … N−1; output rows: k = 1 … N).
    """

    N: int
    n: int
    m: int
    p: int
    H: Array
    F: Array
    Y: Array
    G: Array
    W: Array
    O: Array
    S_cal: Array
    T_cal: Array
    Q_cal: Array
    R_cal: Array
    G_cal: Array
    O_cal: Array
    row_blocks: tuple[tuple[str, int, int], ...] = field(default=())
    row_time: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def n_constraints(self) -> int:
        """Number of rows of ``G``."""
        return int(self.G.shape[0])

    def linear_term(self, x0: Array) -> Array:
        """``q = Fᵀ x0`` — the QP's linear cost for the state ``x0`` (shape ``(Nm,)``)."""
        return self.F.T @ np.asarray(x0, dtype=np.float64)

    def rhs(self, x0: Array) -> Array:
        """``W + O x0`` — the constraint right-hand side for ``x0`` (shape ``(c,)``)."""
        return self.W + self.O @ np.asarray(x0, dtype=np.float64)

    def cost(self, z: Array, x0: Array) -> float:
        """Full objective ``½ zᵀHz + x0ᵀFz + x0ᵀYx0`` (= eq:LQR_cost of the predicted trajectory)."""
        z = np.asarray(z, dtype=np.float64)
        x0 = np.asarray(x0, dtype=np.float64)
        return float(0.5 * z @ self.H @ z + x0 @ self.F @ z + x0 @ self.Y @ x0)


def _bound_vector(value: object, size: int, name: str, default: float) -> Array:
    if value is None:
        return np.full(size, default)
    vec = np.asarray(value, dtype=np.float64).reshape(-1)
    if vec.size == 1:
        vec = np.full(size, float(vec[0]))
    if vec.size != size:
        raise MPCError(f"{name} must have {size} entries, got {vec.size}")
    if np.isnan(vec).any():
        raise MPCError(f"{name} contains NaN")
    return vec


def build_dense_mpc(
    A: object,
    B: object,
    C: object,
    Q: object,
    R: object,
    P: object,
    N: int,
    *,
    u_min: object = None,
    u_max: object = None,
    y_min: object = None,
    y_max: object = None,
    S: object = None,
    Ex: object = None,
    Eu: object = None,
    Cy: object = None,
) -> DenseMPC:
    """Build the dense MPC problem eq:LQ_merged.

    Parameters
    ----------
    A, B, C:
        Discrete-time model eq:lin_sys, shapes ``(n, n)``, ``(n, m)``, ``(p, n)``.
    Q, R, P:
        Stage state weight ``(n, n)``, input weight ``(m, m)``, terminal weight
        ``(n, n)`` of eq:LQR_cost.
    N:
        Prediction horizon (≥ 1).
    u_min, u_max, y_min, y_max:
        Bounds of eq:classic_u_cons / eq:classic_y_cons (scalars broadcast;
        ``None`` or ±inf entries mean "no bound", and those rows are dropped).
        With ``Ex``/``Eu`` given, ``u_min``/``u_max`` bound ``Ex x_k + Eu u_k``
        and have that many entries; with ``Cy`` given, ``y_min``/``y_max``
        bound ``Cy x_k``.
    S:
        Optional stage cross weight ``(n, m)``: cost term ``2 x_kᵀ S u_k``.
    Ex, Eu, Cy:
        Optional constraint maps, see the module docstring.

    Raises
    ------
    MPCError
        Inconsistent shapes, ``N < 1`` or NaN bounds (a ``ValueError`` as well).
    """
    A_ = _as2d(A, "A")
    B_ = _as2d(B, "B")
    C_ = _as2d(C, "C")
    n, m, p = A_.shape[0], B_.shape[1], C_.shape[0]
    if N < 1:
        raise MPCError(f"horizon N must be >= 1, got {N}")
    Q_, R_, P_ = _as2d(Q, "Q"), _as2d(R, "R"), _as2d(P, "P")
    for name, mat, shape in (("A", A_, (n, n)), ("B", B_, (n, m)), ("C", C_, (p, n)),
                             ("Q", Q_, (n, n)), ("R", R_, (m, m)), ("P", P_, (n, n))):
        if mat.shape != shape:
            raise MPCError(f"{name} must have shape {shape}, got {mat.shape}")

    S_cal, T_cal, S0, T0 = prediction_matrices(A_, B_, N)
    R_cal: Array = np.kron(np.eye(N), R_).astype(np.float64)
    Q_cal: Array = np.kron(np.eye(N), Q_).astype(np.float64)
    Q_cal[(N - 1) * n:, (N - 1) * n:] = P_
    QS = Q_cal @ S_cal
    H = 2.0 * (R_cal + S_cal.T @ QS)
    F = 2.0 * (T_cal.T @ QS)
    Y = Q_ + T_cal.T @ Q_cal @ T_cal
    if S is not None:
        S_ = _as2d(S, "S")
        if S_.shape != (n, m):
            raise MPCError(f"S must have shape {(n, m)}, got {S_.shape}")
        IS = np.kron(np.eye(N), S_)
        cross = S0.T @ IS
        H = H + 2.0 * (cross + cross.T)
        F = F + 2.0 * (T0.T @ IS)
    H = 0.5 * (H + H.T)

    # Input-type constraints lo ≤ Ex x_k + Eu u_k ≤ hi, k = 0 … N−1.
    if Ex is None and Eu is None:
        Gu = np.eye(N * m)
        Ou = np.zeros((N * m, n))
        q_u = m
    else:
        Eu_ = _as2d(Eu, "Eu") if Eu is not None else np.zeros((_as2d(Ex, "Ex").shape[0], m))
        Ex_ = _as2d(Ex, "Ex") if Ex is not None else np.zeros((Eu_.shape[0], n))
        if Ex_.shape[1] != n or Eu_.shape[1] != m or Ex_.shape[0] != Eu_.shape[0]:
            raise MPCError("Ex must be (q, n) and Eu (q, m) with the same q")
        q_u = Ex_.shape[0]
        IEx = np.kron(np.eye(N), Ex_)
        Gu = IEx @ S0 + np.kron(np.eye(N), Eu_)
        Ou = -(IEx @ T0)
    Cy_ = C_ if Cy is None else _as2d(Cy, "Cy")
    if Cy_.shape[1] != n:
        raise MPCError(f"Cy must have {n} columns, got {Cy_.shape[1]}")
    q_y = Cy_.shape[0]
    ICy = np.kron(np.eye(N), Cy_)
    G_cal = ICy @ S_cal
    O_cal = ICy @ T_cal

    umax = np.tile(_bound_vector(u_max, q_u, "u_max", np.inf), N)
    umin = np.tile(_bound_vector(u_min, q_u, "u_min", -np.inf), N)
    ymax = np.tile(_bound_vector(y_max, q_y, "y_max", np.inf), N)
    ymin = np.tile(_bound_vector(y_min, q_y, "y_min", -np.inf), N)
    t_u = np.repeat(np.arange(N), q_u)
    t_y = np.repeat(np.arange(1, N + 1), q_y)

    groups = (
        ("u_max", Gu, umax, Ou, t_u),
        ("u_min", -Gu, -umin, -Ou, t_u),
        ("y_max", G_cal, ymax, -O_cal, t_y),
        ("y_min", -G_cal, -ymin, O_cal, t_y),
    )
    G_rows, W_rows, O_rows, times, blocks = [], [], [], [], []
    start = 0
    for name, g, w, o, t in groups:
        keep = np.isfinite(w)
        G_rows.append(g[keep])
        W_rows.append(w[keep])
        O_rows.append(o[keep])
        times.append(t[keep])
        stop = start + int(keep.sum())
        blocks.append((name, start, stop))
        start = stop

    return DenseMPC(
        N=N, n=n, m=m, p=p,
        H=H, F=F, Y=Y,
        G=np.vstack(G_rows), W=np.concatenate(W_rows), O=np.vstack(O_rows),
        S_cal=S_cal, T_cal=T_cal, Q_cal=Q_cal, R_cal=R_cal, G_cal=G_cal, O_cal=O_cal,
        row_blocks=tuple(blocks), row_time=np.concatenate(times).astype(np.int64),
    )
