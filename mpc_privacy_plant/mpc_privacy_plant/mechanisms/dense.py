"""Privacy mechanisms of the dense form (Sections 4 and 5 of the paper).

The plain problem is eq:com_form_without_const,
``min ½zᵀHz + x₀ᵀFz s.t. Gz ≤ W + Ox₀``. Each mechanism decides what the cloud sees:

============================  ======================================================
``plain`` / ``dense``         ``H``, ``G`` once; ``f = Fᵀx₀``, ``e = W + Ox₀`` per step (Thm 3)
``dense_full``                ``H``, ``F``, ``G``, ``W``, ``O`` once; ``x₀`` per step (Thm 2)
``permuted`` / ``dense_permuted``  ``H``, ``PG`` once; ``Fᵀx₀``, ``P(W + Ox₀)`` (Thm 4, 5)
``affine``                    eq:gen_aff / eq:comp_trans: ``H̃ = RᵀHR``, ``G̃ = GR``,
                              ``f̃ = Rᵀ(Fᵀx₀ + Hr)``, ``ẽ = W + Ox₀ − Gr`` (Prop 1)
``affine_permuted``           eq:gen_trans_param: as ``affine`` with ``P`` on the rows (Thm 6)
``affine_permuted_rekeyed``   Remark "Time-varying transformation": fresh ``(R, r, P)`` every
                              ``rekey_every`` instances
``affine_permuted_scaled``    defence against the exact-spectrum attack: ``G̃ = DPGR``,
                              ``ẽ = DP(W + Ox₀ − Gr)``, ``D = diag(d)``, ``d > 0`` secret
                              (log-uniform in [10⁻², 10²]); same feasible set and optimiser
``affine_permuted_scaled_rekeyed``  as the previous with a fresh ``(R, r, P, D)`` every instance
============================  ======================================================

Variants for the attacks of Section 4: ``send_F=True`` sends ``F`` once and ``x₀`` per step
instead of ``Fᵀx₀`` (Thm 4 "H and F known"); ``constrained=False`` drops the constraints
(the "no a priori bounds" case of Section 4.3; the plain reference is then unconstrained too).

Cloud-visible data are :class:`~mpc_privacy_cloud.protocol.QPStructure` (once per key epoch)
and :class:`~mpc_privacy_cloud.protocol.QPInstance` (per step), the protocol's dataclasses;
they hold nothing else. Both carry the epoch's public key identifier ``key_id``
(:func:`~mpc_privacy_plant.mechanisms.epochs.new_key_id`: OS entropy, never derived from a seed).
The proxy verifies the cloud's answer with :meth:`DenseMechanism.certify` (issue 15): the pair
``(ζ*, λ̃)`` is mapped back through the epoch's key and checked against the KKT conditions of
the plain problem (:class:`~mpc_privacy_plant.certificate.KKTCertifier`: one pass over the data,
no solve). :meth:`DenseMechanism.recover` maps ``ζ*`` back and, when ``refine`` is on, polishes
on the plain problem (:mod:`.refine`): the optional local computation.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.mpc.dense import DenseMPC
from mpc_privacy_cloud.protocol import QPInstance, QPStructure
from mpc_privacy_plant.errors import DenseMechanismError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.epochs import EpochBook, KeyIdentity, UnknownInstanceError
from mpc_privacy_plant.mechanisms.keys import (
    DenseKey,
    DistributionName,
    KeySpec,
    key_spec,
    make_rng,
    random_invertible,
    random_offset,
    random_permutation,
    random_row_scaling,
)
from mpc_privacy_plant.mechanisms.refine import KKTPolisher, RefineResult

if TYPE_CHECKING:
    from mpc_privacy_plant.certificate import Certificate, KKTCertifier

Array = NDArray[np.float64]
SendMode = Literal["f", "F", "full"]

__all__ = [
    "DENSE_VARIANTS",
    "Conditioning",
    "DenseMechanism",
    "DenseMechanismError",
    "DenseMechanismProtocol",
    "Recovered",
    "UnknownInstanceError",
    "relative_error",
]

log = logging.getLogger(__name__)


def relative_error(z: Array, z_ref: Array) -> float:
    """``‖z − z_ref‖₂ / max(1, ‖z_ref‖₂)`` — the solution-error measure of the issue."""
    z_ref = np.asarray(z_ref, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(z, dtype=np.float64) - z_ref)) / max(1.0, float(np.linalg.norm(z_ref)))


@dataclass(frozen=True)
class Conditioning:
    """Spectral condition numbers of the plain ``H`` and of the ``H̃`` the cloud sees."""

    cond_H: float
    cond_H_tilde: float


@dataclass(frozen=True)
class Recovered:
    """The proxy's answer for one instance.

    ``z`` ``(Nm,)`` the optimiser of the plain problem (polished when ``refine.refined``),
    ``u0`` ``(m,)`` its first block, ``z_raw`` the unpolished ``Rζ* + r``, ``refine`` the
    polish diagnostics (``None`` when polishing is off), ``key_id`` the identifier of the key
    the instance was issued under.
    """

    index: int
    epoch: int
    z: Array
    u0: Array
    z_raw: Array
    refine: RefineResult | None = field(default=None)
    key_id: int = 0

    @property
    def fallback(self) -> bool:
        """True when a polish was attempted but could not be certified."""
        return self.refine is not None and not self.refine.refined


class DenseMechanismProtocol(Protocol):
    """The proxy-side interface every dense mechanism offers."""

    name: str

    def structure(self) -> QPStructure: ...
    def instance(self, k: int, x_k: Array) -> QPInstance: ...
    def recover(self, instance_index: int, zeta: Array) -> Recovered: ...
    def rekey(self) -> QPStructure: ...


@dataclass(frozen=True)
class _Variant:
    affine: bool
    permute: bool
    send: SendMode
    rekey_default: int | None = None
    scale_rows: bool = False


#: Spread of the secret row scalings ``d`` of the ``*_scaled`` variants: log-uniform in
#: ``[1/spread, spread]`` (four decades; Clarabel's equilibration absorbs it, see the tests).
ROW_SCALE_SPREAD = 1e2

#: Flags of each dense mechanism name (see the module docstring).
DENSE_VARIANTS: dict[str, _Variant] = {
    "plain": _Variant(affine=False, permute=False, send="f"),
    "dense": _Variant(affine=False, permute=False, send="f"),
    "dense_full": _Variant(affine=False, permute=False, send="full"),
    "permuted": _Variant(affine=False, permute=True, send="f"),
    "dense_permuted": _Variant(affine=False, permute=True, send="f"),
    "affine": _Variant(affine=True, permute=False, send="f"),
    "affine_permuted": _Variant(affine=True, permute=True, send="f"),
    "affine_permuted_rekeyed": _Variant(affine=True, permute=True, send="f", rekey_default=1),
    "affine_permuted_scaled": _Variant(affine=True, permute=True, send="f", scale_rows=True),
    "affine_permuted_scaled_rekeyed": _Variant(affine=True, permute=True, send="f", rekey_default=1,
                                               scale_rows=True),
}


@dataclass
class _Epoch:
    key: DenseKey
    structure: QPStructure
    RtFt: Array | None  # Rᵀ Fᵀ  (nv, n)
    f0: Array | None  # Rᵀ H r  (nv,)
    e0: Array  # D P(W − G r)  (c,)  (D = I unless the variant scales rows)
    Oe: Array  # D P O  (c, n)
    certifier: KKTCertifier | None = None  # built at the epoch's first certificate


class DenseMechanism(KeyIdentity):
    """A dense-form mechanism (one of :data:`DENSE_VARIANTS`) for a plain :class:`DenseMPC`.

    Parameters: ``name``; ``mpc`` the plain problem (``model.dense(N)``); ``spec`` the key
    distribution; ``seed`` (``None`` = OS entropy); ``rekey_every`` (renew the key every that
    many instances; ``None`` = never, or the variant's default); ``send_F`` (send ``F`` and
    ``x₀`` instead of ``Fᵀx₀``, for the non-affine variants); ``constrained`` (``False``: drop
    all constraints); ``refine`` (polish answers on the plain problem).
    """

    def __init__(self, name: str, mpc: DenseMPC, *, spec: KeySpec | DistributionName = "paper", seed: int | None = None,
                 rekey_every: int | None = None, send_F: bool = False, constrained: bool = True,
                 refine: bool = True) -> None:
        if name not in DENSE_VARIANTS:
            raise DenseMechanismError(f"unknown dense mechanism {name!r}; known: {sorted(DENSE_VARIANTS)}")
        variant = DENSE_VARIANTS[name]
        send: SendMode = variant.send
        if send_F:
            if variant.affine:
                raise DenseMechanismError(f"{name}: send_F applies to the non-affine mechanisms only")
            if send == "f":
                send = "F"
        if rekey_every is None:
            rekey_every = variant.rekey_default
        if rekey_every is not None and rekey_every < 1:
            raise DenseMechanismError(f"rekey_every must be >= 1 or None, got {rekey_every}")
        self.name = name
        self.variant = variant
        self.send: SendMode = send
        self.spec = key_spec(spec) if isinstance(spec, str) else spec
        self._rng = make_rng(seed)
        self.N, self.n, self.m = mpc.N, mpc.n, mpc.m
        self.H = mpc.H
        self.F = mpc.F
        if constrained:
            self.G, self.W, self.O = mpc.G, mpc.W, mpc.O
        else:
            nv = mpc.H.shape[0]
            self.G, self.W, self.O = np.zeros((0, nv)), np.zeros(0), np.zeros((0, mpc.n))
        self.constrained = constrained
        self._polisher = KKTPolisher(self.H, self.G) if refine else None
        self._epochs: EpochBook[_Epoch] = EpochBook(name, rekey_every)
        self.rekey_seconds = self._epochs.rekey_seconds
        self.rekey()

    @property
    def rekey_every(self) -> int | None:
        """Instances per key epoch (``None`` = the key is never renewed)."""
        return self._epochs.rekey_every

    # -- keys -------------------------------------------------------------------------
    def _draw_key(self, epoch: int) -> DenseKey:
        """One key ``(R, r, P, d)`` of the variant (``R = I``, ``r = 0``, no ``P`` or ``d`` where it has none)."""
        nv, c = self.H.shape[0], self.G.shape[0]
        if self.variant.affine:
            R = random_invertible(nv, self.spec, self._rng)
            r = random_offset(nv, self.spec, self._rng)
        else:
            R, r = np.eye(nv), np.zeros(nv)
        perm = random_permutation(c, self._rng) if self.variant.permute else None
        d = random_row_scaling(c, self._rng, spread=ROW_SCALE_SPREAD) if self.variant.scale_rows else None
        return DenseKey(epoch, R, r, perm, d)

    def rekey(self) -> QPStructure:
        """Start a new key epoch (a fresh ``(R, r, P)``); returns the new :class:`QPStructure`.

        Computes ``H̃ = RᵀHR``, ``G̃ = PGR`` (``DPGR`` for the ``*_scaled`` variants) and the
        per-epoch parts of ``f̃`` and ``ẽ`` (eq:gen_trans_param). The previous epochs stay
        available for late answers.
        """
        return self._epochs.start(self._new_epoch).structure

    def _new_epoch(self, epoch: int, key_id: int) -> _Epoch:
        """Key epoch ``epoch`` (public identifier ``key_id``): a fresh key and what it transforms
        once (eq:gen_trans_param)."""
        c = self.G.shape[0]
        trivial = not (self.variant.affine or (self.variant.permute and c > 1))  # nothing random to renew
        key = self._epochs.fresh(lambda: self._draw_key(epoch), repeatable=trivial)
        R, r, perm = key.R, key.r, key.perm
        rows = perm if perm is not None else slice(None)
        H_t = R.T @ self.H @ R
        H_t = 0.5 * (H_t + H_t.T)
        G_t = (self.G @ R)[rows]
        e0 = (self.W - self.G @ r)[rows]
        Oe = self.O[rows]
        if key.row_scale is not None:  # D > 0 keeps {ζ : G̃ζ ≤ ẽ} and the optimiser unchanged
            G_t = key.row_scale[:, None] * G_t
            e0 = key.row_scale * e0
            Oe = key.row_scale[:, None] * Oe
        structure = QPStructure(
            mechanism=self.name, epoch=epoch, horizon=self.N, H=H_t, G=G_t,
            F=self.F if self.send in ("F", "full") else None,
            W=self.W if self.send == "full" else None,
            O=self.O if self.send == "full" else None, key_id=key_id,
        )
        RtFt = R.T @ self.F.T if self.send == "f" else None
        f0 = R.T @ (self.H @ r) if self.send == "f" else None
        return _Epoch(key, structure, RtFt, f0, e0, Oe)

    @property
    def epoch(self) -> int:
        """The current key epoch id."""
        return self._epochs.epoch

    def structure(self) -> QPStructure:
        """The current epoch's cloud-visible :class:`QPStructure`."""
        return self._epochs.current.structure

    def structure_of(self, instance_index: int) -> QPStructure:
        """The structure of the epoch instance ``instance_index`` was issued in (UnknownInstanceError)."""
        return self._epochs.lookup(instance_index)[0].structure

    # -- per step ---------------------------------------------------------------------
    def instance(self, k: int, x_k: Array) -> QPInstance:
        """Instance ``k`` for the state ``x_k`` ``(n,)``: rekeys first when the epoch is used up."""
        x = np.asarray(x_k, dtype=np.float64).reshape(-1)
        if x.size != self.n or not np.all(np.isfinite(x)):
            raise DenseMechanismError(f"x_k must be a finite vector of size {self.n}, got size {x.size}")
        if self._epochs.due():
            self.rekey()
        ep = self._epochs.issue(k, x)
        epoch, key_id = ep.structure.epoch, ep.structure.key_id
        if self.send == "full":
            return QPInstance(index=int(k), epoch=epoch, x0=x.copy(), key_id=key_id)
        e = ep.e0 + ep.Oe @ x
        if self.send == "F":
            return QPInstance(index=int(k), epoch=epoch, e=e, x0=x.copy(), key_id=key_id)
        assert ep.RtFt is not None and ep.f0 is not None
        return QPInstance(index=int(k), epoch=epoch, f=ep.RtFt @ x + ep.f0, e=e, key_id=key_id)

    def plain_data(self, x_k: Array) -> tuple[Array, Array]:
        """``(q, b) = (Fᵀx, W + Ox)`` of the plain problem (proxy-side reference)."""
        x = np.asarray(x_k, dtype=np.float64).reshape(-1)
        return self.F.T @ x, self.W + self.O @ x

    def recover(self, instance_index: int, zeta: Array) -> Recovered:
        """Map the cloud's ``ζ*`` ``(Nm,)`` of instance ``instance_index`` back: ``z = Rζ* + r``
        (eq:zi_star_F), then polish on the plain problem when enabled."""
        ep, x = self._epochs.lookup(instance_index)
        zeta = np.asarray(zeta, dtype=np.float64).reshape(-1)
        if zeta.size != self.H.shape[0]:
            raise DenseMechanismError(f"zeta must have {self.H.shape[0]} entries, got {zeta.size}")
        z_raw = ep.key.R @ zeta + ep.key.r
        ref: RefineResult | None = None
        z = z_raw
        if self._polisher is not None:
            q, b = self.plain_data(x)
            ref = self._polisher.polish(z_raw, q, b)
            z = ref.z
            if not ref.refined:
                log.warning("%s: instance %d: polish fell back (%s)", self.name, instance_index, ref.reason)
        return Recovered(index=int(instance_index), epoch=ep.structure.epoch, z=z, u0=z[: self.m].copy(),
                         z_raw=z_raw, refine=ref, key_id=ep.structure.key_id)

    def certifier_of(self, instance_index: int) -> KKTCertifier:
        """The KKT certifier of the epoch instance ``instance_index`` was issued in (built once per
        epoch: the key-dependent constants of its tolerances; UnknownInstanceError)."""
        from mpc_privacy_plant.certificate import KKTCertifier  # noqa: PLC0415 -- import cycle: certificate -> mechanisms.keys -> mechanisms/__init__ -> dense

        ep, _ = self._epochs.lookup(instance_index)
        if ep.certifier is None:
            ep.certifier = KKTCertifier(self.H, self.G, ep.key)
        return ep.certifier

    def certify(self, instance_index: int, zeta: Array, duals: Array | None) -> Certificate:
        """Certify the cloud's pair ``(ζ*, λ̃)`` of instance ``instance_index`` on the plain problem:
        ``z = Rζ* + r``, ``λ = PᵀDλ̃`` and the four KKT conditions with the tolerances of
        :class:`~mpc_privacy_plant.certificate.KKTCertifier` (the proxy's per-step work: matrix-vector
        products only). Never raises for a bad answer (see ``KKTCertifier.check``)."""
        certifier = self.certifier_of(instance_index)
        _, x = self._epochs.lookup(instance_index)
        q, b = self.plain_data(x)
        return certifier.check(zeta, duals, q, b)

    def conditioning(self) -> Conditioning:
        """Condition numbers of ``H`` and of the current ``H̃``."""
        return Conditioning(float(np.linalg.cond(self.H)), float(np.linalg.cond(self.structure().H)))

    def __repr__(self) -> str:
        return (f"<DenseMechanism {self.name} N={self.N} epoch={self.epoch} "
                f"distribution={self.spec.distribution} (key hidden)>")
