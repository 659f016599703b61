"""The proxy verifies, it does not solve: a KKT certificate of the plain problem from the cloud's pair.

The proxy knows the plain QP ``min ½zᵀHz + qᵀz s.t. Gz ≤ e`` (eq:com_form_without_const, with
``q = Fᵀx₀``, ``e = W + Ox₀``) and the key ``(R, r, P, D)`` of eq:gen_aff / eq:gen_trans_param
(``D = I`` except for the ``*_scaled`` mechanisms). The cloud solved the transformed QP

    min ½ζᵀH̃ζ + f̃ᵀζ  s.t.  G̃ζ ≤ ẽ,   H̃ = RᵀHR,  f̃ = Rᵀ(q + Hr),  G̃ = DPGR,  ẽ = DP(e − Gr)

and returned ``(ζ, λ̃)``. **Mapping back.** With ``z = Rζ + r`` (eq:zi_star_F):

* stationarity: ``H̃ζ + f̃ + G̃ᵀλ̃ = RᵀHRζ + RᵀHr + Rᵀq + RᵀGᵀPᵀDλ̃ = Rᵀ(Hz + q + Gᵀλ)`` with
  ``λ = PᵀDλ̃``; ``R`` is invertible, so ``H̃ζ + f̃ + G̃ᵀλ̃ = 0 ⇔ Hz + q + Gᵀλ = 0``;
* primal feasibility: ``ẽ − G̃ζ = DP(e − Gr − GRζ) = DP(e − Gz)``; ``D > 0`` and ``P`` a
  permutation, so ``G̃ζ ≤ ẽ ⇔ Gz ≤ e``;
* dual feasibility: ``λ = PᵀDλ̃ ≥ 0 ⇔ λ̃ ≥ 0`` (``D > 0``);
* complementarity: with ``s = e − Gz``, ``λ̃ᵢ(ẽ − G̃ζ)ᵢ = λ̃ᵢ dᵢ (Ps)ᵢ = (Pλ)ᵢ (Ps)ᵢ``: the same
  products, permuted.

In index form (``(Pv)ᵢ = v[perm[i]]``, :class:`~mpc_privacy_plant.mechanisms.keys.DenseKey`):
``λ[perm[i]] = dᵢ λ̃ᵢ``. Hence ``(ζ, λ̃)`` is a KKT pair of the transformed problem iff ``(z, λ)``
is one of the plain problem, and since ``H ≻ 0`` the plain problem has exactly one KKT point: a
certified pair proves that ``z`` is *the* optimiser (up to the tolerances below), whatever the
cloud did to find it. A cloud that answers something else — feasible but not optimal, optimal
for another instance, the right primal with wrong duals — fails at least one condition.

**A-posteriori error bound.** For ``λ ≥ 0`` and ``g = Hz + q + Gᵀλ``, weak duality and the
strong convexity of the objective give, for the optimiser ``z*`` of the problem with the right
hand side relaxed to ``max(e, Gz)`` (which differs from ``e`` by at most ``primal`` per row)::

    μ‖z − z*‖₂² ≤ 2 λᵀ(e − Gz)₊ + ‖g‖₂²/μ,     μ = λ_min(H)

(Λ(w) = ½wᵀHw + qᵀw + λᵀ(Gw − e′) is exactly quadratic, so min_w Λ = Λ(z) − ½gᵀH⁻¹g ≤ f(z*);
and ½‖z − z*‖²_H ≤ f(z) − f(z*) for feasible z). :attr:`Certificate.error_bound` reports it.

**Per-step work.** :meth:`KKTCertifier.check` does one matrix-vector product with ``R``, ``H``,
``G`` and ``Gᵀ`` each and vector work: no factorisation, no solve, no iteration. What depends
only on the model (``μ``, norms of ``H`` and ``G``) and on the key (norms of ``R``, ``R⁻¹``,
``|Rᵀ||H||R|`` …, for the tolerances) is computed once, in the constructor.

No rclpy here; the key stays inside the object (never in a message, a log or the result).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_plant.errors import CertificateError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.keys import DenseKey

Array = NDArray[np.float64]

__all__ = [
    "CLOUD_TOL",
    "PROBABILISTIC_LAMBDA",
    "REASONS",
    "Certificate",
    "CertificateError",
    "KKTCertifier",
    "map_back",
]

#: Relative KKT tolerance the cloud certifies its answers to (the contract with
#: :data:`mpc_privacy_cloud.qp.refine.DEFAULT_TOL`: each transformed residual over the size of its
#: terms). The proxy's tolerances carry it through the key (``‖R⁻ᵀ‖∞`` …) to the plain problem.
CLOUD_TOL = 1e-14
#: λ of the probabilistic rounding-error bound ``|fl(xᵀy) − xᵀy| ≤ λ√k·u·|x|ᵀ|y|`` (Higham & Mary,
#: SIAM J. Sci. Comput. 41 (2019), Thm 3.1; u = 2⁻⁵³): it holds with probability at least
#: ``1 − 2k·exp(−λ²/2)`` ≈ 1 − 5e−12 for λ = 8, k ≤ 600. The deterministic bound k·u would be
#: ~√k ≈ 15× looser and the rounding errors of these products behave randomly (measured residuals
#: of honest answers stay an order of magnitude below the tolerances, see the tests).
PROBABILISTIC_LAMBDA = 8.0
_U = 2.0**-53

#: Reasons of :class:`Certificate` (``"ok"`` when certified); the proxy counts fallbacks by them.
REASONS = ("ok", "no_duals", "malformed", "not_finite", "stationarity", "primal_feasibility",
           "dual_feasibility", "complementarity")
Reason = Literal["ok", "no_duals", "malformed", "not_finite", "stationarity", "primal_feasibility",
                 "dual_feasibility", "complementarity"]


@dataclass(frozen=True)
class Certificate:
    """Outcome of :meth:`KKTCertifier.check` (holds no key material).

    Attributes
    ----------
    certified:
        True when all four KKT conditions of the plain problem hold within their tolerances.
    reason:
        ``"ok"`` or the first failed condition (one of :data:`REASONS`).
    z:
        ``(nv,)`` the mapped-back primal ``Rζ + r`` (empty when the answer was malformed).
    duals:
        ``(nc,)`` the mapped-back multipliers ``λ = PᵀDλ̃`` (empty without duals).
    stationarity, primal, dual, complementarity:
        ``‖Hz + q + Gᵀλ‖∞``, ``max(Gz − e)₊``, ``max(−λ)₊``, ``max|λᵢ(e − Gz)ᵢ|`` (absolute, plain
        units; ``inf`` when not computable).
    stationarity_tol, primal_tol, complementarity_tol:
        The tolerances they were held to (dual feasibility is exact: ``λ̃ ≥ 0`` maps to ``λ ≥ 0``
        without rounding).
    error_bound:
        The a-posteriori bound on ``‖z − z*‖₂`` of the module docstring (``inf`` when ``λ`` has a
        negative entry or is missing).
    """

    certified: bool
    reason: str
    z: Array
    duals: Array
    stationarity: float
    primal: float
    dual: float
    complementarity: float
    stationarity_tol: float
    primal_tol: float
    complementarity_tol: float
    error_bound: float


def map_back(key: DenseKey | None, zeta: ArrayLike, duals: ArrayLike | None) -> tuple[Array, Array | None]:
    """``(z, λ) = (Rζ + r, PᵀDλ̃)`` (module docstring; ``λ[perm[i]] = dᵢ λ̃ᵢ``).

    ``key=None`` is the plain problem (``R = I``, ``r = 0``, no ``P``, no ``D``). ``duals=None``
    (or empty while the problem has rows) gives ``λ = None``. Shapes are not checked here.
    """
    z_ = np.asarray(zeta, dtype=np.float64).reshape(-1)
    lam_t = None if duals is None else np.asarray(duals, dtype=np.float64).reshape(-1)
    if key is None:
        return z_.copy(), None if lam_t is None else lam_t.copy()
    z = key.R @ z_ + key.r
    if lam_t is None:
        return z, None
    scaled = lam_t if key.row_scale is None else key.row_scale * lam_t
    if key.perm is None:
        return z, np.array(scaled, dtype=np.float64)
    lam = np.empty_like(scaled)
    lam[key.perm] = scaled
    return z, lam


def _inf_norm(M: Array) -> float:
    """``‖M‖∞`` (largest absolute row sum; 0 for an empty matrix)."""
    return float(np.abs(M).sum(axis=1).max(initial=0.0)) if M.size else 0.0


class KKTCertifier:
    """Certifier of cloud answers for one plain structure ``(H, G)`` and one key (module docstring).

    Parameters
    ----------
    H:
        ``(nv, nv)`` plain Hessian, symmetric positive definite.
    G:
        ``(nc, nv)`` plain constraint matrix.
    key:
        The :class:`~mpc_privacy_plant.mechanisms.keys.DenseKey` of the epoch (``None`` or a key
        with ``R = I``, ``r = 0`` for the non-affine mechanisms).
    cloud_tol:
        The relative KKT tolerance the cloud certifies to (:data:`CLOUD_TOL`).

    Tolerances (each in the units of its condition; derived in the comments of
    ``__init__``) follow the error of an honest answer through every rounding on its way: the
    cloud's residual on the transformed data (``cloud_tol``), the rounding of the transformed data
    when the proxy formed them, the map back ``Rζ + r`` and the proxy's own products. With the
    paper's keys the key's ``κ(R)`` enters once through ``‖R⁻ᵀ‖∞`` and once through the size of
    the transformed terms (``‖R‖‖ζ‖ ≥ ‖r‖``), i.e. the tolerance scales like ``κ(R)²·‖H‖‖r‖``: the
    accuracy the transformed data themselves allow (see :mod:`mpc_privacy_cloud.qp.refine`).
    """

    def __init__(self, H: ArrayLike, G: ArrayLike, key: DenseKey | None = None, *,
                 cloud_tol: float = CLOUD_TOL) -> None:
        H_ = np.asarray(H, dtype=np.float64)
        if H_.ndim != 2 or H_.shape[0] != H_.shape[1] or H_.shape[0] == 0:
            raise CertificateError(f"H must be square and non-empty, got shape {H_.shape}")
        nv = H_.shape[0]
        G_ = np.asarray(G, dtype=np.float64)
        G_ = G_.reshape(-1, nv) if G_.size else np.zeros((0, nv))
        nc = G_.shape[0]
        if not (np.isfinite(H_).all() and np.isfinite(G_).all()):
            raise CertificateError("H and G must be finite")
        H_ = 0.5 * (H_ + H_.T)
        eig = np.linalg.eigvalsh(H_)
        if not eig[0] > 0:
            raise CertificateError("H must be positive definite: the certificate proves uniqueness through H ≻ 0")
        if key is not None:
            if key.R.shape != (nv, nv) or key.r.shape != (nv,):
                raise CertificateError(f"the key does not fit a problem with {nv} variables")
            for name, v in (("perm", key.perm), ("row_scale", key.row_scale)):
                if v is not None and v.shape != (nc,):
                    raise CertificateError(f"the key's {name} does not fit a problem with {nc} rows")
            if key.row_scale is not None and not np.all(key.row_scale > 0):
                raise CertificateError("the key's row scaling must be positive")
        self._H, self._G, self._GT = H_, G_, np.ascontiguousarray(G_.T)
        self._key = key
        self.n_variables, self.n_constraints = nv, nc
        self.cloud_tol = float(cloud_tol)
        # -- model-only constants ------------------------------------------------------------
        self.mu = float(eig[0])  # λ_min(H): the strong-convexity modulus of the error bound
        self.cond_H = float(eig[-1] / eig[0])
        h_inf = _inf_norm(H_)
        g_inf = _inf_norm(G_)
        gt_inf = _inf_norm(G_.T)
        k = nv + nc + 2  # longest inner product of any step below (Gᵀλ has nc terms, Hz nv)
        gamma = PROBABILISTIC_LAMBDA * math.sqrt(k) * _U
        self._gamma = gamma
        self._h_inf, self._g_inf, self._gt_inf = h_inf, g_inf, gt_inf
        # -- key constants (once per key) ------------------------------------------------------
        if key is None:
            R = np.eye(nv)
            r = np.zeros(nv)
            d = np.ones(nc)
        else:
            R, r = np.asarray(key.R), np.asarray(key.r)
            d = np.ones(nc) if key.row_scale is None else np.asarray(key.row_scale)
        aR = np.abs(R)
        self.cond_R = float(np.linalg.cond(R))
        Rinv = np.linalg.inv(R)
        self._r_inf = _inf_norm(R)  # ‖R‖∞
        self._rr_inf = float(np.abs(r).max(initial=0.0))  # ‖r‖∞
        # ‖H̃‖∞, ‖G̃ᵀ‖∞ of the transformed data (the cloud's residual scale) and ‖Rᵀ‖∞
        H_t = R.T @ H_ @ R
        G_t = (G_ @ R) * d[:, None] if nc else np.zeros((0, nv))
        self._ht_inf = _inf_norm(H_t)
        self._gtt_inf = _inf_norm(G_t.T)
        self._rt_inf = _inf_norm(R.T)
        self._hr_inf = float(np.abs(H_ @ r).max(initial=0.0))  # ‖Hr‖∞ (f̃ = Rᵀ(q + Hr))
        # Rounding of the transformed data, carried to the plain gradient by R⁻ᵀ. Entrywise
        # |E_H| ≤ u·k|Rᵀ||H||R|, |E_f| ≤ u·k|Rᵀ|(|q| + |H||r|), |E_G| ≤ u·k·D|PG||R| (Higham Thm 3.5)
        # bound the worst case, but the rounding errors are independent and of either sign, and the
        # cloud — which does not know R — cannot align its residual with the rows of R⁻ᵀ. So the
        # i-th plain entry (R⁻ᵀv)ᵢ = Σⱼ (R⁻¹)ⱼᵢvⱼ is bounded by λ·sqrt(Σⱼ (R⁻¹)²ⱼᵢ vⱼ²) (Higham &
        # Mary, Thm 3.1) with vⱼ the bound of the j-th transformed entry; these root-sum-squares
        # are precomputed here (w_*), the worst-case products ‖R⁻ᵀ‖∞‖E‖∞‖ζ‖∞ would be ~10⁴× looser.
        Rinv2 = (Rinv**2).T  # (R⁻¹)²ⱼᵢ as a matrix acting on vⱼ²
        A_H = aR.T @ np.abs(H_) @ aR
        self._wH = math.sqrt(float((Rinv2 @ (A_H**2).sum(axis=1)).max()))  # E_Hζ, per ‖ζ‖∞
        self._wFq = math.sqrt(float((Rinv2 @ aR.sum(axis=0) ** 2).max()))  # |Rᵀ||q|, per ‖q‖∞
        self._wFr = math.sqrt(float((Rinv2 @ (aR.T @ (np.abs(H_) @ np.abs(r))) ** 2).max()))  # |Rᵀ||H||r|
        A_G = (np.abs(G_) @ aR) * d[:, None] if nc else np.zeros((0, nv))
        self._wG = math.sqrt(float((Rinv2 @ (A_G**2).sum(axis=0)).max())) if nc else 0.0  # E_Gᵀλ̃, per ‖λ̃‖∞
        self._wC = math.sqrt(float(Rinv2.sum(axis=1).max()))  # a residual bounded entrywise by 1
        # row scales of the cloud's primal certificate, in plain units (divided by dᵢ):
        # ‖G̃ᵢ‖₁/dᵢ ≤ ‖|G||R|‖∞ and |ẽᵢ|/dᵢ ≤ ‖e‖∞ + ‖|G||r|‖∞
        self._bG = _inf_norm(np.abs(G_) @ aR) if nc else 0.0
        self._br = float((np.abs(G_) @ np.abs(r)).max(initial=0.0)) if nc else 0.0
        self._d_max = float(d.max(initial=1.0))

    @property
    def key_conditioning(self) -> float:
        """``κ₂(R)`` of the key (1 for the non-affine mechanisms); the tolerances grow like its square."""
        return self.cond_R

    def tolerances(self, zeta_inf: float, lam_t_inf: float, z_inf: float, lam_inf: float,
                   q_inf: float, e_inf: float) -> tuple[float, float, float]:
        """``(stationarity_tol, primal_tol, complementarity_tol)`` for an answer of these sizes (∞-norms).

        Every term is a first-order bound of one rounding (or of the cloud's certified residual)
        carried to the plain residual; see the comments.
        """
        c, g = self.cloud_tol, self._gamma
        lam_p = PROBABILISTIC_LAMBDA
        # Stationarity. Rᵀ(Hz + q + Gᵀλ) = H̃ζ + f̃ + G̃ᵀλ̃ − (E_Hζ + E_f + E_Gᵀλ̃) up to the map-back
        # rounding, so g = R⁻ᵀ[cloud residual − data rounding] + H·δz + own rounding. The cloud
        # certifies every entry of its residual to c·(‖H̃‖∞‖ζ‖∞ + ‖f̃‖∞ + ‖G̃ᵀ‖∞‖λ̃‖∞); the data
        # rounding entries are u·(A_Hζ), u·|Rᵀ|(|q| + |H||r|), u·A_Gᵀλ̃ (see __init__).
        f_t = self._rt_inf * (q_inf + self._hr_inf)  # ≥ ‖f̃‖∞
        cloud = c * (self._ht_inf * zeta_inf + f_t + self._gtt_inf * lam_t_inf) * self._wC
        data = _U * (self._wH * zeta_inf + self._wFq * q_inf + self._wFr + self._wG * lam_t_inf)
        dz = g * (self._r_inf * zeta_inf + self._rr_inf)  # |fl(Rζ + r) − (Rζ + r)|
        own = g * (self._h_inf * z_inf + q_inf + self._gt_inf * lam_inf) + self._gt_inf * _U * lam_inf
        stat_tol = lam_p * (cloud + data) + self._h_inf * dz + own
        # Primal feasibility (plain row = transformed row / dᵢ). The cloud certifies
        # (G̃ζ − ẽ)ᵢ ≤ c·(‖G̃ᵢ‖₁‖ζ‖∞ + |ẽᵢ|); the data rounding of G̃ and ẽ is γ times the same scale;
        # then the map-back rounding through G and the proxy's own product Gz − e.
        row = self._bG * zeta_inf + e_inf + self._br
        prim_tol = (c + g) * row + self._g_inf * dz + g * (self._g_inf * z_inf + e_inf)
        # Complementarity. λᵢsᵢ equals the transformed λ̃ⱼs̃ⱼ (module docstring); the cloud certifies
        # max|λ̃ⱼs̃ⱼ| ≤ c‖λ̃‖∞·max_j(‖G̃ⱼ‖₁‖ζ‖∞ + |ẽⱼ|) ≤ c‖λ̃‖∞·d_max·row, and the proxy's sᵢ differs
        # from the transformed one by at most primal_tol.
        comp_tol = c * lam_t_inf * self._d_max * row + lam_inf * prim_tol
        return stat_tol, prim_tol, comp_tol

    def check(self, zeta: ArrayLike, duals: ArrayLike | None, q: ArrayLike, e: ArrayLike) -> Certificate:
        """Certify the cloud's ``(ζ, λ̃)`` for the plain data ``(q, e)`` (``q = Fᵀx₀``, ``e = W + Ox₀``).

        Never raises for a bad answer: a wrong size gives ``reason="malformed"``, non-finite
        entries ``"not_finite"``, missing duals (``None`` or empty with rows) ``"no_duals"``;
        otherwise the first failed condition among ``"dual_feasibility"``, ``"primal_feasibility"``,
        ``"stationarity"``, ``"complementarity"``. Wrong sizes of ``q``/``e`` (the proxy's own data)
        raise :class:`CertificateError`.
        """
        nv, nc = self.n_variables, self.n_constraints
        q_ = np.asarray(q, dtype=np.float64).reshape(-1)
        e_ = np.asarray(e, dtype=np.float64).reshape(-1)
        if q_.size != nv or e_.size != nc:
            raise CertificateError(f"q must have {nv} entries and e {nc}, got {q_.size} and {e_.size}")
        zeta_ = np.asarray(zeta, dtype=np.float64).reshape(-1)
        lam_t = None if duals is None else np.asarray(duals, dtype=np.float64).reshape(-1)
        inf = math.inf
        empty = np.zeros(0)

        def fail(reason: Reason, z: Array = empty, lam: Array = empty,
                 res: tuple[float, float, float, float] = (inf, inf, inf, inf),
                 tols: tuple[float, float, float] = (inf, inf, inf)) -> Certificate:
            return Certificate(False, reason, z, lam, *res, *tols, inf)

        if zeta_.size != nv:
            return fail("malformed")
        if lam_t is None or (lam_t.size == 0 and nc > 0):
            if not np.isfinite(zeta_).all():
                return fail("not_finite")
            z, _ = map_back(self._key, zeta_, None)
            return fail("no_duals", z)
        if lam_t.size != nc:
            return fail("malformed")
        if not (np.isfinite(zeta_).all() and np.isfinite(lam_t).all()):
            return fail("not_finite")
        z, lam = map_back(self._key, zeta_, lam_t)
        assert lam is not None
        # one pass over the data: H z, Gᵀλ, G z
        grad = self._H @ z + q_ + self._GT @ lam
        slack = e_ - self._G @ z
        stat = float(np.abs(grad).max(initial=0.0))
        primal = float(max(-slack.min(initial=0.0), 0.0))
        dual = float(max(-lam.min(initial=0.0), 0.0))
        comp = float(np.abs(lam * slack).max(initial=0.0))
        tols = self.tolerances(float(np.abs(zeta_).max(initial=0.0)), float(np.abs(lam_t).max(initial=0.0)),
                               float(np.abs(z).max(initial=0.0)), float(np.abs(lam).max(initial=0.0)),
                               float(np.abs(q_).max(initial=0.0)), float(np.abs(e_).max(initial=0.0)))
        res = (stat, primal, dual, comp)
        if dual > 0.0:  # exact: D > 0 and P keep the sign of every multiplier
            return fail("dual_feasibility", z, lam, res, tols)
        if not primal <= tols[1]:
            return fail("primal_feasibility", z, lam, res, tols)
        if not stat <= tols[0]:
            return fail("stationarity", z, lam, res, tols)
        if not comp <= tols[2]:
            return fail("complementarity", z, lam, res, tols)
        gap = float(lam @ np.maximum(slack, 0.0))
        bound = math.sqrt(2.0 * gap / self.mu + (float(np.linalg.norm(grad)) / self.mu) ** 2)
        return Certificate(True, "ok", z, lam, *res, *tols, bound)

    def __repr__(self) -> str:
        return f"<KKTCertifier nv={self.n_variables} nc={self.n_constraints} (key hidden)>"
