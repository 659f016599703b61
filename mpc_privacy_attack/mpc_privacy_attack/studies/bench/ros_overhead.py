"""Section ``ros_overhead`` (issue 17): what ROS costs per step, by executor, with and without the
eavesdropper, in one process and as five processes, and the memory of a long run.

Figures (all timings are medians of ``repeats`` runs measured side by side, interleaved, so that
a machine shared with other work shows in all columns alike):

* ``overhead``: per horizon N and executor (``events`` | ``single``), the session's step latency
  (state published → input applied, lockstep plant, no recorder, no eavesdropper) minus the
  in-process latency of the same data path (:class:`~mpc_privacy_attack.system.pipeline.Pipeline`,
  same mechanism, seed and solver) — the *ROS overhead per step* of the issue;
* ``eavesdropper``: the session's latency with the eavesdropper (its attacks on their own thread,
  :mod:`mpc_privacy_attack.attack_worker`) against without, and what it skipped;
* ``processes``: the five executables (plant, proxy, cloud, eavesdropper, recorder) as separate
  processes, lockstep plant as fast as it goes: loop rate (steps per second between the first and
  the last input) and per-step latency seen by a watcher node, per solver and N, and the same
  minus the in-process latency (the overhead of the five-process system);
* ``long_session``: a 500-step N = 50 session with recorder and eavesdropper (wall time);
* ``long_run_memory``: a child process runs a realtime-free session of ``memory_steps`` steps with
  the plant's log and the proxy's decisions bounded (``history``) and samples its resident set
  (``/proc/self/statm``) as it goes: RSS at the first and the last sample, and the growth per
  1,000 steps over the second half (flat memory = about 0).

No rclpy import at module level.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

import mpc_privacy_attack.system.session as session
from mpc_privacy_attack.studies.bench.problem import distribution
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, cell, md_table
from mpc_privacy_attack.studies.bench.stats import dist
from mpc_privacy_attack.system.pipeline import Pipeline
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.local_transport import clean_stale_shm
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.proxy_core import ProxyCore

__all__ = ["SECTION", "Sizes", "five_process_run", "inprocess_latency", "session_latency"]

EXECUTORS = ("events", "single")


@dataclass(frozen=True)
class Sizes:
    """The section's own sizes (full / quick)."""

    horizons: tuple[int, ...] = (20, 50)
    steps: int = 300
    repeats: int = 3
    process_horizons: tuple[int, ...] = (5, 20, 50)
    process_solvers: tuple[str, ...] = ("daqp", "clarabel")
    process_steps: int = 500
    long_steps: int = 500
    long_horizon: int = 50
    memory_steps: int = 20_000
    memory_horizon: int = 20
    memory_history: int = 1000

    @classmethod
    def quick(cls) -> Sizes:
        """Smoke-test sizes (seconds, not minutes)."""
        return cls(horizons=(5,), steps=20, repeats=1, process_horizons=(5,), process_solvers=("daqp",),
                   process_steps=30, long_steps=30, long_horizon=5, memory_steps=300, memory_history=50)


