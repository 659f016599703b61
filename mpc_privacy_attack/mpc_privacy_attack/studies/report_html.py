"""Self-contained HTML reports (Jinja2): one for a study, one for ``mpc-privacy analyze``.

A report is one HTML file with its plots inline (PNG as ``data:`` URIs) and its style inline; a
Content-Security-Policy ``<meta>`` forbids every fetch but ``data:`` images, so it opens from disk
with no server and no network, and any reference to an outside file would fail loudly (in the
browser console) instead of silently. The page is rendered from the package template
``templates/report.html.j2`` with autoescaping on (bag paths, error messages and attack names are
data, never markup).

* :func:`write_study_html` — a study (:mod:`~mpc_privacy_attack.studies.study`): what the cloud
  learned per plant class, success rates and error distributions per plant × mechanism (table
  and plots), the plants and mechanisms of the spec, every cell, the failed cells with their error.
* :func:`write_analyze_html` — an analysis report dict (``analyze_bag``'s ``report.json``): the
  attacks' estimates and errors, the true spectrum, the figures the analysis drew (embedded), the
  refusals, skipped messages and the live comparison.

No rclpy import.
"""

from __future__ import annotations

import base64
import datetime as _dt
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jinja2
import matplotlib
import numpy as np

from mpc_privacy_attack.eigen_format import format_eigenvalues
from mpc_privacy_attack.studies.plant_classes import PLANT_CLASSES

__all__ = ["MAX_CELL_ROWS", "render", "write_analyze_html", "write_study_html"]

TEMPLATE = "report.html.j2"
#: Cells listed in a study report's cell table (the whole table is in table.csv).
MAX_CELL_ROWS = 2000


@dataclass
class Cell:
    """One table cell: its text and a CSS class (``num``, ``good``, ``bad`` or empty)."""

    text: str
    cls: str = ""


@dataclass
class Table:
    name: str
    caption: str
    columns: list[str]
    rows: list[list[Cell]]
    note: str = ""


@dataclass
class Figure:
    alt: str
    src: str
    caption: str
    width: int
    height: int


@dataclass
class Section:
    id: str
    title: str
    paragraphs: list[str] = field(default_factory=list)
    facts: list[tuple[str, str]] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)


@dataclass
class Document:
    title: str
    subtitle: str
    sections: list[Section]
    generator: str = "mpc_privacy_attack.studies.report_html"
    generated: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"))


def _environment() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(Path(__file__).resolve().parent / "templates")),
                              autoescape=jinja2.select_autoescape(["html", "j2"], default=True),
                              undefined=jinja2.StrictUndefined, trim_blocks=False, lstrip_blocks=False)


def render(doc: Document) -> str:
    """The HTML text of ``doc`` (the package template, autoescaped)."""
    return _environment().get_template(TEMPLATE).render(doc=doc)


def _write(doc: Document, out_path: str | Path) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(doc), encoding="utf-8")
    return out


# -- formatting ----------------------------------------------------------------------------------


def _num(value: Any, fmt: str = ".2e") -> Cell:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return Cell("—", "num")
    if isinstance(value, bool):
        return Cell("yes" if value else "no", "good" if value else "bad")
    if isinstance(value, int):
        return Cell(str(value), "num")
    return Cell(format(float(value), fmt), "num")


def _rate(value: float | None) -> Cell:
    if value is None:
        return Cell("—", "num")
    return Cell(f"{value:.0%}", "num bad" if value > 0 else "num good")


def _text(value: Any) -> Cell:
    if value is None:
        return Cell("—")
    if isinstance(value, dict):
        return Cell(", ".join(f"{k}: {v}" for k, v in value.items()) or "—")
    return Cell(str(value))


def _png(fig: Any, alt: str, caption: str) -> Figure:
    """A matplotlib figure as an inline PNG (then closed)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 -- pyplot only after _pyplot() set the Agg backend

    buf = io.BytesIO()
    dpi = 100
    fig.savefig(buf, format="png", dpi=dpi)
    w, h = (round(float(v) * dpi) for v in fig.get_size_inches())
    plt.close(fig)
    return Figure(alt, "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii"), caption, w, h)


def _png_file(path: Path, caption: str) -> Figure | None:
    """A PNG file on disk as an inline figure (``None`` when it is missing or not a PNG)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    if not data.startswith(b"\x89PNG\r\n\x1a\n") or len(data) < 24:
        return None
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return Figure(path.stem, "data:image/png;base64," + base64.b64encode(data).decode("ascii"), caption, w, h)


