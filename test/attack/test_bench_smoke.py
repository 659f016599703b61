"""Smoke tests of ``mpc-privacy bench`` (issue 8): keys, finite numbers, positive ratios.

No timing assertions: the machine is shared, only the shape and sanity of the output is tested.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from mpc_privacy_attack.studies.bench import (
    BenchConfig,
    BenchError,
    format_table,
    growth_exponent,
    make_backend,
    peers_available,
    run_bench,
)

# The no-ROS part of the quick configuration: two tiny horizons, two tiny random plants.
TINY = replace(BenchConfig.quick(), horizons=(5, 8), samples={5: 5}, rekeys={5: 1}, random_n=(4, 5),
               random_samples=5, sections=("cloud", "random_n"))


def _positive(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def _check_dist(d: dict[str, Any]) -> None:
    assert d["n"] >= 1
    assert _positive(d["median"]) and _positive(d["p95"])
    assert d["p95"] >= d["median"]


@pytest.fixture(scope="module")
def tiny_results(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Any]:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    return run_bench(out, config=TINY, log=lambda _msg: None), out


def test_cloud_figures_are_finite_and_ratios_positive(tiny_results) -> None:
    results, out = tiny_results
    assert results["errors"] == {}
    assert json.loads(out.read_text()) == results  # the JSON written is what was returned
    backends = results["meta"]["backends"]
    assert {"clarabel_qdldl", "clarabel_faer"} <= set(backends)
    assert set(results["cloud"]) == {"5", "8"}
    for fig in results["cloud"].values():
        assert fig["reference_certified_fraction"] == 1.0  # the reference must be certified by the polish
        for b in backends:
            for problem in ("plain", "transformed"):
                _check_dist(fig["solve_ms"][b][problem])
                err = fig["error"][b][problem]
                assert math.isfinite(err["max"]) and 0 <= err["median"] <= err["max"]
                assert 0.0 <= fig["solved_fraction"][b][problem] <= 1.0
            _check_dist(fig["ratio_transformed_plain"][b])
        for problem in ("plain", "transformed"):
            _check_dist(fig["ratio_faer_qdldl"][problem])
            if "daqp" in backends:
                _check_dist(fig["ratio_clarabel_daqp"][problem])
        # the plain problem solved by the cloud's own back-end agrees with the certified reference
        # far below the solution scale (Clarabel at 1e-9 on a problem with cond(H) ~ 1e2 here)
        assert fig["error"]["clarabel_qdldl"]["plain"]["max"] < 1e-4
    choice = results["backend_choice"]
    assert choice["default"] == "clarabel"
    assert choice["daqp_second_backend"] in ((None,) if "daqp" not in backends else (True, False))


def test_proxy_eavesdropper_and_scaling_keys(tiny_results) -> None:
    results, _ = tiny_results
    for N, figs in results["proxy"].items():
        for name in ("instance", "recover", "polish", "rekey", "cloud_adopt"):
            _check_dist(figs[name]["ms"])
            _check_dist(figs[name]["fraction_of_solve"])
        attacks = results["eavesdropper"][N]
        for name in ("theorem3", "theorem5", "theorem6", "exact_spectrum"):
            _check_dist(attacks[name]["update_ms"])
            _check_dist(attacks[name]["fraction_of_solve"])
    rn = results["random_n"]["n"]
    assert set(rn) == {"4", "5"}
    for fig in rn.values():
        _check_dist(fig["cloud"]["solve_ms"]["clarabel_qdldl"]["transformed"])
    for key in ("vs_N", "vs_n"):
        exps = results["scaling"][key]
        assert "cloud.clarabel_qdldl.transformed" in exps
        assert all(v is None or math.isfinite(v) for v in exps.values())
    table = format_table(results)
    assert "Cloud solve" in table and "Growth exponents against N" in table


def test_the_markdown_carries_date_machine_and_commit(tiny_results, tmp_path) -> None:
    """`make bench` writes doc/results/bench.md from bench.json (issue 13): date, machine, commit."""
    import os
    import re

    from mpc_privacy_attack.studies import render

    results, out = tiny_results
    env = results["meta"]["environment"]
    assert env["cores"] == os.cpu_count() and env["cpu"]
    assert re.fullmatch(r"[0-9a-f]{40}", env["git_commit"])  # the tests run in the checkout
    md = tmp_path / "doc" / "bench.md"
    assert render.main(["bench", str(out), str(md)]) == 0
    text = md.read_text()
    assert text.startswith("# mpc-privacy bench")
    for needle in (f"- date: {env['date']}", env["cpu"], f"{env['cores']} logical cores", env["git_commit"],
                   "## Cloud solve", "## Random plants", "| N | nv×c | back-end |"):
        assert needle in text, needle
    assert text == format_table(results) + "\n"  # rendered from the JSON: the same as the command prints
    # every table is a well-formed pipe table: all lines of one table have the same number of cells
    tables, current = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            current.append(line.count("|"))
        elif current:
            tables.append(current)
            current = []
    assert tables and all(len(set(t)) == 1 for t in tables)


def test_a_section_module_plugs_in_without_editing_the_runner(tmp_path, monkeypatch) -> None:
    """A module of the bench package with a SECTION is found, run, stored and tabled (bench-sections.md)."""
    import mpc_privacy_attack.studies.bench as package
    from mpc_privacy_attack.studies.bench import sections

    (tmp_path / "zz_probe.py").write_text(
        "from mpc_privacy_attack.studies.bench.section import Section, md_table\n"
        "def run(ctx):\n"
        "    return {'zz_probe': {'quick': ctx.quick, 'n': len(ctx.backends)}, 'scaling': {'zz': {'x': 1.0}}}\n"
        "def table(results):\n"
        "    return md_table(['quick', 'n'], [[results['zz_probe']['quick'], results['zz_probe']['n']]])\n"
        "SECTION = Section(name='zz_probe', title='Probe section', run=run, table=table, order=99, default=False)\n")
    monkeypatch.setattr(package, "__path__", [*package.__path__, str(tmp_path)])
    assert list(sections())[-1] == "zz_probe"
    assert "zz_probe" not in [s.name for s in sections().values() if s.default]
    results = run_bench(tmp_path / "b.json", config=replace(TINY, sections=("zz_probe",)), log=lambda _msg: None)
    assert results["errors"] == {} and results["meta"]["sections"] == ["zz_probe"]
    assert results["zz_probe"] == {"quick": True, "n": len(results["meta"]["backends"])}
    assert results["scaling"]["zz"] == {"x": 1.0}
    assert "## Probe section" in format_table(results) and "cloud" not in results


def test_growth_exponent_recovers_a_power_law() -> None:
    sizes = [5, 20, 50, 100]
    assert growth_exponent(sizes, [3.0 * s**1.7 for s in sizes]) == pytest.approx(1.7, rel=1e-12)
    assert growth_exponent([5], [1.0]) is None  # one point gives no slope
    assert growth_exponent([5, 10], [None, 2.0]) is None


def test_unknown_backend_and_section_are_refused(tmp_path) -> None:
    with pytest.raises(BenchError, match="unknown back-end"):
        make_backend("gurobi", np.eye(2), np.zeros((0, 2)))
    with pytest.raises(BenchError, match="unknown bench sections"):
        run_bench(tmp_path / "x.json", config=replace(TINY, sections=("cloud", "gpu")))
    assert not (tmp_path / "x.json").exists()


@pytest.mark.skipif(peers_available()["daqp"] is None, reason="DAQP (requirements/bench.txt) not installed")
def test_daqp_backend_solves_a_small_qp() -> None:
    # min ½‖ζ‖² + 1ᵀζ s.t. ζ ≥ −½ : optimum ζ = −½·1 (active), exact for an active-set method
    ans = make_backend("daqp", np.eye(2), -np.eye(2)).solve(np.ones(2), 0.5 * np.ones(2))
    assert ans.ok
    np.testing.assert_allclose(ans.x, [-0.5, -0.5], atol=1e-12)


@pytest.mark.slow
@pytest.mark.ros
def test_quick_bench_with_session_and_memory(tmp_path) -> None:
    cfg = replace(BenchConfig.quick(), horizons=(5,), samples={5: 4}, rekeys={5: 1}, random_n=(4,),
                  session_steps=8, memory_steps=8)
    results = run_bench(tmp_path / "b.json", config=cfg, log=lambda _msg: None)
    assert results["errors"] == {}
    ses = results["session"]["5"]
    assert ses["steps"] == 8
    assert ses["callback_errors"] == {}
    _check_dist(ses["inprocess_latency_ms"])
    assert _positive(ses["ros_latency_ms"]["median"]) and _positive(ses["ratio_ros_inprocess"]["median"])
    # lockstep: one state, instance, solution and input per step; the recorder joins by discovery,
    # so the first messages of the volatile stream topics may be missed, never more than 4 per step
    for topic in ("/plant/state", "/cloud/qp_instance", "/cloud/qp_solution", "/plant/control"):
        assert ses["per_topic"][topic]["messages"] >= 1
    assert 0 < ses["stream_messages_per_step"] <= 4 and _positive(ses["stream_bytes_per_step"])
    assert ses["per_topic"]["/cloud/qp_structure"]["messages"] == 1  # latched: never missed
    mem = results["memory"]
    assert all(_positive(p["peak_rss_mib"]) for p in mem["processes"].values())
    assert _positive(mem["ratio_session_imports"])


@pytest.mark.ros
@pytest.mark.parametrize("solver", ["clarabel", "daqp"])
def test_bench_solvers_are_the_clouds(solver: str, ros_context, monkeypatch: pytest.MonkeyPatch) -> None:
    """The bench's column for ``--solver X`` runs the solver object a cloud node started with
    ``solver:=X`` builds: same class, same settings (issue 12: no wrapper with settings of its own)."""
    from rclpy.parameter import Parameter

    import mpc_privacy_cloud.service as service_module
    from mpc_privacy_attack.studies.bench import CloudBackend
    from mpc_privacy_cloud.cloud_node import CloudNode
    from mpc_privacy_plant.mechanisms.dense import DenseMechanism
    from mpc_privacy_plant.models import load_model

    built: list[Any] = []
    real = service_module.make_qp_solver

    def spy(*args: Any, **kw: Any) -> Any:
        built.append(real(*args, **kw))
        return built[-1]

    monkeypatch.setattr(service_module, "make_qp_solver", spy)
    model = load_model()
    mech = DenseMechanism("affine_permuted", model.dense(5), seed=1)
    structure = mech.structure()
    node = CloudNode(context=ros_context, parameter_overrides=[Parameter("solver", value=solver)])
    try:
        node.service.set_structure(structure.epoch, structure.H, structure.G)
    finally:
        node.destroy_node()
    cloud_solver = built[-1]
    bench = make_backend("clarabel_qdldl" if solver == "clarabel" else "daqp", structure.H, structure.G)
    assert isinstance(bench, CloudBackend)
    bench_solver = built[-1]
    assert bench_solver is not cloud_solver and bench.solver is bench_solver
    assert type(bench_solver) is type(cloud_solver)
    assert bench_solver.settings == cloud_solver.settings
    expected = {"clarabel": "ClarabelQPSolver", "daqp": "DaqpQPSolver"}[solver]
    assert type(bench_solver).__name__ == expected
    # and the bench answers through the cloud's service: the same solution as the cloud's solver
    inst = mech.instance(0, model.x0)
    ans, ref = bench.solve(inst.f, inst.e), cloud_solver.solve(inst.f, inst.e)
    assert ans.ok and ref.ok
    np.testing.assert_array_equal(ans.x, ref.x)  # same object type, settings and data: bit-identical


@pytest.mark.skipif(peers_available()["osqp"] is None, reason="OSQP (requirements/bench.txt) not installed")
def test_osqp_is_the_registered_back_end() -> None:
    from mpc_privacy_attack.studies.bench import PeerBackend
    from mpc_privacy_cloud.qp import OsqpQPSolver, available_qp_backends

    assert "osqp" in available_qp_backends()
    bench = make_backend("osqp", np.eye(2), -np.eye(2))
    assert isinstance(bench, PeerBackend) and isinstance(bench.solver, OsqpQPSolver)
    ans = bench.solve(np.ones(2), 0.5 * np.ones(2))
    assert ans.ok
    # polishing makes the ADMM answer exact for its active set (both bounds active here)
    np.testing.assert_allclose(ans.x, [-0.5, -0.5], atol=1e-9)


@pytest.mark.skipif(peers_available()["osqp"] is None, reason="OSQP (requirements/bench.txt) not installed")
def test_osqp_back_end_reports_statuses_like_the_others() -> None:
    from mpc_privacy_cloud.qp import QPStatus, make_qp_solver

    solver = make_qp_solver("osqp", np.eye(2), np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert solver.solve(np.zeros(2), [-1.0, -1.0]).status is QPStatus.PRIMAL_INFEASIBLE  # x ≤ −1 and x ≥ 1
    assert solver.solve([np.nan, 0.0], [1.0, 1.0]).status is QPStatus.INVALID_INPUT
    res = solver.solve(np.array([-4.0, 2.0]), [1.0, 1.0])  # min ½‖x‖² − 4x₀ + 2x₁, x₀ ≤ 1: x = (1, −2)
    assert res.ok
    np.testing.assert_allclose(res.x, [1.0, -2.0], atol=1e-9)  # polished: exact for its active set
    assert res.y[0] == pytest.approx(3.0, abs=1e-8) and res.primal_residual <= 1e-9
