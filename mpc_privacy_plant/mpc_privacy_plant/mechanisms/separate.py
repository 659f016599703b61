"""Privacy mechanisms of the separate form (Section 3), proxy side.

All variants are one map of the plant's signals (bold = key):

    x̃ = 𝐓x + 𝐫₁,   ũ = 𝐅x + 𝐅₁Z(x) + 𝐆u + 𝐫₂ (+ 𝐛_k),   ỹ = 𝐒y + 𝐫₃

=============================  ===================================================================
``separate``                   eq:iso, square ``T, G, S``; (Ã, B̃, C̃) eq:lin_transformed, M̃, P̃
                               eq:mod_cost with L of eq:L_form_tr (Theorem 1)
``separate_affine``            eq:affine_tr with offsets r1, r2, r3: eq:aff_tr_system, eq:aff_tr_cost
``separate_lifted``            eq:T_high: T̄ (n̄×n), Ḡ (m̄×m), S̄ (p̄×p) with random left inverses,
                               eq:sys_T_high, eq:cost_T_high, eq:M_tilde_high (Corollary 2)
``separate_rekeyed``           Remark "Time-varying high dimensional affine transformations": eq:iso
                               with a fresh (T_k, F_k, G_k, S_k) every ``rekey_every`` steps (default 1)
``separate_lifted_rekeyed``    the same remark with the lifted, affine map
``polynomial``                 eq:nonlinear_input: ũ = f(x) + Gu, f(x) = r2 + Fx + F1 Z(x) (degree d)
``structured_noise``           eq:high_C_input: lifted map with F̄ = 0; per step a random component
                               in ker T̄ˡ is added to x̃_k, and :meth:`SeparateMechanism.encode_input`
                               gives ũ = Ḡu + b_k with b_k ∈ ker Ḡˡ (eq:lin_trans_high)
=============================  ===================================================================

Caveats of the paper respected by the key generation: ``F`` keeps the effective pair
``(A − BGˡF, C)`` — hence ``(Ã, C̃)`` — observable (Remark "Loss of observability");
``block_diagonal=True`` forces ``F = 0`` (Remark "Treatment of side-knowledge": the cloud
expects a block-diagonal M). ``F`` is also shrunk until the spectral radius of
``A − BGˡF`` is at most ``max(1, ρ(A))·rho_margin``, so the cloud's condensed problem stays
well-posed over long horizons.

The cloud-visible objects are :class:`~mpc_privacy_cloud.mpc.separate.SeparateHandshake` and
:class:`~mpc_privacy_cloud.mpc.separate.SeparateInstance`; the proxy maps the cloud's ``ũ``
sequence back by eq:T_input along the plain model and polishes on the plain dense problem.

Certificates (issue 15, :meth:`SeparateMechanism.certify`). The proxy built the handshake, so it
knows the cloud's own dense QP in transformed coordinates (the same
:class:`~mpc_privacy_cloud.mpc.separate.SeparateCloudMPC`, built once per epoch from the
handshake: ``min ½vᵀH_cv + f_c(x̃_a)ᵀv s.t. G_cv ≤ e_c(x̃_a)``, ``x̃_a = [x̃_k; 1]``). It certifies
the cloud's ``(v, duals)`` on that QP (with ``v = ũ + K Z(x̃)``; ``v = ũ`` without monomials),
recomputes the predicted states from ``v`` itself (one product with ``𝒯, 𝒮``) and maps back by
eq:T_input. For the square variants the change of variables is a bijection, so the certified
optimum of the cloud's QP is the plain optimum. The lifted variants (``separate_lifted``,
``separate_lifted_rekeyed``, ``structured_noise``) leave ``H_c`` singular along ``ker Ḡˡ``: the
certificate's uniqueness argument and its tolerances need ``H_c ≻ 0``, so they are not certified
(:data:`UNCERTIFIABLE`) and the proxy keeps the local polish on for them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from itertools import product

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import DenseMPC
from mpc_privacy_cloud.mpc.lti import is_observable
from mpc_privacy_cloud.mpc.separate import SeparateCloudMPC, monomial_indices, monomials
from mpc_privacy_cloud.protocol import SeparateHandshake, SeparateInstance, SeparateSolution
from mpc_privacy_plant.errors import SeparateMechanismError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.dense import Recovered
from mpc_privacy_plant.mechanisms.epochs import EpochBook, KeyIdentity
from mpc_privacy_plant.mechanisms.keys import (
    DistributionName,
    KeyGenerationError,
    KeySpec,
    SeparateKey,
    key_spec,
    make_rng,
    random_full_column_rank,
    random_left_inverse,
    random_matrix,
    random_offset,
    random_row_scaling,
)
from mpc_privacy_plant.mechanisms.refine import KKTPolisher, RefineResult

Array = NDArray[np.float64]

__all__ = [
    "SEPARATE_VARIANTS",
    "UNCERTIFIABLE",
    "SeparateCertificate",
    "SeparateMechanism",
    "SeparateMechanismError",
    "handshake_from_key",
    "monomial_substitution",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Variant:
    lift: bool = False
    affine: bool = False
    polynomial: bool = False
    noise: bool = False
    rekey_default: int | None = None


@dataclass(frozen=True)
class SeparateCertificate:
    """Outcome of :meth:`SeparateMechanism.certify` (holds no key material).

    ``certified``/``reason`` as :class:`~mpc_privacy_plant.certificate.Certificate` (plus
    ``"uncertifiable"`` for the lifted variants, ``"malformed"`` for missing states of a polynomial
    answer); ``z`` the plain plan mapped back from the certified ``v`` (``None`` unless certified).
    """

    certified: bool
    reason: str
    z: Array | None = None


SEPARATE_VARIANTS: dict[str, _Variant] = {
    "separate": _Variant(),
    "separate_affine": _Variant(affine=True),
    "separate_lifted": _Variant(lift=True),
    "separate_rekeyed": _Variant(rekey_default=1),
    "separate_lifted_rekeyed": _Variant(lift=True, affine=True, rekey_default=1),
    "polynomial": _Variant(affine=True, polynomial=True),
    "structured_noise": _Variant(lift=True, noise=True),
}

#: Variants whose cloud QP has a singular Hessian (lifted inputs): no certificate, local polish.
UNCERTIFIABLE = frozenset(name for name, v in SEPARATE_VARIANTS.items() if v.lift)


class _PlainModel:
    """What the proxy needs of a PlantModel (A, B, C, Q, R, P and the bounds)."""

    A: Array
    B: Array
    C: Array
    Q: Array
    R: Array
    P: Array
    u_min: Array
    u_max: Array
    y_min: Array
    y_max: Array

    def __init__(self, model: object) -> None:
        for name in ("A", "B", "C", "Q", "R", "P", "u_min", "u_max", "y_min", "y_max"):
            setattr(self, name, np.asarray(getattr(model, name), dtype=np.float64))


def _finite_scale(lo: Array, hi: Array) -> float:
    """Size of the finite bounds (1 when there are none): the scale of the bound shifts."""
    finite = np.concatenate([lo[np.isfinite(lo)], hi[np.isfinite(hi)]])
    return float(np.abs(finite).max(initial=1.0))


def monomial_substitution(M: Array, degree: int) -> Array:
    """Matrix ``Π`` with ``Z(Mx) = Π Z(x)`` for a linear map ``M`` ``(n, n)`` (degrees 2 … d).

    Each monomial ``∏ⱼ (M[αⱼ]·x)`` is expanded as the outer product of the rows ``M[αⱼ]``
    and its entries are summed onto the sorted index tuples.
    """
    n = M.shape[0]
    idx = monomial_indices(n, degree)
    col = {t: i for i, t in enumerate(idx)}
    Pi = np.zeros((len(idx), len(idx)))
    for i, alpha in enumerate(idx):
        d = len(alpha)
        tensor = M[alpha[0]]
        for a in alpha[1:]:
            tensor = np.multiply.outer(tensor, M[a])
        for beta in product(range(n), repeat=d):
            Pi[i, col[tuple(sorted(beta))]] += tensor[beta]
    return Pi


def handshake_from_key(model: _PlainModel, key: SeparateKey, *, mechanism: str, degree: int, horizon: int,
                       key_id: int = 0) -> SeparateHandshake:
    """The transformed problem for ``key`` (eq:lin_transformed … eq:non_tr_cost), as a handshake
    for the horizon ``horizon`` labelled with the public key identifier ``key_id``.

    With ``[x; u] = L ψ``, ``ψ = [x̃; ũ; Z(x̃); 1]``::

        L = [[Tˡ, 0, 0, r_x], [−GˡFTˡ, Gˡ, −GˡF₁Π, r_u]],   r_x = −Tˡr₁,  r_u = −Gˡ(r₂ + F r_x)

    (eq:L_form_tr extended by the offsets of eq:affine_tr and the monomials of
    eq:nonlinear_input, ``Z(Tˡx̃) = ΠZ(x̃)``), the stage cost matrix is ``LᵀML`` with
    ``M = bdiag(Q, R)``, the dynamics ``[Ã, B̃, E_z, c_x] = T[A, B]L + [0, 0, 0, r₁]``, the
    outputs ``C̃ = SCTˡ``, ``c_y = SCr_x + r₃``, the terminal cost ``[Tˡ, r_x]ᵀP[Tˡ, r_x]``, the
    input bounds the ``u`` rows of ``L`` and the output bounds ``y = CTˡx̃ + Cr_x``; both bound
    maps are shifted by the key's ``c_u``, ``c_y`` and row-scaled by its positive ``d_u``, ``d_y``.
    """
    A, B, C = model.A, model.B, model.C
    n, m = B.shape
    nt, mt = key.T.shape[0], key.G.shape[0]
    Tl, Gl = key.T_l, key.G_l
    if key.F1 is not None:
        Pi = monomial_substitution(Tl, degree)
        EZu = -Gl @ key.F1 @ Pi
    else:
        EZu = np.zeros((m, 0))
    z = EZu.shape[1]
    r_x = -Tl @ key.r1
    r_u = -Gl @ (key.r2 + key.F @ r_x)
    L = np.zeros((n + m, nt + mt + z + 1))
    L[:n, :nt] = Tl
    L[:n, -1] = r_x
    L[n:, :nt] = -Gl @ key.F @ Tl
    L[n:, nt:nt + mt] = Gl
    L[n:, nt + mt:nt + mt + z] = EZu
    L[n:, -1] = r_u
    Mq = np.zeros((n + m, n + m))
    Mq[:n, :n], Mq[n:, n:] = model.Q, model.R
    M_t = L.T @ Mq @ L
    dyn = key.T @ np.hstack([A, B]) @ L
    dyn[:, -1] += key.r1
    LP = np.hstack([Tl, r_x[:, None]])
    du, dy = key.d_u, key.d_y
    return SeparateHandshake(
        mechanism=mechanism, epoch=key.epoch, degree=degree, horizon=int(horizon),
        A=dyn[:, :nt], B=dyn[:, nt:nt + mt], C=key.S @ C @ Tl,
        c_x=dyn[:, -1], c_y=key.S @ C @ r_x + key.r3, E_z=dyn[:, nt + mt:nt + mt + z],
        M=0.5 * (M_t + M_t.T), P=LP.T @ model.P @ LP,
        Ex=du[:, None] * L[n:, :nt], Eu=du[:, None] * L[n:, nt:nt + mt],
        EZ=du[:, None] * L[n:, nt + mt:nt + mt + z], e0=du * (L[n:, -1] + key.c_u),
        lo=du * (model.u_min + key.c_u), hi=du * (model.u_max + key.c_u),
        Cy=dy[:, None] * (C @ Tl), cy0=dy * (C @ r_x + key.c_y),
        y_lo=dy * (model.y_min + key.c_y), y_hi=dy * (model.y_max + key.c_y), key_id=int(key_id),
    )


class SeparateMechanism(KeyIdentity):
    """A separate-form mechanism (one of :data:`SEPARATE_VARIANTS`) for a plant model.

    Parameters: ``name``; ``model`` (a PlantModel: A, B, C, Q, R, P, bounds, ``dense(N)``);
    ``N`` the horizon (for the plain polish); ``spec``/``seed`` the key distribution and seed;
    ``rekey_every``; ``lift`` extra dimensions ``(n̄−n, m̄−m, p̄−p)`` of the lifted variants;
    ``degree`` of the polynomial map; ``block_diagonal`` forces ``F = 0``; ``refine`` polishes;
    ``rho_margin`` bounds the spectral radius of ``A − BGˡF`` (see module docstring).
    """

    def __init__(self, name: str, model: object, N: int, *, spec: KeySpec | DistributionName = "paper",
                 seed: int | None = None, rekey_every: int | None = None,
                 lift: tuple[int, int, int] = (2, 1, 1), degree: int = 2, block_diagonal: bool = False,
                 refine: bool = True, rho_margin: float = 1.05) -> None:
        if name not in SEPARATE_VARIANTS:
            raise SeparateMechanismError(f"unknown separate mechanism {name!r}; known: {sorted(SEPARATE_VARIANTS)}")
        self.variant = SEPARATE_VARIANTS[name]
        if rekey_every is None:
            rekey_every = self.variant.rekey_default
        if rekey_every is not None and rekey_every < 1:
            raise SeparateMechanismError(f"rekey_every must be >= 1 or None, got {rekey_every}")
        if self.variant.lift and min(lift) < 1:
            raise SeparateMechanismError(f"lift must add at least one dimension to x, u and y, got {lift}")
        if self.variant.polynomial and degree < 2:
            raise SeparateMechanismError(f"the polynomial map needs degree >= 2, got {degree}")
        self.name = name
        self.N = N
        self.plain = _PlainModel(model)
        self.n, self.m = self.plain.B.shape
        self.p = self.plain.C.shape[0]
        self.spec = key_spec(spec) if isinstance(spec, str) else spec
        self.lift = lift if self.variant.lift else (0, 0, 0)
        self.degree = degree if self.variant.polynomial else 1
        self.block_diagonal = block_diagonal
        self.rho_margin = rho_margin
        self._rng = make_rng(seed)
        self.dense_plain: DenseMPC = model.dense(N)  # type: ignore[attr-defined]
        self._polisher = KKTPolisher(self.dense_plain.H, self.dense_plain.G) if refine else None
        self._epochs: EpochBook[tuple[SeparateKey, SeparateHandshake]] = EpochBook(name, rekey_every)
        self._certifiers: dict[int, tuple[SeparateCloudMPC, object]] = {}  # epoch -> (cloud QP, certifier)
        self.rekey_seconds = self._epochs.rekey_seconds
        self.rekey()

    @property
    def rekey_every(self) -> int | None:
        """Instances per key epoch (``None`` = the key is never renewed)."""
        return self._epochs.rekey_every

    # -- keys -------------------------------------------------------------------------
    def _draw_F(self, G_l: Array) -> Array:
        A, B, C = self.plain.A, self.plain.B, self.plain.C
        mt = G_l.shape[1]
        if self.block_diagonal or self.variant.noise:
            return np.zeros((mt, self.n))
        rho_max = max(1.0, float(np.max(np.abs(np.linalg.eigvals(A))))) * self.rho_margin
        for _ in range(100):
            F = random_matrix(mt, self.n, self.spec, self._rng)
            for _shrink in range(60):
                Acl = A - B @ G_l @ F
                if np.max(np.abs(np.linalg.eigvals(Acl))) <= rho_max and is_observable(Acl, C):
                    return F
                F = 0.5 * F
        raise KeyGenerationError("no feedback F keeping (Ã, C̃) observable and the condensed problem well-posed")

    def _draw_key(self, epoch: int) -> SeparateKey:
        """One key of the variant: ``T, G, S`` with random left inverses, ``F``, offsets, bound maps."""
        dn, dm, dp = self.lift
        v = self.variant
        T = random_full_column_rank(self.n + dn, self.n, self.spec, self._rng)
        G = random_full_column_rank(self.m + dm, self.m, self.spec, self._rng)
        S = random_full_column_rank(self.p + dp, self.p, self.spec, self._rng)
        T_l = random_left_inverse(T, self._rng)
        G_l = random_left_inverse(G, self._rng)
        S_l = random_left_inverse(S, self._rng)
        F = self._draw_F(G_l)
        affine_x = v.affine and not v.polynomial  # eq:nonlinear_input keeps x̃ = Tx, ỹ = Sy
        r1 = random_offset(T.shape[0], self.spec, self._rng) if affine_x else np.zeros(T.shape[0])
        r2 = random_offset(G.shape[0], self.spec, self._rng) if v.affine else np.zeros(G.shape[0])
        r3 = random_offset(S.shape[0], self.spec, self._rng) if affine_x else np.zeros(S.shape[0])
        F1 = None
        if v.polynomial:
            nz = len(monomial_indices(self.n, self.degree))
            F1 = random_matrix(G.shape[0], nz, self.spec, self._rng)
        d_u = random_row_scaling(self.m, self._rng)
        d_y = random_row_scaling(self.p, self._rng)
        c_u = np.asarray(self._rng.uniform(-1.0, 1.0, self.m) * _finite_scale(self.plain.u_min, self.plain.u_max),
                         dtype=np.float64)
        c_y = np.asarray(self._rng.uniform(-1.0, 1.0, self.p) * _finite_scale(self.plain.y_min, self.plain.y_max),
                         dtype=np.float64)
        return SeparateKey(epoch, T=T, F=F, G=G, S=S, T_l=T_l, G_l=G_l, S_l=S_l, r1=r1, r2=r2, r3=r3,
                           d_u=d_u, d_y=d_y, c_u=c_u, c_y=c_y, F1=F1)

    def _new_epoch(self, epoch: int, key_id: int) -> tuple[SeparateKey, SeparateHandshake]:
        """Key epoch ``epoch``: a fresh key and its handshake, labelled ``key_id``."""
        key = self._epochs.fresh(lambda: self._draw_key(epoch))
        return key, handshake_from_key(self.plain, key, mechanism=self.name, degree=self.degree, horizon=self.N,
                                     key_id=key_id)

    def rekey(self) -> SeparateHandshake:
        """Start a new key epoch; returns its cloud-visible handshake."""
        return self._epochs.start(self._new_epoch)[1]

    @property
    def epoch(self) -> int:
        """The current key epoch id."""
        return self._epochs.epoch

    def handshake(self) -> SeparateHandshake:
        """The current epoch's handshake (transformed model, cost and bound maps)."""
        return self._epochs.current[1]

    def handshake_of(self, instance_index: int) -> SeparateHandshake:
        """The handshake of the epoch instance ``instance_index`` was issued in
        (UnknownInstanceError if it never was, or is too old)."""
        (_, hs), _ = self._epochs.lookup(instance_index)
        return hs

    # -- per step ---------------------------------------------------------------------
    def instance(self, k: int, x_k: Array) -> SeparateInstance:
        """``x̃_k = Tx_k + r₁`` (plus a random component in ``ker Tˡ`` for ``structured_noise``)."""
        x = np.asarray(x_k, dtype=np.float64).reshape(-1)
        if x.size != self.n or not np.all(np.isfinite(x)):
            raise SeparateMechanismError(f"x_k must be a finite vector of size {self.n}, got size {x.size}")
        if self._epochs.due():
            self.rekey()
        key, hs = self._epochs.issue(k, x)
        xt = key.T @ x + key.r1
        if self.variant.noise:
            xt = xt + self._kernel_noise(key.T_l, scale=float(np.abs(xt).max(initial=1.0)))
        return SeparateInstance(index=int(k), epoch=hs.epoch, x_tilde=xt, key_id=hs.key_id)

    def _kernel_noise(self, left_inverse: Array, *, scale: float) -> Array:
        """A random vector in ``ker(left_inverse)`` (the structured noise of eq:high_C_input)."""
        _, s, Vt = np.linalg.svd(left_inverse)
        rank = int(np.sum(s > s[0] * 1e-12))
        basis = Vt[rank:].T
        return basis @ self._rng.standard_normal(basis.shape[1]) * scale

    def encode_input(self, u: Array) -> Array:
        """eq:high_C_input: ``ũ = Ḡu + b_k`` with a fresh random ``b_k ∈ ker Ḡˡ`` (structured noise)."""
        key, _ = self._epochs[self.epoch]
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        gu = key.G @ u
        return gu + self._kernel_noise(key.G_l, scale=max(1.0, float(np.abs(gu).max(initial=1.0))))

    def decode_input(self, u_tilde: Array) -> Array:
        """``u = Ḡˡũ`` (removes the structured noise exactly)."""
        key, _ = self._epochs[self.epoch]
        return key.G_l @ np.asarray(u_tilde, dtype=np.float64).reshape(-1)

    def output_map(self, y: Array) -> Array:
        """``ỹ = S̄y + r₃`` (eq:T_output / eq:high_T_output)."""
        key, _ = self._epochs[self.epoch]
        return key.S @ np.asarray(y, dtype=np.float64).reshape(-1) + key.r3

    def transform_input(self, x: Array, u: Array) -> Array:
        """eq:T_input / eq:affine_tr / eq:nonlinear_input: ``ũ = Fx + F₁Z(x) + Gu + r₂`` (current key)."""
        key, _ = self._epochs[self.epoch]
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        ut = key.F @ x + key.G @ np.asarray(u, dtype=np.float64).reshape(-1) + key.r2
        if key.F1 is not None:
            ut = ut + key.F1 @ monomials(x, self.degree)
        return ut

    def inputs_from_transformed(self, key: SeparateKey, x0: Array, u_tilde: Array) -> Array:
        """eq:T_input inverted along the plain model: ``u_j = Gˡ(ũ_j − r₂ − Fx_j − F₁Z(x_j))``,
        ``x_{j+1} = Ax_j + Bu_j``; returns ``z = col(u_0 … u_{N−1})`` ``(Nm,)``."""
        A, B = self.plain.A, self.plain.B
        x = np.asarray(x0, dtype=np.float64)
        out = np.empty((u_tilde.shape[0], self.m))
        for j, ut in enumerate(u_tilde):
            w = ut - key.r2 - key.F @ x
            if key.F1 is not None:
                w = w - key.F1 @ monomials(x, self.degree)
            out[j] = key.G_l @ w
            x = A @ x + B @ out[j]
        return out.reshape(-1)

    def inputs_from_pair(self, key: SeparateKey, x_tilde: Array, u_tilde: Array) -> Array:
        """eq:T_input inverted with the cloud's predicted states: ``x_j = Tˡ(x̃_j − r₁)``,
        ``u_j = Gˡ(ũ_j − r₂ − Fx_j − F₁Z(x_j))``; returns ``col(u_0 … u_{N−1})`` ``(Nm,)``.

        Unlike :meth:`inputs_from_transformed` there is no recursion, so errors of the cloud's
        answer are not amplified along the horizon (they are by the polynomial map)."""
        X = (x_tilde[:-1] - key.r1) @ key.T_l.T
        W = u_tilde - key.r2 - X @ key.F.T
        if key.F1 is not None:
            W = W - np.array([monomials(x, self.degree) for x in X]) @ key.F1.T
        return (W @ key.G_l.T).reshape(-1)

    def recover(self, instance_index: int, solution: SeparateSolution | Array) -> Recovered:
        """Map the cloud's answer of an instance back to ``u`` and polish.

        ``solution``: a :class:`SeparateSolution` (inputs and predicted states; the states
        are used, :meth:`inputs_from_pair`) or the bare ``ũ`` sequence ``(N, m̄)``
        (:meth:`inputs_from_transformed`)."""
        (key, hs), x = self._epochs.lookup(instance_index)
        if isinstance(solution, SeparateSolution) and solution.key_id and solution.key_id != hs.key_id:
            raise SeparateMechanismError(f"instance {instance_index}: the answer is for another key "
                                         f"({solution.key_id:016x}, not {hs.key_id:016x})")
        u_t = solution.u_tilde if isinstance(solution, SeparateSolution) else np.asarray(solution, dtype=np.float64)
        u_t = np.asarray(u_t, dtype=np.float64).reshape(-1)
        if u_t.size != self.N * hs.m:
            raise SeparateMechanismError(f"the transformed input sequence must have {self.N * hs.m} entries")
        with np.errstate(all="ignore"):  # a broken answer gives inf/NaN here; the polish rejects it
            if isinstance(solution, SeparateSolution) and solution.x_tilde.shape == (self.N + 1, hs.n):
                z_raw = self.inputs_from_pair(key, solution.x_tilde, u_t.reshape(self.N, hs.m))
            else:
                z_raw = self.inputs_from_transformed(key, x, u_t.reshape(self.N, hs.m))
        z = z_raw
        ref: RefineResult | None = None
        if self._polisher is not None:
            ref = self._polisher.polish(z_raw, self.dense_plain.linear_term(x), self.dense_plain.rhs(x))
            z = ref.z
            if not ref.refined:
                log.warning("%s: instance %d: polish fell back (%s)", self.name, instance_index, ref.reason)
        return Recovered(index=int(instance_index), epoch=hs.epoch, z=z, u0=z[: self.m].copy(), z_raw=z_raw,
                         refine=ref, key_id=hs.key_id)

    def _certifier(self, hs: SeparateHandshake) -> tuple[SeparateCloudMPC, object]:
        """The cloud's QP of handshake ``hs`` and its certifier (once per epoch; the last 8 kept)."""
        from mpc_privacy_plant.certificate import CertificateError, KKTCertifier  # noqa: PLC0415 -- import cycle: certificate -> mechanisms -> separate

        entry = self._certifiers.get(hs.epoch)
        if entry is None:
            cloud = SeparateCloudMPC(hs, self.N)
            try:
                cert: object = KKTCertifier(cloud.dense.H, cloud.dense.G)
            except CertificateError:
                cert = None
            entry = (cloud, cert)
            self._certifiers[hs.epoch] = entry
            for old in sorted(self._certifiers)[:-8]:
                del self._certifiers[old]
        return entry

    def certify(self, instance_index: int, u_tilde: Array, states: Array | None, duals: Array | None,
                x_tilde: Array) -> SeparateCertificate:
        """Certify the cloud's answer of instance ``instance_index`` on the cloud's own QP (module
        docstring) and map the certified ``v`` back to the plain plan.

        ``x_tilde`` is the transformed state the proxy sent (with its structured noise, if any);
        ``states`` the cloud's predicted ``x̃`` (used only to form ``v`` of a polynomial answer).
        Never raises for a bad answer.
        """
        if self.name in UNCERTIFIABLE:
            return SeparateCertificate(False, "uncertifiable")
        (key, hs), _ = self._epochs.lookup(instance_index)
        cloud, certifier = self._certifier(hs)
        if certifier is None:
            return SeparateCertificate(False, "uncertifiable")
        u_t = np.asarray(u_tilde, dtype=np.float64).reshape(-1)
        if u_t.size != self.N * hs.m:
            return SeparateCertificate(False, "malformed")
        v = u_t
        if hs.z:  # v_j = ũ_j + K Z(x̃_j) along the cloud's predicted states
            st = None if states is None else np.asarray(states, dtype=np.float64).reshape(-1)
            if st is None or st.size != (self.N + 1) * hs.n or not np.isfinite(st).all():
                return SeparateCertificate(False, "malformed")
            X = st.reshape(self.N + 1, hs.n)
            with np.errstate(all="ignore"):
                v = (u_t.reshape(self.N, hs.m)
                     + np.array([cloud.K @ monomials(x, hs.degree) for x in X[:-1]])).reshape(-1)
        xa = np.append(np.asarray(x_tilde, dtype=np.float64).reshape(-1), 1.0)
        dense = cloud.dense
        out = certifier.check(v, duals, dense.linear_term(xa), dense.rhs(xa))  # type: ignore[attr-defined]
        if not out.certified:
            return SeparateCertificate(False, out.reason)
        # predicted states from the certified v (not the cloud's), then eq:T_input
        pred = (dense.T_cal @ xa + dense.S_cal @ out.z).reshape(self.N, hs.n + 1)[:, :-1]
        x_t = np.vstack([xa[:-1], pred])
        vv = out.z.reshape(self.N, hs.m)
        u_c = vv - np.array([cloud.K @ monomials(x, hs.degree) for x in x_t[:-1]]) if hs.z else vv
        return SeparateCertificate(True, "ok", self.inputs_from_pair(key, x_t, u_c))

    def __repr__(self) -> str:
        return (f"<SeparateMechanism {self.name} N={self.N} epoch={self.epoch} "
                f"distribution={self.spec.distribution} (key hidden)>")
