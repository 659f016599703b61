"""``mpc-privacy study SPEC.yaml --out DIR``: attack studies at scale, one cell per plant × mechanism × …

A study asks "how often does each attack succeed on plants like mine, and what does each defence
cost?" over many plants, horizons, mechanisms, rekey periods and seeds. The spec (YAML) lists the
axes; every combination (``sample: grid``) or a random sample of them (``sample: {random: 200}``) is
a *cell*, and every cell is an in-process run of the session's data path
(:class:`~mpc_privacy_attack.system.pipeline.Pipeline`: proxy core → cloud service → the live
eavesdropper core as a tap) over a short closed loop, scored against the plant's ground truth.

Spec (every key but ``plants`` and ``mechanisms`` optional)::

    name: my-study
    plants:                      # plant generators and model files
      - class: random_stable     # mpc_privacy_attack.studies.plant_classes (n, m, p default to the class's)
        n: 4
      - class: cb_zero
      - model: default           # the built-in quadruple tank, or a model-file path (relative to the spec)
    mechanisms: [affine_permuted, dense_permuted]
    horizons: [10, 20]           # MPC horizons N
    rekey_every: [null, 5]       # key renewal periods (null: a fixed key)
    seeds: 3                     # 0, 1, 2; or a list [0, 7]; or {start: 100, count: 50}
    steps: 12                    # closed-loop steps (instances) per cell
    sample: grid                 # or {random: 200, seed: 0}: 200 distinct cells drawn from the grid
    success_tol: 1.0e-6          # an attack succeeds when its relative eigenvalue error is below this

The plant of a cell depends on (class, n, m, p, seed) only, so every mechanism and horizon of one
seed faces the same plant (paired comparison); keys are drawn from the seed too (reproducible).

Engine: Dask (``dask.distributed``). By default a ``LocalCluster`` of this machine's cores (worker
processes with one thread each; scheduler, workers and the scheduler's HTTP endpoints listen on
127.0.0.1 only); ``--scheduler ADDRESS`` uses an existing cluster (its workers need this workspace
installed); ``--serial`` runs in this process (the reference the cluster's table is tested
against). Cells stream to ``DIR/cells.jsonl`` as they finish (one JSON line per cell, flushed and
fsynced), so a study is resumable: cells already in the file are skipped (``--retry-failed``
computes failed ones again), and a line torn by a crash is cut off and its cell computed again. A
cell that raises is recorded with its error (``status: failed``) and the study goes on.

The engine itself is :func:`stream_map` (any list of independent tasks with ids → one JSON line
each, resumable, on Dask or serially): figures, the rekey study or a frontier can use it with one
task per horizon or rekey period. Example specs: ``studies/examples/`` (``speedup-200.yaml``, the
200-cell study of the speed-up figure; ``classes.yaml``, every plant class).

Outputs in ``DIR``: ``cells.jsonl`` (the stream), ``table.csv`` and ``table.json`` (one row per
cell of the spec, sorted by cell id), ``summary.json`` (per plant class × mechanism: cells,
failures, success rate, error quantiles, refusals) and ``report.html`` (self-contained, see
:mod:`~mpc_privacy_attack.studies.report_html`). Parquet is not written: pyarrow is not a pinned
dependency, and the tables are small (CSV + JSON).

No rclpy import: studies run in-process without ROS nodes.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import logging
import math
import os
import socket
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from threadpoolctl import threadpool_limits

from mpc_privacy_attack.errors import AttackError

__all__ = [
    "APPROXIMATE_ATTACKS",
    "CELLS_FILE",
    "VOLATILE_FIELDS",
    "Cell",
    "EngineRun",
    "StudyError",
    "StudyRun",
    "StudySpec",
    "add_parser",
    "expand_cells",
    "load_spec",
    "read_rows",
    "run_cell",
    "run_study",
    "stream_map",
    "summarise",
    "table_rows",
]

#: Where the LocalCluster's scheduler serves HTTP (health, metrics): loopback, a free port.
LOOPBACK_ANY_PORT = "127.0.0.1:0"
#: The stream of finished cells (one JSON object per line).
CELLS_FILE = "cells.jsonl"
#: Attacks whose answer is approximate by design (Theorem 6: per-cent errors); the others are exact
#: (their errors are rounding) and an error above ``success_tol`` from them is a *wrong* answer.
APPROXIMATE_ATTACKS = frozenset({"theorem6"})
#: Row fields that depend on the machine and the moment, not on the cell (left out of comparisons).
VOLATILE_FIELDS = ("seconds", "worker", "finished_at")
#: Default relative eigenvalue error below which an attack counts as a success. The exact attacks
#: recover the spectrum up to rounding (~1e-12 on these plants, κ(V) ≤ 4); Theorem 6 is per-cent.
DEFAULT_SUCCESS_TOL = 1e-6
DEFAULT_STEPS = 12
#: Columns of table.csv, in order (dict-valued fields are JSON strings there).
COLUMNS = ("cell_id", "plant", "plant_class", "n", "m", "p", "minimal_order", "relative_degree", "mechanism",
           "horizon", "rekey_every", "seed", "steps", "status", "error", "best_attack", "eig_rel_error",
           "eig_rel_error_minimal", "learned_error", "success", "instances_used", "estimates", "exact_wrong", "attacks",
           "refusals", "fallbacks", "certified", "rmse", "seconds", "worker")


class StudyError(AttackError, ValueError):
    """A malformed study spec (the message names the field)."""


# -- the spec ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantSpec:
    """One plant axis entry: a generator class (``kind = "class"``) or a model (``kind = "model"``).

    ``label`` names it in tables (``random_stable`` or ``random_stable_n6_m2_p2`` when dimensions
    are given; a model's name); ``model`` is the model-file mapping
    (:func:`mpc_privacy_plant.models.model_to_dict`) shipped to the workers, so that a remote
    worker needs no file.
    """

    kind: str
    label: str
    plant_class: str | None = None
    n: int | None = None
    m: int | None = None
    p: int | None = None
    model: dict[str, Any] | None = field(default=None, compare=False)
    model_digest: str = ""


@dataclass(frozen=True)
class StudySpec:
    """A parsed study spec (see the module docstring)."""

    name: str
    plants: tuple[PlantSpec, ...]
    mechanisms: tuple[str, ...]
    horizons: tuple[int, ...]
    rekey_every: tuple[int | None, ...]
    seeds: tuple[int, ...]
    steps: int = DEFAULT_STEPS
    sample: int | None = None  # None: the whole grid; else this many distinct random cells
    sample_seed: int = 0
    success_tol: float = DEFAULT_SUCCESS_TOL


@dataclass(frozen=True)
class Cell:
    """One run of a study: a plant, a mechanism, a horizon, a rekey period and a seed."""

    cell_id: str
    plant: PlantSpec
    mechanism: str
    horizon: int
    rekey_every: int | None
    seed: int
    steps: int
    success_tol: float


def _ints(value: object, where: str, *, allow_none: bool = False, minimum: int = 1) -> tuple[Any, ...]:
    items = value if isinstance(value, list) else [value]
    out: list[int | None] = []
    for v in items:
        if v is None and allow_none:
            out.append(None)
        elif isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise StudyError(f"{where}: expected integers >= {minimum}{' or null' if allow_none else ''}, got {v!r}")
        else:
            out.append(int(v))
    if not out or len(set(out)) != len(out):
        raise StudyError(f"{where}: expected a non-empty list of distinct values, got {value!r}")
    return tuple(out)


def _seeds(value: object) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise StudyError(f"seeds: a count must be >= 1, got {value}")
        return tuple(range(value))
    if isinstance(value, dict):
        if set(value) != {"start", "count"}:
            raise StudyError(f"seeds: a mapping needs exactly 'start' and 'count', got {sorted(value)}")
        start, count = value["start"], value["count"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (start, count)) or start < 0 or count < 1:
            raise StudyError(f"seeds: start >= 0 and count >= 1 integers, got {value}")
        return tuple(range(start, start + count))
    return _ints(value, "seeds", minimum=0)


def _plant(entry: object, base: Path, index: int) -> PlantSpec:
    from mpc_privacy_attack.studies.plant_classes import PLANT_CLASSES  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)
    from mpc_privacy_plant.models import ModelFileError, load_model, model_to_dict  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    where = f"plants[{index}]"
    if not isinstance(entry, dict):
        raise StudyError(f"{where}: expected a mapping with 'class' or 'model', got {entry!r}")
    if ("class" in entry) == ("model" in entry):
        raise StudyError(f"{where}: give exactly one of 'class' and 'model'")
    if "class" in entry:
        unknown = set(entry) - {"class", "n", "m", "p"}
        if unknown:
            raise StudyError(f"{where}: unknown keys {sorted(unknown)}")
        name = entry["class"]
        if name not in PLANT_CLASSES:
            raise StudyError(f"{where}.class: unknown plant class {name!r}; known: {', '.join(PLANT_CLASSES)}")
        dims: dict[str, int | None] = {k: _ints(entry[k], f"{where}.{k}")[0] if k in entry else None
                                       for k in ("n", "m", "p")}
        label = name
        if any(v is not None for v in dims.values()):
            d = PLANT_CLASSES[name].defaults
            n, m, p = (dims[k] if dims[k] is not None else d[i] for i, k in enumerate(("n", "m", "p")))
            label = f"{name}_n{n}_m{m}_p{p}"
        return PlantSpec("class", label, plant_class=name, n=dims["n"], m=dims["m"], p=dims["p"])
    unknown = set(entry) - {"model", "scenario"}
    if unknown:
        raise StudyError(f"{where}: unknown keys {sorted(unknown)}")
    path = entry["model"]
    try:
        model = load_model(None if path == "default" else (base / str(path)), scenario=entry.get("scenario"))
    except (ModelFileError, OSError) as exc:
        raise StudyError(f"{where}.model: {exc}") from None
    data = model_to_dict(model)
    digest = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
    return PlantSpec("model", model.name, model=data, model_digest=digest)


def parse_spec(data: object, *, base: Path = Path(".")) -> StudySpec:
    """Validate a study spec mapping (module docstring) into a :class:`StudySpec`.

    ``base``: directory model-file paths are relative to. Raises :class:`StudyError`.
    """
    from mpc_privacy_plant.mechanisms import MECHANISMS  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    if not isinstance(data, dict):
        raise StudyError(f"a study spec is a mapping, got {type(data).__name__}")
    known = {"name", "plants", "mechanisms", "horizons", "rekey_every", "seeds", "steps", "sample", "success_tol"}
    unknown = set(data) - known
    if unknown:
        raise StudyError(f"unknown keys {sorted(unknown)} (known: {sorted(known)})")
    for key in ("plants", "mechanisms"):
        if key not in data:
            raise StudyError(f"missing key {key!r}")
    plants_raw = data["plants"]
    if not isinstance(plants_raw, list) or not plants_raw:
        raise StudyError("plants: expected a non-empty list")
    plants = tuple(_plant(e, base, i) for i, e in enumerate(plants_raw))
    labels = Counter(p.label for p in plants)
    if any(c > 1 for c in labels.values()):
        raise StudyError(f"plants: duplicate entries {sorted(k for k, c in labels.items() if c > 1)}")
    mechs = data["mechanisms"] if isinstance(data["mechanisms"], list) else [data["mechanisms"]]
    for name in mechs:
        if name not in MECHANISMS:
            raise StudyError(f"mechanisms: unknown mechanism {name!r}; known: {', '.join(MECHANISMS)}")
    if not mechs or len(set(mechs)) != len(mechs):
        raise StudyError(f"mechanisms: expected a non-empty list of distinct names, got {mechs!r}")
    sample, sample_seed = None, 0
    raw_sample = data.get("sample", "grid")
    if isinstance(raw_sample, dict):
        if "random" not in raw_sample or set(raw_sample) - {"random", "seed"}:
            raise StudyError(f"sample: expected 'grid' or {{random: COUNT, seed: S}}, got {raw_sample!r}")
        sample = _ints(raw_sample["random"], "sample.random")[0]
        sample_seed = _ints(raw_sample.get("seed", 0), "sample.seed", minimum=0)[0]
    elif raw_sample != "grid":
        raise StudyError(f"sample: expected 'grid' or {{random: COUNT, seed: S}}, got {raw_sample!r}")
    tol = data.get("success_tol", DEFAULT_SUCCESS_TOL)
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not 0 < float(tol) < 1:
        raise StudyError(f"success_tol: expected a number in (0, 1), got {tol!r}")
    return StudySpec(
        name=str(data.get("name", "study")), plants=plants, mechanisms=tuple(str(m) for m in mechs),
        horizons=_ints(data.get("horizons", [10]), "horizons"),
        rekey_every=_ints(data.get("rekey_every", [None]), "rekey_every", allow_none=True),
        seeds=_seeds(data.get("seeds", 1)), steps=_ints(data.get("steps", DEFAULT_STEPS), "steps", minimum=3)[0],
        sample=sample, sample_seed=sample_seed, success_tol=float(tol))


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study spec file (YAML); model paths are relative to its directory."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise StudyError(f"{path}: {exc}") from None
    return parse_spec(data, base=path.parent)


def _cell_id(plant: PlantSpec, mechanism: str, horizon: int, rekey: int | None, seed: int, steps: int) -> str:
    """A stable identifier of a cell's parameters (16 hex digits of a SHA-256)."""
    ident = {"plant": [plant.kind, plant.plant_class, plant.n, plant.m, plant.p, plant.label, plant.model_digest],
             "mechanism": mechanism, "horizon": horizon, "rekey_every": rekey, "seed": seed, "steps": steps}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def expand_cells(spec: StudySpec) -> list[Cell]:
    """The cells of ``spec``: the whole grid (plants × mechanisms × horizons × rekey periods × seeds,
    in that nesting order), or ``spec.sample`` distinct cells drawn uniformly from it (all of it when
    the grid is smaller) with ``numpy.random.default_rng(spec.sample_seed)``."""
    axes: list[Sequence[Any]] = [spec.plants, spec.mechanisms, spec.horizons, spec.rekey_every, spec.seeds]
    sizes = [len(a) for a in axes]
    total = math.prod(sizes)
    if spec.sample is None or spec.sample >= total:
        indices: Iterable[int] = range(total)
    else:
        rng = np.random.default_rng(spec.sample_seed)
        indices = sorted(int(i) for i in rng.choice(total, size=spec.sample, replace=False))
    cells = []
    for flat in indices:
        picks, rest = [], flat
        for size in reversed(sizes):  # mixed radix: the last axis varies fastest
            rest, i = divmod(rest, size)
            picks.append(i)
        plant, mech, N, rekey, seed = (axes[j][i] for j, i in enumerate(reversed(picks)))
        cells.append(Cell(_cell_id(plant, mech, N, rekey, seed, spec.steps), plant, mech, int(N),
                          None if rekey is None else int(rekey), int(seed), spec.steps, spec.success_tol))
    return cells


# -- one cell ----------------------------------------------------------------------------------------


def _seed(seed: int, *words: str) -> int:
    """A 32-bit seed from ``seed`` and the words (stable across processes: no ``hash()``)."""
    extra = [int.from_bytes(hashlib.sha256(w.encode()).digest()[:4], "little") for w in words]
    return int(np.random.SeedSequence([seed, *extra]).generate_state(1)[0])


def _plant_of(cell: Cell) -> tuple[Any, str | None, int, int, np.ndarray]:
    """The cell's model, its class, minimal order, relative degree and the minimal spectrum."""
    from mpc_privacy_attack.studies.plant_classes import make_plant  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)
    from mpc_privacy_plant.models import model_from_dict  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    spec = cell.plant
    if spec.kind == "class":
        assert spec.plant_class is not None
        rng = np.random.default_rng(_seed(cell.seed, "plant", spec.label))
        g = make_plant(spec.plant_class, rng, n=spec.n, m=spec.m, p=spec.p)
        return g.model, spec.plant_class, g.minimal_order, g.relative_degree, g.minimal_eigenvalues
    assert spec.model is not None
    model = model_from_dict(spec.model, name=spec.label)
    return model, None, model.n, 0, np.linalg.eigvals(model.A)