def _median(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(statistics.median(vals)) if vals else None


def inprocess_latency(model: Any, N: int, steps: int, *, solver: str, seed: int, mechanism: str,
                      key_distribution: str) -> dict[str, Any]:
    """Per-step latency (ms) of the session's data path without ROS (proxy core → cloud service)."""
    proxy = ProxyCore(model, N, mechanism, distribution=distribution(key_distribution), seed=seed)
    res = run_closed_loop(model, N, steps, controller=Pipeline(proxy, CloudService(backend=solver)))
    return dist(res.step_time.tolist())


def session_latency(model: Any, N: int, steps: int, workdir: Path, *, domain_id: int | None, solver: str,
                    seed: int, mechanism: str, key_distribution: str, executor: str, eavesdrop: bool = False,
                    record: bool = False) -> dict[str, Any]:
    """One in-process ROS session: its step latency (ms), wall time and what the eavesdropper skipped."""
    out = workdir / f"s_{executor}_N{N}_{solver}_{int(eavesdrop)}{int(record)}_{time.monotonic_ns()}"
    t0 = time.perf_counter()
    summary = run_session(SessionConfig(mechanism=mechanism, horizon=N, steps=steps, seed=seed,
                                        key_distribution=key_distribution, record=record, eavesdrop=eavesdrop,
                                        domain_id=domain_id, progress=False, cloud_solver=solver,
                                        executor=executor), out, model=model)
    attack = summary.get("attack") or {}
    return {"latency_ms": summary["step_latency_ms"], "wall_s": time.perf_counter() - t0,
            "loop_wall_s": summary["wall_time_s"], "steps": summary["steps"], "fallbacks": summary["fallbacks"],
            "skipped": attack.get("skipped"), "callback_errors": summary.get("callback_errors")}


# --------------------------------------------------------------------------- five processes


def _executable(pkg: str, exe: str) -> str:
    from ament_index_python.packages import get_package_prefix  # noqa: PLC0415 -- a ROS package: the bench imports every section without ROS

    return str(Path(get_package_prefix(pkg)) / "lib" / pkg / exe)


def five_process_run(N: int, steps: int, workdir: Path, *, domain_id: int, solver: str, executor: str,
                     timeout: float = 300.0) -> dict[str, Any]:
    """Plant, proxy, cloud, eavesdropper and recorder as five processes (their executables, the
    environment picks the executor; the plant waits for the recorder). Afterwards the recorder's
    bag gives the header stamps of ``/plant/state`` (the plant's publish time) and
    ``/plant/control`` (the proxy's) of every step (no observer's delay counts).

    Returns the loop rate (steps per second between the first and the last input stamp), the
    per-step latency (input stamp − state stamp of step k, ms; the plant's apply adds a few
    microseconds) and the processes' exit codes.
    """
    clean_stale_shm(domain_id)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id),
               MPC_PRIVACY_EXECUTOR=executor)
    bag = workdir / f"bag_{executor}_N{N}_{solver}_{time.monotonic_ns()}"
    specs = [("mpc_privacy_cloud", "cloud", [f"solver:={solver}"]),
             ("mpc_privacy_plant", "proxy", [f"horizon:={N}"]),
             ("mpc_privacy_attack", "eavesdropper", []),
             ("mpc_privacy_attack", "recorder", [f"bag_path:={bag}"])]
    procs: list[subprocess.Popen] = []

    def start(pkg: str, exe: str, params: list[str]) -> subprocess.Popen:
        cmd = [_executable(pkg, exe), "--ros-args"] + [a for p in params for a in ("-p", p)]
        return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)

    codes: list[int | None] = []
    try:
        procs = [start(*spec) for spec in specs]
        # the plant starts once the proxy, a cloud (/proxy/ready) and the recorder (/recorder/ready) are there
        procs.append(start("mpc_privacy_plant", "plant", [f"steps:={steps}", "wait_for_recorder:=true"]))
        procs[-1].wait(timeout=timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in procs:
            try:
                codes.append(p.wait(timeout=30))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                codes.append(p.wait(timeout=10))
    states: dict[int, float] = {}
    inputs: dict[int, float] = {}
    wanted = {topics.PLANT_STATE: states, topics.PLANT_CONTROL: inputs}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _t, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            # the publisher's stamp (one host: one system clock): the plant's for a state, the proxy's for an input
            wanted[conn.topic].setdefault(int(msg.step), float(msg.header.stamp.sec) + 1e-9 * msg.header.stamp.nanosec)
    ks = sorted(k for k in inputs if k in states)
    lat = [inputs[k] - states[k] for k in ks]
    span = inputs[ks[-1]] - inputs[ks[0]] if len(ks) > 1 else 0.0
    return {"steps_seen": len(ks), "rate_steps_per_s": (len(ks) - 1) / span if span > 0 else None,
            "latency_ms": dist(lat), "exit_codes": dict(zip([s[1] for s in specs] + ["plant"], codes, strict=False))}


# --------------------------------------------------------------------------- long-run memory


def _rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def memory_child(N: int, steps: int, history: int, domain_id: int, out: str) -> None:
    """Body of the long-run child: a realtime-free session of ``steps`` steps, the plant's log and
    the proxy's decisions bounded to ``history``, RSS sampled every 0.25 s; prints one JSON line."""
    from rclpy.parameter import Parameter  # noqa: PLC0415 -- the bench imports every section without rclpy; the child loads it

    import mpc_privacy_plant.plant_node as plant_node  # noqa: PLC0415 -- the bench imports every section without rclpy; the child loads it
    from mpc_privacy_plant.proxy_node import ProxyNode  # noqa: PLC0415 -- the bench imports every section without rclpy; the child loads it

    ProxyNode.decisions_kept = history
    plants: list[Any] = []
    base_init = plant_node.PlantNode.__init__

    def init(self: Any, *args: Any, **kwargs: Any) -> None:
        overrides = [*(kwargs.pop("parameter_overrides", None) or []), Parameter("history", value=history)]
        base_init(self, *args, parameter_overrides=overrides, **kwargs)
        plants.append(self)

    plant_node.PlantNode.__init__ = init  # type: ignore[method-assign]
    samples: list[tuple[int, float]] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            if plants:
                samples.append((int(plants[0].sim.k), _rss_mib()))
            stop.wait(0.25)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        session.run_session(session.SessionConfig(horizon=N, steps=steps, seed=1, record=True, eavesdrop=True,
                                                  domain_id=domain_id, progress=False, cloud_solver="daqp",
                                                  timeout=3600.0), Path(out))
    finally:
        stop.set()
        sampler.join(2.0)
    plant = plants[0]
    print(json.dumps({"samples": samples, "plant_log_u": len(plant.log.u), "plant_log_capacity": plant.log.capacity}))


def long_run_memory(N: int, steps: int, history: int, workdir: Path, domain_id: int) -> dict[str, Any]:
    """Run :func:`memory_child` in a fresh process; RSS at the first and last sample, growth per 1k steps."""
    code = ("from mpc_privacy_attack.studies.bench.ros_overhead import memory_child; "
            f"memory_child({N}, {steps}, {history}, {domain_id}, {str(workdir / 'long_run')!r})")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=7200)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"long-run memory child failed (exit {proc.returncode}): {proc.stderr[-800:]}")
    data = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1])
    samples = [(k, r) for k, r in data["samples"] if k > 0]
    if len(samples) < 2:
        return {"steps": steps, "samples": len(samples), "wall_s": wall}
    half = [(k, r) for k, r in samples if k >= samples[-1][0] / 2] or samples
    ks, rs = np.array([k for k, _ in half], float), np.array([r for _, r in half], float)
    slope = float(np.polyfit(ks, rs, 1)[0] * 1000) if len(half) > 2 and np.ptp(ks) > 0 else None
    return {"steps": steps, "horizon": N, "history": history, "wall_s": wall, "samples": len(samples),
            "rss_start_mib": samples[0][1], "rss_start_step": samples[0][0],
            "rss_end_mib": samples[-1][1], "rss_end_step": samples[-1][0],
            "rss_peak_mib": max(r for _, r in samples), "growth_mib_per_1k_steps_second_half": slope,
            "plant_log_entries": data["plant_log_u"], "plant_log_capacity": data["plant_log_capacity"]}