def _pyplot() -> Any:
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 -- pyplot only after matplotlib.use('Agg') (no GUI backend chosen at import)

    return plt


# -- study ---------------------------------------------------------------------------------------


def _success_plot(groups: Sequence[dict[str, Any]]) -> Figure | None:
    """Success rate per plant × mechanism as a heat map (annotated with successes / cells)."""
    plants = sorted({str(g["plant"]) for g in groups})
    mechs = sorted({str(g["mechanism"]) for g in groups})
    if not plants or not mechs:
        return None
    plt = _pyplot()
    grid = np.full((len(plants), len(mechs)), np.nan)
    notes: dict[tuple[int, int], str] = {}
    for g in groups:
        i, j = plants.index(str(g["plant"])), mechs.index(str(g["mechanism"]))
        if g["success_rate"] is not None:
            grid[i, j] = g["success_rate"]
        notes[i, j] = f"{g['successes']}/{g['cells'] - g['failed']}"
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(mechs) + 3), max(2.6, 0.45 * len(plants) + 1.4)),
                           layout="constrained")
    im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn_r", aspect="auto")
    for (i, j), t in notes.items():
        ax.text(j, i, t, ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(mechs)), mechs, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(plants)), plants, fontsize=8)
    fig.colorbar(im, ax=ax, label="attack success rate")
    ax.set_title("How often the cloud recovers the spectrum")
    return _png(fig, "success rate per plant and mechanism",
                "Share of the cells in which the best attack recovered the (minimal) spectrum within the "
                "success tolerance; annotation: successes / cells that ran.")


