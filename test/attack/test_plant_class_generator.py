"""The plant-class generator (studies/plant_classes.py): every class has the property it names.

The attacks on these plants are tested in test_plant_classes.py (H3); here only the generator:
relative degree, minimality, box widths, pole structure, stability, determinism, refusals.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_privacy_attack.studies.plant_classes import (
    CLUSTER_GAP,
    PLANT_CLASSES,
    PlantClassError,
    make_plant,
    markov_parameters,
)
from mpc_privacy_cloud.mpc.lti import is_controllable, is_observable

SEEDS = range(6)
#: Eigenvalues of A = VΛV⁻¹ with κ(V) ≤ 4 are accurate to ~κ(V)·u·‖Λ‖ (≈ 1e-15); a defective pole
#: (Jordan block) only to ~√u ≈ 1e-8 (its eigenvalue condition is infinite), hence 1e-6 there.
EIG_TOL = 1e-10
JORDAN_TOL = 1e-6


def _rank(M: np.ndarray, rtol: float = 1e-9) -> int:
    s = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(s > rtol * s[0]))


@pytest.mark.parametrize("name", list(PLANT_CLASSES))
def test_every_class_is_deterministic_finite_and_has_its_shapes(name: str) -> None:
    for seed in SEEDS:
        g = make_plant(name, np.random.default_rng(seed))
        h = make_plant(name, np.random.default_rng(seed))
        M = g.model
        assert np.array_equal(M.A, h.model.A) and np.array_equal(M.C, h.model.C)
        n, m, p = PLANT_CLASSES[name].defaults
        assert (M.n, M.m, M.p) == (n, m, p) and g.plant_class == name
        assert np.all(np.isfinite([*M.u_min, *M.u_max, *M.y_min, *M.y_max]))
        assert np.all(M.u_min < 0) and np.all(M.u_max > 0) and np.all(M.y_min < 0) and np.all(M.y_max > 0)
        assert abs(np.linalg.det(M.A)) > 1e-8
        rho = np.max(np.abs(g.eigenvalues))
        if name == "marginally_stable":
            assert abs(rho - 1.0) < EIG_TOL
            assert np.sum(np.abs(np.abs(g.eigenvalues) - 1.0) < EIG_TOL) == 1
        else:
            assert rho < 1.0


@pytest.mark.parametrize("name", list(PLANT_CLASSES))
def test_relative_degree_and_minimality(name: str) -> None:
    for seed in SEEDS:
        g = make_plant(name, np.random.default_rng(seed))
        M = g.model
        h = markov_parameters(M.A, M.B, M.C, 3)
        scale = np.linalg.norm(M.C) * np.linalg.norm(M.B)
        zeros = {"cb_zero": 1, "cb_cab_zero": 2}.get(name, 0)
        assert g.relative_degree == zeros + 1
        for i in range(zeros):
            assert np.linalg.norm(h[i]) < 1e-12 * scale, (name, i)
        assert np.linalg.norm(h[zeros]) > 1e-3 * scale
        ctrb = np.hstack([np.linalg.matrix_power(M.A, i) @ M.B for i in range(M.n)])
        if name == "non_minimal":
            assert g.minimal_order == M.n - 1 and g.minimal_eigenvalues.size == M.n - 1
            assert _rank(ctrb) == M.n - 1 and is_observable(M.A, M.C)
            # the minimal part's spectrum is the spectrum of A without the uncontrollable mode
            d = np.abs(g.eigenvalues[:, None] - g.minimal_eigenvalues[None, :])
            assert np.all(d.min(axis=0) < EIG_TOL)
        else:
            assert g.minimal_order == M.n and is_controllable(M.A, M.B) and is_observable(M.A, M.C)
            assert np.array_equal(g.minimal_eigenvalues, g.eigenvalues)


def _coincidences(u: np.ndarray, y: np.ndarray) -> tuple[int, int, int]:
    """Pairs of equal widths: among inputs, among outputs, input–output."""
    def same(a: np.ndarray, b: np.ndarray, strict_upper: bool) -> int:
        eq = np.isclose(a[:, None], b[None, :], rtol=0, atol=1e-12)
        return int(np.triu(eq, 1).sum() if strict_upper else eq.sum())

    return same(u, u, True), same(y, y, True), same(u, y, False)


@pytest.mark.parametrize(("m", "p"), [(2, 2), (2, 3), (1, 2), (3, 2)])
def test_box_width_classes(m: int, p: int) -> None:
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        eq = make_plant("equal_widths", rng, m=m, p=p)
        assert np.allclose(eq.widths_u, 2.0) and np.allclose(eq.widths_y, 2.0)
        part = make_plant("partial_equal_widths", rng, m=m, p=p)
        assert _coincidences(part.widths_u, part.widths_y) == (0, 0, 1)
        assert np.isclose(part.widths_y[0], part.widths_u[-1])
        base = make_plant("random_stable", rng, m=m, p=p)
        assert _coincidences(base.widths_u, base.widths_y) == (0, 0, 0)
        asym = make_plant("asymmetric_boxes", rng, m=m, p=p)
        M = asym.model
        assert not np.allclose(M.u_min, -M.u_max) and not np.allclose(M.y_min, -M.y_max)
        assert _coincidences(asym.widths_u, asym.widths_y) == (0, 0, 0)


def test_pole_structure_classes() -> None:
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        rep = make_plant("repeated_poles", rng)
        lam = rep.eigenvalues
        d = np.abs(lam[:, None] - lam[None, :]) + np.eye(lam.size)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        assert d[i, j] < EIG_TOL
        assert _rank(rep.model.A - lam[i].real * np.eye(4)) == 2  # diagonalisable: two eigenvectors
        jor = make_plant("jordan_block", rng)
        lam = jor.eigenvalues
        d = np.abs(lam[:, None] - lam[None, :]) + np.eye(lam.size)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        assert d[i, j] < JORDAN_TOL
        mu = 0.5 * (lam[i] + lam[j]).real
        assert _rank(jor.model.A - mu * np.eye(4), rtol=1e-6) == 3  # defective: one eigenvector
        cl = make_plant("clustered_poles", rng)
        real = np.sort(cl.eigenvalues.real[np.abs(cl.eigenvalues.imag) < EIG_TOL])
        gaps = np.diff(real)
        assert np.sum(np.abs(gaps - CLUSTER_GAP) < 1e-9) >= 2
        cp = make_plant("complex_pairs", rng)
        assert np.all(np.abs(cp.eigenvalues.imag) > 1e-3)


@pytest.mark.parametrize(("name", "dims"), [
    ("cb_cab_zero", {"n": 2, "m": 1, "p": 1}),
    ("cb_zero", {"n": 3, "m": 2, "p": 2}),
    ("repeated_poles", {"m": 1}),
    ("random_stable_m_ne_p", {"m": 2, "p": 2}),
    ("jordan_block", {"n": 1}),
    ("nope", {}),
])
def test_impossible_classes_are_refused(name: str, dims: dict[str, int]) -> None:
    with pytest.raises(PlantClassError):
        make_plant(name, np.random.default_rng(0), **dims)
