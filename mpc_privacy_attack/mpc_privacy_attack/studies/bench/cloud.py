"""Section ``cloud``: solve time of the plain and the transformed QP per back-end and horizon, the
proxy's and the eavesdroppers' time beside it, and whether DAQP may be the cloud's second back-end.

Solve time (median, p95) of the plain QP eq:com_form_without_const and of the transformed QP
eq:gen_trans_param (``affine_permuted``, the paper's keys) on the quadruple tank for each horizon
``N``, by the cloud's own solve path (:class:`~.backends.CloudBackend`) for ``--solver clarabel``
(LDL back-ends ``qdldl`` and ``faer``) and ``--solver daqp``, and by OSQP when installed. Every
answer is mapped back (``z = Rζ* + r``, eq:zi_star_F) and compared with a certified reference.
The eavesdroppers' live updates (Theorem 3 on the plain stream, Theorem 5 on ``Fᵀx₀``, Theorem 6
and the exact-spectrum attack on the transformed stream) and the proxy's work (instance, map back
with the KKT polish, rekey, the cloud's adoption of a structure) are timed as fractions of the
cloud's Clarabel solve of the same instance. No rclpy import.
"""

from __future__ import annotations

from typing import Any

from mpc_privacy_attack.studies.bench.problem import backend_choice, flat_medians, measure_problem, summarise_problem
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, cell, md_table, median_p95
from mpc_privacy_attack.studies.bench.stats import exponents

__all__ = ["SECTION"]


def run(ctx: BenchContext) -> dict[str, Any]:
    """Measure every horizon of ``ctx.config.horizons`` (see the module docstring)."""
    cfg = ctx.config
    cloud, proxy, eaves, medians = {}, {}, {}, {}
    for N in cfg.horizons:
        ctx.say(f"bench: cloud N={N} ({cfg.samples_at(N)} instances, back-ends {', '.join(ctx.backends)})")
        raw = measure_problem(ctx.model, N, cfg.samples_at(N), cfg.rekeys_at(N), backends=ctx.backends,
                              mechanism=cfg.mechanism, distribution_name=cfg.key_distribution, seed=cfg.seed + N,
                              peer_samples=cfg.peer_samples_at(N))
        fig = summarise_problem(raw, ctx.backends)
        cloud[N], proxy[N], eaves[N] = fig["cloud"], fig["proxy"], fig["eavesdropper"]
        medians[N] = flat_medians(fig)
    return {"cloud": cloud, "proxy": proxy, "eavesdropper": eaves, "backend_choice": backend_choice(cloud),
            "scaling": {"vs_N": exponents(medians)}}


def _ratio(fig: dict[str, Any], key: str, problem: str, fmt: str) -> str:
    return cell(((fig.get(key) or {}).get(problem) or {}).get("median"), fmt)


def _per_horizon(title: str, sec: dict[str, Any]) -> list[str]:
    """The proxy or eavesdropper table: per horizon, ``ms median/p95 ×fraction of the solve``."""
    names = list(next(iter(sec.values())).keys())
    rows = []
    for N, figs in sec.items():
        cells: list[str] = [str(N)]
        for name in names:
            fig = figs.get(name)
            if fig is None:
                cells.append("—")
                continue
            ms = fig.get("update_ms", fig.get("ms"))
            mark = "" if fig.get("estimating", True) else " (refused)"  # every update refused
            cells.append(f"{median_p95(ms)} ×{cell(fig['fraction_of_solve']['median'], '.2g')}{mark}")
        rows.append(cells)
    return ["", title, "", *md_table(["N", *names], rows)]


def table(results: dict[str, Any]) -> list[str]:
    """Markdown: solve times and errors per back-end and horizon, the ratios, the DAQP choice, the
    proxy and the eavesdroppers."""
    cloud = results["cloud"]
    lines = ["Quadruple tank, `affine_permuted` with the paper's keys. ms median/p95; err = max "
             "‖z−z_ref‖/max(1,‖z_ref‖) against a certified reference; tr/pl = paired ratio, median.", ""]
    rows = []
    for N, fig in cloud.items():
        for b, per in fig["solve_ms"].items():
            err, sol = fig["error"][b], fig["solved_fraction"][b]
            rows.append([N, f"{fig['nv']}×{fig['c']}", b, median_p95(per["plain"]), median_p95(per["transformed"]),
                         cell(fig["ratio_transformed_plain"][b]["median"], ".2f"),
                         cell(err["plain"]["max"], ".1e"), cell(err["transformed"]["max"], ".1e"),
                         cell(min(sol.values()), ".2f")])
    lines += md_table(["N", "nv×c", "back-end", "plain", "transformed", "tr/pl", "err plain", "err tr", "solved"], rows)
    lines += ["", "Paired ratios (median):", ""]
    lines += md_table(["N", "faer/qdldl plain", "faer/qdldl tr", "Clarabel/DAQP plain", "Clarabel/DAQP tr"],
                      [[N, _ratio(fig, "ratio_faer_qdldl", "plain", ".2f"),
                        _ratio(fig, "ratio_faer_qdldl", "transformed", ".2f"),
                        _ratio(fig, "ratio_clarabel_daqp", "plain", ".3g"),
                        _ratio(fig, "ratio_clarabel_daqp", "transformed", ".3g")] for N, fig in cloud.items()])
    choice = results.get("backend_choice")
    if choice:
        lines += ["", f"Second back-end DAQP: {choice['daqp_second_backend']} ({choice['reason']}; worst "
                  f"transformed error DAQP {cell(choice['daqp_transformed_error_max'], '.1e')} vs Clarabel "
                  f"{cell(choice['clarabel_transformed_error_max'], '.1e')})."]
    for title, key in (("Eavesdropper live update (ms median/p95; ×solve = paired fraction of the Clarabel solve; "
                        "(refused) = no estimate at this size):", "eavesdropper"),
                       ("Proxy (ms median/p95; ×solve = fraction of the median transformed solve):", "proxy")):
        if results.get(key):
            lines += _per_horizon(title, results[key])
    return lines


SECTION = Section(name="cloud", title="Cloud solve, proxy and eavesdroppers by horizon", run=run, table=table,
                  order=10)
