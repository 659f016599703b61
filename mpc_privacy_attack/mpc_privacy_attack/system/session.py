"""``mpc-privacy session``: every node of the system in one process on one executor.

Plant (lockstep), proxy, cloud, eavesdropper and recorder run on one executor (``EventsExecutor``,
or ``SingleThreadedExecutor`` with ``executor="single"``, see :func:`~mpc_privacy_cloud.ros.main.make_executor`)
on two DDS domains of their own (issue 14), each in its own rclpy context:

* the *plant domain* (``--domain-id``): plant, the proxy, the plant-side recorder (``OUT/bag/plant``:
  states and inputs, the ground truth); discovery ``LOCALHOST`` and no static peer, always;
* the *cloud domain* (``--cloud-domain-id``): the proxy's cloud-facing node, the cloud, the
  eavesdropper, the cloud-side recorder (``OUT/bag/cloud``: exactly what the cloud saw); discovery
  from the environment (``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_STATIC_PEERS``; LOCALHOST unless set).

``single_domain=True`` puts everything on the plant domain, with one recorder writing ``OUT/bag``
(the layout before issue 14; the bench compares both). ``OUT/summary.json``: keys listed in design.md.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_privacy_cloud.qp import DEFAULT_EPS, make_qp_solver
from mpc_privacy_cloud.ros import topics
from mpc_privacy_cloud.ros.domains import (
    PEERS_ENV,
    confine_transport,
    init_context,
    plant_context,
    resolve_domain_id,
    resolve_domain_pair,
)
from mpc_privacy_cloud.ros.main import callback_error_counts, callbacks_run, confine_discovery, make_executor
from mpc_privacy_plant.certificate_study import ReferenceError, reference_solution
from mpc_privacy_plant.closed_loop import run_closed_loop
from mpc_privacy_plant.mechanisms import relative_error
from mpc_privacy_plant.models import PlantModel, load_model


@dataclass(frozen=True)
class SessionConfig:
    """What a session runs (defaults: the quadruple tank, ``authors``, ``affine_permuted``, N = 20, K = 500)."""

    model_file: str | None = None
    scenario: str | None = None
    mechanism: str = "affine_permuted"
    horizon: int = 20
    steps: int = 500
    seed: int | None = None
    rekey_every: int | None = None
    key_distribution: str = "paper"
    record: bool = True
    eavesdrop: bool = True
    cloud: bool = True  # False: the cloud runs elsewhere (another process or host) on the same domain
    domain_id: int | None = None  # the plant domain (issue 14)
    cloud_domain_id: int | None = None  # the cloud domain (None: a free one other than the plant's)
    single_domain: bool = False  # True: every node on the plant domain (no boundary; for comparison)
    timeout: float = 600.0
    progress: bool = True
    solution_timeout: float = 2.0
    cloud_time_budget: float = 0.0
    cloud_solver: str = "clarabel"  # the cloud node's ``solver`` parameter: clarabel | daqp
    executor: str | None = None  # events | single (None: $MPC_PRIVACY_EXECUTOR, else events), issue 17
    # Fault injection (issue 7): a fraction of instances lost on the way to the cloud; a cloud
    # outage over [start, stop) steps (node destroyed, then a fresh one started); the
    # eavesdropper and recorder joining at a later step.
    drop_fraction: float = 0.0
    drop_seed: int = 0
    cloud_outage: tuple[int, int] | None = None
    late_join_step: int = 0


#: Topics that have a publisher from the start of a session (the proxy creates both structure publishers).
_ALWAYS_PUBLISHED = (topics.PLANT_STATE, topics.PLANT_CONTROL, topics.QP_STRUCTURE, topics.SEPARATE_HANDSHAKE,
                     topics.QP_INSTANCE, topics.QP_SOLUTION)


def _wait_for_discovery(executor, nodes: list[Any], timeout: float) -> None:
    """Spin until every subscription of ``nodes`` on a session topic has matched its publisher,
    so that no node misses the first step (DDS discovery is asynchronous)."""
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        pending = [s.topic_name for n in nodes for s in n.subscriptions
                   if s.topic_name in _ALWAYS_PUBLISHED and s.get_publisher_count() == 0]
        if not pending:
            return
        executor.spin_once(timeout_sec=0.02)
    raise TimeoutError(f"DDS discovery incomplete after {timeout} s: {sorted(set(pending))}")


#: A session has settled when no subscription callback has run for this long after the last step.
QUIET_SECONDS = 0.3
#: Longest wait for a session to settle after its last step.
SETTLE_TIMEOUT = 30.0


def _spin_until_quiet(executor: Any, nodes: list[Any], *, quiet: float, timeout: float) -> None:
    """Spin until no :func:`~mpc_privacy_cloud.ros.main.guarded` callback of ``nodes`` has run for
    ``quiet`` seconds and no node is ``busy`` (the eavesdropper's attack thread), or ``timeout``
    seconds have passed."""
    deadline = time.perf_counter() + timeout
    last, since = callbacks_run(nodes), time.perf_counter()
    while time.perf_counter() < deadline:
        executor.spin_once(timeout_sec=0.02)
        now, count = time.perf_counter(), callbacks_run(nodes)
        if count != last or any(getattr(node, "busy", False) for node in nodes):
            last, since = count, now
        elif now - since >= quiet:
            return


def _percentiles(values: list[float], scale: float = 1e3) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None}
    arr = np.asarray(values) * scale
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95))}


def run_session(config: SessionConfig, out: Path | str, *, model: PlantModel | None = None,
                observer: Callable[[dict[str, Any]], None] | None = None,
                before_start: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run one session and return its summary (also written to ``out/summary.json``).

    ``observer`` (tests, benchmarks) is called with the nodes by name after the run, before
    they are destroyed; ``before_start`` with the plant, proxy and cloud once the session's own
    nodes have matched, before step 0 (a test waits there for nodes of other processes to match).
    """
    confine_discovery()
    if not os.environ.get(PEERS_ENV):  # one host: every participant of the process on loopback (issue 14)
        confine_transport()
    else:
        print(f"session: WARNING: {PEERS_ENV} is set: the process keeps its network transport for the cloud "
              "side, so the plant domain is reachable from those peers; across hosts run the proxy with the "
              "relay (mpc_privacy_plant relay) instead", file=sys.stderr)
    import rclpy  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()

    from mpc_privacy_cloud.cloud_node import CloudNode  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()
    from mpc_privacy_plant.plant_node import PlantNode  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()
    from mpc_privacy_plant.proxy_node import ProxyNode  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model or load_model(config.model_file, scenario=config.scenario)
    if config.single_domain:
        domain_id, cloud_domain_id = resolve_domain_id(config.domain_id), None
    else:  # --domain-id / ROS_DOMAIN_ID / a free one; --cloud-domain-id / another free one
        domain_id, cloud_domain_id = resolve_domain_pair(config.domain_id, config.cloud_domain_id)
    ctx = plant_context(domain_id)
    cloud_ctx = ctx if cloud_domain_id is None else init_context(cloud_domain_id)
    executor = make_executor(config.executor, context=ctx)  # spins the nodes of both contexts
    nodes: list[Any] = []
    try:
        from rclpy.parameter import Parameter  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()

        def params(**kw: Any) -> list[Parameter]:
            return [Parameter(k, value=v) for k, v in kw.items()]

        plant = PlantNode(model=model, context=ctx, autostart=False, parameter_overrides=params(
            steps=config.steps, mode="lockstep", deadline=max(2.0, 4 * config.solution_timeout)))
        proxy = ProxyNode(model=model, seed=config.seed, context=ctx, cloud_context=cloud_ctx,
                          parameter_overrides=params(
            horizon=config.horizon, mechanism=config.mechanism, key_distribution=config.key_distribution,
            rekey_every=config.rekey_every or 0, solution_timeout=config.solution_timeout))

        def make_cloud() -> CloudNode:
            return CloudNode(context=cloud_ctx, parameter_overrides=params(
                drop_fraction=config.drop_fraction, drop_seed=config.drop_seed,
                time_budget=config.cloud_time_budget, solver=config.cloud_solver))

        cloud = make_cloud() if config.cloud else None
        clouds = [cloud] if cloud is not None else []
        nodes += [n for n in (plant, proxy, cloud) if n is not None]
        observers: dict[str, Any] = {"recorder": None, "cloud_recorder": None, "eavesdropper": None}

        def join_observers() -> None:
            if config.record:
                from mpc_privacy_attack.recorder_node import RecorderNode  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()

                if cloud_domain_id is None:
                    observers["recorder"] = RecorderNode(context=ctx, bag_path=out / "bag")
                else:  # OUT/bag/plant: the ground truth; OUT/bag/cloud: what the cloud saw
                    observers["recorder"] = RecorderNode(context=ctx, bag_path=out / "bag", side="plant")
                    observers["cloud_recorder"] = RecorderNode(context=cloud_ctx, bag_path=out / "bag", side="cloud")
            if config.eavesdrop:
                from mpc_privacy_attack.eavesdropper_node import EavesdropperNode  # noqa: PLC0415 -- session stays rclpy-free at import (bench, figures); rclpy after confine_transport()

                observers["eavesdropper"] = EavesdropperNode(context=cloud_ctx)
            for node in observers.values():
                if node is not None:
                    nodes.append(node)
                    executor.add_node(node)

        for node in nodes:
            executor.add_node(node)
        if config.late_join_step <= 0:
            join_observers()
        _wait_for_discovery(executor, [n for n in nodes if n is not plant] + proxy.gateway_nodes[1:], timeout=30.0)
        if before_start is not None:
            before_start({"plant": plant, "proxy": proxy, "cloud": cloud})
        plant.start()
        start = time.perf_counter()
        last_report = 0
        outage = config.cloud_outage
        while not plant.done:
            executor.spin_once(timeout_sec=0.05)
            k = plant.sim.k
            if config.late_join_step > 0 and observers["recorder"] is None and observers["eavesdropper"] is None \
                    and k >= config.late_join_step:
                join_observers()
            if outage is not None and cloud is not None and outage[0] <= k < outage[1]:
                executor.remove_node(cloud)
                nodes.remove(cloud)
                cloud.destroy_node()
                cloud = None
            elif outage is not None and cloud is None and k >= outage[1]:
                cloud = make_cloud()
                clouds.append(cloud)
                nodes.append(cloud)
                executor.add_node(cloud)
            if time.perf_counter() - start > config.timeout:
                raise TimeoutError(f"session did not finish {config.steps} steps in {config.timeout} s")
            if config.progress and plant.sim.k - last_report >= max(1, config.steps // 20):
                last_report = plant.sim.k
                print(f"\r  step {plant.sim.k}/{config.steps}", end="", file=sys.stderr, flush=True)
        # Let the last messages reach the recorder and the eavesdropper: spin until no callback has run
        # for QUIET_SECONDS (an eavesdropper still attacking a burst of keys keeps the count moving).
        _spin_until_quiet(executor, nodes, quiet=QUIET_SECONDS, timeout=SETTLE_TIMEOUT)
        if config.progress:
            print(f"\r  step {plant.sim.k}/{config.steps}", file=sys.stderr)
        wall = time.perf_counter() - start
        recorder, eavesdropper = observers["recorder"], observers["eavesdropper"]
        summary = build_summary(config, model, plant, proxy, clouds, eavesdropper, wall, recorder=recorder,
                                cloud_recorder=observers["cloud_recorder"])
        summary["domain_id"] = domain_id
        summary["cloud_domain_id"] = cloud_domain_id if cloud_domain_id is not None else domain_id
        if observer is not None:
            observer({"plant": plant, "proxy": proxy, "cloud": cloud, "clouds": clouds, "recorder": recorder,
                      "cloud_recorder": observers["cloud_recorder"], "eavesdropper": eavesdropper})
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if callable(close):
                close()
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        if cloud_ctx is not ctx:
            rclpy.shutdown(context=cloud_ctx)
        rclpy.shutdown(context=ctx)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


@dataclass(frozen=True)
class Accuracy:
    """Off-the-hot-path accuracy and cost figures of a session (issue 15), see :func:`accuracy`."""

    solution_errors: list[float]  # applied plans (decisions from the cloud) against the reference
    cloud_errors: list[float]  # the cloud's answers mapped back, before anything the proxy does
    local_solve_seconds: list[float]  # a DAQP solve of the same plain problem, per answered step
    reference_disagreement: float  # largest DAQP/Clarabel disagreement of the reference
    reference_failures: int  # answered states without a reference (a solve failed, or they disagreed)


def accuracy(model: PlantModel, N: int, states: list[np.ndarray], decisions: list[Any]) -> Accuracy:
    """Errors of the applied plans and of the cloud's mapped-back answers against an independent
    reference, and the cost of solving the plain problem locally, after the run.

    The reference is :func:`~mpc_privacy_plant.certificate_study.reference_solution`: DAQP and
    Clarabel at eps 1e−12 on the plain dense problem, required to agree — no code shared with the
    proxy's path (certificate or polish). Errors are ``‖z − z_ref‖₂ / max(1, ‖z_ref‖₂)``. The local
    solve is DAQP at the cloud's default settings (eps 1e−9) on the plain problem of every
    answered state, one workspace reused (as a local controller would run it).
    """
    mpc = model.dense(N)
    chosen = [d for d in decisions if d.step < len(states) and (d.z is not None or d.z_raw is not None)]
    pairs = [(mpc.linear_term(states[d.step]), mpc.rhs(states[d.step])) for d in chosen]
    refs: list[np.ndarray | None]
    failures = 0
    try:
        z_ref, disagreement = reference_solution(mpc.H, mpc.G, pairs)
        refs = list(z_ref)
    except ReferenceError:  # some state has no reference (e.g. infeasible): one by one, counted
        refs, disagreement = [], 0.0
        for pair in pairs:
            try:
                one, dis = reference_solution(mpc.H, mpc.G, [pair])
                refs.append(one[0])
                disagreement = max(disagreement, dis)
            except ReferenceError:
                refs.append(None)
                failures += 1
    sol, cloud = [], []
    for d, ref in zip(chosen, refs, strict=True):
        if ref is None:
            continue
        if d.z is not None:
            sol.append(relative_error(d.z, ref))
        if d.z_raw is not None and np.size(d.z_raw) == ref.size:
            cloud.append(relative_error(d.z_raw, ref) if np.isfinite(d.z_raw).all() else float("inf"))
    local = make_qp_solver("daqp", mpc.H, mpc.G, eps=DEFAULT_EPS)
    times = []
    for q, e in pairs:
        t0 = time.perf_counter()
        local.solve(q, e)
        times.append(time.perf_counter() - t0)
    return Accuracy(sol, cloud, times, disagreement, failures)


def build_summary(config: SessionConfig, model: PlantModel, plant: Any, proxy: Any, clouds: list[Any],
                  eavesdropper: Any, wall: float, *, recorder: Any = None,
                  cloud_recorder: Any = None) -> dict[str, Any]:
    """The summary.json of design.md from the nodes' records.

    ``callback_errors`` is ``{node: {topic: {exception type: count}}}`` of every exception a
    subscription callback raised and :func:`~mpc_privacy_cloud.ros.main.guarded` caught (``{}``
    in a healthy run).
    """
    y = np.asarray(plant.log.y[:-1])
    u = np.asarray(plant.log.u)
    K = len(u)
    tol = 1e-7
    violations = int(np.sum((u < model.u_min - tol) | (u > model.u_max + tol))
                     + np.sum((y < model.y_min - 1e-6) | (y > model.y_max + 1e-6)))
    fallbacks = int(proxy.core.counters.decisions.get("fallback", 0)) + plant.log.holds
    # Plain closed loop in-process (same model, horizon, solver) for the solution error.
    plain = run_closed_loop(model, config.horizon, K)
    dy = float(np.max(np.abs(np.asarray(plant.log.y[:K]) - plain.y[:K]))) if K else float("nan")
    acc = accuracy(model, config.horizon, plant.log.x, proxy.decisions)
    core = proxy.core
    verified = max(1, core.verified)
    summary: dict[str, Any] = {
        "model": model.name,
        "mechanism": config.mechanism,
        "horizon": config.horizon,
        "steps": K,
        "rmse": float(np.linalg.norm(y) / np.sqrt(K)) if K else None,
        "max_abs_u": float(np.max(np.abs(u))) if K else None,
        "constraint_violations": violations,
        "fallbacks": fallbacks,
        "plant_holds": plant.log.holds,
        "solve_time_ms": _percentiles(proxy.solve_times),
        "step_latency_ms": _percentiles(plant.log.latency),
        "max_abs_dy_vs_plain": dy,
        "solution_error": max(acc.solution_errors) if acc.solution_errors else None,
        "cloud_error": max(acc.cloud_errors) if acc.cloud_errors else None,
        "certified_fraction": core.certified / verified if core.verified else None,
        "local_polish": bool(core.local_polish),
        "proxy_ms": _percentiles(core.proxy_seconds),
        "local_polish_ms": _percentiles(core.local_seconds),
        "local_solve_ms": _percentiles(acc.local_solve_seconds),
        "reference_disagreement": acc.reference_disagreement,
        "reference_failures": acc.reference_failures,
        "rekeys": proxy.core.counters.rekeys,
        "faults": {
            "dropped_instances": sum(len(c.dropped) for c in clouds),
            "cloud_restarts": max(0, len(clouds) - 1),
            "cloud_rejected_messages": sum(c.rejected for c in clouds),
            "plant_rejected_inputs": plant.log.rejected_inputs,
            "proxy_fallbacks": int(proxy.core.counters.decisions.get("fallback", 0)),
        },
        "rejections": dict(proxy.core.counters.rejections),
        "wall_time_s": wall,
        "callback_errors": callback_error_counts(
            [n for n in (plant, proxy, *clouds, eavesdropper, recorder, cloud_recorder) if n is not None]),
    }
    summary["attack"] = eavesdropper.summary(model) if eavesdropper is not None else None
    return summary
