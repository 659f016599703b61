"""Section ``memory``: peak resident memory of a ROS session against the in-process pipeline.

``VmHWM`` of three fresh child processes: one that only imports the session's modules, one that
runs the loop in-process (:class:`~mpc_privacy_attack.system.pipeline.Pipeline`), and a
``memory_steps``-step ROS session at ``N = memory_horizon`` with recorder and eavesdropper.
No rclpy import at module level (the children import it).
"""

from __future__ import annotations

import json
import resource
from pathlib import Path
from typing import Any

from mpc_privacy_attack.studies.bench.child import run_child
from mpc_privacy_attack.studies.bench.config import BenchConfig, BenchError
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, cell
from mpc_privacy_attack.studies.bench.session import inprocess_pipeline
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros.domains import resolve_domain_id
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import load_model

__all__ = ["SECTION", "measure_memory", "memory_child"]


def _vmhwm_kib() -> int:
    """Peak resident set of this process (``VmHWM``, KiB; reset by ``exec``, unlike ``ru_maxrss``)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def memory_child(mode: str, N: int, steps: int, out: str, domain: int, seed: int, eavesdrop: bool) -> None:
    """Body of a memory child process: do ``mode`` and print its peak memory as JSON on the last line.

    Raises BenchError for an unknown ``mode``.
    """
    import rclpy  # noqa: F401, PLC0415 -- this module stays rclpy-free; every child imports what a session imports

    if mode == "inprocess":
        model = load_model()
        run_closed_loop(model, N, steps, controller=inprocess_pipeline(model, N, "affine_permuted",
                                                                       distribution_name="paper", seed=seed))
    elif mode == "session":
        run_session(SessionConfig(horizon=N, steps=steps, seed=seed, record=True, eavesdrop=eavesdrop,
                                  domain_id=domain, progress=False), Path(out))
    elif mode != "imports":
        raise BenchError(f"unknown memory mode {mode!r}")
    print(json.dumps({"vmhwm_kib": _vmhwm_kib(),
                      "ru_maxrss_kib": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}))


def measure_memory(cfg: BenchConfig, workdir: Path, domain_id: int | None = None) -> dict[str, Any]:
    """Peak RSS of three child processes: imports only, the in-process loop, the ROS session.

    The session child runs on DDS domain ``domain_id`` (default: this process's, see
    :func:`~mpc_privacy_cloud.ros.domains.resolve_domain_id`; this process keeps holding its claim).
    Raises BenchError when a child fails.
    """
    domain = resolve_domain_id(domain_id)
    results: dict[str, Any] = {}
    for mode in ("imports", "inprocess", "session"):
        code = ("from mpc_privacy_attack.studies.bench.memory import memory_child; "
                f"memory_child({mode!r}, {cfg.memory_horizon}, {cfg.memory_steps}, "
                f"{str(workdir / ('memory_' + mode))!r}, {domain}, {cfg.seed}, {cfg.memory_eavesdrop})")
        data, wall = run_child(code, domain, timeout=900.0, what=f"memory child {mode!r}")
        results[mode] = {"peak_rss_mib": data["vmhwm_kib"] / 1024, "ru_maxrss_mib": data["ru_maxrss_kib"] / 1024,
                         "wall_s": wall}
    base = results["imports"]["peak_rss_mib"]
    return {
        "horizon": cfg.memory_horizon, "steps": cfg.memory_steps, "eavesdrop": cfg.memory_eavesdrop,
        "processes": results,
        "ratio_session_imports": results["session"]["peak_rss_mib"] / base,
        "ratio_inprocess_imports": results["inprocess"]["peak_rss_mib"] / base,
        "ratio_session_inprocess": results["session"]["peak_rss_mib"] / results["inprocess"]["peak_rss_mib"],
        "session_minus_imports_mib": results["session"]["peak_rss_mib"] - base,
        # ru_maxrss of a child started by vfork + exec carries the parent's RSS over exec on Linux,
        # so it bounds the parent, not the child; VmHWM above is the child's own peak
        "children_ru_maxrss_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def run(ctx: BenchContext) -> dict[str, Any]:
    """The three children at ``ctx.config.memory_horizon`` / ``memory_steps``."""
    cfg = ctx.config
    ctx.say(f"bench: memory of a {cfg.memory_steps}-step session at N={cfg.memory_horizon} (child processes)")
    return {"memory": measure_memory(cfg, ctx.workdir, ctx.domain_id)}


def table(results: dict[str, Any]) -> list[str]:
    """Markdown: the three peaks and their ratios."""
    mem = results["memory"]
    p = mem["processes"]
    return [f"{mem['steps']}-step session at N = {mem['horizon']} (peak RSS, MiB): session "
            f"{cell(p['session']['peak_rss_mib'], '.1f')}, in-process loop "
            f"{cell(p['inprocess']['peak_rss_mib'], '.1f')}, imports only {cell(p['imports']['peak_rss_mib'], '.1f')}; "
            f"session/imports {cell(mem['ratio_session_imports'], '.2f')}, session/in-process "
            f"{cell(mem['ratio_session_inprocess'], '.2f')}."]


SECTION = Section(name="memory", title="Memory", run=run, table=table, order=40, needs_ros=True)
