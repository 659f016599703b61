"""PNG figures of the offline analysis and of the paper's Section 6 (Figures 1–4).

Every function builds its own :class:`matplotlib.figure.Figure` on an Agg canvas (no pyplot,
so no global figure state and no display needed), writes one PNG and returns its
:class:`~pathlib.Path` (parent folders are created). Units follow Section 6: outputs and
inputs in V (pump voltages, level sensors), time in s. Bad input raises :class:`PlotError`.
No rclpy import.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import MaxNLocator, MultipleLocator
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_attack.attacks.metrics import match_values
from mpc_privacy_attack.eigen_format import format_complex, format_eigenvalues
from mpc_privacy_attack.errors import AttackError

__all__ = [
    "PlotError",
    "eigenvalues_unit_circle",
    "error_vs_instances",
    "errors_vs_horizon",
    "legend_values",
    "outputs_by_horizon",
    "outputs_inputs",
    "theorem6_eigs",
    "zeros_vs_horizon",
]

Bounds = tuple[ArrayLike, ArrayLike] | None

#: markers of successive estimate sets (the true values are always hollow black circles)
_MARKERS = ("x", "+", "^", "s", "D", "v", "P", "*")
_DPI = 150


class PlotError(AttackError, ValueError):
    """A figure cannot be drawn from the data given; the text says which argument is wrong."""


# ----------------------------------------------------------------------------- helpers
def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path | str) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise PlotError(f"{path}: figures are written as .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI)
    return path


def _series(values: ArrayLike, name: str, *, cols: int | None = None) -> NDArray[np.float64]:
    """``values`` as a finite-shape 2-D float array ``(K, cols)`` (a 1-D array is one column)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise PlotError(f"{name} must have shape (K, dim) with K >= 1, got {np.shape(values)}")
    if cols is not None and arr.shape[1] != cols:
        raise PlotError(f"{name} must have {cols} columns, got {arr.shape[1]}")
    return arr


def _complex(values: ArrayLike, name: str) -> NDArray[np.complex128]:
    arr = np.asarray(values, dtype=np.complex128).reshape(-1)
    if not np.all(np.isfinite(arr)):
        raise PlotError(f"{name} contains non-finite values")
    return arr


def _positive_Ts(Ts: float) -> float:
    Ts = float(Ts)
    if not np.isfinite(Ts) or Ts <= 0:
        raise PlotError(f"Ts must be a positive sampling time in s, got {Ts}")
    return Ts


def _bound_pair(bounds: Bounds, dim: int, name: str) -> tuple[NDArray, NDArray] | None:
    """``(low, high)`` broadcast to ``(dim,)`` each, or ``None``."""
    if bounds is None:
        return None
    try:
        low, high = bounds
        lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (dim,))
        hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (dim,))
    except (TypeError, ValueError) as exc:
        raise PlotError(f"{name} must be (low, high), each a scalar or {dim} values: {exc}") from None
    return lo, hi


def _draw_bounds(ax, pair: tuple[NDArray, NDArray] | None, colors: Sequence[str]) -> None:
    """Dashed horizontal lines at each channel's finite bounds (coloured like the channel, grey if shared)."""
    if pair is None:
        return
    if np.all(pair[0] == pair[0][0]) and np.all(pair[1] == pair[1][0]):  # shared bounds: one grey pair
        pair, colors = (pair[0][:1], pair[1][:1]), ["0.4"]
    for i, (lo, hi) in enumerate(zip(*pair)):
        for value in (lo, hi):
            if np.isfinite(value):
                ax.axhline(value, color=colors[i % len(colors)], linestyle="--", linewidth=0.9, alpha=0.7)


def _channel_colors(count: int) -> list[str]:
    """The first ``count`` colours of the style's property cycle (repeating)."""
    cycle = [entry["color"] for entry in matplotlib.rcParams["axes.prop_cycle"]]
    return [cycle[i % len(cycle)] for i in range(count)]


def _cycle(items: Sequence[str], count: int) -> list[str]:
    return [items[i % len(items)] for i in range(count)]