def _eig_errors(est_eig: np.ndarray, sign_ambiguous: bool, true_eig: np.ndarray) -> float:
    """Relative eigenvalue error (attacks.metrics.eig_error, min over the global sign when the
    attack leaves it open); a wrong count scores ``inf`` (a missing or extra eigenvalue is an error)."""
    from mpc_privacy_attack.attacks.metrics import eig_error  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    if est_eig.size != true_eig.size or est_eig.size == 0:
        return math.inf
    err = eig_error(true_eig, est_eig)
    if sign_ambiguous:
        err = min(err, eig_error(true_eig, -est_eig))
    return float(err)


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _cell_row(cell: Cell) -> dict[str, Any]:
    """The cell's parameters as the first fields of its row."""
    return {"cell_id": cell.cell_id, "plant": cell.plant.label, "plant_class": cell.plant.plant_class,
            "mechanism": cell.mechanism, "horizon": cell.horizon, "rekey_every": cell.rekey_every,
            "seed": cell.seed, "steps": cell.steps}


def _compute(cell: Cell) -> dict[str, Any]:
    """Run the cell: the closed loop through the pipeline with the eavesdropper tap, then score."""
    from mpc_privacy_attack.system.pipeline import EavesdropperTap, Pipeline  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)
    from mpc_privacy_plant.proxy_core import ProxyCore  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    model, _, minimal_order, rel_degree, min_eig = _plant_of(cell)
    full_eig = np.linalg.eigvals(model.A)
    proxy = ProxyCore(model, cell.horizon, cell.mechanism, seed=_seed(cell.seed, "key", cell.mechanism),
                      rekey_every=cell.rekey_every)
    tap = EavesdropperTap()
    pipe = Pipeline(proxy, taps=[tap])
    x = np.asarray(model.x0, dtype=np.float64).copy()
    ys = []
    for k in range(cell.steps):
        rec = pipe.step(k, x)
        ys.append(model.C @ x)
        x = model.A @ x + model.B @ (np.asarray(rec.decision.u, dtype=np.float64) + model.disturbance(k))
        if not np.isfinite(x).all():
            raise FloatingPointError(f"the closed loop diverged at step {k}")
    attacks: dict[str, dict[str, Any]] = {}
    exact_wrong = 0
    for _step, est in tap.estimates:
        err_full = _eig_errors(est.eigenvalues, est.sign_ambiguous, full_eig)
        err_min = _eig_errors(est.eigenvalues, est.sign_ambiguous, min_eig)
        err = min(err_full, err_min)
        if est.attack not in APPROXIMATE_ATTACKS and not err <= cell.success_tol:
            exact_wrong += 1
        a = attacks.setdefault(est.attack, {"estimates": 0})
        a["estimates"] += 1
        a.update(eig_rel_error=_finite(err_full), eig_rel_error_minimal=_finite(err_min),
                 instances_used=int(est.instances_used), verified=bool(est.verified))
    best_name, best = None, math.inf
    for name, a in attacks.items():
        e = min(v for v in (a["eig_rel_error"], a["eig_rel_error_minimal"], math.inf) if v is not None)
        a["learned_error"] = _finite(e)
        if e < best:
            best_name, best = name, e
    refusals = Counter(f"{r.attack}: {r.condition}" for r in tap.core.take_refusals() if not r.collecting)
    b = attacks.get(best_name or "", {})
    y = np.asarray(ys)
    row = _cell_row(cell)
    row.update({
        "n": model.n, "m": model.m, "p": model.p, "minimal_order": minimal_order, "relative_degree": rel_degree,
        "status": "ok", "error": None, "best_attack": best_name,
        "eig_rel_error": b.get("eig_rel_error"), "eig_rel_error_minimal": b.get("eig_rel_error_minimal"),
        "learned_error": _finite(best), "success": bool(best <= cell.success_tol),
        "instances_used": b.get("instances_used"),
        "estimates": len(tap.estimates), "exact_wrong": exact_wrong,
        "attacks": {k: attacks[k] for k in sorted(attacks)}, "refusals": dict(sorted(refusals.items())),
        "fallbacks": int(pipe.fallbacks), "certified": int(proxy.certified),
        "rmse": float(np.linalg.norm(y) / math.sqrt(len(y))),
    })
    return row


