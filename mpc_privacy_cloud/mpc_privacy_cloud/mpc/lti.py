"""Utilities for discrete LTI systems ``x⁺ = Ax + Bu, y = Cx + Du`` (eq:lin_sys).

* :func:`transmission_zeros` — finite generalised eigenvalues of the Rosenbrock
  pencil ``[[A, B], [C, D]] − λ [[I, 0], [0, 0]]`` (square systems).
* :func:`is_controllable` / :func:`is_observable` — the PBH rank test: ``(A, B)``
  is controllable iff ``rank [A − λI, B] = n`` for every eigenvalue ``λ`` of ``A``;
  the rank is decided from the smallest singular value against a relative
  tolerance (an SVD gap), see :func:`pbh_margin`.

No rclpy import.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import LTIError  # defined with the project's other errors

__all__ = [
    "PBH_RTOL",
    "LTIError",
    "is_controllable",
    "is_observable",
    "is_schur_stable",
    "pbh_margin",
    "transmission_zeros",
]

Array = NDArray[np.float64]

# Relative tolerance of the PBH rank decision. A simple eigenvalue is computed
# to ~eps·cond accuracy, a defective one only to ~sqrt(eps) ≈ 1.5e-8, so an
# uncontrollable mode can leave σ_min([A − λ̂I, B]) of that order. 1e-7 sits
# above that floor while any physically meaningful coupling is far larger.
PBH_RTOL = 1e-7

# A generalised eigenvalue α/β of the Rosenbrock pencil is "infinite" when
# |β| is at rounding level: |α/β| above max(1, ‖M‖)/sqrt(eps) (≈ 6.7e7·‖M‖).
_ZERO_MAX_FACTOR = 1.0 / np.sqrt(np.finfo(float).eps)


def _mat(a: ArrayLike, name: str) -> Array:
    out = np.atleast_2d(np.asarray(a, dtype=np.float64))
    if out.ndim != 2:
        raise LTIError(f"{name} must be a matrix, got shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise LTIError(f"{name} contains non-finite entries")
    return out


def transmission_zeros(A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike | None = None) -> NDArray:
    """Finite (invariant) zeros of a square system ``(A, B, C, D)``; for a minimal
    realisation these are its transmission zeros.

    Computes the generalised eigenvalues ``λ`` of ``M v = λ N v`` with the
    Rosenbrock pencil ``M = [[A, B], [C, D]]`` and ``N = [[I_n, 0], [0, 0]]``
    (size ``n + m``) and keeps the finite ones. Shapes: ``A (n, n)``,
    ``B (n, m)``, ``C (m, n)``, ``D (m, m)`` (zero when ``None``). Returns a
    complex array sorted by decreasing modulus (possibly empty).
    """
    A_, B_, C_ = _mat(A, "A"), _mat(B, "B"), _mat(C, "C")
    n, m, p = A_.shape[0], B_.shape[1], C_.shape[0]
    if A_.shape != (n, n) or B_.shape[0] != n or C_.shape[1] != n:
        raise LTIError(f"inconsistent shapes A {A_.shape}, B {B_.shape}, C {C_.shape}")
    if m != p:
        raise LTIError(f"transmission zeros need a square system, got m = {m} inputs, p = {p} outputs")
    D_ = np.zeros((p, m)) if D is None else _mat(D, "D")
    if D_.shape != (p, m):
        raise LTIError(f"D must have shape {(p, m)}, got {D_.shape}")
    M = np.block([[A_, B_], [C_, D_]])
    Nmat = np.zeros_like(M)
    Nmat[:n, :n] = np.eye(n)
    alpha_beta = sla.eig(M, Nmat, right=False, homogeneous_eigvals=True)
    alpha, beta = alpha_beta[0], alpha_beta[1]
    bound = _ZERO_MAX_FACTOR * max(1.0, float(np.linalg.norm(M, 2)))
    finite = np.abs(beta) * bound > np.abs(alpha)
    zeros = alpha[finite] / beta[finite]
    return zeros[np.argsort(-np.abs(zeros), kind="stable")]


def pbh_margin(A: ArrayLike, B: ArrayLike) -> float:
    """Relative PBH controllability margin ``min_λ σ_min([A − λI, B]) / max(1, ‖[A, B]‖₂)``.

    ``λ`` runs over the eigenvalues of ``A`` (shape ``(n, n)``), ``B`` has shape
    ``(n, m)``. Zero means exactly uncontrollable; :func:`is_controllable`
    compares it with ``PBH_RTOL``.
    """
    A_, B_ = _mat(A, "A"), _mat(B, "B")
    n = A_.shape[0]
    if A_.shape != (n, n) or B_.shape[0] != n:
        raise LTIError(f"inconsistent shapes A {A_.shape}, B {B_.shape}")
    scale = max(1.0, float(np.linalg.norm(np.hstack([A_, B_]), 2)))
    lams = np.linalg.eigvals(A_)
    pencils = np.concatenate(
        [A_[None, :, :] - lams[:, None, None] * np.eye(n)[None], np.broadcast_to(B_, (n, *B_.shape))],
        axis=2,
    )
    sigma_min = np.linalg.svd(pencils, compute_uv=False)[:, -1] if n else np.ones(1)
    return float(sigma_min.min() / scale)


def is_controllable(A: ArrayLike, B: ArrayLike, *, rtol: float = PBH_RTOL) -> bool:
    """True when ``(A, B)`` passes the PBH rank test with relative tolerance ``rtol``."""
    return pbh_margin(A, B) > rtol


def is_observable(A: ArrayLike, C: ArrayLike, *, rtol: float = PBH_RTOL) -> bool:
    """True when ``(A, C)`` is observable (PBH test on the dual pair ``(Aᵀ, Cᵀ)``)."""
    return pbh_margin(_mat(A, "A").T, _mat(C, "C").T) > rtol


def is_schur_stable(A: ArrayLike) -> bool:
    """True when every eigenvalue of ``A`` lies strictly inside the unit circle."""
    return bool(np.max(np.abs(np.linalg.eigvals(_mat(A, "A"))), initial=0.0) < 1.0)
