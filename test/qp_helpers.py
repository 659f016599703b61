"""Random QPs with a prescribed KKT point, shared by the tests of every QP back-end."""

from __future__ import annotations

import numpy as np


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random symmetric positive definite matrix with eigenvalues >= 1 (well conditioned)."""
    M = rng.standard_normal((n, n))
    return M @ M.T + np.eye(n)  # eigenvalues >= 1, cond ~ O(n^2·few)


def qp_with_known_kkt(rng: np.random.Generator, nv: int, nc: int, n_active: int):
    """A strictly convex QP whose KKT point (x*, y*) is prescribed: q and b are built from it.

    Returns ``(H, G, q, b, x_star, y_star)``; the first ``n_active`` rows are active with
    multipliers in [0.5, 2] (strictly complementary), the others strictly inside.
    """
    H = random_spd(rng, nv)
    G = rng.standard_normal((nc, nv))
    x_star = rng.standard_normal(nv)
    y_star = np.zeros(nc)
    y_star[:n_active] = rng.uniform(0.5, 2.0, n_active)
    slack = np.zeros(nc)
    slack[n_active:] = rng.uniform(0.5, 2.0, nc - n_active)
    b = G @ x_star + slack
    q = -H @ x_star - G.T @ y_star
    return H, G, q, b, x_star, y_star
