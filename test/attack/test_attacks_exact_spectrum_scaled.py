"""The row-scaled exact spectrum attack against ``affine_permuted_scaled`` (G̃ = DPGR).

Data come from the proxy's own mechanism with paper keys (R, r uniform in [−10³, 10³], d
log-uniform in [10⁻², 10²]). Identification is checked on invariants only: spec(A) up to the
global sign, and the singular values of each Markov parameter in the width-normalised labels
``W_y⁻¹ h(k) W_u`` (invariant under the signed relabelling the attack leaves open).

Tolerances: normalising a row by its norm costs a few roundings per entry, so after step 3
the data are those of the unscaled attack up to O(eps) relative; its error budget then
applies (Markov parameters ≈ κ(R)·eps ≈ 1e-13, Ho–Kalman amplification s₁/s_n of the tank's
Hankel matrix ≲ 1e3), so the issue's 1e-8 bound has orders of margin (measured ≲ 2e-13).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mpc_privacy_attack.attacks import AttackRefused
from mpc_privacy_attack.attacks.exact_spectrum import exact_spectrum_attack
from mpc_privacy_attack.attacks.exact_spectrum_scaled import (
    ScaledExactSpectrumError,
    normalise_rows,
    scaled_exact_spectrum_attack,
)
from mpc_privacy_cloud.mpc.dense import markov_blocks
from mpc_privacy_plant.mechanisms import make_mechanism
from mpc_privacy_plant.models import load_model

MODEL = load_model()
SPEC_TOL = 1e-8  # the bound; see the module docstring
MARKOV_TOL = 1e-8  # relative to the largest singular value; same budget as the spectrum


def spectrum_error(true, est) -> float:
    """max_i |λ̂ − λ| / |λ| after optimal matching, minimised over the global sign."""
    true = np.asarray(true, complex)

    def err(e):
        cost = np.abs(true[:, None] - e[None, :]) / np.abs(true)[:, None]
        r, c = linear_sum_assignment(cost)
        return cost[r, c].max()

    est = np.asarray(est, complex)
    return float(min(err(est), err(-est)))


def cloud_view(name: str, N: int, instances: int, seed: int):
    """(G̃, [ẽ_i]) of one key epoch: the scenario's x0 and random states in the tank's range."""
    mech = make_mechanism(name, MODEL, N, distribution="paper", seed=seed)
    rng = np.random.default_rng(seed)
    X = [MODEL.x0, *rng.uniform(-3, 3, (instances - 1, MODEL.n))]
    es = [mech.instance(k, x).e for k, x in enumerate(X)]
    assert mech.epoch == 0
    return mech.structure().G, es


@pytest.mark.parametrize("instances", [2, 3])
@pytest.mark.parametrize("N", [20, 50])
def test_scaled_attack_recovers_tank_spectrum(N: int, instances: int) -> None:
    G_t, es = cloud_view("affine_permuted_scaled", N, instances, seed=10 * N + instances)
    lam = np.linalg.eigvals(MODEL.A)
    res = scaled_exact_spectrum_attack(G_t, es, N=N, n=MODEL.n)
    assert res.diagnostics["row_scale_spread"] > 10.0  # the rows really carry different scalings
    assert spectrum_error(lam, res.estimates["eigenvalues"]) < SPEC_TOL
    # Markov parameters: W_y⁻¹ h(k) W_u up to signed relabelling and the global sign → singular values.
    width_u, width_y = MODEL.u_max - MODEL.u_min, MODEL.y_max - MODEL.y_min
    h = markov_blocks(MODEL.A, MODEL.B, MODEL.C, N) * width_u[None, None, :] / width_y[None, :, None]
    sv_true = np.linalg.svd(h, compute_uv=False)
    sv_est = np.linalg.svd(res.estimates["markov"], compute_uv=False)
    assert np.abs(sv_est - sv_true).max() <= MARKOV_TOL * sv_true.max()


@pytest.mark.parametrize("N", [20, 50])
def test_existing_attack_refuses_scaled_rows(N: int) -> None:
    G_t, es = cloud_view("affine_permuted_scaled", N, 3, seed=N)
    with pytest.raises(AttackRefused) as info:
        exact_spectrum_attack(G_t, es, N=N, n=MODEL.n)
    assert info.value.condition == "rows_paired"


@pytest.mark.parametrize("N", [20, pytest.param(50, marks=pytest.mark.slow)])
def test_one_instance_per_key_broken_by_structure(N: int) -> None:
    """Without bound variation the span flag and the block-Toeplitz beam split the rows."""
    G_t, es = cloud_view("affine_permuted_scaled", N, 1, seed=3 + N)
    res = scaled_exact_spectrum_attack(G_t, es, N=N, n=MODEL.n)
    assert res.diagnostics["separated_by"] == "structure:span_flag"
    assert spectrum_error(np.linalg.eigvals(MODEL.A), res.estimates["eigenvalues"]) < SPEC_TOL


def test_per_instance_rekeying_with_scaling_is_broken_every_epoch() -> None:
    N = 20
    lam = np.linalg.eigvals(MODEL.A)
    mech = make_mechanism("affine_permuted_scaled_rekeyed", MODEL, N, seed=4)
    rng = np.random.default_rng(4)
    for k, x in enumerate(rng.uniform(-3, 3, (2, MODEL.n))):
        e = mech.instance(k, x).e
        res = scaled_exact_spectrum_attack(mech.structure().G, [e], N=N, n=MODEL.n)
        assert spectrum_error(lam, res.estimates["eigenvalues"]) < SPEC_TOL
    assert mech.epoch == 1


def test_unstructured_rows_are_refused() -> None:
    """± pairs of random rows have no nested-span structure: the one-instance split refuses."""
    rng = np.random.default_rng(0)
    N, m, p = 4, 2, 2
    rows = rng.standard_normal((N * (m + p), N * m))
    G_t = np.vstack([rows, -rows]) * rng.uniform(0.1, 10.0, (2 * N * (m + p), 1))
    e = rng.uniform(1.0, 2.0, 2 * N * (m + p))
    with pytest.raises(AttackRefused) as info:
        scaled_exact_spectrum_attack(G_t, [e], N=N)
    assert info.value.condition == "span_flag"


def test_normalisation_removes_the_row_scaling() -> None:
    N = 5
    G_s, es_s = cloud_view("affine_permuted_scaled", N, 1, seed=8)
    G_p, es_p = cloud_view("affine_permuted", N, 1, seed=8)  # same (R, r, P): d is drawn after them
    Gs, Es = normalise_rows(G_s, np.column_stack(es_s))
    Gp, Ep = normalise_rows(G_p, np.column_stack(es_p))
    # Row scaling and normalisation are a few roundings per entry (cond 1): 1e-12 is generous.
    np.testing.assert_allclose(Gs, Gp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Es, Ep, rtol=1e-12)


def test_bad_input_raises_clear_errors() -> None:
    G_t, es = cloud_view("affine_permuted_scaled", 5, 2, seed=1)
    with pytest.raises(ScaledExactSpectrumError, match="multiple of N"):
        scaled_exact_spectrum_attack(G_t, es, N=3)
    with pytest.raises(ScaledExactSpectrumError, match="bound vector"):
        scaled_exact_spectrum_attack(G_t, [es[0][:-1]], N=5)
    with pytest.raises(ScaledExactSpectrumError, match="state order"):
        scaled_exact_spectrum_attack(G_t, es, N=5, n=0)
    G_bad = G_t.copy()
    G_bad[0] = 0.0
    with pytest.raises(AttackRefused) as info:
        scaled_exact_spectrum_attack(G_bad, es, N=5)
    assert info.value.condition == "rows_paired"
