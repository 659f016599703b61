"""The exact-spectrum attacks on plants whose leading Markov parameters vanish (issue 12).

With ``CB = 0`` (relative degree 2, e.g. an input delay) or ``CB = CAB = 0`` (relative degree
3) the output rows of 𝓖 at the first output times are zero: they carry no decision variable,
hold no information about R, and the attacks drop them (and their bounds) and recover spec(A)
from the remaining rows. In MIMO each output channel ``i`` has its own relative degree ``d_i``
(one channel with a zero row in ``CB``, another without).

Plants come from :func:`relative_degree_plant` (own generator: stable, minimal, at least one
complex eigenvalue pair, exact structural zeros or, after an orthogonal similarity, zeros up to
rounding). The cloud's view ``(G̃, ẽ_i)`` is built by the proxy's own mechanism code
(``make_mechanism``, paper keys); the attack never sees the key or the permutation. The score
reference is ``numpy.linalg.eigvals`` of the true A, matched by assignment, over the global sign
``λ ↦ −λ`` that the attack documents as unidentifiable (``eigenvalues_flipped``).

Tolerance (SPEC_TOL): the attack's Markov parameters carry the rounding of one solve with R̂,
≈ κ(R)·eps ≲ 1e-12 relative (κ(R) ≲ 1e4 for paper keys); Ho–Kalman amplifies it by at most
about s₁/s_n of the Hankel matrix (plants kept with s_n/s₁ ≥ MIN_HANKEL_RATIO = 1e-4), and an
eigenvalue moves by at most κ(V) (≤ 20 here) times the error of A, relative to |λ| ≥ 0.1: the
first-order bound is 1e-12·1e4·20·10 = 2e-6 (measured ≲ 1e-11).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from mpc_privacy_attack.attacks import AttackRefused
from mpc_privacy_attack.attacks.exact_spectrum import exact_spectrum_attack
from mpc_privacy_attack.attacks.exact_spectrum_scaled import scaled_exact_spectrum_attack
from mpc_privacy_attack.attacks.ho_kalman import block_hankel
from mpc_privacy_cloud.mpc.dense import markov_blocks
from mpc_privacy_cloud.mpc.lti import is_controllable, is_observable
from mpc_privacy_plant.mechanisms import make_mechanism
from mpc_privacy_plant.models import PlantModel, Scenario

Array = NDArray[np.float64]

SPEC_TOL = 2e-6  # first-order bound of the module docstring
MIN_HANKEL_RATIO = 1e-4  # s_n/s_1 of the exact Hankel matrix for which SPEC_TOL holds
MAX_EIGVEC_COND = 20.0
MIN_MODULUS = 0.1


def _level_sizes(m: int, p: int, degrees: list[int]) -> NDArray[np.intp]:
    """Least number of states per level in :func:`relative_degree_plant`."""
    D = max(degrees)
    read = D - np.asarray(degrees) + 1
    need = np.array([max(1, int(np.sum(read == lv)), min(m, p) if 1 < lv < D else 1) for lv in range(1, D + 1)])
    need[D - 1] = max(int(need[D - 1]), m)
    return need


def min_states(m: int, p: int, degrees: list[int]) -> int:
    """Least state order for which :func:`relative_degree_plant` can build the level structure."""
    return int(_level_sizes(m, p, degrees).sum())


def relative_degree_plant(rng: np.random.Generator, n: int, m: int, p: int, degrees: list[int], *,
                          rounded: bool = False, max_tries: int = 500) -> tuple[Array, Array, Array]:
    """A random stable minimal plant ``(A, B, C)`` whose output ``i`` has relative degree ``degrees[i]``.

    States are split in levels ``1 … D`` (``D = max(degrees)``); ``B`` acts on level ``D``
    only, output ``i`` reads level ``D − d_i + 1`` only, and ``A`` moves a state at most one
    level down per step (``A[a, b] = 0`` when ``level(a) < level(b) − 1``). Hence
    ``C_i A^k B = 0`` exactly for ``k < d_i − 1`` and, generically, ``C_i A^{d_i−1} B ≠ 0``:
    ``h_i(k) = 0`` for ``k < d_i`` (eq:markov). Levels are wide enough (``B``'s level holds ``m``
    states, a read level as many as the channels reading it, a middle level ``min(m, p)``) for a
    full-rank leading Markov parameter. ``A`` is scaled to a spectral radius in [0.6, 0.95];
    kept only with a complex eigenvalue pair (|Im| > 0.05), moduli ≥ MIN_MODULUS, eigenvalues
    apart by ≥ 0.05, eigenvector condition ≤ MAX_EIGVEC_COND, controllable and observable.
    ``rounded``: apply a random orthogonal similarity, so that the zeros hold up to rounding only.
    """
    D = max(degrees)
    read = D - np.asarray(degrees) + 1
    need = _level_sizes(m, p, degrees)
    if need.sum() > n:
        raise ValueError(f"n = {n} is too small for relative degrees {degrees} with m = {m}")
    for _ in range(max_tries):
        sizes = need + np.bincount(rng.integers(0, D, n - int(need.sum())), minlength=D)
        level = np.repeat(np.arange(1, D + 1), sizes)
        A = rng.standard_normal((n, n)) * (level[:, None] >= level[None, :] - 1)
        lam = np.linalg.eigvals(A)
        A = A * (rng.uniform(0.6, 0.95) / np.abs(lam).max())
        lam, V = np.linalg.eig(A)
        gaps = np.abs(lam[:, None] - lam[None, :]) + np.eye(n)
        if (not np.any(np.abs(lam.imag) > 0.05) or np.abs(lam).min() < MIN_MODULUS or gaps.min() < 0.05
                or np.linalg.cond(V) > MAX_EIGVEC_COND):
            continue
        B = rng.standard_normal((n, m)) * (level == D)[:, None]
        C = rng.standard_normal((p, n)) * (level[None, :] == read[:, None])
        if rounded:
            Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
            A, B, C = Q.T @ A @ Q, Q.T @ B, C @ Q
        if is_controllable(A, B, rtol=1e-4) and is_observable(A, C, rtol=1e-4):
            return A, B, C
    raise RuntimeError(f"no plant with relative degrees {degrees} found in {max_tries} tries")


def plant_model(A: Array, B: Array, C: Array, rng: np.random.Generator, *, u_max: Array | None = None,
                y_max: Array | None = None) -> PlantModel:
    """A :class:`PlantModel` for ``(A, B, C)``: symmetric boxes, input widths in [1, 3], outputs in [8, 12]."""
    n, m = B.shape
    p = C.shape[0]
    u_max = 0.5 + 0.5 * rng.permutation(m) + rng.uniform(0.0, 0.4, m) if u_max is None else u_max
    y_max = 4.0 + 0.5 * rng.permutation(p) + rng.uniform(0.0, 0.4, p) if y_max is None else y_max
    scen = Scenario(name="random", x0=rng.standard_normal(n), disturbance_start=0,
                    disturbance_amplitude=np.zeros(m), disturbance_decay=1.0)
    return PlantModel(name=f"reldeg_n{n}_m{m}_p{p}", A=A, B=B, C=C, Q=np.eye(n), R=np.eye(m), P=np.zeros((n, n)),
                      u_min=-u_max, u_max=u_max, y_min=-y_max, y_max=y_max, Ts=1.0, scenario=scen)


def cloud_view(model: PlantModel, N: int, instances: int, seed: int,
               mechanism: str = "affine_permuted") -> tuple[Array, list[Array]]:
    """``(G̃, [ẽ_i])`` of one key epoch of the proxy's mechanism, states uniform in [−2, 2]."""
    mech = make_mechanism(mechanism, model, N, distribution="paper", seed=seed)
    rng = np.random.default_rng(seed)
    es = [mech.instance(k, x).e for k, x in enumerate(rng.uniform(-2.0, 2.0, (instances, model.n)))]
    assert mech.epoch == 0  # one key for all instances
    return mech.structure().G, es


