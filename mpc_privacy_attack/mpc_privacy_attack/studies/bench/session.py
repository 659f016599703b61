"""Section ``session``: per-step latency of a ROS 2 lockstep session against the same loop in-process.

State published → input applied, over ROS (the five nodes of :mod:`mpc_privacy_attack.system.session`)
and in-process (the :class:`~mpc_privacy_attack.system.pipeline.Pipeline` of the same cores,
mechanism, seed and solver), run in-process → ROS → in-process; messages and bytes per step from
the recorded bag; the in-process stage breakdown (instance, solve, map back) and the ROS
overhead. No rclpy import at module level (the session runner imports it when it runs).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader

from mpc_privacy_attack.studies.bench.config import BenchConfig, BenchError
from mpc_privacy_attack.studies.bench.problem import distribution
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, cell, md_table, median_p95
from mpc_privacy_attack.studies.bench.stats import dist, growth_exponent
from mpc_privacy_attack.system.pipeline import Pipeline
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.models import PlantModel
from mpc_privacy_plant.proxy_core import ProxyCore

__all__ = ["SECTION", "bag_traffic", "inprocess_pipeline", "measure_session", "session_bags"]


def inprocess_pipeline(model: PlantModel, N: int, mechanism: str, *, distribution_name: str, seed: int) -> Pipeline:
    """The session's data path without ROS: :class:`ProxyCore` → :class:`CloudService` (its defaults)."""
    proxy = ProxyCore(model, N, mechanism, distribution=distribution(distribution_name), seed=seed)
    return Pipeline(proxy, CloudService())


def session_bags(bag: Path) -> list[Path]:
    """The rosbag2 folders of a session's ``bag`` folder: itself when it is one bag, else its
    sub-folders that are bags (one per recorder, e.g. ``plant`` and ``cloud`` with two domains)."""
    if (bag / "metadata.yaml").is_file():
        return [bag]
    return sorted(d for d in bag.iterdir() if (d / "metadata.yaml").is_file()) if bag.is_dir() else []


def bag_traffic(bag: Path) -> dict[str, dict[str, int]]:
    """Messages and serialised (CDR) bytes per topic of a recorded session (all its bags, see
    :func:`session_bags`; a topic recorded by two recorders is counted once, from the larger count).

    Raises BenchError when ``bag`` holds no bag.
    """
    bags = session_bags(bag)
    if not bags:
        raise BenchError(f"{bag}: no rosbag2 folder (metadata.yaml) there")
    out: dict[str, dict[str, int]] = {}
    for one in bags:
        per: dict[str, dict[str, int]] = {}
        with AnyReader([one]) as reader:
            for conn, _t, raw in reader.messages(connections=reader.connections):
                entry = per.setdefault(conn.topic, {"messages": 0, "bytes": 0})
                entry["messages"] += 1
                entry["bytes"] += len(raw)
        for topic, entry in per.items():
            if entry["messages"] > out.get(topic, {"messages": -1})["messages"]:
                out[topic] = entry
    return out


