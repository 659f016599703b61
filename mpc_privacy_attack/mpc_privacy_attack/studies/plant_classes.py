"""Random plants by class: the plant generators of the attack tests and of ``mpc-privacy study``.

Each class names a property the attacks of :mod:`mpc_privacy_attack.attacks` must cope with
(issue 16's list): distinct, equal or partially equal box widths (the exact-spectrum attack separates
the rows of ``G̃`` by the widths of their boxes), ``m ≠ p``, asymmetric boxes, relative degree 2 and 3
(``CB = 0``, ``CB = CAB = 0``), repeated, clustered, defective (Jordan) and complex poles, a
marginally stable pole, and a non-minimal realisation (an uncontrollable mode: what the cloud can see
is the minimal part only, Lemma 1 — the Markov parameters ``CA^{i-1}B`` are those of the minimal
realisation).

``make_plant(name, rng, n=, m=, p=)`` returns a :class:`GeneratedPlant`: the
:class:`~mpc_privacy_plant.models.PlantModel` (ready for ``make_mechanism``) with its ground truth
(minimal order, relative degree, full and minimal spectra, box widths). Construction:
``A = V Λ V⁻¹`` with ``Λ`` block diagonal (real poles, 2 × 2 rotation blocks for complex pairs, a
Jordan block where asked) and ``V = U₁ diag(s) U₂`` (``U₁, U₂`` random orthogonal, ``s`` uniform in
``[0.5, 2]``, so ``κ(V) ≤ 4`` and the spectrum is well conditioned except where the class says
otherwise); ``B``, ``C`` standard normal, then projected for the relative-degree classes; a draw is
repeated until the class's controllability/observability property holds (PBH test,
:mod:`mpc_privacy_cloud.mpc.lti`). Cost ``Q = I, R = I, P = 0``; scenario: ``x0`` standard normal,
no disturbance. Deterministic given the generator ``rng``.

Pure numpy: no rclpy, no files.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_attack.errors import AttackError
from mpc_privacy_cloud.mpc.lti import is_controllable, is_observable
from mpc_privacy_plant.models import PlantModel, Scenario

Array = NDArray[np.float64]

__all__ = [
    "PLANT_CLASSES",
    "GeneratedPlant",
    "PlantClass",
    "PlantClassError",
    "class_names",
    "make_plant",
    "markov_parameters",
]

#: PBH tolerance of the draws (the default of random_stable_model): a mode this close to losing
#: controllability or observability is redrawn, so "minimal" plants are minimal with margin.
_PBH_RTOL = 1e-4
#: Draws tried per plant before giving up (each succeeds with probability close to one).
_MAX_TRIES = 200
#: Pole moduli of the stable classes.
_RADIUS = (0.3, 0.95)
#: Spacing of the clustered poles (relative to 1): close, but far above rounding (κ(V) ≤ 4 keeps
#: their eigenvalue condition numbers moderate).
CLUSTER_GAP = 1e-3


class PlantClassError(AttackError, ValueError):
    """Unknown plant class, or dimensions the class cannot have (e.g. ``CB = CAB = 0`` needs ``n > 2m``)."""


@dataclass(frozen=True, eq=False)
class GeneratedPlant:
    """A random plant of one class with its ground truth.

    ``model``: the plant (``A (n, n)``, ``B (n, m)``, ``C (p, n)``, bounds, cost, scenario).
    ``minimal_order``: order of a minimal realisation of ``(A, B, C)`` (``n`` unless ``non_minimal``).
    ``relative_degree``: ``1 +`` the number of leading zero Markov parameters ``C A^{i-1} B``.
    ``eigenvalues``: spectrum of ``A`` (all ``n``); ``minimal_eigenvalues``: spectrum of the minimal
    part, the only one the cloud's data determine (Lemma 1). ``widths_u``, ``widths_y``: box widths
    ``u_max − u_min``, ``y_max − y_min``.
    """

    model: PlantModel
    plant_class: str
    minimal_order: int
    relative_degree: int
    eigenvalues: NDArray[np.complex128]
    minimal_eigenvalues: NDArray[np.complex128]
    widths_u: Array
    widths_y: Array


@dataclass(frozen=True)
class PlantClass:
    """A named plant generator: ``build(rng, n, m, p) -> GeneratedPlant``; ``defaults = (n, m, p)``."""

    name: str
    description: str
    defaults: tuple[int, int, int]
    build: Callable[[np.random.Generator, int, int, int], GeneratedPlant]


# -- building blocks -------------------------------------------------------------------------------


def _rotation(r: float, th: float) -> Array:
    return r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def _block_diag(blocks: list[Array]) -> Array:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i:i + k, i:i + k] = b
        i += k
    return out


def _random_blocks(rng: np.random.Generator, n: int, *, complex_share: float = 0.5) -> list[Array]:
    """Real poles (random sign) and complex pairs, moduli uniform in :data:`_RADIUS`."""
    blocks: list[Array] = []
    k = 0
    while k < n:
        r = float(rng.uniform(*_RADIUS))
        if k + 1 < n and rng.random() < complex_share:
            blocks.append(_rotation(r, float(rng.uniform(0.1, np.pi - 0.1))))
            k += 2
        else:
            blocks.append(np.array([[r * float(rng.choice([-1.0, 1.0]))]]))
            k += 1
    return blocks


def _similarity(rng: np.random.Generator, n: int) -> Array:
    """``V = U₁ diag(s) U₂`` with ``s ∈ [0.5, 2]``: ``κ(V) ≤ 4``."""
    U1, _ = np.linalg.qr(rng.standard_normal((n, n)))
    U2, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return U1 @ np.diag(rng.uniform(0.5, 2.0, n)) @ U2


def _conjugate(V: Array, Lam: Array) -> Array:
    return V @ Lam @ np.linalg.inv(V)


def _distinct_widths(rng: np.random.Generator, k: int, base: float) -> Array:
    """``k`` half-widths ``base + 0.5·(a permutation of 0…k−1) + U(0, 0.4)``: pairwise ≥ 0.1 apart."""
    return base + 0.5 * rng.permutation(k) + rng.uniform(0.0, 0.4, k)


def markov_parameters(A: Array, B: Array, C: Array, count: int) -> list[Array]:
    """``[C B, C A B, …, C A^{count−1} B]`` (Lemma 1's ``h(1) … h(count)``)."""
    out, M = [], B.copy()
    for _ in range(count):
        out.append(C @ M)
        M = A @ M
    return out


def _relative_degree(A: Array, B: Array, C: Array) -> int:
    scale = max(1.0, float(np.linalg.norm(C) * np.linalg.norm(B)))
    for i, h in enumerate(markov_parameters(A, B, C, A.shape[0] + 1)):
        if float(np.linalg.norm(h)) > 1e-12 * scale:
            return i + 1
    return A.shape[0] + 1  # zero transfer function (never generated)


def _finish(name: str, rng: np.random.Generator, A: Array, B: Array, C: Array, *, minimal_order: int,
            minimal_eigenvalues: NDArray[Any] | None = None, u_half: Array | None = None, y_half: Array | None = None,
            u_center: Array | None = None, y_center: Array | None = None) -> GeneratedPlant:
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    u_half = _distinct_widths(rng, m, 0.5) if u_half is None else np.asarray(u_half, dtype=np.float64)
    y_half = _distinct_widths(rng, p, 4.0) if y_half is None else np.asarray(y_half, dtype=np.float64)
    uc = np.zeros(m) if u_center is None else np.asarray(u_center, dtype=np.float64)
    yc = np.zeros(p) if y_center is None else np.asarray(y_center, dtype=np.float64)
    scen = Scenario(name="random", x0=np.asarray(rng.standard_normal(n), dtype=np.float64), disturbance_start=0,
                    disturbance_amplitude=np.zeros(m), disturbance_decay=1.0)
    model = PlantModel(name=f"{name}_n{n}_m{m}_p{p}", A=A, B=B, C=C, Q=np.eye(n), R=np.eye(m), P=np.zeros((n, n)),
                       u_min=uc - u_half, u_max=uc + u_half, y_min=yc - y_half, y_max=yc + y_half, Ts=1.0,
                       scenario=scen)
    eig = np.linalg.eigvals(A).astype(np.complex128)
    min_eig = eig if minimal_eigenvalues is None else np.asarray(minimal_eigenvalues, dtype=np.complex128)
    return GeneratedPlant(model=model, plant_class=name, minimal_order=int(minimal_order),
                          relative_degree=_relative_degree(A, B, C), eigenvalues=eig, minimal_eigenvalues=min_eig,
                          widths_u=model.u_max - model.u_min, widths_y=model.y_max - model.y_min)


def _draw(name: str, rng: np.random.Generator, n: int, m: int, p: int,
          spectrum: Callable[[np.random.Generator, int], Array],
          widths: Callable[[np.random.Generator, int, int], dict[str, Array]] | None = None) -> GeneratedPlant:
    """A minimal plant ``A = V Λ V⁻¹`` with ``Λ = spectrum(rng, n)``, ``B``, ``C`` standard normal."""
    for _ in range(_MAX_TRIES):
        A = _conjugate(_similarity(rng, n), spectrum(rng, n))
        B = rng.standard_normal((n, m))
        C = rng.standard_normal((p, n))
        if is_controllable(A, B, rtol=_PBH_RTOL) and is_observable(A, C, rtol=_PBH_RTOL):
            extra = widths(rng, m, p) if widths is not None else {}
            return _finish(name, rng, A, B, C, minimal_order=n, **extra)
    raise PlantClassError(f"{name}: no controllable and observable draw in {_MAX_TRIES} tries (n={n}, m={m}, p={p})")


def _check_dims(name: str, n: int, m: int, p: int, *, min_n: int = 1) -> None:
    if min(n, m, p) < 1 or n < min_n:
        raise PlantClassError(f"{name}: needs n >= {min_n}, m >= 1, p >= 1; got n={n}, m={m}, p={p}")


# -- the classes -----------------------------------------------------------------------------------


def _random_spectrum(rng: np.random.Generator, n: int) -> Array:
    return _block_diag(_random_blocks(rng, n))


def _random_stable(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("random_stable", n, m, p)
    return _draw("random_stable", rng, n, m, p, _random_spectrum)


def _random_stable_m_ne_p(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("random_stable_m_ne_p", n, m, p)
    if m == p:
        raise PlantClassError(f"random_stable_m_ne_p: needs m != p, got m = p = {m}")
    return _draw("random_stable_m_ne_p", rng, n, m, p, _random_spectrum)


def _equal_widths(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("equal_widths", n, m, p)
    return _draw("equal_widths", rng, n, m, p, _random_spectrum,
                 lambda r, m_, p_: {"u_half": np.ones(m_), "y_half": np.ones(p_)})


def _partial_widths(rng: np.random.Generator, m: int, p: int) -> dict[str, Array]:
    """Exactly one coincidence: the first output's width equals the last input's; every other width
    is distinct from all others (inputs ``< 0.9 + 0.5(m − 1)``, outputs ``≥ 4``)."""
    u = _distinct_widths(rng, m, 0.5)
    y = _distinct_widths(rng, p, 4.0)
    y[0] = u[-1]
    return {"u_half": u, "y_half": y}


def _partial_equal_widths(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("partial_equal_widths", n, m, p)
    return _draw("partial_equal_widths", rng, n, m, p, _random_spectrum, _partial_widths)


def _asymmetric(rng: np.random.Generator, m: int, p: int) -> dict[str, Array]:
    """Distinct widths, boxes not centred at 0 (``u_min ≠ −u_max``; the box still contains 0)."""
    u, y = _distinct_widths(rng, m, 0.5), _distinct_widths(rng, p, 4.0)
    return {"u_half": u, "y_half": y, "u_center": u * rng.uniform(-0.6, 0.6, m),
            "y_center": y * rng.uniform(-0.6, 0.6, p)}


def _asymmetric_boxes(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("asymmetric_boxes", n, m, p)
    return _draw("asymmetric_boxes", rng, n, m, p, _random_spectrum, _asymmetric)


def _relative_degree_class(name: str, zeros: int, rng: np.random.Generator, n: int, m: int,
                           p: int) -> GeneratedPlant:
    """``C A^i B = 0`` for ``i < zeros``: rows of ``C`` orthogonal to ``[B, AB, …, A^{zeros−1}B]``."""
    _check_dims(name, n, m, p)
    if n - zeros * m < p:
        raise PlantClassError(f"{name}: needs n - {zeros}m >= p for a C of full row rank; got n={n}, m={m}, p={p}")
    for _ in range(_MAX_TRIES):
        A = _conjugate(_similarity(rng, n), _random_spectrum(rng, n))
        B = rng.standard_normal((n, m))
        K = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(zeros)])
        Qk, _ = np.linalg.qr(K, mode="complete")
        null = Qk[:, K.shape[1]:]  # orthonormal basis of range(K)^⊥
        C = rng.standard_normal((p, null.shape[1])) @ null.T
        if is_controllable(A, B, rtol=_PBH_RTOL) and is_observable(A, C, rtol=_PBH_RTOL):
            return _finish(name, rng, A, B, C, minimal_order=n)
    raise PlantClassError(f"{name}: no controllable and observable draw in {_MAX_TRIES} tries")


def _cb_zero(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    return _relative_degree_class("cb_zero", 1, rng, n, m, p)


def _cb_cab_zero(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    return _relative_degree_class("cb_cab_zero", 2, rng, n, m, p)


def _repeated_spectrum(rng: np.random.Generator, n: int) -> Array:
    """A real pole of multiplicity 2 (diagonalisable), the rest random."""
    lam = float(rng.uniform(*_RADIUS)) * float(rng.choice([-1.0, 1.0]))
    return _block_diag([np.array([[lam]]), np.array([[lam]]), *_random_blocks(rng, n - 2)])


def _repeated_poles(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("repeated_poles", n, m, p, min_n=2)
    if m < 2 or p < 2:  # a diagonalisable double pole needs two inputs and two outputs (PBH)
        raise PlantClassError(f"repeated_poles: a double pole needs m >= 2 and p >= 2, got m={m}, p={p}")
    return _draw("repeated_poles", rng, n, m, p, _repeated_spectrum)


def _clustered_spectrum(rng: np.random.Generator, n: int) -> Array:
    """Three real poles :data:`CLUSTER_GAP` apart, the rest random."""
    k = min(3, n)
    lam = float(rng.uniform(0.5, 0.9))
    return _block_diag([np.array([[lam + i * CLUSTER_GAP]]) for i in range(k)] + _random_blocks(rng, n - k))


def _clustered_poles(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("clustered_poles", n, m, p, min_n=2)
    return _draw("clustered_poles", rng, n, m, p, _clustered_spectrum)


def _jordan_spectrum(rng: np.random.Generator, n: int) -> Array:
    """A 2 × 2 Jordan block ``[[λ, 1], [0, λ]]`` (defective: one eigenvector), the rest random."""
    lam = float(rng.uniform(*_RADIUS)) * float(rng.choice([-1.0, 1.0]))
    return _block_diag([np.array([[lam, 1.0], [0.0, lam]]), *_random_blocks(rng, n - 2)])


def _jordan_block(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("jordan_block", n, m, p, min_n=2)
    return _draw("jordan_block", rng, n, m, p, _jordan_spectrum)


def _complex_spectrum(rng: np.random.Generator, n: int) -> Array:
    """Complex pairs only (one real pole when ``n`` is odd)."""
    blocks = [_rotation(float(rng.uniform(*_RADIUS)), float(rng.uniform(0.1, np.pi - 0.1))) for _ in range(n // 2)]
    if n % 2:
        blocks.append(np.array([[float(rng.uniform(*_RADIUS))]]))
    return _block_diag(blocks)


def _complex_pairs(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("complex_pairs", n, m, p, min_n=2)
    return _draw("complex_pairs", rng, n, m, p, _complex_spectrum)


def _marginal_spectrum(rng: np.random.Generator, n: int) -> Array:
    """One pole at ``+1`` (an integrator), the rest stable."""
    return _block_diag([np.array([[1.0]]), *_random_blocks(rng, n - 1)])


def _marginally_stable(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    _check_dims("marginally_stable", n, m, p)
    return _draw("marginally_stable", rng, n, m, p, _marginal_spectrum)


def _non_minimal(rng: np.random.Generator, n: int, m: int, p: int) -> GeneratedPlant:
    """One uncontrollable (but observable) stable mode: ``Λ = diag(Λ₁, μ)`` and ``V⁻¹B = [B₁; 0]``.

    The minimal part is ``(Λ₁, B₁, C V[:, :n−1])`` of order ``n − 1``; ``μ`` is drawn at least 0.1
    away from every pole of ``Λ₁`` so the minimal spectrum is well defined.
    """
    _check_dims("non_minimal", n, m, p, min_n=2)
    for _ in range(_MAX_TRIES):
        Lam1 = _random_spectrum(rng, n - 1)
        lam1 = np.linalg.eigvals(Lam1)
        mu = float(rng.uniform(*_RADIUS)) * float(rng.choice([-1.0, 1.0]))
        if np.min(np.abs(lam1 - mu)) < 0.1:
            continue
        V = _similarity(rng, n)
        Bt = np.vstack([rng.standard_normal((n - 1, m)), np.zeros((1, m))])
        A = _conjugate(V, _block_diag([Lam1, np.array([[mu]])]))
        B = V @ Bt
        C = rng.standard_normal((p, n))
        C1 = C @ V[:, : n - 1]
        if (is_controllable(Lam1, Bt[: n - 1], rtol=_PBH_RTOL) and is_observable(Lam1, C1, rtol=_PBH_RTOL)
                and is_observable(A, C, rtol=_PBH_RTOL)):
            return _finish("non_minimal", rng, A, B, C, minimal_order=n - 1, minimal_eigenvalues=lam1)
    raise PlantClassError(f"non_minimal: no suitable draw in {_MAX_TRIES} tries")


PLANT_CLASSES: dict[str, PlantClass] = {c.name: c for c in (
    PlantClass("random_stable", "random Schur-stable MIMO, distinct box widths", (4, 2, 2), _random_stable),
    PlantClass("random_stable_m_ne_p", "random Schur-stable MIMO with m != p", (4, 2, 3), _random_stable_m_ne_p),
    PlantClass("equal_widths", "every input and output box of width 2", (4, 2, 2), _equal_widths),
    PlantClass("partial_equal_widths", "one output box as wide as one input box, all other widths distinct",
               (4, 2, 2), _partial_equal_widths),
    PlantClass("asymmetric_boxes", "boxes not centred at 0 (u_min != -u_max)", (4, 2, 2), _asymmetric_boxes),
    PlantClass("cb_zero", "relative degree 2: CB = 0, CAB != 0", (4, 2, 2), _cb_zero),
    PlantClass("cb_cab_zero", "relative degree 3: CB = CAB = 0", (4, 1, 1), _cb_cab_zero),
    PlantClass("repeated_poles", "a diagonalisable double real pole", (4, 2, 2), _repeated_poles),
    PlantClass("clustered_poles", f"three real poles {CLUSTER_GAP:g} apart", (4, 2, 2), _clustered_poles),
    PlantClass("jordan_block", "a 2x2 Jordan block (defective A)", (4, 2, 2), _jordan_block),
    PlantClass("complex_pairs", "complex-conjugate pole pairs only", (4, 2, 2), _complex_pairs),
    PlantClass("marginally_stable", "one pole at +1, the rest stable", (4, 2, 2), _marginally_stable),
    PlantClass("non_minimal", "one uncontrollable mode: minimal order n - 1", (4, 2, 2), _non_minimal),
)}


def class_names() -> tuple[str, ...]:
    """Names of every plant class, in the order of :data:`PLANT_CLASSES`."""
    return tuple(PLANT_CLASSES)


def make_plant(name: str, rng: np.random.Generator, *, n: int | None = None, m: int | None = None,
               p: int | None = None) -> GeneratedPlant:
    """A random plant of class ``name`` (see :data:`PLANT_CLASSES`); ``n, m, p`` default to the class's.

    Raises :class:`PlantClassError` for an unknown class or dimensions the class cannot have.
    """
    cls = PLANT_CLASSES.get(name)
    if cls is None:
        raise PlantClassError(f"unknown plant class {name!r}; known: {', '.join(PLANT_CLASSES)}")
    dn, dm, dp = cls.defaults
    return cls.build(rng, dn if n is None else int(n), dm if m is None else int(m), dp if p is None else int(p))
