"""Projected gradient for the input-box dense MPC, its fixed-point encoding and error bounds.

Problem (eq:LQ_merged with only the input box eq:classic_u_cons)::

    min_z ½ zᵀHz + x0ᵀFz   s.t.  lo ≤ z ≤ hi,   lo = 1⊗u_min, hi = 1⊗u_max.

Projected gradient with fixed step ``1/L``, ``L = λ_max(H)``, ``μ = λ_min(H) > 0``::

    z_{j+1} = Π(M z_j + N x0),   M = I − H/L,   N = −Fᵀ/L,   Π = clip to [lo, hi].

``z ↦ Π(Mz + Nx0)`` is a contraction with factor ``ρ = 1 − μ/L`` in the 2-norm (Π is
non-expansive, ``‖M‖₂ = 1 − μ/L``), so from any ``z_0`` in the box
``‖z_K − z*‖₂ ≤ ρ^K ‖hi − lo‖₂``; :func:`iterations_for_tolerance` picks the smallest
``K_pg`` with ``ρ^K ‖hi − lo‖₂ ≤ tol`` (a priori, for every state and warm start).

Fixed point (scale ``s = 2^f``): ``ẑ = round(s z)``, ``x̂ = round(s x0)``, ``M̂ = round(s M)``,
``N̂ = round(s N)``; the cloud returns ``v = M̂ẑ + N̂x̂`` (scale ``s²``) and the proxy uses
``v / s²``. Entry ``i`` of the error ``v/s² − (Mz + Nx0)`` is, with ``|M̂/s − M| ≤ 1/(2s)``
and ``|ẑ/s − z| ≤ 1/(2s)`` entrywise (:func:`iteration_error_bound`)::

    ε_it = (‖M‖∞ + ‖z‖₁ + ‖N‖∞ + ‖x0‖₁)/(2s) + (Nm + n)/(4s²) + γ,

``‖z‖₁ ≤ Nm·z_max`` (``z`` is in the box), and ``γ`` covers the float64 rounding of the decoding
and of the plain loop (``(Nm + n + 2)·2^{-52}·(‖M‖∞ z_max + ‖N‖∞ ‖x0‖∞)``). Over ``K`` iterations
from the same ``z_0`` and ``x0`` the encrypted iterate stays within
``√(Nm)·ε_it·(1 − ρ^K)/(1 − ρ)`` (2-norm) of the plain one (:func:`solve_error_bound`).

No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import DenseMPC

__all__ = [
    "DEFAULT_FRAC_BITS",
    "DEFAULT_TOLERANCE",
    "GradientMap",
    "decode_scaled",
    "encode_matrix",
    "encode_vector",
    "gradient_map",
    "iteration_error_bound",
    "iterations_for_tolerance",
    "projected_gradient",
    "shift_warm_start",
    "solve_error_bound",
]

Array = NDArray[np.float64]

#: Fractional bits of the fixed-point encoding: scale 2^-32 ≈ 2.3e-10. The products stay far below
#: n/2 (about 2^{2f+10} ≪ 2^{2047}), and the cloud's exponents have about f bits, so the cloud's
#: cost grows linearly with f.
DEFAULT_FRAC_BITS = 32
#: A priori distance to the QP optimum after K_pg iterations (2-norm, inputs in the plant's units).
DEFAULT_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class GradientMap:
    """The affine part of one projected-gradient iteration and its constants.

    ``M (Nm, Nm) = I − H/L``, ``N (Nm, n) = −Fᵀ/L``, box ``lo, hi (Nm,)``, ``L = λ_max(H)``,
    ``mu = λ_min(H)``, ``rho = 1 − μ/L`` (contraction factor), ``m`` inputs, ``horizon`` N.
    """

    M: Array
    N: Array
    lo: Array
    hi: Array
    L: float
    mu: float
    m: int
    horizon: int

    @property
    def rho(self) -> float:
        """Contraction factor ``1 − μ/L`` of the projected-gradient map."""
        return 1.0 - self.mu / self.L

    @property
    def n_vars(self) -> int:
        """``N·m``."""
        return int(self.M.shape[0])

    @property
    def n_states(self) -> int:
        """``n``."""
        return int(self.N.shape[1])

    @property
    def z_max(self) -> float:
        """``max_i max(|lo_i|, |hi_i|)``: a bound on ``‖z‖∞`` for every iterate in the box."""
        return float(max(np.abs(self.lo).max(), np.abs(self.hi).max()))


def gradient_map(dense: DenseMPC, u_min: Array, u_max: Array) -> GradientMap:
    """``M = I − H/L``, ``N = −Fᵀ/L`` and the box of eq:classic_u_cons for the dense problem.

    Raises ``ValueError`` if a bound is infinite (the scheme needs a compact box) or ``H`` is
    not positive definite.
    """
    lo = np.tile(np.asarray(u_min, dtype=np.float64).reshape(-1), dense.N)
    hi = np.tile(np.asarray(u_max, dtype=np.float64).reshape(-1), dense.N)
    if lo.size != dense.N * dense.m or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("the encrypted scheme needs finite input bounds u_min, u_max (m entries each)")
    if np.any(lo >= hi):
        raise ValueError("u_min must be < u_max")
    ev = np.linalg.eigvalsh(dense.H)
    mu, L = float(ev[0]), float(ev[-1])
    if mu <= 0:
        raise ValueError(f"H is not positive definite (λ_min = {mu:.3g})")
    M = np.eye(dense.N * dense.m) - dense.H / L
    N = -dense.F.T / L
    return GradientMap(M=M, N=N, lo=lo, hi=hi, L=L, mu=mu, m=dense.m, horizon=dense.N)


def iterations_for_tolerance(gm: GradientMap, tol: float = DEFAULT_TOLERANCE) -> int:
    """Smallest ``K`` with ``ρ^K ‖hi − lo‖₂ ≤ tol`` (a priori bound on ``‖z_K − z*‖₂``)."""
    if tol <= 0:
        raise ValueError("tol must be > 0")
    diam = float(np.linalg.norm(gm.hi - gm.lo))
    if diam <= tol:
        return 1
    rho = gm.rho
    if rho <= 0.0:
        return 1
    return max(1, math.ceil(math.log(tol / diam) / math.log(rho)))


def shift_warm_start(z: Array, m: int) -> Array:
    """Warm start of the next step: ``[z_1 … z_{N−1}, z_{N−1}]`` (drop the applied block, repeat the last)."""
    return np.concatenate([z[m:], z[-m:]])


def projected_gradient(gm: GradientMap, x0: Array, z0: Array, iterations: int) -> Array:
    """``iterations`` plain (float64) projected-gradient steps ``z ← Π(Mz + Nx0)`` from ``z0``."""
    z = np.clip(np.asarray(z0, dtype=np.float64), gm.lo, gm.hi)
    c = gm.N @ np.asarray(x0, dtype=np.float64)
    for _ in range(iterations):
        z = np.clip(gm.M @ z + c, gm.lo, gm.hi)
    return z


def encode_vector(v: Array, frac_bits: int) -> list[int]:
    """``round(2^f v)`` entrywise as Python integers (scaling by 2^f is exact in float64)."""
    scaled = np.rint(np.ldexp(np.asarray(v, dtype=np.float64), frac_bits))
    return [int(t) for t in scaled.reshape(-1)]


def encode_matrix(A: Array, frac_bits: int) -> NDArray[np.object_]:
    """``round(2^f A)`` as an object array of Python integers (what the cloud holds in the clear)."""
    A = np.asarray(A, dtype=np.float64)
    out = np.empty(A.shape, dtype=object)
    out[...] = [[int(t) for t in row] for row in np.rint(np.ldexp(A, frac_bits))]
    return out


def decode_scaled(values: list[int], frac_bits: int) -> Array:
    """``v / 2^{2f}`` as float64 (Python's int division rounds correctly: relative error ≤ 2^-53)."""
    den = 1 << (2 * frac_bits)
    return np.array([v / den for v in values], dtype=np.float64)


def iteration_error_bound(gm: GradientMap, x0: Array, frac_bits: int) -> float:
    """``ε_it``: entrywise bound on ``|v/s² − (Mz + Nx0)|`` for one iteration (module docstring)."""
    s = float(2**frac_bits)
    x0 = np.asarray(x0, dtype=np.float64)
    nm, n = gm.n_vars, gm.n_states
    m_inf = float(np.abs(gm.M).sum(axis=1).max())
    n_inf = float(np.abs(gm.N).sum(axis=1).max())
    quant = (m_inf + nm * gm.z_max + n_inf + float(np.abs(x0).sum())) / (2 * s) + (nm + n) / (4 * s * s)
    gamma = (nm + n + 2) * 2.0**-52 * (m_inf * gm.z_max + n_inf * float(np.abs(x0).max(initial=0.0)))
    return quant + gamma


def solve_error_bound(gm: GradientMap, x0: Array, frac_bits: int, iterations: int) -> float:
    """Bound on ``‖z̃_K − z_K‖₂`` between the encrypted and the plain iterate (same ``x0``, ``z0``).

    ``√(Nm)·ε_it·Σ_{j<K} ρ^j`` (the per-iteration error is contracted by every later iteration).
    """
    rho = gm.rho
    geo = float(iterations) if rho >= 1.0 else (1.0 - rho**iterations) / (1.0 - rho)
    return math.sqrt(gm.n_vars) * iteration_error_bound(gm, x0, frac_bits) * geo
