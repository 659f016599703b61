"""The cloud's side of the separate form (Section 3): build and solve MPC from a handshake.

In the separate form the plant sends a *transformed* model, cost and bounds once (the
handshake) and then, per step, the transformed state ``x̃_k``; the cloud returns the
transformed input sequence ``ũ``. One handshake format covers every variant of Section 3:

* dynamics ``x̃⁺ = Ãx̃ + B̃ũ + E_z Z(x̃) + c_x``, outputs ``ỹ = C̃x̃ + c_y``
  (eq:lin_transformed, eq:aff_tr_system, eq:sys_T_high, eq:non_tr_system);
* stage cost ``ψᵀ M ψ`` over the features ``ψ = [x̃; ũ; Z(x̃); 1]`` and terminal cost
  ``[x̃; 1]ᵀ P [x̃; 1]`` (eq:mod_cost with the cross term of M̃, eq:aff_tr_cost, eq:cost_T_high,
  eq:non_tr_cost);
* input-type bounds ``lo ≤ E_x x̃ + E_u ũ + E_Z Z(x̃) + e₀ ≤ hi`` (k = 0 … N−1) and output bounds
  ``y_lo ≤ C_y x̃ + c_y0 ≤ y_hi`` (k = 1 … N): eq:classic_u_cons / eq:classic_y_cons as constraint maps.

``Z(x̃)`` lists the monomials of degree 2 … ``degree`` (:func:`monomials`; empty for
``degree ≤ 1``). The handshake, the instance and the solution are the protocol's
(:mod:`mpc_privacy_cloud.protocol`). The cloud uses nothing but the handshake:

1. a polynomial term is removed by the input change ``v = ũ + K Z(x̃)`` with ``K = B̃⁺E_z``
   (possible because ``E_z`` lies in the range of ``B̃``, as the Remark "Polynomial form" notes);
2. offsets are absorbed by a constant state: ``x_a = [x̃; 1]``;
3. :func:`~mpc_privacy_cloud.mpc.dense.build_dense_mpc` with the cross term ``S`` and the
   maps ``Ex``, ``Eu``, ``Cy`` gives the dense QP, solved by Clarabel per step.

No rclpy import.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations_with_replacement

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.errors import SeparateMPCError  # defined with the project's other errors
from mpc_privacy_cloud.mpc.dense import DenseMPC, build_dense_mpc
from mpc_privacy_cloud.protocol import SeparateHandshake, SeparateInstance, SeparateSolution
from mpc_privacy_cloud.qp import DEFAULT_EPS, QPStatus, check_hessian, make_qp_solver
from mpc_privacy_cloud.qp.refine import CloudRefineError, CloudRefiner

Array = NDArray[np.float64]

__all__ = [
    "SeparateCloudMPC",
    "SeparateMPCError",
    "monomial_indices",
    "monomials",
]

# Relative size below which the polynomial parts left after the change of input must be
# rounding: they cancel exactly in exact arithmetic; the products of key-sized matrices
# (entries up to 1e3, cond up to 1e6) leave about 1e-16 · 1e6 · few relative, so 1e-7
# accepts rounding and rejects a genuinely non-reducible handshake.
REDUCTION_RTOL = 1e-7


@lru_cache(maxsize=32)
def monomial_indices(n: int, degree: int) -> tuple[tuple[int, ...], ...]:
    """Index tuples of the monomials of degree 2 … ``degree`` in ``n`` variables, in
    ``combinations_with_replacement`` order (the ordering of ``Z(x)`` in eq:nonlinear_input)."""
    out: list[tuple[int, ...]] = []
    for d in range(2, degree + 1):
        out.extend(combinations_with_replacement(range(n), d))
    return tuple(out)


def monomials(x: Array, degree: int) -> Array:
    """``Z(x)`` ``(z,)``: the monomials of degree 2 … ``degree`` of ``x`` ``(n,)``."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    idx = monomial_indices(x.size, degree)
    return np.array([np.prod(x[list(t)]) for t in idx], dtype=np.float64)


