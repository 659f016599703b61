"""``mpc-privacy analyze BAG --out DIR``: every applicable attack on a recorded session, offline.

The bag is decoded with the definitions embedded in it; what the cloud saw is replayed, in the
recorded order, through the same :class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore` the live
eavesdropper runs, so the offline estimates equal the live ones (checked and reported as
``matches_live``). Writes ``report.json``, ``report.md``, ``report.html`` (self-contained) and PNG
figures. Ground-truth errors are computed only when a model is given (``--truth``), outside the cloud's view.

Two-domain sessions (issue 14) record two bags: the cloud-side bag (what the cloud saw: the
evidence) and the plant-side bag (states and inputs: the ground truth of the loop). Either or both
may be given (or the session's bag directory, which holds both): the attacks run on the cloud
traffic only; the recorded loop (RMSE, the outputs/inputs figure) comes from the plant-side bag
when one is given (``truth_source`` in the report). The key is never needed.

A bag is evidence: messages that cannot be decoded or are malformed are left out of the analysis
and counted by topic and reason (``skipped_messages`` in report.json, listed in report.md; see
:func:`~mpc_privacy_attack.bag.read_session`); an exception of the eavesdropper core on a
message is counted likewise (``replay_errors``) and the replay goes on, as the live node does.
Eigenvalues are written with :mod:`~mpc_privacy_attack.eigen_format` (complex ones as complex).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from mpc_privacy_attack.bag import BagError, SessionData, bag_parts, needs_recovery, read_session, recover_bag
from mpc_privacy_attack.eavesdropper_core import EavesdropperCore, Estimate, evaluate
from mpc_privacy_attack.eigen_format import eig_pairs, format_eigenvalues
from mpc_privacy_attack.studies import plots
from mpc_privacy_attack.studies.report_html import write_analyze_html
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
    handlers: dict[str, Callable[[Any], list[Estimate]]] = {
        topics.QP_STRUCTURE: core.on_structure, topics.QP_INSTANCE: core.on_instance,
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


def plant_side(part: Path) -> bool:
    """Is the bag ``part`` a plant-side recording (issue 14: only ``/plant/*`` topics, no cloud topic)?"""
    with AnyReader([part]) as reader:
        recorded = {c.topic for c in reader.connections}
    return bool(recorded) and recorded <= {topics.PLANT_STATE, topics.PLANT_CONTROL}


def analyze_bag(bag: Path | str | Sequence[Path | str], out: Path | str, *, truth: PlantModel | None = None,
                figures: bool = True) -> dict[str, Any]:
    """Analyse a recorded session; returns the report (also written to ``out``).

    ``bag``: one bag, a session's bag directory (``plant/`` and ``cloud/``), or a list of bags
    (e.g. the cloud-side and the plant-side bag); see :func:`~mpc_privacy_attack.bag.bag_parts`.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recovery = None
    if needs_recovery(bag):
        target = out / "recovered_bag"
        if target.exists():
            shutil.rmtree(target)
        parts = bag_parts(bag)
        if len(parts) == 1:
            recovery = recover_bag(parts[0], target)
            bag = target
        else:  # every part into target/<i>-<name> (recovered, or copied as it is)
            recovery = recover_bag(_staged(parts, out / "staged_parts"), target)
            bag = target
    parts = bag_parts(bag)
    truth_parts = [p for p in parts if plant_side(p)] if len(parts) > 1 else []
    data = read_session(parts)
    if truth_parts:  # the plant-side bag is the truth of the loop: states and inputs only from it
        loop = read_session(truth_parts)
        data.states, data.inputs = loop.states, loop.inputs
    if not data.structures and not data.handshakes:
        raise BagError(f"{bag}: the bag holds no QP structure: nothing the cloud saw can be analysed")
    replay_errors: dict[str, dict[str, int]] = {}
    core, estimates = replay(data, errors=replay_errors)
    mechanisms = sorted({s.mechanism for s in data.structures} | {h.mechanism for h in data.handshakes})
    report: dict[str, Any] = {
        "bag": str(bag) if isinstance(bag, str | Path) else " + ".join(map(str, bag)),
        "bags": {"plant_side": [str(p) for p in truth_parts],
                 "other": [str(p) for p in parts if p not in truth_parts]},
        "truth_source": ("plant-side bag" if truth_parts else "recorded loop" if data.states else "none")
                        + (" + model" if truth is not None else ""),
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
    write_analyze_html(report, out / "report.html")  # the same report, self-contained, for a browser
    return report


def _staged(parts: list[Path], stage: Path) -> Path:
    """A session bag directory at ``stage`` made of links to the two ``parts``: ``plant`` for the one
    that holds only plant topics (or is named so), ``cloud`` for the other."""
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    if len(parts) != 2:
        raise BagError(f"{' + '.join(map(str, parts))}: an unclosed bag among more than two cannot be recovered "
                       "together; recover each with recover_bag()")
    for part in parts:
        name = "plant" if part.name == "plant" or (part.name != "cloud" and (part / "metadata.yaml").exists()
                                                    and plant_side(part)) else "cloud"
        (stage / name).symlink_to(part.resolve(), target_is_directory=True)
    return stage


def _figures(data: SessionData, core: EavesdropperCore, series: dict[str, tuple[list[int], list[float]]],
             truth: PlantModel | None, out: Path) -> tuple[list[str], dict[str, str]]:
    """Draw the analysis figures; returns the files written and, per figure not drawn, why
    (a :class:`~mpc_privacy_attack.studies.plots.PlotError`: the data cannot be plotted)."""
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

    def fmt_eig(a: dict[str, Any]) -> str:
        # evaluate(): eig_rel_error None with eig_unmatched > 0 is an infinite error (wrong order, issue 16)
        return f"∞ ({a['eig_unmatched']} unmatched)" if a.get("eig_unmatched") else fmt(a.get("eig_rel_error"))

    for name, a in report["attacks"].items():
        eig = format_eigenvalues(a["eig_est"], sort=True)
        sign = " (± global sign)" if a.get("sign_ambiguous") else ""
        lines.append(f"| {name} | {a['instances_used']} | {eig}{sign} | {fmt_eig(a)} | "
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
