"""The row-scaled defence ``affine_permuted_scaled``: ``G̃ = DPGR``, ``ẽ = DP(W + Ox₀ − Gr)``.

``D = diag(d)``, ``d > 0`` secret, keeps the feasible set ``{ζ : G̃ζ ≤ ẽ}`` and hence the
optimiser, so the proxy's ``z = Rζ* + r`` and its KKT polish on the plain problem are
unchanged. References are the plain QP polished on the plain problem (as in
test_mechanisms_dense.py); tolerances are those of the issue (1e-6 for paper keys, 1e-9 for
orthogonal ones), which the polished plan meets with orders of margin (the polish is a KKT
solve of the plain problem, cond ≲ 1e4, rounding ≲ 1e-12).
"""

from __future__ import annotations

import numpy as np
import pytest
from mechanism_helpers import CertifiedPlain

from mpc_privacy_cloud.protocol import cloud_qp_data
from mpc_privacy_cloud.qp import ClarabelQPSolver, solve_qp
from mpc_privacy_plant.closed_loop import ControlStep, run_closed_loop
from mpc_privacy_plant.mechanisms import KKTPolisher, make_mechanism, relative_error
from mpc_privacy_plant.models import load_model

MODEL = load_model()
TOL = {"paper": 1e-6, "orthogonal": 1e-9}  # the bounds (see the module docstring)


def _polished_plain(N: int, x: np.ndarray) -> np.ndarray:
    mpc = MODEL.dense(N)
    q, b = mpc.linear_term(x), mpc.rhs(x)
    res = solve_qp(mpc.H, q, mpc.G, b)
    assert res.ok
    pr = KKTPolisher(mpc.H, mpc.G).polish(res.x, q, b)
    assert pr.refined
    return pr.z


class _Cloud:
    """Solves the transformed QP from cloud-visible data only (one solver per key epoch)."""

    def __init__(self) -> None:
        self.solvers: dict[int, ClarabelQPSolver] = {}

    def __call__(self, mech, k: int, x: np.ndarray) -> np.ndarray:
        inst = mech.instance(k, x)
        st = mech.structure()
        if st.epoch not in self.solvers:
            self.solvers = {st.epoch: ClarabelQPSolver(st.H, st.G)}
        _, q, _, b = cloud_qp_data(st, inst)
        res = self.solvers[st.epoch].solve(q, b)
        assert res.ok, res.status
        return res.x


@pytest.mark.parametrize("distribution", ["paper", "orthogonal"])
@pytest.mark.parametrize("N", [5, 20, 50])
@pytest.mark.parametrize("name", ["affine_permuted_scaled", "affine_permuted_scaled_rekeyed"])
def test_scaled_solution_matches_plain(name: str, N: int, distribution: str) -> None:
    mech = make_mechanism(name, MODEL, N, distribution=distribution, seed=21)
    cloud = _Cloud()
    rng = np.random.default_rng(3)
    for k, x in enumerate([MODEL.x0, *rng.uniform(-3, 3, (3, MODEL.n))]):
        rec = mech.recover(k, cloud(mech, k, x))
        assert rec.refine is not None and rec.refine.refined
        assert relative_error(rec.z, _polished_plain(N, x)) <= TOL[distribution]


def test_rows_are_scaled_not_paired() -> None:
    """G̃ = D·(P G R): the plain ± pairs are gone, and D cancels in the feasible set."""
    N = 20
    mech = make_mechanism("affine_permuted_scaled", MODEL, N, seed=5)
    ref = make_mechanism("affine_permuted", MODEL, N, seed=5)  # same (R, r, P) draws come first
    key = mech._epochs.current.key
    d = key.row_scale
    assert d is not None and d.shape == (mech.G.shape[0],) and np.all(d > 0)
    assert np.ptp(np.log10(d)) > 1.0  # the scalings span more than a decade
    G_t, G_ref = mech.structure().G, ref.structure().G
    np.testing.assert_array_equal(G_t, d[:, None] * G_ref)
    x = MODEL.x0
    np.testing.assert_allclose(mech.instance(0, x).e, d * ref.instance(0, x).e, rtol=1e-12)
    # No row of G̃ is the exact negative of another (each plain ± pair now has d_a ≠ d_b).
    norms = np.linalg.norm(G_t, axis=1)
    dist = np.linalg.norm(G_t[:, None, :] + G_t[None, :, :], axis=2) / norms[:, None]
    assert dist.min() > 1e-6


def test_scaled_key_repr_hides_row_scale() -> None:
    mech = make_mechanism("affine_permuted_scaled", MODEL, 5, seed=9)
    key = mech._epochs.current.key
    text = repr(key) + str(key) + f"{key}" + repr(mech)
    assert "row_scale:" in repr(key)  # the field is listed by shape only
    for value in key.row_scale[:10]:
        assert f"{value:.4g}"[:5] not in text
    other = make_mechanism("affine_permuted", MODEL, 5, seed=9)._epochs.current.key
    assert other.row_scale is None and "row_scale" not in repr(other)



@pytest.mark.parametrize("name", ["affine_permuted_scaled", "affine_permuted_scaled_rekeyed"])
def test_closed_loop_100_steps_equals_plain(name: str) -> None:
    N, steps = 20, 100
    ref = run_closed_loop(MODEL, N, steps, controller=CertifiedPlain(MODEL, N))
    mech = make_mechanism(name, MODEL, N, distribution="paper", seed=31)
    cloud = _Cloud()
    fallbacks = 0

    def control(k: int, x: np.ndarray) -> ControlStep:
        nonlocal fallbacks
        rec = mech.recover(k, cloud(mech, k, x))
        fallbacks += rec.fallback
        return ControlStep(u=rec.u0, fallback=rec.fallback)

    out = run_closed_loop(MODEL, N, steps, controller=control)
    assert fallbacks == 0
    # 1e-6 is the bound; polished inputs are exact to rounding (Δy ~ 1e-13).
    assert np.abs(out.y - ref.y).max() <= 1e-6
    assert out.max_abs_u == pytest.approx(1.0, abs=1e-9)  # inputs saturate: constraints matter
    if name.endswith("rekeyed"):
        assert mech.epoch == steps - 1
