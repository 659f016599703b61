"""``mpc-privacy session``: every node of the system in one process on one executor.

Plant (lockstep), proxy, cloud, eavesdropper and recorder run on one ``SingleThreadedExecutor``
in their own rclpy context, on a DDS domain of their own and with discovery confined to this host.
The session writes the bag to ``OUT/bag`` and ``OUT/summary.json`` (keys listed in design.md).
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_privacy_cloud import topics
from mpc_privacy_cloud.ros_main import confine_discovery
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
    domain_id: int | None = None
    timeout: float = 600.0
    progress: bool = True
    solution_timeout: float = 2.0
    cloud_time_budget: float = 0.0
    cloud_solver: str = "clarabel"  # the cloud node's ``solver`` parameter: clarabel | daqp
    # Fault injection (issue 7): a fraction of instances lost on the way to the cloud; a cloud
    # outage over [start, stop) steps (node destroyed, then a fresh one started); the
    # eavesdropper and recorder joining at a later step.
    drop_fraction: float = 0.0
    drop_seed: int = 0
    cloud_outage: tuple[int, int] | None = None
    late_join_step: int = 0


def pick_domain_id(requested: int | None) -> int:
    """The DDS domain of a session: the requested one, ``ROS_DOMAIN_ID``, or a random one in 1–100."""
    if requested is not None:
        return requested
    if os.environ.get("ROS_DOMAIN_ID"):
        return int(os.environ["ROS_DOMAIN_ID"])
    return random.SystemRandom().randint(1, 100)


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


def _percentiles(values: list[float], scale: float = 1e3) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None}
    arr = np.asarray(values) * scale
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95))}


def run_session(config: SessionConfig, out: Path | str, *, model: PlantModel | None = None,
                observer: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run one session and return its summary (also written to ``out/summary.json``).

    ``observer`` (tests, benchmarks) is called with the nodes by name after the run, before
    they are destroyed.
    """
    confine_discovery()
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from mpc_privacy_cloud.cloud_node import CloudNode
    from mpc_privacy_plant.plant_node import PlantNode
    from mpc_privacy_plant.proxy_node import ProxyNode

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model or load_model(config.model_file, scenario=config.scenario)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=pick_domain_id(config.domain_id))
    executor = SingleThreadedExecutor(context=ctx)
    nodes: list[Any] = []
    try:
        from rclpy.parameter import Parameter

        def params(**kw: Any) -> list[Parameter]:
            return [Parameter(k, value=v) for k, v in kw.items()]

        plant = PlantNode(model=model, context=ctx, autostart=False, parameter_overrides=params(
            steps=config.steps, mode="lockstep", deadline=max(2.0, 4 * config.solution_timeout)))
        proxy = ProxyNode(model=model, seed=config.seed, context=ctx, parameter_overrides=params(
            horizon=config.horizon, mechanism=config.mechanism, key_distribution=config.key_distribution,
            rekey_every=config.rekey_every or 0, solution_timeout=config.solution_timeout))

        def make_cloud() -> CloudNode:
            return CloudNode(context=ctx, parameter_overrides=params(
                drop_fraction=config.drop_fraction, drop_seed=config.drop_seed,
                time_budget=config.cloud_time_budget, solver=config.cloud_solver))

        cloud = make_cloud() if config.cloud else None
        clouds = [cloud] if cloud is not None else []
        nodes += [n for n in (plant, proxy, cloud) if n is not None]
        observers: dict[str, Any] = {"recorder": None, "eavesdropper": None}

        def join_observers() -> None:
            if config.record:
                from mpc_privacy_attack.recorder_node import RecorderNode

                observers["recorder"] = RecorderNode(context=ctx, bag_path=out / "bag")
            if config.eavesdrop:
                from mpc_privacy_attack.eavesdropper_node import EavesdropperNode

                observers["eavesdropper"] = EavesdropperNode(context=ctx)
            for node in observers.values():
                if node is not None:
                    nodes.append(node)
                    executor.add_node(node)

        for node in nodes:
            executor.add_node(node)
        if config.late_join_step <= 0:
            join_observers()
        _wait_for_discovery(executor, [n for n in nodes if n is not plant], timeout=30.0)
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
        # let the last messages reach the recorder and the eavesdropper
        settle = time.perf_counter() + 0.3
        while time.perf_counter() < settle:
            executor.spin_once(timeout_sec=0.02)
        if config.progress:
            print(f"\r  step {plant.sim.k}/{config.steps}", file=sys.stderr)
        wall = time.perf_counter() - start
        recorder, eavesdropper = observers["recorder"], observers["eavesdropper"]
        summary = build_summary(config, model, plant, proxy, clouds, eavesdropper, wall)
        if observer is not None:
            observer({"plant": plant, "proxy": proxy, "cloud": cloud, "clouds": clouds, "recorder": recorder,
                      "eavesdropper": eavesdropper})
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if callable(close):
                close()
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=ctx)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _solution_errors(model: PlantModel, N: int, states: list[np.ndarray], decisions) -> list[float]:
    """‖z*_transformed − z*_plain‖ / max(1, ‖z*_plain‖) for every step the proxy answered from the cloud."""
    from mpc_privacy_cloud.qp import ClarabelQPSolver
    from mpc_privacy_plant.mechanisms.refine import KKTPolisher

    mpc = model.dense(N)
    solver = ClarabelQPSolver(mpc.H, mpc.G, eps=1e-10)
    polisher = KKTPolisher(mpc.H, mpc.G)  # a certified reference: Clarabel alone is good to ~1e-6 here
    errors = []
    for decision in decisions:
        if decision.z is None or decision.step >= len(states):
            continue
        x = states[decision.step]
        q, b = mpc.linear_term(x), mpc.rhs(x)
        ref = solver.solve(q, b)
        if ref.ok:
            z_ref = polisher.polish(ref.x, q, b).z
            errors.append(float(np.linalg.norm(decision.z - z_ref) / max(1.0, np.linalg.norm(z_ref))))
    return errors


def build_summary(config: SessionConfig, model: PlantModel, plant, proxy, clouds, eavesdropper,
                  wall: float) -> dict[str, Any]:
    """The summary.json of design.md from the nodes' records."""
    from mpc_privacy_plant.closed_loop import run_closed_loop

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
    z_err = _solution_errors(model, config.horizon, plant.log.x, proxy.decisions)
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
        "solution_error": max(z_err) if z_err else None,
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
    }
    summary["attack"] = eavesdropper.summary(model) if eavesdropper is not None else None
    return summary