def legend_values(label: str, values: NDArray[np.complex128], *, digits: int = 3, per_line: int = 2) -> str:
    """``label`` followed by ``values`` (complex ones as complex, :mod:`eigen_format`), ``per_line`` a line."""
    if values.size == 0:
        return label
    parts = format_eigenvalues(values, digits, sort=True, sep="\x00").split("\x00")
    rows = [", ".join(parts[i:i + per_line]) for i in range(0, len(parts), per_line)]
    return label + ":\n" + "\n".join(rows)


def _positive_or_nan(values: ArrayLike) -> NDArray[np.float64]:
    """Values for a log axis: non-positive or non-finite entries become NaN (gaps in the line)."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    return np.where(np.isfinite(arr) & (arr > 0), arr, np.nan)


# ----------------------------------------------------------------------------- analysis figures
def outputs_inputs(y: ArrayLike, u: ArrayLike, Ts: float, path: Path | str, *, title: str = "",
                   y_bounds: Bounds = None, u_bounds: Bounds = None) -> Path:
    """Outputs ``y (K, p)`` over ``t = kTs`` above the inputs ``u (K, m)`` (zero-order hold), bounds dashed.

    ``y_bounds``/``u_bounds`` are ``(low, high)`` (scalars or one value per channel; infinite
    bounds are not drawn): the constraints eq:classic_u_cons and eq:classic_y_cons.
    """
    Y = _series(y, "y")
    U = _series(u, "u")
    if Y.shape[0] != U.shape[0]:
        raise PlotError(f"y and u must have the same number of steps, got {Y.shape[0]} and {U.shape[0]}")
    Ts = _positive_Ts(Ts)
    t = np.arange(Y.shape[0]) * Ts
    fig = _figure(7.0, 5.0)
    ax_y, ax_u = fig.subplots(2, 1, sharex=True)
    colors = _channel_colors(max(Y.shape[1], U.shape[1]))
    for i in range(Y.shape[1]):
        ax_y.plot(t, Y[:, i], color=colors[i], label=f"$y_{{{i + 1}}}$")
    _draw_bounds(ax_y, _bound_pair(y_bounds, Y.shape[1], "y_bounds"), colors)
    for i in range(U.shape[1]):
        ax_u.step(t, U[:, i], where="post", color=colors[i], label=f"$u_{{{i + 1}}}$")
    _draw_bounds(ax_u, _bound_pair(u_bounds, U.shape[1], "u_bounds"), colors)
    ax_y.set_ylabel("output y [V]")
    ax_u.set_ylabel("input u [V]")
    ax_u.set_xlabel("time [s]")
    for ax in (ax_y, ax_u):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", ncols=2, fontsize="small")
    ax_u.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + Ts)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _zoom_box(true: NDArray[np.complex128], estimates: Mapping[str, NDArray[np.complex128]]) -> tuple[float, ...]:
    """Square ``(x0, x1, y0, y1)`` around the true spectrum (or the first estimate set when none is given).

    The box holds the centre values and every estimate within ``max(0.1, 5·spread)`` of one
    of them (``spread`` = extent of the centre values), plus a 10 % margin for the markers;
    estimates further away are visible on the full unit-circle axis only.
    """
    centre = true if true.size else next((e for e in estimates.values() if e.size), np.zeros(0, complex))
    if centre.size == 0:
        return (-1.1, 1.1, -1.1, 1.1)
    spread = max(float(np.ptp(centre.real)), float(np.ptp(centre.imag)))
    reach = max(0.1, 5.0 * spread)
    near = [centre]
    for est in estimates.values():
        if est.size:
            dist = np.min(np.abs(est[:, None] - centre[None, :]), axis=1)
            near.append(est[dist <= reach])
    pts = np.concatenate(near)
    half = 0.5 * max(float(np.ptp(pts.real)), float(np.ptp(pts.imag)), 0.02)
    half *= 1.1  # margin so markers on the edge stay whole
    cx = 0.5 * (pts.real.min() + pts.real.max())
    cy = 0.5 * (pts.imag.min() + pts.imag.max())
    return (cx - half, cx + half, cy - half, cy + half)


def eigenvalues_unit_circle(true: ArrayLike, estimates: Mapping[str, ArrayLike], path: Path | str, *,
                            title: str = "") -> Path:
    """True eigenvalues (hollow circles) and each estimate set (own marker) in the complex plane.

    Left: the unit circle with everything; right: a zoom around the true spectrum (for the
    quadruple tank all four lie in 0.95–0.98, Section 6), its region outlined on the left.
    ``true`` may be empty (no ground truth); then the zoom centres on the first estimate set.
    The legend lists the values of each set (:func:`legend_values`: complex ones as ``a ± bj``).
    """
    tv = _complex(true, "true")
    if not isinstance(estimates, Mapping):
        raise PlotError("estimates must map a label to an array of eigenvalues")
    est = {str(k): _complex(v, f"estimates[{k!r}]") for k, v in estimates.items()}
    if tv.size == 0 and not any(v.size for v in est.values()):
        raise PlotError("nothing to plot: no true eigenvalues and no estimates")
    fig = _figure(10.0, 4.8)
    ax_full, ax_zoom = fig.subplots(1, 2)
    theta = np.linspace(0.0, 2 * np.pi, 721)
    box = _zoom_box(tv, est)
    colors = _channel_colors(len(est))
    for ax in (ax_full, ax_zoom):
        ax.plot(np.cos(theta), np.sin(theta), color="0.6", linewidth=1.0, label="unit circle")
        ax.axhline(0.0, color="0.85", linewidth=0.8, zorder=0)
        ax.axvline(0.0, color="0.85", linewidth=0.8, zorder=0)
        if tv.size:
            ax.plot(tv.real, tv.imag, "o", markersize=10, markerfacecolor="none", markeredgecolor="k",
                    markeredgewidth=1.5, label=legend_values("true λ(A)", tv), zorder=3)
        for (label, values), marker, color in zip(est.items(), _cycle(_MARKERS, len(est)), colors):
            ax.plot(values.real, values.imag, marker, color=color, markersize=8, markeredgewidth=1.5,
                    linestyle="none", label=legend_values(label, values), zorder=4)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("Re λ")
        ax.grid(True, alpha=0.3)
    ax_full.set_ylabel("Im λ")
    reach = max(1.1, *(float(np.max(np.abs(v))) * 1.05 for v in [tv, *est.values()] if v.size))
    ax_full.set_xlim(-reach, reach)
    ax_full.set_ylim(-reach, reach)
    for axis in (ax_full.xaxis, ax_full.yaxis):
        # unit steps up to |λ| = 5; beyond, a few round ticks (an estimate far outside the circle)
        axis.set_major_locator(MultipleLocator(0.5 if reach <= 2.5 else 1.0) if reach <= 5.0
                               else MaxNLocator(nbins=8, steps=[1, 2, 5, 10]))
    ax_full.add_patch(Rectangle((box[0], box[2]), box[1] - box[0], box[3] - box[2], fill=False,
                                edgecolor="tab:red", linewidth=1.0))
    ax_full.set_title("unit circle")
    ax_zoom.set_xlim(box[0], box[1])
    ax_zoom.set_ylim(box[2], box[3])
    ax_zoom.set_title("zoom (red box)")
    for spine in ax_zoom.spines.values():
        spine.set_edgecolor("tab:red")
    handles, labels = ax_zoom.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right center", fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def error_vs_instances(series: Mapping[str, tuple[Sequence[int], Sequence[float]]], path: Path | str, *,
                       ylabel: str = "relative eigenvalue error") -> Path:
    """Each attack's error against the number of QP instances it used (log y; non-positive values omitted)."""
    if not isinstance(series, Mapping) or not series:
        raise PlotError("series must map an attack name to (instances, errors) and not be empty")
    fig = _figure(7.0, 4.2)
    ax = fig.subplots()
    drawn = 0
    for i, (name, pair) in enumerate(series.items()):
        try:
            xs, ys = pair
        except (TypeError, ValueError):
            raise PlotError(f"series[{name!r}] must be a pair (instances, errors)") from None
        x = np.asarray(xs, dtype=np.float64).reshape(-1)
        y = _positive_or_nan(ys)
        if x.size != y.size:
            raise PlotError(f"series[{name!r}]: {x.size} instance counts but {y.size} errors")
        if np.any(np.isfinite(y)):
            drawn += 1
        ax.plot(x, y, marker=_MARKERS[i % len(_MARKERS)], markersize=4, label=str(name))
    if drawn == 0:
        raise PlotError("no series has a positive finite error to draw on a log axis")
    ax.set_yscale("log")
    ax.set_xlabel("QP instances seen by the cloud")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    return _save(fig, path)


