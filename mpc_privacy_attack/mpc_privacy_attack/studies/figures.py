"""``mpc-privacy figures``: the paper's Figures 1–4 (Section 6, sec:num_sim) regenerated.

* Figure 1 (fig:outputs): closed-loop outputs for N = 5, 20, 50, K = 500, read from the bags of
  ROS sessions this module runs (mechanism ``affine_permuted``, the cloud sees only the
  transformed QPs); ``e_N`` is the session's rmse ``‖y‖₂/√K``.
* Figure 2 (fig:Alg_result): ε_A, ε_B (eq:A_error_index) of Theorem 4 (thrm:HF_knwon, the
  paper's N → ∞ relations, ``method="paper"``) on ``H`` and ``F`` of the default model's dense
  problem, and ε_Y (eq:Y_infty), for N = 5 … 60. The sharper ``method="exact"`` errors are in
  ``figures.json`` too (machine precision from N = 10; not plotted).
* Figure 3 (fig:zero_location): transmission zeros of ``(Â, B̂, C)`` from Figure 2's estimates.
* Figure 4 (fig:eigen_values): the eavesdropper's last Theorem 6 (thrm:iden_R_r_P_with_F)
  eigenvalue estimate in each session of Figure 1 (from the bag's ``/attack/estimate``).

``figures.json`` holds every plotted number with the paper's numbers beside ours, and
:func:`format_markdown` the result file of ``make figures``. No rclpy import at module level (the
sessions import it themselves).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpc_privacy_attack.attacks import AttackRefused, eig_error, epsilon_Y, theorem4_HF, transmission_zeros_of
from mpc_privacy_attack.attacks.metrics import match_values, relative_error, unmatched_count
from mpc_privacy_attack.bag import read_session
from mpc_privacy_attack.errors import AttackError
from mpc_privacy_attack.studies import plots
from mpc_privacy_attack.studies import results as results_md
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros.domains import resolve_domain_id
from mpc_privacy_plant.models import PlantModel, load_model

__all__ = ["PAPER", "FiguresError", "format_markdown", "run_figures"]

#: The paper's Section 6 numbers (sec:num_sim), reported beside ours in figures.json.
PAPER: dict[str, Any] = {
    "rmse": {"5": 0.67, "20": 0.55, "50": 0.49},
    "eps_A_eps_B_below_at_N50": 0.05,
    "zeros": [1.02, 0.89],
    "zeros_rel_error_below_at_N50": 0.10,
    "spec_A": [0.968, 0.978, 0.950, 0.964],
}

FIG1_HORIZONS = (5, 20, 50)
QUICK_HORIZONS = (5, 20)
SWEEP_HORIZONS = tuple(range(5, 61))
QUICK_SWEEP_HORIZONS = (5, 10, 15, 20)
FILES = {"fig1": "fig1_outputs.png", "fig2": "fig2_errors_vs_horizon.png", "fig3": "fig3_zeros_vs_horizon.png",
         "fig4": "fig4_theorem6_eigs.png"}
MECHANISM = "affine_permuted"


class FiguresError(AttackError, RuntimeError):
    """The figures cannot be produced (bad arguments, a session that failed, an unusable output folder)."""


def _progress(enabled: bool, done: int, total: int, what: str, start: float) -> None:
    if enabled:
        width = 20
        bar = "#" * (width * done // total) + "." * (width - width * done // total)
        print(f"\r[figures] [{bar}] {done}/{total} {what:<40s} {time.perf_counter() - start:6.1f} s",
              end="\n" if done == total else "", file=sys.stderr, flush=True)


def _finite(value: float) -> float | None:
    """``value``, or ``None`` when it is infinite (JSON has no inf; the count of unmatched
    eigenvalues next to it says why, see attacks.metrics.eig_error)."""
    return float(value) if np.isfinite(value) else None


def _pairs(values: np.ndarray) -> list[list[float]]:
    """Complex values as ``[[re, im], …]`` (JSON has no complex numbers)."""
    return [[float(v.real), float(v.imag)] for v in np.asarray(values, dtype=complex).reshape(-1)]


# ----------------------------------------------------------------------------- sessions (Figures 1 and 4)
def _session(N: int, steps: int, seed: int, domain_id: int, out: Path, model: PlantModel) -> tuple[dict, bool]:
    """Run (or reuse, if a finished session with the same N, K and mechanism is there) one session in ``out``."""
    summary_path = out / "summary.json"
    if out.exists():
        try:
            old = json.loads(summary_path.read_text())
        except (OSError, ValueError):
            old = None
        if (old and old.get("horizon") == N and old.get("steps") == steps and old.get("mechanism") == MECHANISM
                and (out / "bag").exists()):
            return old, True
        raise FiguresError(f"{out} exists and is not a finished session with N = {N}, K = {steps}; "
                           "remove it or choose another --out")
    config = SessionConfig(horizon=N, steps=steps, mechanism=MECHANISM, seed=seed, domain_id=domain_id,
                           progress=False, scenario=model.scenario.name)
    return run_session(config, out, model=model), False


def _from_bag(bag: Path) -> tuple[np.ndarray, dict | None]:
    """Outputs ``y (K, p)`` in step order and the last Theorem 6 estimate of a session bag."""
    data = read_session(bag)
    if not data.states:
        raise FiguresError(f"{bag}: the bag holds no plant states")
    states = sorted(data.states, key=lambda s: s["step"])
    y = np.vstack([s["y"] for s in states])
    t6 = [e for e in data.estimates if e["attack"] == "theorem6" and np.size(e["eig"])]
    return y, (max(t6, key=lambda e: e["instances_used"]) if t6 else None)


# ----------------------------------------------------------------------------- sweep (Figures 2 and 3)
def theorem4_sweep(model: PlantModel, horizons: tuple[int, ...]) -> dict[str, Any]:
    """ε_A, ε_B, ε_Y and the zeros of ``(Â, B̂, C)`` of Theorem 4 on ``model.dense(N)`` for each N.

    ``method="paper"`` is what Figures 2 and 3 plot; the ``exact`` errors are recorded beside.
    A refusal (horizon too short) leaves ``None`` at that N with the reason.
    """
    true_zeros = transmission_zeros_of(model.A, model.B, model.C)
    rows: dict[str, list] = {k: [] for k in ("eps_A", "eps_B", "eps_Y", "eps_A_exact", "eps_B_exact",
                                             "zeros", "zeros_rel_error", "refused")}
    zero_arrays: list[np.ndarray | None] = []
    for N in horizons:
        mpc = model.dense(N)
        rows["eps_Y"].append(epsilon_Y(model.A, model.Q, model.P, N))
        try:
            est = theorem4_HF(mpc.H, mpc.F, N, model.m, method="paper").estimates
            A, B = est["A"], est["B"]
            zeros = transmission_zeros_of(A, B, model.C)
            rows["eps_A"].append(relative_error(model.A, A))
            rows["eps_B"].append(relative_error(model.B, B))
            rows["zeros"].append(_pairs(zeros))
            rows["zeros_rel_error"].append(_zero_errors(true_zeros, zeros))
            rows["refused"].append(None)
            zero_arrays.append(zeros)
        except AttackRefused as exc:
            for key in ("eps_A", "eps_B", "zeros", "zeros_rel_error"):
                rows[key].append(None)
            rows["refused"].append(str(exc))
            zero_arrays.append(None)
        try:
            ex = theorem4_HF(mpc.H, mpc.F, N, model.m, method="exact").estimates
            rows["eps_A_exact"].append(relative_error(model.A, ex["A"]))
            rows["eps_B_exact"].append(relative_error(model.B, ex["B"]))
        except AttackRefused:
            rows["eps_A_exact"].append(None)
            rows["eps_B_exact"].append(None)
    return {"N": list(horizons), **rows, "true_zeros": _pairs(true_zeros), "_zero_arrays": zero_arrays}


def _zero_errors(true_zeros: np.ndarray, zeros: np.ndarray) -> list[float | None]:
    """Per true zero (in the given order), ``|ẑ − z| / |z|`` of its matched estimate (``None`` if unmatched)."""
    if np.size(zeros) == 0:
        return [None] * len(true_zeros)
    t_m, e_m = match_values(true_zeros, zeros)
    out: list[float | None] = [None] * len(true_zeros)
    for t_val, e_val in zip(t_m, e_m):
        j = int(np.argmin(np.abs(true_zeros - t_val)))
        out[j] = float(abs(e_val - t_val) / abs(t_val))
    return out


def _at(sweep: dict[str, Any], key: str, N: int) -> Any:
    return sweep[key][sweep["N"].index(N)] if N in sweep["N"] else None


# ----------------------------------------------------------------------------- result file
def _num(value: Any, fmt: str = ".3f") -> str:
    return "—" if value is None else format(value, fmt)


def format_markdown(result: dict[str, Any]) -> str:
    """The result file of ``make figures`` (``doc/results/figures.md``): a header with the date,
    machine and git commit of the run, then each figure's headline numbers beside the paper's
    (every plotted number is in ``figures.json``) and the PNG files."""
    paper, cfg = result["paper"], result["config"]
    f2, f3 = result["fig2"], result["fig3"]
    lines = results_md.header("The paper's Figures 1–4, regenerated" + (" (quick)" if cfg.get("quick") else ""),
                              result.get("environment"), "make figures")
    lines += [f"{cfg['model']} ({cfg['scenario']} scenario), mechanism `{cfg['mechanism']}`, K = {cfg['steps']} "
              f"steps per session, horizons {cfg['horizons']}, Theorem 4 sweep N = {cfg['sweep_horizons'][0]} … "
              f"{cfg['sweep_horizons'][-1]}, keys seeded {cfg['seed']} + N.", "",
              "| figure | ours | paper |", "|---|---|---|"]
    rmse = result["fig1"]["rmse"]
    lines.append("| 1: closed-loop RMSE e_N (ROS sessions) | " + ", ".join(f"e{N} = {_num(v)}" for N, v in rmse.items())
                 + " | " + ", ".join(f"e{N} = {v}" for N, v in paper["rmse"].items()) + " |")
    lines.append(f"| 2: ε_A, ε_B of Theorem 4 at N = {f2['at_N']} | {_num(f2['eps_A_at_N'])}, "
                 f"{_num(f2['eps_B_at_N'])} | < {paper['eps_A_eps_B_below_at_N50']} |")
    zeros = f3.get("zeros_rel_error_at_N") or []
    lines.append(f"| 3: zero errors at N = {f3['at_N']} | " + ", ".join(_num(e) for e in zeros)
                 + f" | < {paper['zeros_rel_error_below_at_N50']} |")
    by_n = result["fig4"]["by_N"]
    lines.append("| 4: Theorem 6 eigenvalue error | " + ", ".join(
        f"N = {N}: {_num((v or {}).get('eig_rel_error'))}" for N, v in by_n.items()) + " | approximate |")
    lines += ["", "Files (in the `--out` folder of the run): " + ", ".join(
        f"`{Path(v).name}`" for v in result["files"].values()) + ", `figures.json`."]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- entry point
def run_figures(out: Path, *, quick: bool = False, progress: bool = True, scenario: str | None = None,
                seed: int = 2026, domain_id: int | None = None) -> dict[str, Any]:
    """Regenerate Figures 1–4 into ``out``, write ``out/figures.json``; return it without the trajectories.

    ``quick``: sessions for N = 5, 20 with K = 100 and the sweep N = 5, 10, 15, 20 (a smoke test).
    Sessions go to ``out/sessions/N{N}`` (reused when already complete), one after the other on
    one DDS domain (``domain_id``, else ``ROS_DOMAIN_ID``, else a free one:
    :func:`~mpc_privacy_cloud.ros.domains.resolve_domain_id`), with keys seeded
    ``seed + N``. ``scenario`` (``authors`` by default, or ``paper``) is the closed-loop preset.
    """
    out = Path(out)
    domain = resolve_domain_id(domain_id)
    machine = results_md.environment()  # date, CPU, cores, git commit of this run (for the markdown)
    out.mkdir(parents=True, exist_ok=True)
    model = load_model(None, scenario=scenario)
    horizons = QUICK_HORIZONS if quick else FIG1_HORIZONS
    steps = 100 if quick else 500
    sweep_N = QUICK_SWEEP_HORIZONS if quick else SWEEP_HORIZONS
    total = len(horizons) * 2 + 5
    done = 0
    start = time.perf_counter()

    sessions: dict[str, Any] = {}
    runs: dict[int, np.ndarray] = {}
    t6_by_N: dict[int, np.ndarray] = {}
    true_eig = np.linalg.eigvals(model.A)
    for N in horizons:
        _progress(progress, done, total, f"session N = {N}, K = {steps}", start)
        sdir = out / "sessions" / f"N{N}"
        try:
            summary, reused = _session(N, steps, seed + N, domain, sdir, model)
        except FiguresError:
            raise
        except Exception as exc:
            raise FiguresError(f"session N = {N} failed: {type(exc).__name__}: {exc}") from exc
        done += 1
        _progress(progress, done, total, f"reading bag N = {N}", start)
        y, t6 = _from_bag(sdir / "bag")
        runs[N] = y
        entry: dict[str, Any] = {
            "dir": str(sdir), "reused": reused, "rmse": summary.get("rmse"),
            "rmse_from_bag": float(np.linalg.norm(y[:steps]) / np.sqrt(len(y[:steps]))),
            "paper_rmse": PAPER["rmse"].get(str(N)), "constraint_violations": summary.get("constraint_violations"),
            "fallbacks": summary.get("fallbacks"), "solution_error": summary.get("solution_error"),
            "t_s": (np.arange(len(y)) * model.Ts).tolist(), "y": y.tolist(),
            "theorem6": None,
        }
        if t6 is not None:
            t6_by_N[N] = t6["eig"]
            entry["theorem6"] = {"instances_used": t6["instances_used"], "eig": _pairs(t6["eig"]),
                                 # inf (a wrong number of eigenvalues) -> null + eig_unmatched (JSON has no inf)
                                 "eig_rel_error": _finite(eig_error(true_eig, t6["eig"])),
                                 "eig_unmatched": unmatched_count(true_eig, t6["eig"])}
        sessions[str(N)] = entry
        done += 1

    _progress(progress, done, total, "Figure 1", start)
    files = {"fig1": plots.outputs_by_horizon(runs, model.Ts, out / FILES["fig1"],
                                              y_bounds=(model.y_min, model.y_max))}
    done += 1
    _progress(progress, done, total, f"Theorem 4 sweep N = {sweep_N[0]}…{sweep_N[-1]}", start)
    sweep = theorem4_sweep(model, sweep_N)
    zero_arrays = sweep.pop("_zero_arrays")
    done += 1
    _progress(progress, done, total, "Figures 2 and 3", start)
    files["fig2"] = plots.errors_vs_horizon(sweep["N"], sweep["eps_A"], sweep["eps_B"], sweep["eps_Y"],
                                            out / FILES["fig2"])
    true_zeros = transmission_zeros_of(model.A, model.B, model.C)
    files["fig3"] = plots.zeros_vs_horizon(sweep["N"], zero_arrays, true_zeros, out / FILES["fig3"])
    done += 2
    _progress(progress, done, total, "Figure 4", start)
    if not t6_by_N:
        raise FiguresError("no session produced a Theorem 6 estimate; Figure 4 cannot be drawn")
    files["fig4"] = plots.theorem6_eigs(t6_by_N, true_eig, out / FILES["fig4"])
    done += 1
    _progress(progress, done, total, "done", start)

    ref_N = 50 if 50 in sweep["N"] else sweep["N"][-1]
    result: dict[str, Any] = {
        "config": {"quick": quick, "model": model.name, "scenario": model.scenario.name, "mechanism": MECHANISM,
                   "steps": steps, "horizons": list(horizons), "sweep_horizons": list(sweep_N), "seed": seed,
                   "domain_id": domain,
                   "theorem4_method_plotted": "paper", "Ts_s": model.Ts},
        "paper": PAPER,
        "fig1": {"sessions": sessions,
                 "rmse": {N: s["rmse"] for N, s in sessions.items()},
                 "paper_rmse": {N: PAPER["rmse"].get(N) for N in sessions}},
        "fig2": {k: sweep[k] for k in ("N", "eps_A", "eps_B", "eps_Y", "eps_A_exact", "eps_B_exact", "refused")}
        | {"at_N": ref_N, "eps_A_at_N": _at(sweep, "eps_A", ref_N), "eps_B_at_N": _at(sweep, "eps_B", ref_N),
           "paper_eps_A_eps_B_below_at_N50": PAPER["eps_A_eps_B_below_at_N50"]},
        "fig3": {"N": sweep["N"], "zeros": sweep["zeros"], "zeros_rel_error": sweep["zeros_rel_error"],
                 "true_zeros": sweep["true_zeros"], "at_N": ref_N,
                 "zeros_rel_error_at_N": _at(sweep, "zeros_rel_error", ref_N),
                 "paper_zeros": PAPER["zeros"], "paper_zeros_rel_error_below_at_N50":
                     PAPER["zeros_rel_error_below_at_N50"]},
        "fig4": {"true_eig": _pairs(true_eig), "paper_spec_A": PAPER["spec_A"],
                 "by_N": {N: s["theorem6"] for N, s in sessions.items()}},
        "files": {k: str(v) for k, v in files.items()},
        "wall_time_s": time.perf_counter() - start,
        "environment": machine,
    }
    result = results_md.jsonable(result)
    path = out / "figures.json"
    path.write_text(json.dumps(result, indent=1, allow_nan=False))
    # The returned summary leaves out the plotted trajectories (they are in figures.json).
    brief = json.loads(json.dumps(result))
    for entry in brief["fig1"]["sessions"].values():
        entry.pop("t_s")
        entry.pop("y")
    brief["figures_json"] = str(path)
    return brief
