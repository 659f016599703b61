"""One in-process pipeline: proxy core → cloud service → taps, the session's data path without ROS.

Per plant step ``k`` with state ``x_k``::

    structure?, instance = proxy.request(k, x_k)        # the key never leaves the proxy
    cloud.set_structure(structure) (new key epoch only)  # eq:comp_trans, once per epoch
    answer = cloud.solve(instance)                       # the honest-but-curious cloud (Definition 1)
    proxy.screen(answer) → resend once | decide           # as the proxy node does on /cloud/qp_solution
    decision = proxy.answer(k, ζ*, duals)                # map back (eq:zi_star_F) and certify
    tap(traffic) for every message the cloud saw          # eavesdropper, byte counter, ...

The cores are the very objects the ROS nodes wrap (:class:`~mpc_privacy_plant.proxy_core.ProxyCore`,
:class:`~mpc_privacy_cloud.service.CloudService`), so what the bench, the rekey study and the
closed-loop experiments measure here is the session's arithmetic minus the transport. The taps
see exactly what crosses the plant–cloud link (structure or handshake, instance, answer), in
the order the cloud sees it, after the proxy has decided: their time is never charged to the
proxy or to the cloud.

A :class:`Pipeline` is a controller of :func:`mpc_privacy_plant.closed_loop.run_closed_loop`
(``(k, x) -> ControlStep``): the plant package defines the loop and the controller shape and
never imports this package (dependency direction attack → plant → cloud).

No rclpy import (a plain module, usable wherever ROS is not).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_privacy_attack.eavesdropper_core import EavesdropperCore, Estimate
from mpc_privacy_cloud.protocol import (
    AnswerStatus,
    CloudAnswer,
    QPInstance,
    QPStructure,
    SeparateHandshake,
    SeparateInstance,
)
from mpc_privacy_cloud.qp import QPStatus
from mpc_privacy_cloud.service import CloudService, StructureError
from mpc_privacy_plant.closed_loop import ControlStep
from mpc_privacy_plant.proxy_core import SCREEN_IGNORE, SCREEN_RESEND, SOURCE_MPC, Decision, ProxyCore

__all__ = [
    "ANSWER",
    "INSTANCE",
    "STRUCTURE",
    "CloudTraffic",
    "EavesdropperTap",
    "PayloadCounter",
    "Pipeline",
    "StepRecord",
    "Tap",
]

#: :attr:`CloudTraffic.kind` of a structure (dense form) or handshake (separate form).
STRUCTURE = "structure"
#: :attr:`CloudTraffic.kind` of an instance.
INSTANCE = "instance"
#: :attr:`CloudTraffic.kind` of the cloud's answer.
ANSWER = "answer"

Structure = QPStructure | SeparateHandshake
Instance = QPInstance | SeparateInstance


@dataclass(frozen=True)
class CloudTraffic:
    """One message of the plant–cloud link, as the cloud sees it.

    ``kind`` is :data:`STRUCTURE` (``message`` a ``QPStructure`` or ``SeparateHandshake``),
    :data:`INSTANCE` (``QPInstance`` or ``SeparateInstance``) or :data:`ANSWER`
    (:class:`~mpc_privacy_cloud.service.CloudAnswer`); ``step`` is the plant step that caused it,
    ``horizon`` the horizon ``N`` the structure message carries.
    """

    step: int
    kind: str
    horizon: int
    message: Structure | Instance | CloudAnswer


#: A tap: called with every message the cloud sees (its return value is ignored).
Tap = Callable[[CloudTraffic], object]


@dataclass(frozen=True)
class StepRecord:
    """What one :meth:`Pipeline.step` did and how long each stage took (seconds, ``perf_counter``).

    ``request_s``: the proxy builds the instance (and the structure, with the rekey, when an epoch
    starts); ``adopt_s``: the cloud adopts a new structure (0 when none was sent); ``solve_s``:
    the cloud solves the instance (including a resent one); ``answer_s``: the proxy screens the
    answer, maps it back and certifies it; ``taps_s``: all taps together. ``traffic`` is what the
    cloud saw in this step, in order.
    """

    step: int
    decision: Decision
    answer: CloudAnswer
    traffic: tuple[CloudTraffic, ...]
    request_s: float
    adopt_s: float
    solve_s: float
    answer_s: float
    taps_s: float
    structure_sent: bool
    resent: bool = False

    @property
    def cloud_s(self) -> float:
        """The cloud's time in this step: adoption plus solve."""
        return self.adopt_s + self.solve_s

    @property
    def proxy_s(self) -> float:
        """The proxy's time in this step: instance build plus answer handling."""
        return self.request_s + self.answer_s


