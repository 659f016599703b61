"""Statistics of the bench: distributions, paired ratios, growth exponents (no rclpy); ``jsonable`` is
:func:`mpc_privacy_attack.studies.results.jsonable`, the studies' one JSON conversion."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mpc_privacy_attack.studies.results import jsonable

__all__ = ["dist", "error_summary", "exponents", "growth_exponent", "jsonable", "ratio_dist"]


def dist(seconds: Sequence[float], scale: float = 1e3) -> dict[str, float | int | None]:
    """``{median, p95, n}`` of the finite entries of ``seconds`` times ``scale`` (default: in ms).

    Returns ``None`` for the median and p95 of an empty sample.
    """
    arr = np.asarray([s for s in seconds if math.isfinite(s)], dtype=np.float64) * scale
    if not arr.size:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)), "n": int(arr.size)}


def ratio_dist(num: Sequence[float], den: Sequence[float]) -> dict[str, float | int | None]:
    """Distribution (median, p95) of the paired ratios ``num_i / den_i`` (same instance, same loop).

    Pairs with a non-finite or non-positive side are left out.
    """
    pairs = [a / b for a, b in zip(num, den) if math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0]
    return dist(pairs, scale=1.0)


def error_summary(errors: Sequence[float]) -> dict[str, float | None]:
    """``{median, max}`` of relative solution errors (NaN = no usable answer, excluded)."""
    arr = np.asarray([e for e in errors if math.isfinite(e)], dtype=np.float64)
    if not arr.size:
        return {"median": None, "max": None}
    return {"median": float(np.median(arr)), "max": float(np.max(arr))}


def growth_exponent(sizes: Sequence[float], values: Sequence[float | None]) -> float | None:
    """Least-squares slope ``b`` of ``log v = log a + b log s`` (``v ≈ a·sᵇ``); ``None`` if < 2 points."""
    pts = [(s, v) for s, v in zip(sizes, values) if v is not None and math.isfinite(v) and v > 0 and s > 0]
    if len(pts) < 2 or len({s for s, _ in pts}) < 2:
        return None
    x = np.log([s for s, _ in pts])
    y = np.log([v for _, v in pts])
    return float(np.polyfit(x, y, 1)[0])


def exponents(by_size: dict[int, dict[str, float | None]]) -> dict[str, float | None]:
    """Figure name → :func:`growth_exponent` over the sizes of ``by_size`` (size → figure → median)."""
    sizes = sorted(by_size)
    names = sorted({name for figs in by_size.values() for name in figs})
    return {name: growth_exponent(sizes, [by_size[s].get(name) for s in sizes]) for name in names}
