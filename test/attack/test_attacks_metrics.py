"""Similarity-respecting metrics."""

from __future__ import annotations

import numpy as np

from mpc_privacy_attack.attacks import (
    eig_error,
    epsilon_Y,
    gap_rank,
    markov_error,
    relative_error,
    similarity_residual,
    unmatched_count,
    zero_error,
)
from mpc_privacy_plant.models import load_model


def test_eig_error_is_permutation_invariant():
    lam = np.array([0.9, 0.5 + 0.1j, 0.5 - 0.1j, -0.3])
    assert eig_error(lam, lam[::-1]) == 0.0
    assert np.isclose(eig_error(lam, lam * 1.01), 0.01)


def test_eig_error_counts_missing_and_extra_eigenvalues():
    # Issue 16: an estimate of the wrong order matched on its common part scored 0 here before.
    lam = np.array([0.9, 0.5 + 0.1j, 0.5 - 0.1j, -0.3])
    assert eig_error(lam, lam[:3]) == float("inf")  # one missing
    assert eig_error(lam, np.append(lam, 0.2)) == float("inf")  # one extra
    assert eig_error(lam, []) == float("inf") and eig_error([], lam) == float("inf")
    assert unmatched_count(lam, lam[:3]) == 1 and unmatched_count(lam, lam) == 0


def test_similarity_metrics():
    mdl = load_model()
    S = np.random.default_rng(0).standard_normal((4, 4)) + 3 * np.eye(4)
    Si = np.linalg.inv(S)
    At, Bt, Ct = S @ mdl.A @ Si, S @ mdl.B, mdl.C @ Si
    assert markov_error((mdl.A, mdl.B, mdl.C), (At, Bt, Ct)) < 1e-12
    assert similarity_residual(mdl.A, mdl.B, At, Bt) < 1e-10
    assert similarity_residual(mdl.A, mdl.B, At * 1.01, Bt) > 1e-4
    assert relative_error(mdl.A, At) > 1e-2  # raw matrices are not similarity invariant


def test_zero_error_and_eps_Y():
    assert zero_error([1.02, 0.89], [0.89, 1.02]) == 0.0
    assert zero_error([1.0], [1.0, 2.0]) == float("inf")
    mdl = load_model()
    assert epsilon_Y(mdl.A, mdl.Q, mdl.P, 50) < epsilon_Y(mdl.A, mdl.Q, mdl.P, 5)


def test_gap_rank():
    assert gap_rank(np.array([3.0, 2.0, 1e-14, 1e-15]))[0] == 2
    assert gap_rank(np.array([1.0, 1e-3, 1e-17]))[0] == 2