# --------------------------------------------------------------------------- the section


def run(ctx: BenchContext) -> dict[str, Any]:
    """Measure everything of the module docstring on ``ctx.domain_id``."""
    sz = Sizes.quick() if ctx.quick else Sizes()
    cfg = ctx.config
    common: dict[str, Any] = {"mechanism": cfg.mechanism, "key_distribution": cfg.key_distribution}
    out: dict[str, Any] = {"sizes": sz.__dict__}

    overhead: dict[str, Any] = {}
    eaves: dict[str, Any] = {}
    for N in sz.horizons:
        seed = cfg.seed + N
        ctx.say(f"bench: ros_overhead N={N} ({sz.steps} steps × {sz.repeats}: in-process, events, single, "
                "events + eavesdropper)")
        runs: dict[str, list[dict[str, Any]]] = {"inprocess": [], "events": [], "single": [], "eaves": []}
        for _ in range(sz.repeats):  # interleaved: a noisy neighbour hits every column alike
            runs["inprocess"].append(inprocess_latency(ctx.model, N, sz.steps, solver="daqp", seed=seed, **common))
            for kind in EXECUTORS:
                runs[kind].append(session_latency(ctx.model, N, sz.steps, ctx.workdir, domain_id=ctx.domain_id,
                                                  solver="daqp", seed=seed, executor=kind, **common))
            runs["eaves"].append(session_latency(ctx.model, N, sz.steps, ctx.workdir, domain_id=ctx.domain_id,
                                                 solver="daqp", seed=seed, executor="events", eavesdrop=True,
                                                 **common))
        inproc = _median([r["median"] for r in runs["inprocess"]])
        row: dict[str, Any] = {"inprocess_ms": inproc, "solver": "daqp"}
        for kind in EXECUTORS:
            lat = _median([r["latency_ms"]["median"] for r in runs[kind]])
            row[kind] = {"latency_ms": lat, "p95_ms": _median([r["latency_ms"]["p95"] for r in runs[kind]]),
                         "overhead_ms": lat - inproc if lat is not None and inproc is not None else None,
                         "runs": [r["latency_ms"]["median"] for r in runs[kind]]}
        overhead[str(N)] = row
        with_e = _median([r["latency_ms"]["median"] for r in runs["eaves"]])
        eaves[str(N)] = {"without_ms": row["events"]["latency_ms"], "with_ms": with_e,
                         "difference_ms": (with_e - row["events"]["latency_ms"])
                         if with_e is not None and row["events"]["latency_ms"] is not None else None,
                         "skipped": [r["skipped"] for r in runs["eaves"]],
                         "runs": [r["latency_ms"]["median"] for r in runs["eaves"]]}
    out["overhead"] = overhead
    out["eavesdropper"] = eaves

    procs: dict[str, Any] = {}
    if ctx.domain_id is not None:
        for solver in sz.process_solvers:
            for N in sz.process_horizons:
                ctx.say(f"bench: ros_overhead five processes N={N} {solver} ({sz.process_steps} steps)")
                run_ = five_process_run(N, sz.process_steps, ctx.workdir, domain_id=ctx.domain_id, solver=solver,
                                        executor="events")
                inproc = inprocess_latency(ctx.model, N, min(sz.process_steps, 300), solver=solver,
                                           seed=cfg.seed + N, **common)["median"]
                lat = run_["latency_ms"]["median"]
                run_["inprocess_ms"] = inproc
                run_["overhead_ms"] = lat - inproc if lat is not None and inproc is not None else None
                procs[f"{solver}/{N}"] = run_
        N20 = 20 if 20 in sz.process_horizons else sz.process_horizons[0]
        ctx.say(f"bench: ros_overhead five processes N={N20} daqp, single-threaded executor")
        procs[f"daqp/{N20}/single"] = five_process_run(N20, sz.process_steps, ctx.workdir, domain_id=ctx.domain_id,
                                                       solver="daqp", executor="single")
    out["processes"] = procs

    ctx.say(f"bench: ros_overhead {sz.long_steps}-step session N={sz.long_horizon} with recorder and eavesdropper")
    out["long_session"] = session_latency(ctx.model, sz.long_horizon, sz.long_steps, ctx.workdir,
                                          domain_id=ctx.domain_id, solver="clarabel", seed=cfg.seed,
                                          executor="events", eavesdrop=True, record=True, **common)
    if ctx.domain_id is not None:
        ctx.say(f"bench: ros_overhead long-run memory ({sz.memory_steps} steps, history {sz.memory_history})")
        out["long_run_memory"] = long_run_memory(sz.memory_horizon, sz.memory_steps, sz.memory_history,
                                                 ctx.workdir, ctx.domain_id)
    return {"ros_overhead": out}


