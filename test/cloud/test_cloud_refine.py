"""Cloud-side active-set refinement (mpc_privacy_cloud.qp.refine, issue 15).

The refinement runs on the transformed QP the cloud holds, after either back-end, and must return
a certified primal-dual pair whose mapped-back primal ``Rζ + r`` is as accurate as the transformed
data allow: 1e−8 relative where ``2.2e−16·κ(R)²·κ(H)`` (the rounding of ``H̃ = RᵀHR`` seen in the
plain problem) permits it. The reference is independent of the refinement: DAQP on the plain
problem, agreeing with Clarabel at eps 1e−12.
"""

from __future__ import annotations

import numpy as np
import pytest
from certificate_helpers import BACKENDS, MECHANISMS, case, cloud_answers, floor_indicator, relative
from qp_helpers import qp_with_known_kkt

from mpc_privacy_cloud.qp import make_qp_solver
from mpc_privacy_cloud.qp.refine import DEFAULT_TOL, CloudRefineError, CloudRefiner

#: The issue's accuracy goal for the mapped-back primal.
GOAL = 1e-8
#: Where the goal is out of reach: the measured cloud_error stays below ~20× the conditioning
#: indicator 2.2e−16·κ(R)²·κ(H) (ratio 1.7 … 17 over mechanisms, N = 5 … 100, seeds 1 … 3: the
#: rounding of H̃ is amplified through the offset r, which the indicator leaves out); 100× keeps
#: a margin and is still far below the raw interior-point error (1e−3 … 3e−2).
FLOOR_FACTOR = 100.0


@pytest.mark.parametrize("N", [5, 20, 50])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", MECHANISMS)
def test_refined_answer_is_certified_and_accurate(name: str, N: int, backend: str) -> None:
    c = case(name, N)
    worst_raw = worst = 0.0
    for k, (res, ans) in enumerate(cloud_answers(name, N, backend)):
        assert ans.certified, f"state {k}: {ans.reason}"
        assert max(ans.stationarity, ans.primal, ans.dual, ans.complementarity) <= DEFAULT_TOL
        assert np.all(ans.duals >= 0.0)
        z = c.key.R @ ans.zeta + c.key.r
        worst = max(worst, relative(z, c.z_ref[k]))
        worst_raw = max(worst_raw, relative(c.key.R @ res.x + c.key.r, c.z_ref[k]))
    allowed = max(GOAL, FLOOR_FACTOR * floor_indicator(c))
    print(f"{name} {backend} N={N}: raw {worst_raw:.1e} refined {worst:.1e} (allowed {allowed:.1e}, "
          f"κ(H̃) = {np.linalg.cond(c.structure.H):.1e})")
    assert worst <= allowed
    # the key drawn with this seed leaves the goal reachable at these horizons
    assert floor_indicator(c) <= GOAL
    assert worst <= GOAL


@pytest.mark.parametrize("name", ["affine_permuted", "affine_permuted_scaled"])
def test_refinement_reaches_the_floor_at_N100(name: str) -> None:
    c = case(name, 100, trajectory=2, random=2)
    solver = make_qp_solver("daqp", c.structure.H, c.structure.G, eps=1e-9)
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    allowed = max(GOAL, FLOOR_FACTOR * floor_indicator(c))
    for k, (f_t, e_t) in enumerate(c.cloud):
        res = solver.solve(f_t, e_t)
        ans = refiner.refine(res.x, res.y, f_t, e_t)
        assert ans.certified, ans.reason
        assert relative(c.key.R @ ans.zeta + c.key.r, c.z_ref[k]) <= allowed


def test_interior_point_answer_needs_the_refinement() -> None:
    """Clarabel's raw answer is not a certified pair of the transformed QP; the refined one is."""
    c = case("affine_permuted", 20)
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    for (res, ans), (f_t, e_t) in zip(cloud_answers("affine_permuted", 20, "clarabel"), c.cloud, strict=True):
        raw = refiner.residuals(res.x, res.y, f_t, e_t)
        assert max(raw) > DEFAULT_TOL
        assert ans.certified


