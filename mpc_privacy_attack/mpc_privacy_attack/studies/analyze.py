"""``mpc-privacy analyze BAG --out DIR``: every applicable attack on a recorded session, offline.

The bag is decoded with the definitions embedded in it; what the cloud saw is replayed, in the
recorded order, through the same :class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore` the live
eavesdropper runs, so the offline estimates equal the live ones (checked and reported as
``matches_live``). Writes ``report.json``, ``report.md`` and PNG figures. Ground-truth errors are
computed only when a model is given (``--truth``), outside the cloud's view.

A bag is evidence: messages that cannot be decoded or are malformed are left out of the analysis
and counted by topic and reason (``skipped_messages`` in report.json, listed in report.md; see
:func:`~mpc_privacy_attack.bag.read_session`); an exception of the eavesdropper core on a
message is counted likewise (``replay_errors``) and the replay goes on, as the live node does.
Eigenvalues are written with :mod:`~mpc_privacy_attack.eigen_format` (complex ones as complex).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from mpc_privacy_attack.bag import SessionData, needs_recovery, read_session, recover_bag
from mpc_privacy_attack.eavesdropper_core import EavesdropperCore, Estimate, evaluate
from mpc_privacy_attack.eigen_format import eig_pairs, format_eigenvalues
from mpc_privacy_cloud.ros import topics
from mpc_privacy_plant.models import PlantModel


def replay(data: SessionData, *, n: int | None = None,
           errors: dict[str, dict[str, int]] | None = None) -> tuple[EavesdropperCore, list[Estimate]]:
    """Feed the recorded cloud traffic through a fresh eavesdropper core; return it and every estimate.

    An exception the core raises on one message drops that message, as the live node's guarded
    callback does; it is counted in ``errors`` ({topic: {"Type: text": count}}) when given, and
    re-raised when not.
    """
    core = EavesdropperCore(n=n)
    handlers = {topics.QP_STRUCTURE: core.on_structure, topics.QP_INSTANCE: core.on_instance,
                topics.QP_SOLUTION: core.on_solution, topics.SEPARATE_HANDSHAKE: core.on_handshake}
    estimates: list[Estimate] = []
    for topic, view in data.cloud_stream():
        try:
            estimates.extend(handlers[topic](view))
        except Exception as exc:
            if errors is None:
                raise
            per_topic = errors.setdefault(topic, {})
            key = f"{type(exc).__name__}: {exc}"
            per_topic[key] = per_topic.get(key, 0) + 1
    return core, estimates


def compare_with_live(estimates: list[Estimate], live: list[dict[str, Any]]) -> dict[str, Any]:
    """Largest difference between the offline and the live estimates, attack by attack in order."""
    offline: dict[str, list[Estimate]] = {}
    for e in estimates:
        offline.setdefault(e.attack, []).append(e)
    seen: dict[str, int] = {}
    worst, compared, missing = 0.0, 0, 0
    for rec in live:
        if rec.get("status", 0) != 0:  # a refusal or "collecting" notice, not an estimate
            continue
        i = seen[rec["attack"]] = seen.get(rec["attack"], -1) + 1
        mine = offline.get(rec["attack"], [])
        if i >= len(mine) or mine[i].instances_used != rec["instances_used"] \
                or mine[i].eigenvalues.size != rec["eig"].size:
            missing += 1
            continue
        compared += 1
        if rec["eig"].size:
            diff = np.abs(np.sort_complex(mine[i].eigenvalues) - np.sort_complex(rec["eig"]))
            worst = max(worst, float(np.max(diff)))
    return {"compared": compared, "missing": missing, "max_abs_eig_difference": worst,
            "matches_live": compared > 0 and missing == 0 and worst == 0.0}


def analyze_bag(bag: Path | str, out: Path | str, *, truth: PlantModel | None = None,
                figures: bool = True) -> dict[str, Any]:
    """Analyse one session bag; returns the report (also written to ``out``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recovery = None
    if needs_recovery(bag):
        target = out / "recovered_bag"
        if target.exists():
            shutil.rmtree(target)
        recovery = recover_bag(bag, target)
        bag = target
    data = read_session(bag)
    if not data.structures and not data.handshakes:
        from mpc_privacy_attack.bag import BagError

        raise BagError(f"{bag}: the bag holds no QP structure: nothing the cloud saw can be analysed")
    replay_errors: dict[str, dict[str, int]] = {}
    core, estimates = replay(data, errors=replay_errors)
    mechanisms = sorted({s["mechanism"] for s in data.structures + data.handshakes})
    report: dict[str, Any] = {
        "bag": str(bag),
        "messages": data.counts,
        "skipped_messages": data.skipped,
        "replay_errors": replay_errors,
        "mechanisms": mechanisms,
        "key_epochs": len(data.structures) + len(data.handshakes),
        "instances": len(data.instances),
        "attacks": {},
        "refusals": dict(core.refusals),
        "live_comparison": compare_with_live(estimates, data.estimates),
    }
    if recovery is not None:
        report["recovery"] = {"source": str(recovery.source), "messages_recovered": recovery.messages,
                              "file_bytes": recovery.file_bytes, "readable_bytes": recovery.readable_bytes,
                              "lost_bytes": recovery.lost_bytes, "last_timestamp_ns": recovery.last_timestamp_ns}
    series: dict[str, tuple[list[int], list[float]]] = {}
    for name, est in core.latest.items():
        entry: dict[str, Any] = {"instances_used": est.instances_used, "eig_est": eig_pairs(est.eigenvalues),
                                 "sign_ambiguous": est.sign_ambiguous,
                                 "residuals": {k: v for k, v in est.residuals.items() if np.isfinite(v)}}
        if truth is not None:
            entry.update(evaluate(est, truth.A, truth.B))
        report["attacks"][name] = entry
    if truth is not None:
        report["eig_true"] = eig_pairs(np.linalg.eigvals(truth.A))
        for est in estimates:
            err = evaluate(est, truth.A, truth.B)["eig_rel_error"]
            if err is not None:
                xs, ys = series.setdefault(est.attack, ([], []))
                xs.append(est.instances_used)
                ys.append(max(err, 1e-17))
    if data.states:
        y = np.array([s["y"] for s in data.states])
        report["rmse"] = float(np.linalg.norm(y) / np.sqrt(len(y)))
    if figures:
        report["figures"], report["figure_errors"] = _figures(data, core, series, truth, out)
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float))
    (out / "report.md").write_text(render_markdown(report))
    return report