def run_cell(cell: Cell) -> dict[str, Any]:
    """One cell's row (never raises): the result, or ``status: failed`` with the error and the last
    lines of its traceback. BLAS runs single-threaded (as in the rekey study) so a cell computes the
    same numbers in this process and in a worker."""
    t0 = time.perf_counter()
    try:
        with threadpool_limits(limits=1, user_api="blas"), np.errstate(all="ignore"):
            row = _compute(cell)
    except Exception as exc:  # recorded in the row (status failed), never lost
        row = _failed_row(cell, exc)
    row["seconds"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def _failed_row(cell: Cell, exc: BaseException) -> dict[str, Any]:
    row = _cell_row(cell)
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)[-3:])
    row.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=tb[-2000:], success=False)
    return row


# -- the stream on disk ------------------------------------------------------------------------------


def _json_safe(obj: Any) -> Any:
    """JSON-ready copy: non-finite floats → ``None``, numpy scalars → Python."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


@dataclass
class StreamState:
    """What :func:`read_rows` found: the rows by cell id (the last line of a cell wins), and the
    lines it could not use (``torn``: an unfinished last line, cut off; ``bad``: unparsable lines)."""

    rows: dict[str, dict[str, Any]]
    torn_bytes: int = 0
    bad_lines: int = 0


def read_rows(path: Path, *, repair: bool = False) -> StreamState:
    """Read a ``cells.jsonl`` stream. ``repair``: cut an unfinished last line off the file (a crash
    while writing it), so that appending continues on a line boundary."""
    rows: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return StreamState(rows)
    raw = path.read_bytes()
    end = raw.rfind(b"\n") + 1
    torn = len(raw) - end
    if torn and repair:
        with path.open("r+b") as fh:
            fh.truncate(end)
    bad = 0
    for line in raw[:end].splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            rows[str(row["cell_id"])] = row
        except (ValueError, KeyError, TypeError):
            bad += 1
    return StreamState(rows, torn_bytes=torn, bad_lines=bad)


class _Stream:
    """Append-only writer of ``cells.jsonl``: one line per row, flushed and fsynced."""

    def __init__(self, path: Path) -> None:
        self._fh = path.open("a", encoding="utf-8")

    def write(self, row: dict[str, Any]) -> None:
        self._fh.write(json.dumps(_json_safe(row), allow_nan=False, sort_keys=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


class _Progress:
    """A one-line progress bar on stderr: done / total, failures, elapsed and remaining time."""

    def __init__(self, total: int, enabled: bool, width: int = 30) -> None:
        self.total, self.enabled, self.width = total, enabled, width
        self.done = self.failed = 0
        self.t0 = time.perf_counter()

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        self.failed += int(row.get("status") != "ok")
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        frac = self.done / self.total if self.total else 1.0
        tty = sys.stderr.isatty()
        if not tty and self.done != self.total and int(10 * frac) == int(10 * (self.done - 1) / self.total):
            return  # not a terminal (a log file): one line per tenth, not one per cell
        bar = "#" * round(frac * self.width)
        eta = el / self.done * (self.total - self.done) if self.done else 0.0
        sys.stderr.write(f"{chr(13) if tty else ''}study [{bar:<{self.width}}] {self.done}/{self.total} cells, "
                         f"{self.failed} failed, {el:.0f} s, ~{eta:.0f} s left {'' if tty else chr(10)}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled and self.done and sys.stderr.isatty():
            sys.stderr.write("\n")


# -- the study ---------------------------------------------------------------------------------------


@dataclass
class StudyRun:
    """What one :func:`run_study` call did: cells of the spec, cells found done in the stream
    (``skipped``), cells computed now and how many of them failed, torn bytes cut off, seconds,
    and the engine (``serial``, ``local:<workers>`` or the scheduler address)."""

    cells: int
    skipped: int
    computed: int
    failed: int
    torn_bytes: int
    seconds: float
    engine: str
    out: str
    files: dict[str, str] = field(default_factory=dict)


def _serial(run: Callable[[Any], dict[str, Any]], items: Sequence[Any]) -> Generator[dict[str, Any], None, None]:
    for item in items:
        yield run(item)


def _dask(run: Callable[[Any], dict[str, Any]], items: Sequence[Any], ids: Sequence[str], client: Any,
          on_error: Callable[[Any, BaseException], dict[str, Any]]) -> Generator[dict[str, Any], None, None]:
    """Rows as the cluster finishes them (any order). A task that fails outside ``run`` (its worker
    died, the task could not be deserialised) is recorded by ``on_error(item, exception)``."""
    from dask.distributed import as_completed  # noqa: PLC0415 -- dask.distributed only for a cluster run (--serial and mpc-privacy --help never load it)

    futures = client.map(run, list(items), key=[f"mpc-privacy-{i}" for i in ids], pure=False)
    by_key = {f.key: item for f, item in zip(futures, items, strict=True)}
    try:
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except Exception as exc:  # the worker side failed: recorded as the task's error
                row = on_error(by_key[fut.key], exc)
                row.update(seconds=None, worker=None)
                yield row
    finally:
        client.cancel(futures)


def _local_client(workers: int) -> Any:
    """A LocalCluster of ``workers`` processes with one thread each, everything on loopback.

    The scheduler always runs its HTTP endpoints (health, metrics; the Bokeh dashboard only when
    bokeh is installed, which it is not here): ``dashboard_address="127.0.0.1:0"`` puts them on
    loopback at a free port (``None`` would take the scheduler's host but the fixed port 8787, which
    a second study on this host would find taken). Workers and nannies listen on ``host`` too.
    """
    from dask.distributed import Client, LocalCluster  # noqa: PLC0415 -- dask.distributed only for a cluster run (--serial and mpc-privacy --help never load it)

    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=LOOPBACK_ANY_PORT, worker_dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster)


@dataclass
class EngineRun:
    """What :func:`stream_map` did: tasks given, found done in the stream (``skipped``), computed now
    and how many of those failed, torn bytes cut off the stream, and the engine used."""

    tasks: int
    skipped: int
    computed: int
    failed: int
    torn_bytes: int
    engine: str


def stream_map(run: Callable[[Any], dict[str, Any]], items: Sequence[Any], ids: Sequence[str], stream_path: Path, *,
               on_error: Callable[[Any, BaseException], dict[str, Any]], scheduler: str | None = None,
               workers: int | None = None, serial: bool = False, retry_failed: bool = False,
               limit: int | None = None, progress: bool = False,
               on_row: Callable[[dict[str, Any]], None] | None = None) -> EngineRun:
    """The study engine, for any list of independent tasks: ``run(item)`` for every item whose id is
    not yet in the JSON-lines file ``stream_path``, on Dask or serially, each row appended to the
    file as it finishes (flushed and fsynced).

    ``run`` returns a JSON-ready dict with ``"cell_id"`` equal to the item's id and ``"status"``
    (``"ok"`` or anything else = failed) and should not raise (:func:`run_cell` records its errors);
    it must be a module-level function (Dask pickles it to the workers). ``on_error(item, exc)``
    builds the row of a task that failed outside ``run`` (a worker died). Resumable: ids found in
    the file are skipped (failed ones too unless ``retry_failed``); a torn last line is cut off
    first. ``scheduler`` / ``serial`` / ``workers``: an existing scheduler, this process, or a
    LocalCluster of ``workers`` processes (default ``os.cpu_count()``) with one thread each, on
    loopback. ``limit``: at most this many tasks now. ``on_row``: called after each row is on
    disk; an exception it raises stops the run (remaining cluster tasks are cancelled).

    Figures, the rekey study or a frontier can run on it as well: one item per independent
    computation (e.g. one horizon, one rekey period), one row each.
    """
    state = read_rows(stream_path, repair=True)
    done = {cid for cid, r in state.rows.items() if r.get("status") == "ok" or not retry_failed}
    todo = [(i, item) for i, item in zip(ids, items, strict=True) if i not in done]
    skipped = len(items) - len(todo)
    if limit is not None:
        todo = todo[: max(0, int(limit))]
    client = None
    if scheduler is not None:
        from dask.distributed import Client  # noqa: PLC0415 -- dask.distributed only for a cluster run (--serial and mpc-privacy --help never load it)

        engine = f"scheduler {scheduler}"
        if todo:
            client = Client(scheduler)
    elif serial:
        engine = "serial"
    else:
        nw = int(workers or os.cpu_count() or 1)
        engine = f"local:{nw}"
        if todo:
            client = _local_client(nw)
    bar = _Progress(len(todo), progress)
    stream = _Stream(stream_path)
    todo_items = [item for _, item in todo]
    rows = (_serial(run, todo_items) if client is None
            else _dask(run, todo_items, [i for i, _ in todo], client, on_error))
    try:
        for row in rows:
            stream.write(row)
            bar.update(row)
            if on_row is not None:
                on_row(row)
    finally:
        rows.close()  # an interrupted cluster run cancels its remaining tasks before the client closes
        stream.close()
        bar.close()
        if client is not None:
            cluster = client.cluster if scheduler is None else None
            client.close()
            if cluster is not None:
                cluster.close()
    return EngineRun(tasks=len(items), skipped=skipped, computed=bar.done, failed=bar.failed,
                     torn_bytes=state.torn_bytes, engine=engine)


def run_study(spec: StudySpec, out: str | Path, *, scheduler: str | None = None, workers: int | None = None,
              serial: bool = False, retry_failed: bool = False, limit: int | None = None,
              progress: bool = False, on_row: Callable[[dict[str, Any]], None] | None = None,
              report: bool = True) -> StudyRun:
    """Run (or resume) the study ``spec`` into directory ``out`` on :func:`stream_map`; see the
    module docstring.

    ``scheduler``: address of an existing Dask scheduler; else ``serial`` (this process) or a
    LocalCluster of ``workers`` processes (default ``os.cpu_count()``), one thread each.
    ``retry_failed``: compute failed cells again. ``limit``: compute at most this many cells now
    (the rest on a later call). ``on_row``: called with every row after it is on disk (an exception
    it raises, e.g. KeyboardInterrupt, stops the study; the rows on disk stay). ``report``: write
    the tables, summary and HTML report at the end.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells = expand_cells(spec)
    (out / "spec.json").write_text(json.dumps(_spec_json(spec), indent=2) + "\n", encoding="utf-8")
    eng = stream_map(run_cell, cells, [c.cell_id for c in cells], out / CELLS_FILE, on_error=_failed_row,
                     scheduler=scheduler, workers=workers, serial=serial, retry_failed=retry_failed, limit=limit,
                     progress=progress, on_row=on_row)
    run = StudyRun(cells=len(cells), skipped=eng.skipped, computed=eng.computed, failed=eng.failed,
                   torn_bytes=eng.torn_bytes, seconds=time.perf_counter() - t0, engine=eng.engine, out=str(out))
    if report:
        run.files = write_outputs(spec, out, run)
    return run


