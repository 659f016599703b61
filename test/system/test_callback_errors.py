"""Exceptions a subscription callback raises are counted, never silently swallowed (issue 12).

:func:`~mpc_privacy_cloud.ros.main.guarded` keeps a node alive when a message provokes an
exception, and counts it by topic and exception type; ``mpc-privacy session`` reports the counts
by node in summary.json (``callback_errors``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_cloud.ros.main import callback_error_counts, guarded


class _Logger:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def error(self, text: str, **_kw: Any) -> None:
        self.errors.append(text)


class _FakeNode:
    """What :func:`guarded` uses of a node: its name and its logger."""

    def __init__(self, name: str) -> None:
        self._name = name
        self.logger = _Logger()

    def get_name(self) -> str:
        return self._name

    def get_logger(self) -> _Logger:
        return self.logger


def _handler(msg: Any) -> None:
    if msg == "bad value":
        raise ValueError("a value this handler cannot take")
    if msg == "missing":
        raise KeyError("field")


def test_guarded_counts_by_topic_and_type_and_keeps_going() -> None:
    node, quiet = _FakeNode("proxy"), _FakeNode("cloud")
    seen: list[Any] = []
    state = guarded(node, "/plant/state", lambda m: (_handler(m), seen.append(m)))
    control = guarded(node, "/plant/control", _handler)
    ok = guarded(quiet, "/cloud/qp_instance", seen.append)
    for msg in ("fine", "bad value", "bad value", "missing", "fine"):
        state(msg)  # never raises
    control("missing")
    ok("fine")
    assert seen == ["fine", "fine", "fine"]
    assert callback_error_counts([node, quiet]) == {
        "proxy": {"/plant/state": {"ValueError": 2, "KeyError": 1}, "/plant/control": {"KeyError": 1}},
    }
    assert len(node.logger.errors) == 4 and "ValueError" in node.logger.errors[0]
    assert callback_error_counts([quiet]) == {}  # a healthy node adds nothing


def test_counts_of_nodes_with_one_name_add_up() -> None:
    first, second = _FakeNode("cloud"), _FakeNode("cloud")  # a cloud restarted within a session
    for node in (first, second):
        guarded(node, "/cloud/qp_instance", _handler)("missing")
    assert callback_error_counts([first, second]) == {"cloud": {"/cloud/qp_instance": {"KeyError": 2}}}


class InjectedFaultError(RuntimeError):
    """Raised on purpose by the test's eavesdropper."""


@pytest.mark.ros
def test_a_raising_callback_shows_in_summary_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The eavesdropper's solution handler raises on every message: the session still completes,
    and summary.json counts one InjectedFaultError per solution it received, under its node and topic."""
    from mpc_privacy_attack.eavesdropper_core import EavesdropperCore
    from mpc_privacy_attack.system.session import SessionConfig, run_session
    from mpc_privacy_cloud.ros import topics

    calls: list[int] = []

    def broken(self: EavesdropperCore, view: Any) -> list[Any]:
        calls.append(1)
        raise InjectedFaultError("test fault")

    monkeypatch.setattr(EavesdropperCore, "on_solution", broken)
    steps = 12
    summary = run_session(SessionConfig(horizon=5, steps=steps, seed=3, domain_id=TEST_DOMAIN_ID, progress=False,
                                        record=False), tmp_path)
    assert summary["steps"] == steps and summary["fallbacks"] == 0  # the loop itself is unaffected
    assert calls, "the patched handler never ran"
    expected = {"eavesdropper": {topics.QP_SOLUTION: {"InjectedFaultError": len(calls)}}}
    assert summary["callback_errors"] == expected
    assert json.loads((tmp_path / "summary.json").read_text())["callback_errors"] == expected
    assert len(calls) == steps  # one solution per step, each delivered once (reliable, matched before step 0)