class Pipeline:
    """Proxy core → cloud service → taps for one plant (see the module docstring).

    Parameters
    ----------
    proxy:
        The proxy (holds the key; builds instances, maps answers back, decides the input).
    cloud:
        The cloud service (default: ``CloudService()``, the cloud node's defaults).
    taps:
        Callables fed every :class:`CloudTraffic` of a step, after the proxy's decision.

    Attributes
    ----------
    stages:
        Per stage (``request``, ``adopt``, ``solve``, ``answer``, ``taps``) the seconds of every step.
    fallbacks:
        Steps whose input was the proxy's fallback.
    refused_structures:
        Structures the cloud refused, by the :class:`StructureError` text's first clause (the
        instance then gets ``NO_STRUCTURE``, the proxy resends once, then falls back: as over ROS).
    """

    def __init__(self, proxy: ProxyCore, cloud: CloudService | None = None, taps: Sequence[Tap] = ()) -> None:
        self.proxy = proxy
        self.cloud = CloudService() if cloud is None else cloud
        self.taps: list[Tap] = list(taps)
        self.stages: dict[str, list[float]] = {"request": [], "adopt": [], "solve": [], "answer": [], "taps": []}
        self.fallbacks = 0
        self.refused_structures: Counter[str] = Counter()
        self.last: StepRecord | None = None

    @property
    def horizon(self) -> int:
        """The proxy's horizon ``N`` (carried by every structure message)."""
        return int(self.proxy.N)

    def _adopt(self, structure: Structure) -> None:
        """The cloud adopts ``structure`` (a refusal is counted; the instance then finds no structure)."""
        try:
            if isinstance(structure, SeparateHandshake):
                self.cloud.set_handshake(structure, self.horizon)
            else:
                self.cloud.set_structure(structure.epoch, structure.H, structure.G, F=structure.F, W=structure.W,
                                         O=structure.O, key_id=structure.key_id)
        except StructureError as exc:
            self.refused_structures[str(exc).split(":")[0]] += 1

    def _solve(self, instance: Instance) -> CloudAnswer:
        """The cloud's answer to ``instance`` (the structure of its key decides the form)."""
        return self.cloud.answer(instance)

    def step(self, k: int, x: np.ndarray) -> StepRecord:
        """Run plant step ``k`` at state ``x`` through proxy, cloud and taps; return its record."""
        N = self.horizon
        traffic: list[CloudTraffic] = []
        t0 = time.perf_counter()
        structure, instance = self.proxy.request(k, x)
        t1 = time.perf_counter()
        adopt = 0.0
        if structure is not None:
            traffic.append(CloudTraffic(k, STRUCTURE, N, structure))
            self._adopt(structure)
            adopt = time.perf_counter() - t1
        traffic.append(CloudTraffic(k, INSTANCE, N, instance))
        t2 = time.perf_counter()
        answer = self._solve(instance)
        solve = time.perf_counter() - t2
        traffic.append(CloudTraffic(k, ANSWER, N, answer))
        t3 = time.perf_counter()
        screening = self.proxy.screen(k, answer.key_id, mismatch=_mismatch(answer),
                                      size=int(np.size(answer.zeta)) if answer.ok else None)
        resent = False
        if screening.action == SCREEN_RESEND:  # the cloud lacks (or holds a wrong) structure: once
            assert screening.structure is not None and screening.instance is not None
            resent = True
            t_a = time.perf_counter()
            traffic.append(CloudTraffic(k, STRUCTURE, N, screening.structure))
            self._adopt(screening.structure)
            t_b = time.perf_counter()
            traffic.append(CloudTraffic(k, INSTANCE, N, screening.instance))
            answer = self._solve(screening.instance)
            t_c = time.perf_counter()
            traffic.append(CloudTraffic(k, ANSWER, N, answer))
            adopt += t_b - t_a
            solve += t_c - t_b
            t3 += t_c - t_a  # the resend is cloud time, not proxy time
            screening = self.proxy.screen(k, answer.key_id, mismatch=_mismatch(answer),
                                          size=int(np.size(answer.zeta)) if answer.ok else None)
        if screening.action == SCREEN_IGNORE:  # not ours (cannot happen in-process): counted, fall back
            decision = self.proxy.fallback(k, f"answer ignored: {screening.reason}")
        else:
            decision = self.proxy.answer(
                k, answer.zeta if answer.ok else None, ok=answer.ok, reason=_reason(answer),
                states=answer.states if np.size(answer.states) else None,
                duals=answer.duals if np.size(answer.duals) else None)
        t4 = time.perf_counter()
        for message in traffic:
            for tap in self.taps:
                tap(message)
        t5 = time.perf_counter()
        record = StepRecord(step=int(k), decision=decision, answer=answer, traffic=tuple(traffic),
                            request_s=t1 - t0, adopt_s=adopt, solve_s=solve, answer_s=t4 - t3, taps_s=t5 - t4,
                            structure_sent=structure is not None, resent=resent)
        for name, value in (("request", record.request_s), ("adopt", adopt), ("solve", solve),
                            ("answer", record.answer_s), ("taps", record.taps_s)):
            self.stages[name].append(value)
        self.fallbacks += int(decision.source != SOURCE_MPC)
        self.last = record
        return record

    def __call__(self, k: int, x: np.ndarray) -> ControlStep:
        """The pipeline as a controller of :func:`~mpc_privacy_plant.closed_loop.run_closed_loop`."""
        rec = self.step(k, x)
        status = rec.answer.status
        qp_status = None if status is AnswerStatus.NO_STRUCTURE else QPStatus(status.value)
        return ControlStep(u=rec.decision.u, status=qp_status, solve_time=rec.answer.solve_time,
                           fallback=rec.decision.source != SOURCE_MPC)