def table(results: dict[str, Any]) -> list[str]:
    """Markdown: overhead per executor, eavesdropper effect, five-process rates, long runs."""
    sec = results["ros_overhead"]
    lines = md_table(
        ["N", "in-process ms", "events ms", "events overhead ms", "single ms", "single overhead ms",
         "with eavesdropper ms", "eavesdropper skipped"],
        [[N, cell(r["inprocess_ms"]), cell(r["events"]["latency_ms"]), cell(r["events"]["overhead_ms"]),
          cell(r["single"]["latency_ms"]), cell(r["single"]["overhead_ms"]),
          cell(sec["eavesdropper"][N]["with_ms"]), sec["eavesdropper"][N]["skipped"]]
         for N, r in sec["overhead"].items()])
    if sec.get("processes"):
        lines += ["", *md_table(["five processes (solver/N)", "loop rate steps/s", "latency ms median",
                                 "p95", "overhead ms", "exit codes"],
                                [[name, cell(p["rate_steps_per_s"]), cell(p["latency_ms"]["median"]),
                                  cell(p["latency_ms"]["p95"]), cell(p.get("overhead_ms")),
                                  " ".join(f"{k}={v}" for k, v in p["exit_codes"].items())]
                                 for name, p in sec["processes"].items()])]
    long = sec.get("long_session")
    if long:
        lines += ["", f"{long['steps']}-step session N = {sec['sizes']['long_horizon']} with recorder and "
                      f"eavesdropper (Clarabel): wall time {cell(long['wall_s'])} s "
                      f"(loop {cell(long['loop_wall_s'])} s), "
                      f"eavesdropper skipped {long['skipped']}."]
    mem = sec.get("long_run_memory")
    if mem and "rss_start_mib" in mem:
        lines += ["", f"{mem['steps']}-step realtime-free session (N = {mem['horizon']}, history {mem['history']}): "
                      f"RSS {cell(mem['rss_start_mib'])} MiB at step {mem['rss_start_step']}, "
                      f"{cell(mem['rss_end_mib'])} MiB at step {mem['rss_end_step']} "
                      f"(peak {cell(mem['rss_peak_mib'])}), "
                      f"growth {cell(mem['growth_mib_per_1k_steps_second_half'])} MiB per 1,000 steps over the "
                      "second half."]
    return lines


SECTION = Section(name="ros_overhead", title="ROS overhead, loop rate and eavesdropper (issue 17)", run=run,
                  table=table, order=50, needs_ros=True, default=True)
