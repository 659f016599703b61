"""Secret keys of the privacy mechanisms and their random generation.

Two key families:

* :class:`DenseKey` ``(R, r, P)`` of eq:gen_aff / eq:gen_trans_param (dense form);
* :class:`SeparateKey` ``(T, F, G, S, r1, r2, r3)`` of eq:iso / eq:affine_tr, with the
  higher-dimensional ``(T̄, Ḡ, S̄)`` of eq:T_high and their left inverses, and the
  polynomial part ``F1`` of eq:nonlinear_input.

Key objects hold the proxy's secret and must never leave it: their ``repr``/``str``/
``format`` show shapes only, they refuse pickling, copying and ``__getstate__``, they
have ``__slots__`` (no ``__dict__`` for ``vars()``), and their arrays are read-only.

Distributions (:class:`KeySpec`):

* ``"paper"`` — every entry uniform in ``[−10³, 10³]`` (Section 6, "Affine transformation
  and permutation"); a draw whose condition number exceeds ``max_cond`` is redrawn,
  which guarantees invertibility in floating point.
* ``"orthogonal"`` — ``scale · Q · diag(s)`` with ``Q`` Haar-orthogonal and ``s``
  log-uniform in ``[κ^{-1/2}, κ^{1/2}]`` so ``cond ≤ κ = max_cond`` by construction;
  offsets uniform in ``[−offset_scale, offset_scale]``. Better conditioned (hence more
  accurate) at the price of a smaller key space.

Randomness comes from ``numpy.random.default_rng()`` (OS entropy) unless the user
passes a seed for a reproducible experiment.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Literal, NoReturn

import numpy as np
from numpy.typing import NDArray

# defined with the project's other errors (mpc_privacy_plant.errors)
from mpc_privacy_plant.errors import KeyGenerationError, KeySerialisationError, MechanismKeyError

Array = NDArray[np.float64]
DistributionName = Literal["paper", "orthogonal"]

__all__ = [
    "DenseKey",
    "KeyGenerationError",
    "KeySerialisationError",
    "KeySpec",
    "MechanismKeyError",
    "SecretMaterial",
    "SeparateKey",
    "key_spec",
    "make_rng",
    "random_full_column_rank",
    "random_invertible",
    "random_left_inverse",
    "random_matrix",
    "random_offset",
    "random_permutation",
    "random_row_scaling",
]

#: Maximum number of redraws before :class:`KeyGenerationError` is raised.
MAX_DRAWS = 100


@dataclass(frozen=True)
class KeySpec:
    """How keys are drawn.

    ``distribution``: ``"paper"`` or ``"orthogonal"`` (see module docstring).
    ``scale``: entry bound of the paper's distribution (10³) or the singular-value
    centre of the orthogonal one. ``offset_scale``: bound of offset entries
    (``r``, ``r1``, ``r2``, ``r3``). ``max_cond``: condition-number bound of every
    square / full-column-rank key matrix (rejection bound for ``"paper"``,
    construction bound κ for ``"orthogonal"``).
    """

    distribution: DistributionName = "paper"
    scale: float = 1e3
    offset_scale: float = 1e3
    max_cond: float = 1e6

    def __post_init__(self) -> None:
        if self.distribution not in ("paper", "orthogonal"):
            raise KeyGenerationError(
                f"unknown key distribution {self.distribution!r}; choose 'paper' or 'orthogonal'"
            )
        if not (self.scale > 0 and self.offset_scale >= 0 and self.max_cond >= 1):
            raise KeyGenerationError("scale must be > 0, offset_scale >= 0 and max_cond >= 1")


def key_spec(distribution: DistributionName | KeySpec = "paper") -> KeySpec:
    """Default :class:`KeySpec` of a distribution name.

    ``"paper"``: entries of matrices and offsets uniform in [−10³, 10³], cond ≤ 10⁶.
    ``"orthogonal"``: ``Q·diag(s)``, cond ≤ 10, singular values around 1, offsets in [−1, 1]
    (the size of the bounded inputs of the plant, so the offset does not swamp the solution).
    """
    if isinstance(distribution, KeySpec):
        return distribution
    if distribution == "paper":
        return KeySpec("paper", scale=1e3, offset_scale=1e3, max_cond=1e6)
    if distribution == "orthogonal":
        return KeySpec("orthogonal", scale=1.0, offset_scale=1.0, max_cond=10.0)
    raise KeyGenerationError(f"unknown key distribution {distribution!r}; choose 'paper' or 'orthogonal'")


def make_rng(seed: int | None = None) -> np.random.Generator:
    """Random generator: OS entropy when ``seed is None``, else reproducible from ``seed``."""
    return np.random.default_rng(seed)


def _haar_orthogonal(size: int, rng: np.random.Generator) -> Array:
    """Haar-distributed orthogonal matrix (QR of a Gaussian matrix with sign correction)."""
    Qm, Rm = np.linalg.qr(rng.standard_normal((size, size)))
    return Qm * np.sign(np.diag(Rm))


def _log_uniform_singular_values(count: int, spec: KeySpec, rng: np.random.Generator) -> Array:
    half = 0.5 * np.log(spec.max_cond)
    return spec.scale * np.exp(rng.uniform(-half, half, size=count))


def random_matrix(rows: int, cols: int, spec: KeySpec, rng: np.random.Generator) -> Array:
    """Unconstrained random matrix of shape ``(rows, cols)`` (e.g. the feedback ``F`` of eq:iso).

    ``"paper"``: entries uniform in ``[−scale, scale]``; ``"orthogonal"``: Gaussian entries
    with standard deviation ``scale/√cols`` (the same size as the orthogonal key matrices).
    """
    if spec.distribution == "paper":
        return rng.uniform(-spec.scale, spec.scale, size=(rows, cols))
    return rng.standard_normal((rows, cols)) * (spec.scale / np.sqrt(max(cols, 1)))


def random_invertible(size: int, spec: KeySpec, rng: np.random.Generator) -> Array:
    """Random invertible matrix ``(size, size)`` with ``cond₂ ≤ spec.max_cond``.

    Used for ``R`` (eq:gen_aff) and ``T``, ``G``, ``S`` (eq:iso). The paper's draw is
    rejected and redrawn while its condition number exceeds the bound.
    """
    return random_full_column_rank(size, size, spec, rng)


def random_full_column_rank(rows: int, cols: int, spec: KeySpec, rng: np.random.Generator) -> Array:
    """Random ``(rows, cols)`` matrix, ``rows ≥ cols``, full column rank with ``cond₂ ≤ max_cond``.

    The ``T̄``, ``Ḡ``, ``S̄`` of eq:T_high (square when ``rows == cols``).
    """
    if rows < cols or cols < 1:
        raise KeyGenerationError(f"need rows >= cols >= 1 for a full-column-rank key, got {rows}x{cols}")
    if spec.distribution == "orthogonal":
        Qm = _haar_orthogonal(rows, rng)[:, :cols]
        V = _haar_orthogonal(cols, rng)
        return (Qm * _log_uniform_singular_values(cols, spec, rng)) @ V.T
    for _ in range(MAX_DRAWS):
        M = rng.uniform(-spec.scale, spec.scale, size=(rows, cols))
        sv = np.linalg.svd(M, compute_uv=False)
        if sv[-1] > 0 and sv[0] / sv[-1] <= spec.max_cond:
            return M
    raise KeyGenerationError(
        f"no {rows}x{cols} key with condition number <= {spec.max_cond:g} in {MAX_DRAWS} draws"
    )


def random_left_inverse(M: Array, rng: np.random.Generator, *, spread: float = 1.0) -> Array:
    """A random left inverse ``Mˡ`` (``Mˡ M = I``) of a full-column-rank ``M`` ``(r, c)``.

    ``Mˡ = M⁺ + Z (I − M M⁺)`` with ``Z`` Gaussian scaled by ``spread·‖M⁺‖₂`` — every left
    inverse has this form, so the paper's "any left inverse" of eq:sys_T_high is drawn at
    random. For a square ``M`` this is ``M⁻¹``.
    """
    pinv = np.linalg.pinv(M)
    r, c = M.shape
    if r == c:
        return np.asarray(np.linalg.inv(M), dtype=np.float64)
    Z = rng.standard_normal((c, r)) * (spread * np.linalg.norm(pinv, 2))
    return pinv + Z @ (np.eye(r) - M @ pinv)


def random_offset(size: int, spec: KeySpec, rng: np.random.Generator) -> Array:
    """Offset vector ``(size,)`` with entries uniform in ``[−offset_scale, offset_scale]`` (``r`` of eq:gen_aff)."""
    return rng.uniform(-spec.offset_scale, spec.offset_scale, size=size)


def random_row_scaling(size: int, rng: np.random.Generator, *, spread: float = 10.0) -> Array:
    """Positive scalings ``(size,)`` log-uniform in ``[1/spread, spread]`` (rows of bound maps)."""
    return np.exp(rng.uniform(-np.log(spread), np.log(spread), size=size))


def random_permutation(size: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """Uniformly random permutation of ``range(size)``: row ``i`` of ``P`` is row ``perm[i]`` of ``I``."""
    return rng.permutation(size).astype(np.int64)


def _frozen(a: NDArray[Any] | None) -> NDArray[Any] | None:
    if a is None:
        return None
    a = np.asarray(a)
    out = np.array(a, dtype=np.float64 if a.dtype.kind == "f" else a.dtype, copy=True)
    out.flags.writeable = False
    return out


class SecretMaterial:
    """Base of every object that holds key material (the affine keys here, the Paillier key of
    :mod:`mpc_privacy_plant.encrypted.keys`): ``str``/``format`` give the ``repr``, which each
    subclass writes without values, and every serial form (pickle, ``copy``, ``deepcopy``,
    ``__getstate__``) raises :class:`KeySerialisationError`."""

    __slots__ = ()

    def __str__(self) -> str:
        return repr(self)

    def __format__(self, spec: str) -> str:
        return repr(self)

    def _refuse(self, *args: Any, **kwargs: Any) -> NoReturn:
        raise KeySerialisationError(f"{type(self).__name__} is secret key material and cannot be serialised")

    __reduce__ = _refuse
    __reduce_ex__ = _refuse
    __getstate__ = _refuse
    __setstate__ = _refuse
    __copy__ = _refuse
    __deepcopy__ = _refuse


class _Secret(SecretMaterial):
    """Base of the affine key objects: values are hidden from every textual or serial form."""

    __slots__ = ("epoch",)
    _fields: tuple[str, ...] = ()
    epoch: int

    def __init__(self, epoch: int, **arrays: NDArray[Any] | None) -> None:
        object.__setattr__(self, "epoch", int(epoch))
        for name in self._fields:
            object.__setattr__(self, name, _frozen(arrays.get(name)))

    def __setattr__(self, name: str, value: object) -> NoReturn:
        raise AttributeError(f"{type(self).__name__} is immutable")

    def _shape_text(self) -> str:
        parts = []
        for name in self._fields:
            value = getattr(self, name)
            if value is not None:
                parts.append(f"{name}:{'x'.join(str(s) for s in value.shape)}")
        return " ".join(parts)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} epoch={self.epoch} {self._shape_text()} (values hidden)>"

    def digest(self) -> bytes:
        """SHA-256 over the key's bytes: lets the proxy check that a new key never repeats an old one.

        Kept inside the proxy (it is derived from the key); never logged or sent.
        """
        h = hashlib.sha256()
        for name in self._fields:
            value = getattr(self, name)
            if value is not None:
                h.update(name.encode())
                h.update(np.ascontiguousarray(value).tobytes())
        return h.digest()

    def entries(self) -> Array:
        """All real-valued key entries concatenated (for leak tests; never for messages)."""
        vals = [np.asarray(getattr(self, n), dtype=np.float64).ravel() for n in self._fields
                if getattr(self, n) is not None and getattr(self, n).dtype.kind == "f"]
        return np.concatenate(vals) if vals else np.zeros(0)


class DenseKey(_Secret):
    """Key ``(R, r, P)`` of eq:gen_trans_param.

    ``R`` ``(Nm, Nm)`` invertible, ``r`` ``(Nm,)``, ``perm`` ``(c,)`` integer permutation with
    ``(P v)[i] = v[perm[i]]`` (``None`` when constraints are not permuted). ``R = I``, ``r = 0``
    stand for "no affine map" (permutation-only mechanisms). ``row_scale`` ``(c,)`` positive
    (``G̃ = D P G R`` with ``D = diag(row_scale)``, the row-scaled defence; ``None`` = no scaling).
    """

    __slots__ = ("R", "perm", "r", "row_scale")
    _fields = ("R", "r", "perm", "row_scale")
    R: Array
    r: Array
    perm: NDArray[np.int64] | None
    row_scale: Array | None

    def __init__(self, epoch: int, R: Array, r: Array, perm: NDArray[np.int64] | None,
                 row_scale: Array | None = None) -> None:
        super().__init__(epoch, R=R, r=r, perm=perm, row_scale=row_scale)


class SeparateKey(_Secret):
    """Key of the separate form: eq:iso, eq:affine_tr, eq:T_high, eq:nonlinear_input.

    Shapes: ``T`` ``(n̄, n)``, ``F`` ``(m̄, n)``, ``G`` ``(m̄, m)``, ``S`` ``(p̄, p)`` (square
    ``n̄ = n`` … in eq:iso), their left inverses ``T_l``, ``G_l``, ``S_l`` (the inverses in the
    square case), offsets ``r1`` ``(n̄,)``, ``r2`` ``(m̄,)``, ``r3`` ``(p̄,)`` (zero for the linear
    map) and the polynomial coefficients ``F1`` ``(m̄, z)`` of eq:nonlinear_input (``None``
    when the input map is affine).
    """

    __slots__ = ("F", "F1", "G", "G_l", "S", "S_l", "T", "T_l", "c_u", "c_y", "d_u", "d_y", "r1", "r2", "r3")
    _fields = ("T", "F", "G", "S", "T_l", "G_l", "S_l", "r1", "r2", "r3", "F1", "d_u", "d_y", "c_u", "c_y")
    T: Array
    F: Array
    G: Array
    S: Array
    T_l: Array
    G_l: Array
    S_l: Array
    r1: Array
    r2: Array
    r3: Array
    F1: Array | None
    d_u: Array
    d_y: Array
    c_u: Array
    c_y: Array

    def __init__(self, epoch: int, *, T: Array, F: Array, G: Array, S: Array,
                 T_l: Array, G_l: Array, S_l: Array, r1: Array, r2: Array, r3: Array,
                 d_u: Array, d_y: Array, c_u: Array, c_y: Array, F1: Array | None = None) -> None:
        super().__init__(epoch, T=T, F=F, G=G, S=S, T_l=T_l, G_l=G_l, S_l=S_l,
                         r1=r1, r2=r2, r3=r3, F1=F1, d_u=d_u, d_y=d_y, c_u=c_u, c_y=c_y)
