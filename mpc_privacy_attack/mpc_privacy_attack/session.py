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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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
    domain_id: int | None = None
    timeout: float = 600.0
    progress: bool = True
    drop_fraction: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def pick_domain_id(requested: int | None) -> int:
    """The DDS domain of a session: the requested one, ``ROS_DOMAIN_ID``, or a random one in 1–100."""
    if requested is not None:
        return requested
    if os.environ.get("ROS_DOMAIN_ID"):
        return int(os.environ["ROS_DOMAIN_ID"])
    return random.SystemRandom().randint(1, 100)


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

        plant = PlantNode(model=model, context=ctx,
                          parameter_overrides=params(steps=config.steps, mode="lockstep"))
        proxy = ProxyNode(model=model, seed=config.seed, context=ctx, parameter_overrides=params(
            horizon=config.horizon, mechanism=config.mechanism, key_distribution=config.key_distribution,
            rekey_every=config.rekey_every or 0))
        cloud = CloudNode(context=ctx)
        nodes += [plant, proxy, cloud]
        recorder = eavesdropper = None
        if config.record:
            from mpc_privacy_attack.recorder_node import RecorderNode

            recorder = RecorderNode(context=ctx, bag_path=out / "bag")
            nodes.append(recorder)
        if config.eavesdrop:
            from mpc_privacy_attack.eavesdropper_node import EavesdropperNode

            eavesdropper = EavesdropperNode(context=ctx)
            nodes.append(eavesdropper)
        for node in nodes:
            executor.add_node(node)
        start = time.perf_counter()
        last_report = 0
        while not plant.done:
            executor.spin_once(timeout_sec=0.05)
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
        summary = build_summary(config, model, plant, proxy, cloud, eavesdropper, wall)
        if observer is not None:
            observer({"plant": plant, "proxy": proxy, "cloud": cloud, "recorder": recorder,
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

    mpc = model.dense(N)
    solver = ClarabelQPSolver(mpc.H, mpc.G)
    errors = []
    for decision in decisions:
        if decision.z is None or decision.step >= len(states):
            continue
        x = states[decision.step]
        ref = solver.solve(mpc.linear_term(x), mpc.rhs(x))
        if ref.ok:
            errors.append(float(np.linalg.norm(decision.z - ref.x) / max(1.0, np.linalg.norm(ref.x))))
    return errors


def build_summary(config: SessionConfig, model: PlantModel, plant, proxy, cloud, eavesdropper,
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
        "rejections": dict(proxy.core.counters.rejections),
        "wall_time_s": wall,
    }
    summary["attack"] = eavesdropper.summary(model) if eavesdropper is not None else None
    return summary
