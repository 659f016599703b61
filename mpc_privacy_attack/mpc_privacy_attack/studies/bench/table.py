"""The markdown of ``bench.json``: a header (date, machine, git commit), then one ``## title`` per
section with that section's own table, the growth exponents and the failed sections. No rclpy import.
"""

from __future__ import annotations

from typing import Any

from mpc_privacy_attack.studies import results as results_md
from mpc_privacy_attack.studies.bench.backends import bench_backends
from mpc_privacy_attack.studies.bench.runner import sections
from mpc_privacy_attack.studies.bench.section import cell, md_table

__all__ = ["format_table"]

#: Growth-exponent groups of ``results["scaling"]`` and their labels.
_SCALING = (("vs_N", "against N"), ("vs_n", "against n (random plants)"), ("session_vs_N", "session against N"))


def format_table(results: dict[str, Any]) -> str:
    """Markdown of :func:`~mpc_privacy_attack.studies.bench.runner.run_bench` results (medians/p95 in
    ms unless stated): the header, every present section's table, the growth exponents, the errors."""
    meta = results.get("meta", {})
    cloud_variants = set(bench_backends()) - {"osqp"}
    lines = results_md.header("mpc-privacy bench" + (" (quick)" if meta.get("quick") else ""),
                              meta.get("environment"), "make bench")
    lines.append(f"Back-ends {', '.join(meta.get('backends', []))}; clarabel {meta.get('clarabel')}, numpy "
                 f"{meta.get('numpy')}; BLAS limited to one thread; wall {cell(meta.get('wall_s'), '.0f')} s.")
    settings = meta.get("backend_settings") or {}
    if settings:
        lines += ["", "Back-ends: " + "; ".join(
            f"{name} = {info['class']}" + (" (the cloud's, default settings)" if name in cloud_variants else
                                          " (optional peer)") for name, info in settings.items()) + "."]
    for section in sections().values():
        if _present(section.name, results):
            lines += ["", f"## {section.title}", "", *section.table(results)]
    sc = results.get("scaling")
    if sc and any(v is not None for key, _ in _SCALING for v in (sc.get(key) or {}).values()):
        lines += ["", "## Scaling", "", "Growth exponent b of median ≈ a·sizeᵇ, least squares on log-log data."]
        for key, label in _SCALING:
            if any(v is not None for v in (sc.get(key) or {}).values()):
                lines += ["", f"Growth exponents {label}:", "",
                          *md_table(["figure", "b"], [[name, cell(v, ".2f")] for name, v in sc[key].items()])]
    if results.get("errors"):
        lines += ["", "## Failed sections", ""] + [f"- SECTION FAILED: {name}: {msg}"
                                                    for name, msg in results["errors"].items()]
    return "\n".join(lines)


def _present(name: str, results: dict[str, Any]) -> bool:
    """True when section ``name`` left its figures in ``results`` (its key is there)."""
    return name in results and name not in results.get("errors", {})
