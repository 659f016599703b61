"""``mpc-privacy study``: the Dask engine gives the serial table, resumes, records failures (issue 19).

The cells are real (plant generator → pipeline → eavesdropper core → scoring), kept small
(N = 8 … 10, 6 closed-loop steps) so one study takes seconds; the LocalCluster has two worker
processes with one thread each, on loopback, without a dashboard.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from mpc_privacy_attack.studies import study
from mpc_privacy_attack.studies.study import (
    CELLS_FILE,
    VOLATILE_FIELDS,
    StudyError,
    expand_cells,
    parse_spec,
    read_rows,
    run_study,
    table_rows,
)

#: A spec of 12 cells: 3 plants (one of them impossible: CB = CAB = 0 needs n − 2m ≥ p, here
#: n = 2, m = p = 1, so its cells fail in the worker) × 2 mechanisms × 2 seeds.
SPEC: dict[str, Any] = {
    "name": "test",
    "plants": [{"class": "random_stable"}, {"class": "cb_zero"}, {"class": "cb_cab_zero", "n": 2, "m": 1, "p": 1}],
    "mechanisms": ["affine_permuted", "separate"],
    "horizons": [8],
    "seeds": 2,
    "steps": 6,
}
BAD_PLANT = "cb_cab_zero_n2_m1_p1"


def _stable(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without the fields that depend on the machine and the moment (time, worker)."""
    return [{k: v for k, v in r.items() if k not in VOLATILE_FIELDS} for r in rows]


def _lines(out: Path) -> list[str]:
    return (out / CELLS_FILE).read_text().splitlines()