def spectrum_error(A: Array, est: object) -> float:
    """Largest relative eigenvalue error after matching by assignment, over the global sign.

    Reference: ``numpy.linalg.eigvals(A)``; a missing or extra eigenvalue scores ``inf``.
    """
    true = np.linalg.eigvals(A)
    e = np.asarray(est, dtype=np.complex128).reshape(-1)
    if e.size != true.size:
        return float("inf")

    def err(x: NDArray[np.complex128]) -> float:
        cost = np.abs(true[:, None] - x[None, :]) / np.abs(true)[:, None]
        r, c = linear_sum_assignment(cost)
        return float(cost[r, c].max())

    return min(err(e), err(-e))


def hankel_ratio(A: Array, B: Array, C: Array, N: int, n: int) -> float:
    """``s_n/s_1`` of the exact Hankel matrix of ``h(1 … N)`` (the split Ho–Kalman uses)."""
    s = np.linalg.svd(block_hankel(markov_blocks(A, B, C, N), N - N // 2, N // 2), compute_uv=False)
    return float(s[n - 1] / s[0]) if s.size >= n else 0.0


def well_posed(rng: np.random.Generator, n: int, m: int, p: int, degrees: list[int], N: int, *,
               rounded: bool = False) -> tuple[Array, Array, Array]:
    """A :func:`relative_degree_plant` whose identification at horizon N is well conditioned."""
    for _ in range(50):
        A, B, C = relative_degree_plant(rng, n, m, p, degrees, rounded=rounded)
        if hankel_ratio(A, B, C, N, n) >= MIN_HANKEL_RATIO:
            return A, B, C
    raise RuntimeError("no well-conditioned plant found")


def check_exact(res: Any, A: Array, degrees: list[int]) -> None:
    """The answer is right, verified by the attack itself, and reports the relative degrees."""
    assert res.preconditions["data_reproduced"]
    assert res.diagnostics["verification_residual"] < 1e-9  # measured ≲ 1e-13: rounding, not structure
    assert sorted(res.diagnostics["relative_degree"]) == sorted(degrees)
    assert res.diagnostics["dropped_zero_rows"] == 2 * sum(d - 1 for d in degrees)
    err = spectrum_error(A, res.estimates["eigenvalues"])
    assert err < SPEC_TOL, err
    np.testing.assert_array_equal(res.estimates["eigenvalues_flipped"], -res.estimates["eigenvalues"])


CASES = [  # (m, p, degrees): SISO and MIMO, m = p and m != p
    (1, 1, [2]), (2, 2, [2, 2]), (1, 3, [2, 2, 2]), (3, 2, [2, 2]),
    (1, 1, [3]), (2, 1, [3]), (2, 3, [3, 3, 3]),
]


@pytest.mark.parametrize("rounded", [False, True], ids=["exact_zeros", "rounded_zeros"])
@pytest.mark.parametrize(("m", "p", "degrees"), CASES)
def test_vanishing_leading_markov_parameters(m: int, p: int, degrees: list[int], rounded: bool) -> None:
    """CB = 0 & CAB ≠ 0, and CB = CAB = 0: the spectrum from the remaining rows, 3 instances and 1."""
    rng = np.random.default_rng(1000 * m + 100 * p + 10 * max(degrees) + rounded)
    n = max(4, min_states(m, p, degrees)) + int(rng.integers(0, 2))
    for N, instances in ((2 * n + 1, 3), (16, 1)):
        A, B, C = well_posed(rng, n, m, p, degrees, N, rounded=rounded)
        assert np.abs(markov_blocks(A, B, C, max(degrees) - 1)).max() < 1e-12  # the leading h(k) vanish
        G, es = cloud_view(plant_model(A, B, C, rng), N, instances, seed=int(rng.integers(2**31)))
        res = exact_spectrum_attack(G, es, N=N, n=n)
        check_exact(res, A, degrees)
        if instances == 1:
            assert res.diagnostics["separated_by"].startswith("bound_width")


@pytest.mark.parametrize(("m", "p", "degrees"), [(1, 2, [1, 2]), (2, 2, [2, 1]), (2, 3, [1, 3, 2]), (3, 2, [3, 1])])
def test_partial_relative_degree_mimo(m: int, p: int, degrees: list[int]) -> None:
    """One output channel with a zero row in CB (or CAB), another without: rows end at different times."""
    rng = np.random.default_rng(7000 + 10 * m + p)
    n = max(6, min_states(m, p, degrees))
    for N, instances in ((2 * n + 1, 3), (2 * n + 6, 1)):
        A, B, C = well_posed(rng, n, m, p, degrees, N)
        G, es = cloud_view(plant_model(A, B, C, rng), N, instances, seed=int(rng.integers(2**31)))
        check_exact(exact_spectrum_attack(G, es, N=N, n=n), A, degrees)
        if N > 2 * n + 1:
            # The order need not be given: the Hankel gap shows it (N > 2n+1 leaves the gap room).
            res = exact_spectrum_attack(G, es, N=N)
            assert res.diagnostics["order"] == n
            check_exact(res, A, degrees)


@pytest.mark.parametrize(("m", "p", "degrees"), [(1, 1, [2]), (2, 3, [3, 3, 3]), (2, 2, [1, 2])])
def test_row_scaled_variant(m: int, p: int, degrees: list[int]) -> None:
    """G̃ = DPGR: zero rows stay zero under D; with two or more instances the spectrum is recovered."""
    rng = np.random.default_rng(8000 + 10 * m + p)
    n = max(5, min_states(m, p, degrees))
    N = 2 * n + 2
    for rounded in (False, True):
        A, B, C = well_posed(rng, n, m, p, degrees, N, rounded=rounded)
        model = plant_model(A, B, C, rng)
        G, es = cloud_view(model, N, 3, seed=int(rng.integers(2**31)), mechanism="affine_permuted_scaled")
        check_exact(scaled_exact_spectrum_attack(G, es, N=N, n=n), A, degrees)
    # One instance per key: the structural split needs every time group {u_{t-1}, y_t} (m + p rows).
    A, B, C = well_posed(rng, n, 2, 2, [2, 2], N)
    G, es = cloud_view(plant_model(A, B, C, rng), N, 1, seed=5, mechanism="affine_permuted_scaled")
    with pytest.raises(AttackRefused) as info:
        scaled_exact_spectrum_attack(G, es, N=N, n=n)
    assert info.value.condition == "span_flag"


def test_refusals_name_the_missing_information() -> None:
    rng = np.random.default_rng(9)
    # CB = CAB = 0 and N = 2: every output row is zero, nothing is left to identify.
    A, B, C = relative_degree_plant(rng, 4, 1, 1, [3])
    G, es = cloud_view(plant_model(A, B, C, rng), 2, 3, seed=1)
    with pytest.raises(AttackRefused) as info:
        exact_spectrum_attack(G, es, N=2)
    assert info.value.condition == "relative_degree_identifiable"
    # Relative degrees 1 and 4 at N = 4: only one time step has a row of both channels, too few
    # to tell which channel the remaining rows belong to.
    A, B, C = relative_degree_plant(rng, 6, 1, 2, [1, 4])
    G, es = cloud_view(plant_model(A, B, C, rng), 4, 3, seed=2)
    with pytest.raises(AttackRefused) as info:
        exact_spectrum_attack(G, es, N=4)
    assert info.value.condition == "relative_degree_identifiable"
    # SISO n = 4 with CB = 0 at N = 7 < 2n+1: h(1) = 0 is known, but h(2 … 7) are too few.
    A, B, C = relative_degree_plant(rng, 4, 1, 1, [2])
    G, es = cloud_view(plant_model(A, B, C, rng), 7, 3, seed=3)
    with pytest.raises(AttackRefused) as info:
        exact_spectrum_attack(G, es, N=7, n=4)
    assert info.value.condition == "N >= 2n+1"


@pytest.mark.parametrize("degrees", [[1, 1], [2, 2], [1, 2]])
def test_wrong_order_is_refused_not_labelled_exact(degrees: list[int]) -> None:
    """Given an order below the true one, Ho–Kalman still returns n − 1 eigenvalues; the a-posteriori
    check (the realisation must reproduce G̃) refuses them instead of labelling them exact."""
    rng = np.random.default_rng(11 + sum(degrees))
    n, N = 5, 14
    A, B, C = well_posed(rng, n, 2, 2, degrees, N)
    G, es = cloud_view(plant_model(A, B, C, rng), N, 3, seed=4)
    with pytest.raises(AttackRefused) as info:
        exact_spectrum_attack(G, es, N=N, n=n - 1)
    # the Hankel matrix shows n modes (order_consistent), else the check refuses (data_reproduced)
    assert info.value.condition in ("order_consistent", "data_reproduced")
    check_exact(exact_spectrum_attack(G, es, N=N, n=n), A, degrees)


def test_random_sweep_has_no_wrong_exact_answer() -> None:
    """Random classes (relative degree 2, 3, mixed; exact/rounded zeros; 1 or 3 instances; n given
    or not; plain and row-scaled): every answer is right, every refusal is named."""
    rng = np.random.default_rng(2026)
    tally: Counter[str] = Counter()
    for _ in range(40):
        m, p = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        kind = str(rng.choice(["cb0", "cab0", "mixed"]))
        if kind == "mixed":
            p = max(p, 2)
            degrees = [1, int(rng.integers(2, 4)), *[int(d) for d in rng.integers(1, 4, p - 2)]]
        else:
            degrees = [2 if kind == "cb0" else 3] * p
        n = max(4, min_states(m, p, degrees)) + int(rng.integers(0, 2))
        N = int(rng.choice([2 * n + 1, 2 * n + 4]))
        A, B, C = well_posed(rng, n, m, p, degrees, N, rounded=bool(rng.random() < 0.3))
        scaled = bool(rng.random() < 0.3)
        G, es = cloud_view(plant_model(A, B, C, rng), N, int(rng.choice([1, 3])), seed=int(rng.integers(2**31)),
                           mechanism="affine_permuted_scaled" if scaled else "affine_permuted")
        attack = scaled_exact_spectrum_attack if scaled else exact_spectrum_attack
        try:
            res = attack(G, es, N=N, n=None if rng.random() < 0.3 else n)
        except AttackRefused as exc:
            assert exc.condition  # a named reason
            tally[f"refused:{exc.condition}"] += 1
            continue
        assert spectrum_error(A, res.estimates["eigenvalues"]) < SPEC_TOL, (kind, degrees, m, p, n, N)
        tally["exact"] += 1
    print(dict(tally))
    assert tally["exact"] >= 20  # the sweep must exercise the attack, not only its refusals