def _mismatch(answer: CloudAnswer) -> bool:
    """True when the answer says the cloud lacks, or holds a wrong, structure (the node's status codes)."""
    return answer.status in (AnswerStatus.NO_STRUCTURE, AnswerStatus.INVALID_INPUT)


def _reason(answer: CloudAnswer) -> str:
    """The rejection reason of a failed answer: the status, never the cloud's free text (as the node)."""
    return f"cloud status {answer.status.value}"


# -- taps ------------------------------------------------------------------------------------------


def _float64_entries(message: Any) -> int:
    """Float64 entries of the arrays a cloud-link message carries (its payload, without headers)."""
    total = 0
    for value in vars(message).values():
        if isinstance(value, np.ndarray) and value.dtype.kind in "fc":
            total += int(value.size)
    return total


@dataclass
class PayloadCounter:
    """A tap counting messages and float64 payload bytes (8 per array entry) per kind.

    The payload is what the arrays of the protocol dataclasses hold; a ROS message adds its
    header and CDR framing (a few dozen bytes), which only a recorded bag measures.
    """

    messages: Counter = field(default_factory=Counter)
    payload_bytes: Counter = field(default_factory=Counter)

    def __call__(self, traffic: CloudTraffic) -> None:
        self.messages[traffic.kind] += 1
        self.payload_bytes[traffic.kind] += 8 * _float64_entries(traffic.message)


class EavesdropperTap:
    """A tap feeding the live :class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore`.

    ``on_estimates(traffic, estimates)`` (optional) is called after every message with the
    estimates the core published for it; :attr:`estimates` keeps ``(step, estimate)`` of all.
    """

    def __init__(self, core: EavesdropperCore | None = None, *,
                 on_estimates: Callable[[CloudTraffic, list[Estimate]], object] | None = None) -> None:
        self.core = EavesdropperCore() if core is None else core
        self.on_estimates = on_estimates
        self.estimates: list[tuple[int, Estimate]] = []

    def __call__(self, traffic: CloudTraffic) -> list[Estimate]:
        msg = traffic.message
        if isinstance(msg, SeparateHandshake):
            out = self.core.on_handshake(msg)
        elif isinstance(msg, QPStructure):
            out = self.core.on_structure(msg)
        elif isinstance(msg, SeparateInstance):  # on the wire a QPInstance whose x0 is x̃_k (as the node reads it)
            out = self.core.on_instance(QPInstance(index=msg.index, epoch=msg.epoch, x0=msg.x_tilde,
                                                   key_id=msg.key_id))
        elif isinstance(msg, QPInstance):
            out = self.core.on_instance(msg)
        else:
            out = self.core.on_solution(msg)
        self.estimates.extend((traffic.step, est) for est in out)
        if self.on_estimates is not None:
            self.on_estimates(traffic, out)
        return out