def _figures(data: SessionData, core: EavesdropperCore, series: dict[str, tuple[list[int], list[float]]],
             truth: PlantModel | None, out: Path) -> tuple[list[str], dict[str, str]]:
    """Draw the analysis figures; returns the files written and, per figure not drawn, why
    (a :class:`~mpc_privacy_attack.studies.plots.PlotError`: the data cannot be plotted)."""
    from mpc_privacy_attack.studies import plots

    made: list[Path] = []
    failed: dict[str, str] = {}

    def draw(name: str, make) -> None:
        try:
            made.append(make())
        except plots.PlotError as exc:
            failed[name] = str(exc)

    if data.states and data.inputs:
        y = np.array([s["y"] for s in data.states])
        u = np.array([i["u"] for i in data.inputs])
        K = min(len(y), len(u))
        Ts = truth.Ts if truth is not None else 1.0
        bounds = {}
        if truth is not None:
            bounds = {"y_bounds": (truth.y_min, truth.y_max), "u_bounds": (truth.u_min, truth.u_max)}
        draw("outputs_inputs", lambda: plots.outputs_inputs(y[:K], u[:K], Ts, out / "outputs_inputs.png",
                                                            title="closed loop (as recorded)", **bounds))
    if core.latest:
        true = np.linalg.eigvals(truth.A) if truth is not None else np.zeros(0, dtype=complex)
        draw("eigenvalues", lambda: plots.eigenvalues_unit_circle(
            true, {k: e.eigenvalues for k, e in core.latest.items()}, out / "eigenvalues.png",
            title="what the cloud learns"))
    if series:
        draw("error_vs_instances", lambda: plots.error_vs_instances(series, out / "error_vs_instances.png"))
    return [str(p) for p in made], failed


def render_markdown(report: dict[str, Any]) -> str:
    """A short human-readable report."""
    lines = [f"# Analysis of `{report['bag']}`", "",
             f"- mechanisms: {', '.join(report['mechanisms']) or 'none'}; key epochs: {report['key_epochs']}; "
             f"instances: {report['instances']}",
             f"- messages per topic: {report['messages']}"]
    if "recovery" in report:
        r = report["recovery"]
        lines.append(f"- **recovered** from an unclosed bag: {r['messages_recovered']} messages; the last "
                     f"{r['lost_bytes']} of {r['file_bytes']} bytes (the unfinished chunk) were lost")
    skipped = report.get("skipped_messages") or {}
    if skipped:
        total = sum(sum(r.values()) for r in skipped.values())
        lines.append(f"- **skipped {total} malformed or undecodable message{'s' if total != 1 else ''}** "
                     "(left out of the analysis below):")
        for topic, reasons in sorted(skipped.items()):
            for reason, count in sorted(reasons.items()):
                lines.append(f"  - `{topic}`: {count} × {reason}")
    else:
        lines.append("- skipped messages: none (every message decoded and well formed)")
    for topic, errs in sorted((report.get("replay_errors") or {}).items()):
        for err, count in sorted(errs.items()):
            lines.append(f"- **replay error** on `{topic}` ({count} message{'s' if count != 1 else ''} "
                         f"dropped): {err}")
    if "rmse" in report:
        lines.append(f"- RMSE of y (‖y‖₂/√K): {report['rmse']:.4f}")
    live = report["live_comparison"]
    verdict = "identical" if live["matches_live"] else "DIFFERENT"
    lines.append(f"- offline replay vs live eavesdropper: {live['compared']} estimates compared, "
                 f"max |Δλ| = {live['max_abs_eig_difference']:.3g} ({verdict})")
    lines += ["", "| attack | instances | eigenvalues | relative eigenvalue error | ε_A | ε_B |",
              "|---|---|---|---|---|---|"]

    def fmt(v: Any) -> str:
        return "—" if v is None else f"{v:.3g}"

    for name, a in report["attacks"].items():
        eig = format_eigenvalues(a["eig_est"], sort=True)
        sign = " (± global sign)" if a.get("sign_ambiguous") else ""
        lines.append(f"| {name} | {a['instances_used']} | {eig}{sign} | {fmt(a.get('eig_rel_error'))} | "
                     f"{fmt(a.get('eps_A'))} | {fmt(a.get('eps_B'))} |")
    if "eig_true" in report:
        lines.append("")
        lines.append("True spectrum: " + format_eigenvalues(report["eig_true"], sort=True))
    if report["refusals"]:
        lines += ["", "Refused attacks:"] + [f"- {k}: {v}" for k, v in report["refusals"].items()]
    for name, why in (report.get("figure_errors") or {}).items():
        lines.append(f"- figure {name} not drawn: {why}")
    for fig in report.get("figures", []):
        lines.append(f"\n![{Path(fig).stem}]({Path(fig).name})")
    return "\n".join(lines) + "\n"
