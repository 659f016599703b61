"""Tests of mpc_privacy_cloud.mpc.lti (zeros, controllability, observability)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sig

from mpc_privacy_cloud.mpc.lti import (
    LTIError,
    is_controllable,
    is_observable,
    is_schur_stable,
    pbh_margin,
    transmission_zeros,
)


def test_siso_zero_matches_transfer_function_numerator() -> None:
    rng = np.random.default_rng(0)
    A = np.diag([0.2, 0.5, -0.3]) + 0.1 * rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 1))
    C = rng.standard_normal((1, 3))
    num, _ = sig.ss2tf(A, B, C, np.zeros((1, 1)))
    expected = np.roots(np.trim_zeros(num[0], "f"))
    zeros = transmission_zeros(A, B, C)
    # ss2tf/roots of a degree-2 polynomial with O(1) coefficients: ~1e-12 accurate.
    np.testing.assert_allclose(np.sort_complex(zeros), np.sort_complex(expected.astype(complex)), atol=1e-8)


def test_mimo_zeros_make_transfer_matrix_singular() -> None:
    rng = np.random.default_rng(1)
    n, m = 4, 2
    A = 0.5 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((m, n))
    zeros = transmission_zeros(A, B, C)
    assert zeros.size == n - m   # generic square system with D = 0, CB invertible: n − m zeros
    for z in zeros:
        Gz = C @ np.linalg.solve(z * np.eye(n) - A, B)
        s = np.linalg.svd(Gz, compute_uv=False)
        # G(z) loses rank at a zero: σ_min/σ_max at rounding level of the solve (cond(zI−A) ~ 10).
        assert s[-1] / s[0] < 1e-8


def test_feedthrough_changes_zeros() -> None:
    A, B, C = np.array([[0.5]]), np.array([[1.0]]), np.array([[1.0]])
    # G(z) = 1/(z − 0.5) + 1 = (z + 0.5)/(z − 0.5): zero at −0.5.
    np.testing.assert_allclose(transmission_zeros(A, B, C, [[1.0]]), [-0.5], atol=1e-12)
    assert transmission_zeros(A, B, C).size == 0


def test_non_square_system_rejected() -> None:
    with pytest.raises(LTIError, match="square system"):
        transmission_zeros(np.eye(2), np.ones((2, 1)), np.eye(2))


def test_controllability_and_observability() -> None:
    A = np.diag([0.5, 0.8])
    assert not is_controllable(A, np.array([[1.0], [0.0]]))   # mode 0.8 not reached
    assert is_controllable(A, np.array([[1.0], [1.0]]))
    assert not is_observable(A, np.array([[0.0, 1.0]]))       # mode 0.5 not seen
    assert is_observable(A, np.array([[1.0, 1.0]]))
    # Repeated eigenvalue with a single input cannot be controllable (PBH rank 1 < 2).
    assert not is_controllable(0.7 * np.eye(2), np.array([[1.0], [2.0]]))


def test_near_uncontrollable_margin_scales_with_coupling() -> None:
    A = np.diag([0.5, 0.8])
    margins = [pbh_margin(A, np.array([[1.0], [eps]])) for eps in (1e-2, 1e-4, 1e-6)]
    assert margins[0] > margins[1] > margins[2] > 0
    assert not is_controllable(A, np.array([[1.0], [1e-12]]))


def test_schur_stability() -> None:
    assert is_schur_stable(np.diag([0.9, -0.5]))
    assert not is_schur_stable(np.array([[1.0, 1.0], [0.0, 0.5]]))


def test_non_finite_rejected() -> None:
    with pytest.raises(LTIError, match="non-finite"):
        is_controllable(np.array([[np.inf]]), np.ones((1, 1)))