def _check_shapes(hs: SeparateHandshake) -> None:
    """Raise :class:`SeparateMPCError` unless every handshake field has the shape its dimensions imply.

    With ``n̄ = A.shape[0]``, ``m̄ = B.shape[1]``, ``z = E_z.shape[1]``, ``q = Ex.shape[0]`` and
    ``r = Cy.shape[0]``: ``A (n̄, n̄)``, ``B, E_z (n̄, ·)``, ``C (p̄, n̄)``, ``c_x (n̄,)``, ``c_y (p̄,)``,
    ``Ex (q, n̄)``, ``Eu (q, m̄)``, ``EZ (q, z)``, ``e0, lo, hi (q,)``, ``Cy (r, n̄)``, ``cy0, y_lo,
    y_hi (r,)`` (wire data checked before any product, so that a malformed handshake is refused
    and a numpy shape error below is a bug).
    """
    n, m, z = hs.n, hs.m, hs.z
    p, q, r = hs.C.shape[0], hs.Ex.shape[0], hs.Cy.shape[0]
    expected = {"A": (n, n), "B": (n, m), "C": (p, n), "c_x": (n,), "c_y": (p,), "E_z": (n, z),
                "Ex": (q, n), "Eu": (q, m), "EZ": (q, z), "e0": (q,), "lo": (q,), "hi": (q,),
                "Cy": (r, n), "cy0": (r,), "y_lo": (r,), "y_hi": (r,)}
    for name, shape in expected.items():
        got = np.shape(getattr(hs, name))
        if got != shape:
            raise SeparateMPCError(f"handshake field {name} must have shape {shape}, got {got}")