def measure_session(model: PlantModel, N: int, steps: int, cfg: BenchConfig, workdir: Path,
                    domain_id: int | None = None) -> dict[str, Any]:
    """ROS lockstep session vs the in-process pipeline at horizon ``N`` (in-process → ROS → in-process).

    The session runs on DDS domain ``domain_id`` (default: ``ROS_DOMAIN_ID``, else a free one).
    """
    seed = cfg.seed + N
    pipes: list[Pipeline] = []
    inproc_steps: list[float] = []

    def inprocess() -> None:
        pipe = inprocess_pipeline(model, N, cfg.mechanism, distribution_name=cfg.key_distribution, seed=seed)
        res = run_closed_loop(model, N, steps, controller=pipe)
        inproc_steps.extend(res.step_time.tolist())
        pipes.append(pipe)

    inprocess()
    out = workdir / f"session_N{N}"
    t0 = time.perf_counter()
    summary = run_session(SessionConfig(mechanism=cfg.mechanism, horizon=N, steps=steps, seed=seed,
                                        key_distribution=cfg.key_distribution, record=True, eavesdrop=False,
                                        domain_id=domain_id, progress=False), out, model=model)
    session_wall = time.perf_counter() - t0
    inprocess()
    traffic = bag_traffic(out / "bag")
    K = int(summary["steps"])
    total_msgs = sum(v["messages"] for v in traffic.values())
    total_bytes = sum(v["bytes"] for v in traffic.values())
    once = traffic.get(topics.QP_STRUCTURE, {"messages": 0, "bytes": 0})
    ros = summary["step_latency_ms"]
    inproc = dist(inproc_steps)
    # the stages of the sessions' nodes: instance (+ the cloud's adoption), solve, answer (map back)
    stage_s = {"instance": [r + a for p in pipes for r, a in zip(p.stages["request"], p.stages["adopt"])],
               "solve": [v for p in pipes for v in p.stages["solve"]],
               "answer": [v for p in pipes for v in p.stages["answer"]]}
    stages = {name: dist(values) for name, values in stage_s.items()}
    ratio = {q: (ros[q] / inproc[q]) if ros.get(q) and inproc.get(q) else None for q in ("median", "p95")}
    overhead = ros["median"] - inproc["median"] if ros.get("median") and inproc.get("median") else None
    return {
        "N": N, "steps": K, "ros_latency_ms": ros, "inprocess_latency_ms": inproc, "ratio_ros_inprocess": ratio,
        "ros_overhead_ms": overhead, "inprocess_stages_ms": stages,
        "ros_solve_ms": summary["solve_time_ms"], "fallbacks_ros": summary["fallbacks"],
        "callback_errors": summary.get("callback_errors"),
        "fallbacks_inprocess": sum(p.fallbacks for p in pipes),
        "messages_per_step": total_msgs / max(1, K), "bytes_per_step": total_bytes / max(1, K),
        "stream_messages_per_step": (total_msgs - once["messages"]) / max(1, K),
        "stream_bytes_per_step": (total_bytes - once["bytes"]) / max(1, K), "structure_bytes": once["bytes"],
        "per_topic": {t: {"messages_per_step": v["messages"] / max(1, K), "bytes_per_step": v["bytes"] / max(1, K),
                          "messages": v["messages"], "bytes": v["bytes"]} for t, v in sorted(traffic.items())},
        "bag_file_bytes_per_step": sum(f.stat().st_size for f in (out / "bag").rglob("*.mcap")) / max(1, K),
        "session_wall_s": session_wall,
    }


def run(ctx: BenchContext) -> dict[str, Any]:
    """One session per horizon of ``ctx.config.session_horizons`` on ``ctx.domain_id``."""
    cfg = ctx.config
    sessions = {}
    for N in cfg.session_horizons:
        ctx.say(f"bench: session N={N} ({cfg.session_steps} steps, ROS vs in-process)")
        sessions[N] = measure_session(ctx.model, N, cfg.session_steps, cfg, ctx.workdir, ctx.domain_id)
    ns = sorted(sessions)
    exps = {key: growth_exponent(ns, [sessions[N][key]["median"] for N in ns])
            for key in ("ros_latency_ms", "inprocess_latency_ms")}
    return {"session": sessions, "scaling": {"session_vs_N": exps}}


def table(results: dict[str, Any]) -> list[str]:
    """Markdown: latency over ROS and in-process, traffic per step, stages and ROS overhead."""
    rows = []
    for N, s in results["session"].items():
        st = s["inprocess_stages_ms"]
        rows.append([N, median_p95(s["ros_latency_ms"]), median_p95(s["inprocess_latency_ms"]),
                     cell(s["ratio_ros_inprocess"]["median"], ".2f"), cell(s["stream_messages_per_step"], ".3g"),
                     cell(s["stream_bytes_per_step"], ".4g"), cell(s["structure_bytes"], ".3g"),
                     cell(st["instance"]["median"]), cell(st["solve"]["median"]), cell(st["answer"]["median"]),
                     cell(s["ros_overhead_ms"])])
    return ["Lockstep: state published → input applied (ms median/p95); messages and bytes per step without the "
            "one-off structure (+once, bytes); in-process stages and ROS extra: ms, median.", "",
            *md_table(["N", "ROS", "in-process", "ROS/in-proc", "msgs/step", "bytes/step", "+once", "instance",
                       "solve", "answer", "ROS extra"], rows)]


SECTION = Section(name="session", title="ROS session against the in-process pipeline", run=run, table=table,
                  order=30, needs_ros=True)