# ----------------------------------------------------------------------------- the paper's Figures 1–4
def outputs_by_horizon(runs: Mapping[int, ArrayLike], Ts: float, path: Path | str, *,
                       y_bounds: Bounds = None) -> Path:
    """Figure 1 (fig:outputs): ``y_1`` and ``y_2`` of the closed loop for each horizon N (``runs[N]`` is ``(K, p)``).

    The legend gives ``e_N = ‖y‖₂/√K`` of each run (the paper's rmse).
    """
    if not isinstance(runs, Mapping) or not runs:
        raise PlotError("runs must map a horizon N to its outputs (K, p) and not be empty")
    arrays = {int(N): _series(y, f"runs[{N}]") for N, y in sorted(runs.items())}
    p = next(iter(arrays.values())).shape[1]
    if any(a.shape[1] != p for a in arrays.values()):
        raise PlotError("every run must have the same number of outputs")
    Ts = _positive_Ts(Ts)
    fig = _figure(7.0, 2.4 * p + 0.6)
    axes = fig.subplots(p, 1, sharex=True, squeeze=False)[:, 0]
    pair = _bound_pair(y_bounds, p, "y_bounds")
    for N, Y in arrays.items():
        t = np.arange(Y.shape[0]) * Ts
        rmse = float(np.linalg.norm(Y) / np.sqrt(Y.shape[0]))
        for i, ax in enumerate(axes):
            ax.plot(t, Y[:, i], label=f"N = {N}  ($e_{{{N}}}$ = {rmse:.2f})" if i == 0 else None)
    for i, ax in enumerate(axes):
        if pair is not None:
            drawn = False
            for value in (pair[0][i], pair[1][i]):
                if np.isfinite(value):
                    ax.axhline(value, color="0.4", linestyle="--", linewidth=0.9,
                               label="output bounds" if i == 0 and not drawn else None)
                    drawn = True
        ax.set_ylabel(f"$y_{{{i + 1}}}$ [V]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(left=0.0)
    fig.suptitle("Figure 1: closed-loop outputs for prediction horizons N")
    return _save(fig, path)


def errors_vs_horizon(N: Sequence[int], eps_A: Sequence[float], eps_B: Sequence[float], eps_Y: Sequence[float],
                      path: Path | str) -> Path:
    """Figure 2 (fig:Alg_result): ε_A, ε_B (eq:A_error_index) of Theorem 4 and ε_Y against N (log y).

    Entries that are ``None``/NaN (attack refused at that N) are gaps; a dotted line marks 5 %.
    """
    Ns = np.asarray(N, dtype=np.float64).reshape(-1)
    curves = {"$\\epsilon_A$": eps_A, "$\\epsilon_B$": eps_B, "$\\epsilon_Y$": eps_Y}
    values = {}
    for label, ys in curves.items():
        arr = _positive_or_nan(np.asarray(ys, dtype=object).astype(np.float64))
        if arr.size != Ns.size:
            raise PlotError(f"{label.strip('$')}: {arr.size} values for {Ns.size} horizons")
        values[label] = arr
    if Ns.size == 0 or not any(np.any(np.isfinite(v)) for v in values.values()):
        raise PlotError("nothing to plot: no horizon has a finite positive error")
    fig = _figure(7.0, 4.2)
    ax = fig.subplots()
    for (label, arr), marker in zip(values.items(), ("o", "s", "^")):
        ax.plot(Ns, arr, marker=marker, markersize=3.5, label=label)
    ax.axhline(0.05, color="0.4", linestyle=":", linewidth=1.0, label="5 %")
    ax.set_yscale("log")
    ax.set_xlabel("prediction horizon N")
    ax.set_ylabel("relative error (Frobenius)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("Figure 2: Theorem 4 from H and F alone")
    return _save(fig, path)


def zeros_vs_horizon(N: Sequence[int], zero_estimates: Sequence[ArrayLike], true_zeros: ArrayLike,
                     path: Path | str) -> Path:
    """Figure 3 (fig:zero_location): the zeros of ``(Â, B̂, C)`` against N beside the true zeros.

    At each N the estimated zeros are matched one-to-one to the true ones (least total
    distance) and their real parts drawn (complex estimates are hollow markers); a band of
    ±10 % surrounds each true zero. Estimates outside the visible range sit on its edge as
    triangles pointing away.
    """
    Ns = np.asarray(N, dtype=np.float64).reshape(-1)
    tz = _complex(true_zeros, "true_zeros")
    tz = tz[np.argsort(-tz.real)]
    if tz.size == 0:
        raise PlotError("true_zeros is empty")
    if len(zero_estimates) != Ns.size:
        raise PlotError(f"{len(zero_estimates)} zero sets for {Ns.size} horizons")
    matched = np.full((Ns.size, tz.size), np.nan, dtype=np.complex128)
    for k, est in enumerate(zero_estimates):
        if est is None:
            continue
        ev = _complex(est, f"zero_estimates[{k}]")
        if ev.size == 0:
            continue
        t_m, e_m = match_values(tz, ev)
        for t_val, e_val in zip(t_m, e_m):
            matched[k, int(np.argmin(np.abs(tz - t_val)))] = e_val
    margin = max(0.6, 0.3 * float(np.ptp(tz.real)))
    lo, hi = float(np.min(tz.real)) - margin, float(np.max(tz.real)) + margin
    fig = _figure(8.0, 4.2)
    ax = fig.subplots()
    colors = _channel_colors(tz.size)
    step = float(np.min(np.diff(np.unique(Ns)))) if np.unique(Ns).size > 1 else 1.0
    for j, z in enumerate(tz):
        c = colors[j]
        ax.axhline(z.real, color=c, linestyle="--", linewidth=1.0,
                   label=f"true $z_{{{j + 1}}}$ = {format_complex(z, 3)}")
        ax.axhspan(z.real - 0.1 * abs(z), z.real + 0.1 * abs(z), color=c, alpha=0.08)
        re = matched[:, j].real
        im = matched[:, j].imag
        inside = np.isfinite(re) & (re >= lo) & (re <= hi)
        real_pts = inside & (np.abs(im) <= 1e-9 * np.maximum(1.0, np.abs(re)))
        ax.plot(Ns, np.where(inside, re, np.nan), color=c, linewidth=1.0, alpha=0.6)
        ax.plot(Ns[real_pts], re[real_pts], "o", color=c, markersize=4, label=f"estimate of $z_{{{j + 1}}}$")
        cplx = inside & ~real_pts
        if np.any(cplx):
            ax.plot(Ns[cplx], re[cplx], "o", markerfacecolor="none", markeredgecolor=c, markersize=5,
                    label=f"Re of complex estimate of $z_{{{j + 1}}}$")
        # off-scale estimates: triangles on the edge, nudged sideways so both zeros stay visible
        nudge = (j - 0.5 * (tz.size - 1)) * 0.25 * step
        above, below = np.isfinite(re) & (re > hi), np.isfinite(re) & (re < lo)
        ax.plot(Ns[above] + nudge, np.full(int(above.sum()), hi), "^", color=c, markersize=6, clip_on=False)
        ax.plot(Ns[below] + nudge, np.full(int(below.sum()), lo), "v", color=c, markersize=6, clip_on=False)
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(color="0.5", alpha=0.2))
    labels.append("±10 % of the true zero")
    handles.append(ax.plot([], [], "v", color="0.4", linestyle="none")[0])
    labels.append("estimate off scale")
    ax.set_ylim(lo, hi)
    ax.set_xlabel("prediction horizon N")
    ax.set_ylabel("zero of $(\\hat A, \\hat B, C)$")
    ax.grid(True, alpha=0.3)
    fig.legend(handles, labels, loc="outside right center", fontsize="small")
    ax.set_title("Figure 3: zeros of $(\\hat A, \\hat B, C)$ inferred by the cloud (Theorem 4)")
    return _save(fig, path)


def theorem6_eigs(by_N: Mapping[int, ArrayLike], true: ArrayLike, path: Path | str) -> Path:
    """Figure 4 (fig:eigen_values): Theorem 6 (thrm:iden_R_r_P_with_F) eigenvalue estimates for each N beside λ(A)."""
    if not isinstance(by_N, Mapping) or not by_N:
        raise PlotError("by_N must map a horizon N to eigenvalue estimates and not be empty")
    estimates = {f"N = {int(N)}": eig for N, eig in sorted(by_N.items())}
    return eigenvalues_unit_circle(true, estimates, path,
                                   title="Figure 4: Theorem 6 eigenvalue estimates under random (R, r, P)")
