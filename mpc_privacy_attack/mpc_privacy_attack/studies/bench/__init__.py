"""``mpc-privacy bench``: the performance figures of issue 8, every one measured side by side.

Each section (a distribution or a ratio of variants timed in the same loop, so machine noise
cancels; absolute numbers on a shared 2-core machine are noisy, ratios much less so) is a module of
this package with a module-level ``SECTION`` (:class:`~.section.Section`); the runner finds them:

``cloud`` (:mod:`.cloud`)
    Solve time of the plain and the transformed QP per back-end and horizon, errors against a
    certified reference, whether DAQP may be the second back-end; the proxy's and the
    eavesdroppers' time as fractions of the cloud's solve.
``random_n`` (:mod:`.random_n`)
    The same figures for random plants with ``n = 4 … 32`` at fixed ``N``.
``session`` (:mod:`.session`)
    Per-step latency of a ROS 2 lockstep session against the in-process
    :class:`~mpc_privacy_attack.system.pipeline.Pipeline`; traffic per step from the bag.
``memory`` (:mod:`.memory`)
    Peak resident memory of a ROS session, of the in-process loop and of the imports alone.

``scaling``: for every figure, the growth exponent ``b`` of ``median ≈ a·Nᵇ`` (and ``a·nᵇ``).
The QP back-ends come from the registry of :mod:`mpc_privacy_cloud.qp` only (:mod:`.backends`);
optional peers (OSQP, ``requirements/bench.txt``) are skipped when missing and reported as such.
``bench.json`` and its markdown (:func:`format_table`, written by ``make bench`` to
``doc/results/bench.md``) carry the date, machine and git commit. No rclpy import.
"""

from __future__ import annotations

from mpc_privacy_attack.studies.bench.backends import (
    CloudBackend,
    PeerBackend,
    available_backends,
    backend_settings,
    bench_backends,
    make_backend,
    peers_available,
)
from mpc_privacy_attack.studies.bench.config import CLOUD_BACKEND, REFERENCE_EPS, BenchConfig, BenchError
from mpc_privacy_attack.studies.bench.runner import main, run_bench, sections
from mpc_privacy_attack.studies.bench.section import BenchContext, Section, md_table
from mpc_privacy_attack.studies.bench.stats import growth_exponent
from mpc_privacy_attack.studies.bench.table import format_table

__all__ = [
    "CLOUD_BACKEND",
    "REFERENCE_EPS",
    "BenchConfig",
    "BenchContext",
    "BenchError",
    "CloudBackend",
    "PeerBackend",
    "Section",
    "available_backends",
    "backend_settings",
    "bench_backends",
    "format_table",
    "growth_exponent",
    "main",
    "make_backend",
    "md_table",
    "peers_available",
    "run_bench",
    "sections",
]