def _spec_json(spec: StudySpec) -> dict[str, Any]:
    d = asdict(spec)
    for p in d["plants"]:
        p.pop("model", None)  # the model matrices are in the rows' plant label + digest
    return d


# -- tables and summary ------------------------------------------------------------------------------


def table_rows(spec: StudySpec, out: str | Path) -> list[dict[str, Any]]:
    """The rows of the spec's cells found in ``out/cells.jsonl``, sorted by cell id."""
    rows = read_rows(Path(out) / CELLS_FILE).rows
    return sorted((rows[c.cell_id] for c in expand_cells(spec) if c.cell_id in rows), key=lambda r: r["cell_id"])


def _quantiles(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "max": None, "min": None}
    a = np.asarray(values, dtype=np.float64)
    return {"min": float(a.min()), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": float(a.max())}


def summarise(rows: Sequence[dict[str, Any]], *, group: Sequence[str] = ("plant", "mechanism")) -> list[dict[str, Any]]:
    """Per group (default: plant × mechanism): cells, failed, successes, success rate (of the cells
    that ran), exact answers that were wrong, error quantiles of the best attack (finite errors;
    ``no_estimate`` counts the cells without one), best attacks and refusals by condition."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(g) for g in group), []).append(r)
    out = []
    for key, rs in sorted(groups.items(), key=lambda kv: tuple(str(v) for v in kv[0])):
        ok = [r for r in rs if r.get("status") == "ok"]
        errs = [r["learned_error"] for r in ok if r.get("learned_error") is not None]
        refusals: Counter[str] = Counter()
        for r in ok:
            refusals.update(r.get("refusals") or {})
        succ = sum(1 for r in ok if r.get("success"))
        out.append({**dict(zip(group, key, strict=True)), "cells": len(rs), "failed": len(rs) - len(ok),
                    "successes": succ, "success_rate": succ / len(ok) if ok else None,
                    "exact_wrong": sum(int(r.get("exact_wrong") or 0) for r in ok),
                    "no_estimate": sum(1 for r in ok if r.get("learned_error") is None),
                    "error": _quantiles(errs),
                    "best_attacks": dict(sorted(Counter(str(r.get("best_attack")) for r in ok).items())),
                    "refusals": dict(refusals.most_common())})
    return out


def _csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: json.dumps(_json_safe(v), sort_keys=True) if isinstance(v, dict | list) else
                    ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def write_outputs(spec: StudySpec, out: Path, run: StudyRun | None = None) -> dict[str, str]:
    """Write ``table.csv``, ``table.json``, ``summary.json`` and ``report.html``; returns their paths."""
    from mpc_privacy_attack.studies.report_html import write_study_html  # noqa: PLC0415 -- loaded only when cells run (mpc-privacy --help imports this module for its parser)

    rows = table_rows(spec, out)
    summary = {"name": spec.name, "cells": len(expand_cells(spec)), "rows": len(rows),
               "failed": sum(1 for r in rows if r.get("status") != "ok"), "success_tol": spec.success_tol,
               "by_plant_mechanism": summarise(rows), "by_class": summarise(rows, group=("plant_class",)),
               "by_mechanism_horizon": summarise(rows, group=("mechanism", "horizon", "rekey_every")),
               "run": None if run is None else {k: v for k, v in asdict(run).items() if k != "files"},
               "spec": _spec_json(spec)}
    files = {"table_csv": out / "table.csv", "table_json": out / "table.json", "summary": out / "summary.json",
             "report": out / "report.html"}
    files["table_csv"].write_text(_csv(rows), encoding="utf-8")
    files["table_json"].write_text(json.dumps(_json_safe(rows), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    files["summary"].write_text(json.dumps(_json_safe(summary), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    write_study_html(summary, rows, files["report"])
    return {k: str(v) for k, v in files.items()}


def format_summary(path: str | Path) -> str:
    """The study's summary (``summary.json``) as a markdown table: plant × mechanism → success."""
    s = json.loads(Path(path).read_text(encoding="utf-8"))
    lines = ["| plant | mechanism | cells | failed | success rate | median error | max error | exact wrong |",
             "|---|---|---|---|---|---|---|---|"]
    for g in s["by_plant_mechanism"]:
        rate = "—" if g["success_rate"] is None else f"{g['success_rate']:.0%}"
        med, mx = g["error"]["median"], g["error"]["max"]
        lines.append(f"| {g['plant']} | {g['mechanism']} | {g['cells']} | {g['failed']} | {rate} | "
                     f"{'—' if med is None else f'{med:.1e}'} | {'—' if mx is None else f'{mx:.1e}'} | "
                     f"{g['exact_wrong']} |")
    return "\n".join(lines)


# -- command line ------------------------------------------------------------------------------------


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``study`` on the ``mpc-privacy`` subcommand parsers ``sub``."""
    s = sub.add_parser("study", help="attack studies at scale on Dask (plants × mechanisms × horizons × seeds)")
    s.add_argument("spec", help="study spec (YAML; see mpc_privacy_attack.studies.study)")
    s.add_argument("--out", required=True, help="output directory (resumed when it holds cells.jsonl)")
    s.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (default: a LocalCluster)")
    s.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: CPU count)")
    s.add_argument("--serial", action="store_true", help="run every cell in this process (no Dask)")
    s.add_argument("--retry-failed", action="store_true", help="compute failed cells again")
    s.add_argument("--limit", type=int, default=None, help="compute at most this many cells now")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=_cli)
    return s


def _cli(args: argparse.Namespace) -> int:
    try:
        spec = load_spec(args.spec)
    except StudyError as exc:
        print(f"mpc-privacy study: {exc}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("mpc-privacy study: --workers must be >= 1", file=sys.stderr)
        return 2
    run = run_study(spec, args.out, scheduler=args.scheduler, workers=args.workers, serial=args.serial,
                    retry_failed=args.retry_failed, limit=args.limit, progress=not args.no_progress)
    print(format_summary(run.files["summary"]))
    print(f"\n{run.cells} cells: {run.skipped} already done, {run.computed} computed ({run.failed} failed) "
          f"on {run.engine} in {run.seconds:.1f} s" + (f"; cut {run.torn_bytes} torn bytes" if run.torn_bytes else ""))
    print("files: " + ", ".join(run.files.values()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mpc_privacy_attack.studies.study SPEC --out DIR …``."""
    ap = argparse.ArgumentParser(prog="python -m mpc_privacy_attack.studies.study")
    sub = ap.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = ap.parse_args(["study", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())

