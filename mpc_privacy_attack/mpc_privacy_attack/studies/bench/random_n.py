"""Section ``random_n``: the cloud / proxy / eavesdropper figures for random plants with growing ``n``.

Random stable plants with ``n = 4 … 32`` at a fixed horizon ``N`` (the QP size ``Nm × 2N(m+p)``
does not grow with ``n``; the key-side work does). No rclpy import.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_privacy_attack.studies.bench.config import CLOUD_BACKEND
from mpc_privacy_attack.studies.bench.problem import flat_medians, measure_problem, summarise_problem
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, cell, md_table
from mpc_privacy_attack.studies.bench.stats import exponents
from mpc_privacy_plant.models import random_stable_model

__all__ = ["SECTION"]


def run(ctx: BenchContext) -> dict[str, Any]:
    """Measure one random plant per ``n`` of ``ctx.config.random_n`` at ``N = random_N``."""
    cfg = ctx.config
    rng = np.random.default_rng(cfg.seed)
    per_n, medians = {}, {}
    for n in cfg.random_n:
        ctx.say(f"bench: random plant n={n} at N={cfg.random_N}")
        plant = random_stable_model(n, cfg.random_m, cfg.random_p, rng=rng)
        raw = measure_problem(plant, cfg.random_N, cfg.random_samples, 2, backends=ctx.backends,
                              mechanism=cfg.mechanism, distribution_name=cfg.key_distribution, seed=cfg.seed + n)
        per_n[n] = summarise_problem(raw, ctx.backends)
        medians[n] = flat_medians(per_n[n])
    return {"random_n": {"N": cfg.random_N, "m": cfg.random_m, "p": cfg.random_p, "n": per_n},
            "scaling": {"vs_n": exponents(medians)}}


def table(results: dict[str, Any]) -> list[str]:
    """Markdown: per ``n`` the medians of the cloud, proxy and eavesdropper figures."""
    rn = results["random_n"]
    rows = []
    for n, fig in rn["n"].items():
        c = fig["cloud"]
        dq = c["solve_ms"].get("daqp")
        rows.append([
            n, cell(c["solve_ms"][CLOUD_BACKEND]["plain"]["median"]),
            cell(c["solve_ms"][CLOUD_BACKEND]["transformed"]["median"]),
            cell(c["ratio_transformed_plain"][CLOUD_BACKEND]["median"], ".2f"),
            cell(dq["transformed"]["median"] if dq else None),
            cell(c["error"][CLOUD_BACKEND]["transformed"]["max"], ".1e"),
            cell(c["error"]["daqp"]["transformed"]["max"] if dq else None, ".1e"),
            cell(fig["proxy"]["instance"]["ms"]["median"]), cell(fig["proxy"]["recover"]["ms"]["median"]),
            cell(fig["proxy"]["rekey"]["ms"]["median"]),
            cell(fig["eavesdropper"]["theorem3"]["update_ms"]["median"]),
            cell(fig["eavesdropper"]["theorem6"]["update_ms"]["median"])])
    return [f"Random stable plants at N = {rn['N']} (m = {rn['m']}, p = {rn['p']}); ms, median.", "",
            *md_table(["n", "Clarabel plain", "Clarabel tr", "tr/pl", "DAQP tr", "err Clarabel tr", "err DAQP tr",
                       "instance", "map back", "rekey", "Theorem 3", "Theorem 6"], rows)]


SECTION = Section(name="random_n", title="Random plants of growing order n", run=run, table=table, order=20)