class SeparateCloudMPC:
    """The cloud's MPC for one handshake and horizon ``N`` (steps 1–3 of the module docstring)."""

    def __init__(self, handshake: SeparateHandshake, N: int, *, eps: float = DEFAULT_EPS,
                 refine: bool = False) -> None:
        if N < 1:
            raise SeparateMPCError(f"horizon N must be >= 1, got {N}")
        hs = handshake
        n, m, z = hs.n, hs.m, hs.z
        if hs.M.shape != (n + m + z + 1,) * 2 or hs.P.shape != (n + 1, n + 1):
            raise SeparateMPCError("handshake cost matrices do not match the model dimensions")
        _check_shapes(hs)
        self.handshake = hs
        self.N = N
        # Step 1: v = ũ + K Z(x̃) removes the polynomial part.
        if z:
            K, *_ = np.linalg.lstsq(hs.B, hs.E_z, rcond=None)
            scale = max(1.0, float(np.abs(hs.E_z).max()))
            if float(np.abs(hs.B @ K - hs.E_z).max()) > REDUCTION_RTOL * scale * max(1.0, np.abs(K).max()):
                raise SeparateMPCError("the polynomial dynamics term is not in the range of B̃: not reducible")
        else:
            K = np.zeros((m, 0))
        self.K = K
        # ψ = Λ [x̃; v; Z; 1] with ũ = v − K Z.
        dim = n + m + z + 1
        Lam = np.eye(dim)
        Lam[n:n + m, n + m:n + m + z] = -K
        Mv = Lam.T @ hs.M @ Lam
        EE = np.hstack([hs.Ex, hs.Eu, hs.EZ, hs.e0[:, None]]) @ Lam
        if z:
            zsl = slice(n + m, n + m + z)
            m_scale = max(1.0, float(np.abs(hs.M).max()))
            if float(np.abs(Mv[zsl]).max()) > REDUCTION_RTOL * m_scale * max(1.0, np.abs(K).max()) ** 2:
                raise SeparateMPCError("the polynomial cost terms do not vanish after the change of input")
            keep = np.r_[0:n + m, n + m + z]
            Mv = Mv[np.ix_(keep, keep)]
            EE = EE[:, keep]
        # Step 2: constant state; order [x̃; 1; v].
        order = np.r_[0:n, n + m, n:n + m]
        Ma = Mv[np.ix_(order, order)]
        Ma = 0.5 * (Ma + Ma.T)
        na = n + 1
        A_a = np.block([[hs.A, hs.c_x[:, None]], [np.zeros((1, n)), np.ones((1, 1))]])
        B_a = np.vstack([hs.B, np.zeros((1, m))])
        C_a = np.hstack([hs.C, hs.c_y[:, None]])
        Ex_a = np.hstack([EE[:, :n], EE[:, n + m:]])
        Eu_a = EE[:, n:n + m]
        Cy_a = np.hstack([hs.Cy, hs.cy0[:, None]])
        self.dense: DenseMPC = build_dense_mpc(
            A_a, B_a, C_a, Ma[:na, :na], Ma[na:, na:], 0.5 * (hs.P + hs.P.T), N,
            S=Ma[:na, na:], Ex=Ex_a, Eu=Eu_a, Cy=Cy_a,
            u_min=hs.lo, u_max=hs.hi, y_min=hs.y_lo, y_max=hs.y_hi,
        )
        # the one Hessian check of this structure (the service does not repeat it); raises HessianError
        self.hessian = check_hessian(self.dense.H)
        self._solver = make_qp_solver("clarabel", self.hessian, self.dense.G, eps=eps)
        # Issue 15: the active-set refinement of the cloud's own QP. It needs H ≻ 0; the lifted
        # variants (m̃ > m) leave H singular along ker Ḡˡ, and their answers go out unrefined.
        self.refiner: CloudRefiner | None = None
        self.refine_reason = "" if refine else "refinement off"
        if refine:
            try:
                self.refiner = CloudRefiner(self.dense.H, self.dense.G)
            except CloudRefineError as exc:
                self.refine_reason = str(exc)

    def solve(self, instance: SeparateInstance) -> SeparateSolution:
        """Solve for ``x̃_k`` and return the transformed input sequence ``ũ_0 … ũ_{N−1}``."""
        hs = self.handshake
        if instance.epoch != hs.epoch:
            raise SeparateMPCError(f"instance of epoch {instance.epoch} for a handshake of epoch {hs.epoch}")
        if instance.key_id != hs.key_id:
            raise SeparateMPCError(f"instance of key {instance.key_id:016x} for a handshake of key {hs.key_id:016x}")
        xt = np.asarray(instance.x_tilde, dtype=np.float64).reshape(-1)
        if xt.size != hs.n or not np.all(np.isfinite(xt)):
            raise SeparateMPCError(f"x_tilde must be a finite vector of size {hs.n}")
        xa = np.append(xt, 1.0)
        q, b = self.dense.linear_term(xa), self.dense.rhs(xa)
        res = self._solver.solve(q, b)
        x_v, duals, status = res.x, np.asarray(res.y, dtype=np.float64).reshape(-1), res.status
        certified, refine_time = False, 0.0
        if self.refiner is not None and np.isfinite(res.x).all():
            ans = self.refiner.refine(res.x, duals if duals.size == b.size else None, q, b)
            refine_time = ans.seconds
            if ans.certified:
                x_v, duals, status, certified = ans.zeta, ans.duals, QPStatus.SOLVED, True
        v = x_v.reshape(self.N, hs.m)
        # Predicted transformed states x̃_1 … x̃_N (eq:cost_all_block_matrices: 𝓣x_a + 𝓢v).
        pred = (self.dense.T_cal @ xa + self.dense.S_cal @ x_v).reshape(self.N, hs.n + 1)[:, :-1]
        x_t = np.vstack([xt, pred])
        if hs.z:
            # ũ_j = v_j − K Z(x̃_j) along the predicted transformed trajectory.
            u_t = v - np.array([self.K @ monomials(x, hs.degree) for x in x_t[:-1]])
        else:
            u_t = v
        return SeparateSolution(index=instance.index, epoch=hs.epoch, u_tilde=u_t, x_tilde=x_t,
                                status=status, solve_time=res.solve_time + refine_time, key_id=hs.key_id,
                                duals=duals if duals.size == b.size else np.zeros(0), certified=certified,
                                refine_time=refine_time)