def test_known_kkt_point_recovered_from_a_poor_start() -> None:
    rng = np.random.default_rng(7)
    H, G, q, b, x_star, y_star = qp_with_known_kkt(rng, 12, 30, 5)
    refiner = CloudRefiner(H, G)
    # a start far off, no duals: the loop still finds the active set (the polish is global here)
    for z0, y0 in ((x_star + 0.3 * rng.standard_normal(12), None), (np.zeros(12), None),
                   (x_star + 1e-6, y_star + 1e-6)):
        ans = refiner.refine(z0, y0, q, b)
        assert ans.certified, ans.reason
        assert np.allclose(ans.zeta, x_star, rtol=0, atol=1e-10)
        assert np.allclose(ans.duals, y_star, rtol=0, atol=1e-10)
        assert np.all(ans.duals[5:] == 0.0)  # exact zeros off the active set


def test_unconstrained_and_empty_rows() -> None:
    rng = np.random.default_rng(3)
    H, _, q, _, _, _ = qp_with_known_kkt(rng, 6, 1, 0)
    refiner = CloudRefiner(H, np.zeros((0, 6)))
    ans = refiner.refine(np.zeros(6), None, q, np.zeros(0))
    assert ans.certified and ans.active == 0
    assert np.allclose(H @ ans.zeta, -q, atol=1e-12)


def test_bad_answers_and_inputs() -> None:
    rng = np.random.default_rng(5)
    H, G, q, b, x_star, _ = qp_with_known_kkt(rng, 8, 16, 3)
    refiner = CloudRefiner(H, G)
    nan = refiner.refine(np.full(8, np.nan), None, q, b)
    # a non-finite back-end answer: restart from the empty set, the answer is still certified
    assert nan.certified and np.allclose(nan.zeta, x_star, atol=1e-10)
    bad_data = refiner.refine(x_star, None, np.full(8, np.inf), b)
    assert not bad_data.certified and bad_data.reason == "instance data not finite"
    with pytest.raises(CloudRefineError):
        refiner.refine(np.zeros(7), None, q, b)
    with pytest.raises(CloudRefineError):
        refiner.refine(np.zeros(8), np.zeros(3), q, b)
    with pytest.raises(CloudRefineError):
        CloudRefiner(-np.eye(3), np.zeros((0, 3)))
    with pytest.raises(CloudRefineError):
        CloudRefiner(np.ones((2, 3)), np.zeros((0, 3)))


def test_infeasible_instance_is_not_certified() -> None:
    G = np.array([[1.0], [-1.0]])
    refiner = CloudRefiner(np.eye(1), G)
    ans = refiner.refine(np.zeros(1), None, np.zeros(1), np.array([-1.0, -1.0]))  # x ≤ −1 and x ≥ 1
    assert not ans.certified
    assert ans.reason


def test_degenerate_active_sets() -> None:
    """A weakly active row (slack 0, multiplier 0) and a duplicated active row (dependent KKT rows)."""
    rng = np.random.default_rng(9)
    H, G, q, b, x_star, _ = qp_with_known_kkt(rng, 10, 20, 3)
    b = b.copy()
    b[10] = G[10] @ x_star  # weakly active: on the boundary with a zero multiplier
    G2 = np.vstack([G, G[0]])  # row 0 twice: the KKT matrix of the active set is singular
    b2 = np.append(b, b[0])
    for Gm, bm in ((G, b), (G2, b2)):
        refiner = CloudRefiner(H, Gm)
        for y0 in (None, np.ones(Gm.shape[0])):
            ans = refiner.refine(x_star + 1e-3 * rng.standard_normal(10), y0, q, bm)
            assert ans.certified, ans.reason
            assert np.allclose(ans.zeta, x_star, rtol=0, atol=1e-9)
