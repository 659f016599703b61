"""Sizes of one bench run and the bench's error (no rclpy)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mpc_privacy_attack.errors import AttackError

__all__ = ["CLOUD_BACKEND", "PROBLEMS", "REFERENCE_EPS", "BenchConfig", "BenchError"]

#: The cloud's default back-end (CloudService: Clarabel, qdldl, eps 1e-9).
CLOUD_BACKEND = "clarabel_qdldl"
#: Tolerance of the reference solve; the KKT polish then makes it exact up to rounding.
REFERENCE_EPS = 1e-10
#: The two problems timed side by side: eq:com_form_without_const and eq:gen_trans_param.
PROBLEMS = ("plain", "transformed")


class BenchError(AttackError, RuntimeError):
    """The bench cannot run (bad configuration, a child process failed)."""


@dataclass(frozen=True)
class BenchConfig:
    """Sizes of one bench run (:meth:`full` < 10 min on 2 shared cores, :meth:`quick` < 1 min).

    ``samples`` maps a horizon to the number of consecutive closed-loop instances timed there
    (fewer at long horizons, where a solve takes seconds); ``peer_samples`` caps how many of them
    every back-end solves (the rest only the cloud's Clarabel, which the proxy and the
    eavesdroppers need); horizons not listed there use all of them. ``sections``: the sections
    to run (``None``: every registered section marked ``default``, see
    :mod:`mpc_privacy_attack.studies.bench.section`). ``preset`` is ``"full"`` or ``"quick"``
    (set by :meth:`full` / :meth:`quick`): sections with sizes of their own read it
    (``BenchContext.quick``).
    """

    horizons: tuple[int, ...] = (5, 20, 50, 100, 200)
    samples: dict[int, int] = field(default_factory=lambda: {5: 40, 20: 40, 50: 24, 100: 12, 200: 10})
    peer_samples: dict[int, int] = field(default_factory=lambda: {200: 4})
    rekeys: dict[int, int] = field(default_factory=lambda: {5: 5, 20: 5, 50: 4, 100: 3, 200: 2})
    random_n: tuple[int, ...] = (4, 8, 16, 32)
    random_N: int = 20
    random_samples: int = 24
    random_m: int = 2
    random_p: int = 2
    session_horizons: tuple[int, ...] = (20, 50)
    session_steps: int = 150
    memory_horizon: int = 50
    memory_steps: int = 500
    memory_eavesdrop: bool = True
    mechanism: str = "affine_permuted"
    key_distribution: str = "paper"
    seed: int = 2026
    sections: tuple[str, ...] | None = None
    preset: str = "full"

    @classmethod
    def full(cls) -> BenchConfig:
        """The configuration of ``mpc-privacy bench``."""
        return cls()

    @classmethod
    def quick(cls) -> BenchConfig:
        """A smoke-test configuration (tiny sizes, every section)."""
        return cls(horizons=(5, 10), samples={5: 6, 10: 6}, rekeys={5: 2, 10: 2}, random_n=(4, 6),
                   random_N=5, random_samples=6, session_horizons=(5,), session_steps=12,
                   memory_horizon=5, memory_steps=20, preset="quick")

    def samples_at(self, N: int) -> int:
        """Instances timed at horizon ``N`` (the entry of the nearest listed horizon at or below)."""
        keys = sorted(k for k in self.samples if k <= N) or sorted(self.samples)
        return int(self.samples[keys[-1]])

    def peer_samples_at(self, N: int) -> int:
        """Instances at horizon ``N`` solved by every back-end (the first ones of the stream)."""
        return min(self.samples_at(N), int(self.peer_samples.get(N, self.samples_at(N))))

    def rekeys_at(self, N: int) -> int:
        """Rekeys timed at horizon ``N``."""
        keys = sorted(k for k in self.rekeys if k <= N) or sorted(self.rekeys)
        return int(self.rekeys[keys[-1]])