def _error_plot(rows: Sequence[dict[str, Any]]) -> Figure | None:
    """The best attack's relative eigenvalue error of every cell, per plant (log scale), by mechanism."""
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return None
    plt = _pyplot()
    plants = sorted({str(r["plant"]) for r in ok})
    mechs = sorted({str(r["mechanism"]) for r in ok})
    fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(plants) + 3), 3.8), layout="constrained")
    rng = np.random.default_rng(0)  # jitter only
    for j, mech in enumerate(mechs):
        xs, ys = [], []
        for r in ok:
            if r["mechanism"] != mech:
                continue
            e = r.get("learned_error")
            xs.append(plants.index(str(r["plant"])) + (j - (len(mechs) - 1) / 2) * 0.6 / max(1, len(mechs))
                      + rng.uniform(-0.04, 0.04))
            ys.append(1e1 if e is None else max(float(e), 1e-17))
        ax.scatter(xs, ys, s=12, alpha=0.7, label=mech)
    ax.axhline(1e1, color="0.6", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_ylim(1e-17, 1e2)
    ax.set_xticks(range(len(plants)), plants, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("relative eigenvalue error")
    ax.set_title("Error of the best attack per cell (at 10: no estimate)")
    ax.legend(fontsize=7, loc="upper left", ncols=min(4, len(mechs)))
    return _png(fig, "eigenvalue error distribution",
                "Relative error of the best attack's eigenvalues (against the spectrum of A or of its minimal "
                "part, the smaller: the learned error), one dot per "
                "cell; cells without any estimate are drawn at 10 (dotted line).")


def write_study_html(summary: dict[str, Any], rows: Sequence[dict[str, Any]], out_path: str | Path) -> Path:
    """Write the study report (module docstring) from ``summary.json``'s dict and the table rows."""
    spec = summary.get("spec") or {}
    run = summary.get("run") or {}
    tol = summary.get("success_tol")
    learned = Section("learned", "What the cloud learned", paragraphs=[
        f"An attack succeeds when its eigenvalues match the spectrum of A, or of its minimal part (what the "
        f"cloud's data determine for a non-minimal plant), with relative error below {tol:g} (the learned "
        "error); a high success rate (red) means the mechanism did not hide the spectrum. 'exact wrong' "
        "counts answers of exact attacks (all but Theorem 6) above that "
        "tolerance: an exact attack should refuse rather than answer wrongly."])
    learned.tables.append(Table("by_class", "Per plant class", [
        "plant class", "cells", "failed", "success rate", "median error", "max error", "no estimate",
        "exact wrong", "best attacks"], [
        [_text(g["plant_class"] or "model file"), _num(g["cells"]), _num(g["failed"]), _rate(g["success_rate"]),
         _num(g["error"]["median"]), _num(g["error"]["max"]), _num(g["no_estimate"]),
         Cell(str(g["exact_wrong"]), "num bad" if g["exact_wrong"] else "num"), _text(g["best_attacks"])]
        for g in summary.get("by_class", [])]))
    pm = summary.get("by_plant_mechanism", [])
    learned.tables.append(Table("by_plant_mechanism", "Per plant and mechanism", [
        "plant", "mechanism", "cells", "failed", "success rate", "min error", "median error", "p90 error",
        "max error", "exact wrong", "refusals"], [
        [_text(g["plant"]), _text(g["mechanism"]), _num(g["cells"]), _num(g["failed"]), _rate(g["success_rate"]),
         _num(g["error"]["min"]), _num(g["error"]["median"]), _num(g["error"]["p90"]), _num(g["error"]["max"]),
         _num(g["exact_wrong"]), _text(g["refusals"])] for g in pm]))
    learned.tables.append(Table("by_mechanism_horizon", "Per mechanism, horizon and rekey period", [
        "mechanism", "N", "rekey every", "cells", "failed", "success rate", "median error"], [
        [_text(g["mechanism"]), _num(g["horizon"]), _text("fixed key" if g["rekey_every"] is None else
                                                            g["rekey_every"]), _num(g["cells"]), _num(g["failed"]),
         _rate(g["success_rate"]), _num(g["error"]["median"])] for g in summary.get("by_mechanism_horizon", [])]))
    plots = Section("plots", "Success rates and error distributions")
    for fig in (_success_plot(pm), _error_plot(rows)):
        if fig is not None:
            plots.figures.append(fig)
    if not plots.figures:
        plots.paragraphs.append("No cell ran: nothing to plot.")
    setup = Section("setup", "Plants and mechanisms")
    setup.facts = [("mechanisms", ", ".join(spec.get("mechanisms", []))),
                   ("horizons N", ", ".join(str(v) for v in spec.get("horizons", []))),
                   ("rekey every", ", ".join("fixed" if v is None else str(v) for v in spec.get("rekey_every", []))),
                   ("seeds", f"{len(spec.get('seeds', []))} ({', '.join(str(s) for s in spec.get('seeds', [])[:8])}"
                             f"{', …' if len(spec.get('seeds', [])) > 8 else ''})"),
                   ("closed-loop steps per cell", str(spec.get("steps"))),
                   ("sample", "whole grid" if spec.get("sample") is None else
                    f"{spec['sample']} random cells (seed {spec.get('sample_seed')})")]
    plant_rows = []
    for p in spec.get("plants", []):
        if p.get("kind") == "class":
            cls = PLANT_CLASSES.get(p.get("plant_class") or "")
            dims = cls.defaults if cls is not None else (None, None, None)
            n, m, pp = (p.get(k) if p.get(k) is not None else d for k, d in zip(("n", "m", "p"), dims, strict=True))
            plant_rows.append([_text(p["label"]), _text("generator"), _text(f"n={n}, m={m}, p={pp}"),
                               _text(cls.description if cls is not None else "")])
        else:
            plant_rows.append([_text(p["label"]), _text("model file"), _text("—"),
                               _text(f"model digest {p.get('model_digest', '')}")])
    setup.tables.append(Table("plants", "Plants", ["plant", "kind", "dimensions", "description"], plant_rows))
    cells = Section("cells", "Cells")
    cols = ["cell", "plant", "mechanism", "N", "rekey", "seed", "status", "best attack", "eigenvalue error",
            "error (minimal part)", "learned error", "success", "instances", "exact wrong", "fallbacks", "seconds"]
    cell_rows = [[_text(r["cell_id"]), _text(r["plant"]), _text(r["mechanism"]), _num(r["horizon"]),
                  _text("fixed" if r.get("rekey_every") is None else r["rekey_every"]), _num(r["seed"]),
                  Cell(str(r["status"]), "good" if r["status"] == "ok" else "bad"), _text(r.get("best_attack")),
                  _num(r.get("eig_rel_error")), _num(r.get("eig_rel_error_minimal")),
                  _num(r.get("learned_error")), _num(bool(r.get("success"))),
                  _num(r.get("instances_used")), _num(r.get("exact_wrong")), _num(r.get("fallbacks")),
                  _num(r.get("seconds"), ".2f")] for r in rows[:MAX_CELL_ROWS]]
    note = "" if len(rows) <= MAX_CELL_ROWS else f"First {MAX_CELL_ROWS} of {len(rows)} cells; all are in table.csv."
    cells.tables.append(Table("cells", f"{len(rows)} cells", cols, cell_rows, note))
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        cols_failed = ["cell", "plant", "mechanism", "N", "error"]
        cells.tables.append(Table("failed", f"{len(failed)} failed cells", cols_failed, [
            [_text(r["cell_id"]), _text(r["plant"]), _text(r["mechanism"]), _num(r["horizon"]),
             Cell(str(r.get("error")), "bad")] for r in failed]))
    subtitle = (f"{summary.get('rows')} of {summary.get('cells')} cells, {summary.get('failed')} failed"
                + (f"; last run: {run.get('computed')} computed on {run.get('engine')} in {run.get('seconds', 0):.1f} s"
                   if run else ""))
    doc = Document(f"Study {summary.get('name', '')}", subtitle, [learned, plots, setup, cells])
    return _write(doc, out_path)


# -- analyze -------------------------------------------------------------------------------------


def _eig_text(pairs: Any) -> str:
    try:
        return format_eigenvalues(pairs or [], sort=True)
    except (TypeError, ValueError):
        return str(pairs)


def write_analyze_html(report_dict: dict[str, Any], out_path: str | Path) -> Path:
    """Write the HTML report of one analysed session from ``analyze_bag``'s report dict.

    The figures the analysis wrote (``report_dict["figures"]``, PNG paths) are embedded; a figure
    file that is missing is listed as such instead.
    """
    r = report_dict
    overview = Section("session", "The session", facts=[
        ("bag", str(r.get("bag"))), ("mechanisms", ", ".join(r.get("mechanisms") or []) or "none"),
        ("key epochs", str(r.get("key_epochs"))), ("instances", str(r.get("instances"))),
        ("messages per topic", ", ".join(f"{k}: {v}" for k, v in (r.get("messages") or {}).items())),
    ])
    if "rmse" in r:
        overview.facts.append(("RMSE of y", f"{r['rmse']:.4f}"))
    live = r.get("live_comparison") or {}
    if live:
        overview.facts.append(("offline vs live", f"{live.get('compared')} estimates compared, max |Δλ| = "
                                                   f"{live.get('max_abs_eig_difference', 0):.3g} "
                                                   f"({'identical' if live.get('matches_live') else 'DIFFERENT'})"))
    learned = Section("learned", "What the cloud learned")
    rows = []
    for name, a in (r.get("attacks") or {}).items():
        sign = " (± global sign)" if a.get("sign_ambiguous") else ""
        rows.append([_text(name), _num(a.get("instances_used")), _text(_eig_text(a.get("eig_est")) + sign),
                     _num(a.get("eig_rel_error")), _num(a.get("eps_A")), _num(a.get("eps_B"))])
    learned.tables.append(Table("attacks", "Estimates (the latest of each attack)", [
        "attack", "instances", "eigenvalues", "relative eigenvalue error", "ε_A", "ε_B"], rows))
    if not rows:
        learned.paragraphs.append("No attack produced an estimate.")
    if "eig_true" in r:
        learned.facts.append(("true spectrum", _eig_text(r["eig_true"])))
    refusals = r.get("refusals") or {}
    if refusals:
        learned.tables.append(Table("refusals", "Refused attacks", ["attack", "condition"],
                                    [[_text(k), _text(v)] for k, v in refusals.items()]))
    figs = Section("figures", "Figures")
    for path in r.get("figures") or []:
        fig = _png_file(Path(path), Path(path).stem.replace("_", " "))
        if fig is None:
            figs.paragraphs.append(f"figure {path}: missing or not a PNG")
        else:
            figs.figures.append(fig)
    for name, why in (r.get("figure_errors") or {}).items():
        figs.paragraphs.append(f"figure {name} not drawn: {why}")
    if not figs.figures and not figs.paragraphs:
        figs.paragraphs.append("The analysis drew no figure.")
    evidence = Section("evidence", "Evidence quality")
    skipped = r.get("skipped_messages") or {}
    evidence.tables.append(Table("skipped", "Skipped messages", ["topic", "reason", "count"], [
        [_text(t), _text(reason), _num(c)]
        for t, reasons in sorted(skipped.items()) for reason, c in sorted(reasons.items())]))
    errors = r.get("replay_errors") or {}
    evidence.tables.append(Table("replay_errors", "Replay errors", ["topic", "error", "messages dropped"], [
        [_text(t), _text(e), _num(c)] for t, errs in sorted(errors.items()) for e, c in sorted(errs.items())]))
    if "recovery" in r:
        rec = r["recovery"]
        evidence.facts.append(("recovered bag", f"{rec.get('messages_recovered')} messages; {rec.get('lost_bytes')} of "
                                                f"{rec.get('file_bytes')} bytes lost"))
    doc = Document("Analysis of a recorded session", str(r.get("bag")), [overview, learned, figs, evidence])
    return _write(doc, out_path)