@pytest.fixture
def count_computed(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Cell ids computed in this process (serial runs): study._compute wrapped with a counter."""
    seen: list[str] = []
    original = study._compute

    def counted(cell: study.Cell) -> dict[str, Any]:
        seen.append(cell.cell_id)
        return original(cell)

    monkeypatch.setattr(study, "_compute", counted)
    return seen


def test_cluster_table_equals_serial_table(tmp_path: Path) -> None:
    spec = parse_spec(SPEC)
    serial = run_study(spec, tmp_path / "serial", serial=True, report=False)
    cluster = run_study(spec, tmp_path / "cluster", workers=2, report=False)
    assert (serial.engine, cluster.engine) == ("serial", "local:2")
    assert serial.computed == cluster.computed == 12
    a, b = table_rows(spec, tmp_path / "serial"), table_rows(spec, tmp_path / "cluster")
    assert len(a) == len(b) == 12
    assert _stable(a) == _stable(b)  # bit for bit: BLAS single-threaded in both, the same seeds
    # The cluster's cells ran in worker processes, not here.
    workers = {r["worker"] for r in b if r["worker"]}
    assert workers and all(not w.endswith(f":{os.getpid()}") for w in workers)
    assert all(r["worker"].endswith(f":{os.getpid()}") for r in a)
    # Something was learned (the table is not trivially empty) and the impossible plant failed.
    ok = [r for r in a if r["status"] == "ok"]
    assert len(ok) == 8 and all(r["success"] for r in ok), [(r["plant"], r["learned_error"]) for r in ok]
    failed = [r for r in b if r["status"] == "failed"]
    assert {r["plant"] for r in failed} == {BAD_PLANT} and len(failed) == 4
    assert all(r["error"].startswith("PlantClassError: cb_cab_zero: needs n - 2m >= p") for r in failed)
    assert cluster.failed == serial.failed == 4


@pytest.fixture(scope="module")
def cluster() -> Iterator[tuple[str, list[tuple[int, Any]]]]:
    """A LocalCluster of two workers (the study's own factory) for the ``--scheduler`` tests: its
    scheduler address, and the listening sockets it opened (this process and its children)."""
    import psutil

    me = psutil.Process()

    def listening() -> list[tuple[int, Any]]:
        return [(p.pid, c.laddr) for p in [me, *me.children(recursive=True)]
                for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]

    before = set(listening())
    client = study._local_client(2)
    try:
        opened = [s for s in listening() if s not in before]
        yield client.scheduler.address, opened
    finally:
        local = client.cluster
        client.close()
        local.close()


def test_local_cluster_listens_on_loopback_only(cluster: tuple[str, list[tuple[int, Any]]]) -> None:
    """Scheduler, its HTTP endpoints, nannies and workers: every listening socket on 127.0.0.1."""
    from dask.distributed import Client

    address, opened = cluster
    assert address.startswith("tcp://127.0.0.1:"), address
    with Client(address) as client:
        info = client.scheduler_info()
    assert len(info["workers"]) == 2
    for w in info["workers"].values():
        assert w["host"] == "127.0.0.1" and w["nthreads"] == 1, w
    assert len(opened) >= 5, opened  # scheduler, its HTTP server, two nannies, two workers
    assert all(addr.ip == "127.0.0.1" for _, addr in opened), opened
    assert info["services"].get("dashboard") != 8787  # a free port, not the fixed default


def test_interrupted_study_resumes_without_redoing_cells(tmp_path: Path, count_computed: list[str]) -> None:
    spec = parse_spec(SPEC)
    out = tmp_path / "study"
    seen: list[str] = []

    def interrupt_after_five(row: dict[str, Any]) -> None:
        seen.append(row["cell_id"])
        if len(seen) == 5:
            raise KeyboardInterrupt  # as Ctrl-C in the middle of the study

    with pytest.raises(KeyboardInterrupt):
        run_study(spec, out, serial=True, on_row=interrupt_after_five, report=False)
    first = _lines(out)
    assert len(first) == 5 and count_computed == seen
    count_computed.clear()
    run = run_study(spec, out, serial=True)
    assert (run.skipped, run.computed) == (5, 7)
    assert len(count_computed) == 7 and not set(count_computed) & set(seen)  # no finished cell redone
    lines = _lines(out)
    assert lines[:5] == first and len(lines) == 12  # the finished cells' lines are untouched
    assert {c.cell_id for c in expand_cells(spec)} == set(read_rows(out / CELLS_FILE).rows)
    # A third call finds everything done and computes nothing.
    count_computed.clear()
    again = run_study(spec, out, serial=True, report=False)
    assert (again.skipped, again.computed, count_computed) == (12, 0, [])


def test_interrupted_study_on_a_scheduler_resumes(tmp_path: Path, count_computed: list[str],
                                                  cluster: tuple[str, list[tuple[int, Any]]]) -> None:
    spec = parse_spec(SPEC)
    out = tmp_path / "study"
    got: list[str] = []

    def interrupt_after_three(row: dict[str, Any]) -> None:
        got.append(row["cell_id"])
        if len(got) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(spec, out, scheduler=cluster[0], on_row=interrupt_after_three, report=False)
    assert len(_lines(out)) == 3 and count_computed == []  # computed on the cluster's workers
    run = run_study(spec, out, serial=True, report=False)
    assert (run.skipped, run.computed) == (3, 9)
    assert sorted(count_computed) == sorted({c.cell_id for c in expand_cells(spec)} - set(got))


def test_torn_last_line_is_cut_and_its_cell_computed_again(tmp_path: Path, count_computed: list[str]) -> None:
    spec = parse_spec(SPEC)
    out = tmp_path / "study"
    run_study(spec, out, serial=True, limit=4, report=False)
    lines = _lines(out)
    assert len(lines) == 4
    torn = lines[3][: len(lines[3]) // 2]  # a crash half-way through writing the fourth line
    (out / CELLS_FILE).write_text("\n".join(lines[:3]) + "\n" + torn)
    count_computed.clear()
    run = run_study(spec, out, serial=True, report=False)
    assert run.torn_bytes == len(torn.encode())
    assert (run.skipped, run.computed) == (3, 9)
    state = read_rows(out / CELLS_FILE)
    assert state.bad_lines == 0 and state.torn_bytes == 0 and len(state.rows) == 12
    assert json.loads(lines[3])["cell_id"] in count_computed


def test_failed_cells_are_recorded_and_retried_on_request(tmp_path: Path, count_computed: list[str]) -> None:
    spec = parse_spec(SPEC)
    out = tmp_path / "study"
    run = run_study(spec, out, serial=True)
    assert (run.computed, run.failed) == (12, 4)
    rows = read_rows(out / CELLS_FILE).rows
    failed = {cid for cid, r in rows.items() if r["status"] == "failed"}
    assert len(failed) == 4 and all("traceback" in rows[c] and rows[c]["error"] for c in failed)
    summary = json.loads((out / "summary.json").read_text())
    by_plant = {(g["plant"], g["mechanism"]): g for g in summary["by_plant_mechanism"]}
    bad = by_plant[(BAD_PLANT, "separate")]
    assert bad["failed"] == 2 and bad["success_rate"] is None
    assert by_plant[("random_stable", "affine_permuted")]["success_rate"] == 1.0
    csv_lines = (out / "table.csv").read_text().splitlines()
    assert len(csv_lines) == 13 and csv_lines[0].startswith("cell_id,plant,plant_class")
    count_computed.clear()
    again = run_study(spec, out, serial=True, retry_failed=True, report=False)
    assert (again.skipped, again.computed, again.failed) == (8, 4, 4)
    assert set(count_computed) == failed


def test_random_sample_is_distinct_and_reproducible() -> None:
    spec = parse_spec({**SPEC, "seeds": {"start": 10, "count": 50}, "sample": {"random": 30, "seed": 3}})
    cells = expand_cells(spec)
    assert len(cells) == 30 and len({c.cell_id for c in cells}) == 30
    assert [c.cell_id for c in expand_cells(spec)] == [c.cell_id for c in cells]
    other = parse_spec({**SPEC, "seeds": {"start": 10, "count": 50}, "sample": {"random": 30, "seed": 4}})
    assert {c.cell_id for c in expand_cells(other)} != {c.cell_id for c in cells}
    grid = parse_spec({**SPEC, "seeds": {"start": 10, "count": 50}})
    assert {c.cell_id for c in cells} <= {c.cell_id for c in expand_cells(grid)}
    assert all(10 <= c.seed < 60 for c in cells)


@pytest.mark.parametrize(("change", "message"), [
    ({"mechanisms": ["nope"]}, "unknown mechanism 'nope'"),
    ({"plants": [{"class": "nope"}]}, "unknown plant class 'nope'"),
    ({"plants": [{"class": "random_stable", "model": "default"}]}, "exactly one of"),
    ({"horizons": [0]}, "horizons"),
    ({"steps": 2}, "steps"),
    ({"seeds": {"start": 0}}, "seeds"),
    ({"sample": "everything"}, "sample"),
    ({"extra": 1}, "unknown keys"),
    ({"plants": [{"model": "no/such/file.yaml"}]}, "plants[0].model"),
])
def test_bad_specs_are_refused_with_the_field(change: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_spec({**SPEC, **change})


def test_model_file_plants_run_and_the_command_is_registered(tmp_path: Path) -> None:
    from mpc_privacy_attack.system.cli import build_parser, main

    (tmp_path / "spec.yaml").write_text(
        "name: cli\nplants:\n  - model: default\nmechanisms: [dense_permuted]\nhorizons: [10]\nseeds: 1\nsteps: 5\n")
    args = build_parser().parse_args(["study", str(tmp_path / "spec.yaml"), "--out", str(tmp_path / "o"), "--serial"])
    assert args.func is study._cli
    assert main(["study", str(tmp_path / "spec.yaml"), "--out", str(tmp_path / "o"), "--serial", "--no-progress"]) == 0
    rows = json.loads((tmp_path / "o" / "table.json").read_text())
    assert len(rows) == 1 and rows[0]["plant"] == "quadruple_tank" and rows[0]["status"] == "ok"
    assert rows[0]["best_attack"] == "exact_spectrum" and rows[0]["success"]
    assert (tmp_path / "o" / "report.html").read_text().startswith("<!DOCTYPE html>")


def _double(item: int) -> dict[str, Any]:
    return {"cell_id": f"t{item}", "status": "ok" if item != 3 else "failed", "value": 2 * item}


def test_stream_map_runs_any_task_list_resumably(tmp_path: Path) -> None:
    """The engine under the study, for other studies (figures, rekey periods): rows by id, resumed."""
    path = tmp_path / "tasks.jsonl"
    items = list(range(6))
    ids = [f"t{i}" for i in items]
    first = study.stream_map(_double, items, ids, path, on_error=lambda item, exc: {}, serial=True, limit=4)
    assert (first.tasks, first.skipped, first.computed, first.failed) == (6, 0, 4, 1)
    second = study.stream_map(_double, items, ids, path, on_error=lambda item, exc: {}, serial=True)
    assert (second.skipped, second.computed, second.failed) == (4, 2, 0)
    rows = read_rows(path).rows
    assert sorted(rows) == sorted(ids) and [rows[i]["value"] for i in ids] == [0, 2, 4, 6, 8, 10]
    third = study.stream_map(_double, items, ids, path, on_error=lambda item, exc: {}, serial=True,
                             retry_failed=True)
    assert (third.skipped, third.computed) == (5, 1)  # only the failed task t3 again
