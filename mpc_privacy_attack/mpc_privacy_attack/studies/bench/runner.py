"""``mpc-privacy bench``: find the sections, run them, write ``bench.json`` (and its markdown).

The sections are the modules of this package that define ``SECTION``
(:class:`~mpc_privacy_attack.studies.bench.section.Section`), run in their ``order``. No rclpy
import (the ROS sections import it through the session runner).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import clarabel
import numpy as np
from threadpoolctl import threadpool_limits

import mpc_privacy_attack.studies.bench as _package
from mpc_privacy_attack.studies import results as results_md
from mpc_privacy_attack.studies.bench.backends import available_backends, backend_settings, peers_available
from mpc_privacy_attack.studies.bench.config import BenchConfig, BenchError
from mpc_privacy_attack.studies.bench.section import BenchContext, Section
from mpc_privacy_attack.studies.bench.stats import jsonable
from mpc_privacy_cloud.ros.domains import resolve_domain_id
from mpc_privacy_plant.models import load_model

__all__ = ["main", "run_bench", "sections"]


def sections() -> dict[str, Section]:
    """Every section of the package by name, in their ``order`` (modules defining ``SECTION``).

    Raises BenchError when two modules define sections of the same name.
    """
    found: list[Section] = []
    for info in pkgutil.iter_modules(_package.__path__):
        if info.name.startswith("_") or info.name in ("runner", "table"):
            continue  # __main__ would run the bench; the runner and the formatter define no section
        module = importlib.import_module(f"{_package.__name__}.{info.name}")
        section = getattr(module, "SECTION", None)
        if isinstance(section, Section):
            found.append(section)
    by_name: dict[str, Section] = {}
    for section in sorted(found, key=lambda s: (s.order, s.name)):
        if section.name in by_name:
            raise BenchError(f"two bench sections are named {section.name!r}")
        by_name[section.name] = section
    return by_name


def _selected(cfg: BenchConfig, known: dict[str, Section]) -> list[Section]:
    """The sections ``cfg`` asks for (default: every ``default`` one), in their order."""
    if cfg.sections is None:
        return [s for s in known.values() if s.default]
    unknown = set(cfg.sections) - set(known)
    if unknown:
        raise BenchError(f"unknown bench sections {sorted(unknown)}; known: {list(known)}")
    return [s for s in known.values() if s.name in cfg.sections]


def run_bench(out: Path, *, quick: bool = False, config: BenchConfig | None = None,
              log: Callable[[str], None] | None = None, domain_id: int | None = None,
              markdown: Path | None = None) -> dict[str, Any]:
    """Run the bench (``config`` or the full / quick preset), write JSON to ``out``, return the results.

    Keys: ``meta`` (configuration, back-ends and their settings, versions, and ``environment``:
    date, CPU model, cores, git commit), one key per section (``cloud``, ``proxy`` and
    ``eavesdropper`` per horizon and ``backend_choice`` from ``cloud``; ``random_n``; ``session``;
    ``memory``; those of added sections), ``scaling`` (``vs_N``, ``vs_n``, ``session_vs_N``:
    figure → growth exponent of ``median ≈ a·sizeᵇ``), ``errors`` (section → message of a
    section that failed; the others still run). Sections not selected are absent.
    ``markdown``: also write :func:`~mpc_privacy_attack.studies.bench.table.format_table` there.

    The ROS sections run on DDS domain ``domain_id``, else ``ROS_DOMAIN_ID``, else a free one
    picked and claimed for this process (:func:`~mpc_privacy_cloud.ros.domains.resolve_domain_id`).
    Raises BenchError for unknown sections (nothing is written then).
    """
    from mpc_privacy_attack.studies.bench.table import format_table  # noqa: PLC0415 -- import cycle: bench.table imports runner.sections

    cfg = config or (BenchConfig.quick() if quick else BenchConfig.full())
    chosen = _selected(cfg, sections())
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out)
    backends = available_backends()
    domain = resolve_domain_id(domain_id) if any(s.needs_ros for s in chosen) else None

    started = time.perf_counter()
    results: dict[str, Any] = {"meta": {
        "quick": cfg.preset == "quick", "config": asdict(cfg), "sections": [s.name for s in chosen],
        "backends": backends, "peers": peers_available(),
        "backend_settings": {b: backend_settings(b) for b in backends}, "domain_id": domain,
        "clarabel": clarabel.__version__, "numpy": np.__version__, "python": platform.python_version(),
        "machine": platform.machine(), "environment": results_md.environment(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "section_wall_s": {},
    }, "scaling": {}, "errors": {}}
    model = load_model()
    # BLAS at one thread for every measurement: the machine has 2 cores (shared with other
    # work) and the problems are small (G is 400 × 100 at N = 50, 1600 × 400 at N = 200), so BLAS
    # threads gain nothing and only add contention and timing noise (several-fold at N = 50 in
    # the rekey study).
    with tempfile.TemporaryDirectory(prefix="mpc-privacy-bench-") as tmp, \
            threadpool_limits(limits=1, user_api="blas") as blas:
        results["meta"]["blas_threads_before"] = blas.get_original_num_threads().get("blas")
        ctx = BenchContext(config=cfg, model=model, backends=backends, say=say, workdir=Path(tmp), domain_id=domain)
        for section in chosen:
            t0 = time.perf_counter()
            try:
                part = section.run(ctx)
            except Exception as exc:  # one failed section must not lose a ten-minute run: recorded
                results["errors"][section.name] = f"{type(exc).__name__}: {exc}"
                say(f"bench: section {section.name} failed: {type(exc).__name__}: {exc}")
                continue
            results["scaling"].update(part.pop("scaling", {}))
            results.update(part)
            results["meta"]["section_wall_s"][section.name] = time.perf_counter() - t0
    results["meta"]["wall_s"] = time.perf_counter() - started
    results = jsonable(results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    if markdown is not None:
        results_md.write(markdown, format_table(results))
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpc_privacy_attack.studies.bench --out FILE [--quick] [--markdown FILE]``: run, print the
    markdown, write the JSON (and the markdown)."""
    from mpc_privacy_attack.studies.bench.table import format_table  # noqa: PLC0415 -- import cycle: bench.table imports runner.sections

    known = sections()
    ap = argparse.ArgumentParser(prog="mpc-privacy bench", description="performance figures, side by side")
    ap.add_argument("--out", required=True, type=Path, help="JSON file to write")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the tables as markdown here")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke test, < 1 minute)")
    ap.add_argument("--sections", default=None,
                    help=f"comma-separated subset of {','.join(known)} (default: every default section)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="DDS domain of the sessions (default: ROS_DOMAIN_ID, else a free one of this host)")
    args = ap.parse_args(argv)
    cfg = BenchConfig.quick() if args.quick else BenchConfig.full()
    if args.sections:
        wanted = tuple(s.strip() for s in args.sections.split(",") if s.strip())
        unknown = set(wanted) - set(known)
        if unknown:
            ap.error(f"unknown sections {sorted(unknown)}; known: {list(known)}")
        cfg = replace(cfg, sections=wanted)
    results = run_bench(args.out, quick=args.quick, config=cfg, domain_id=args.domain_id, markdown=args.markdown)
    print(format_table(results))
    return 1 if results.get("errors") else 0
