"""A bag holding malformed messages on session topics is analysed, not crashed on (issue 12).

A recorded session is copied message by message into a new bag with SessionBagWriter, with
malformed messages of every session topic mixed in (NaN/Inf, wrong lengths, a Matrix whose
rows × cols disagrees with its data, truncated CDR, a foreign type on a session topic, a
non-session topic). ``analyze`` must exit 0, count every bad message by topic and reason in
report.json (``skipped_messages``), say so in report.md, and give the same attack numbers as the
clean copy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.bag import SessionBagWriter, read_session
from mpc_privacy_attack.studies.analyze import analyze_bag
from mpc_privacy_attack.system.cli import main as cli_main
from mpc_privacy_attack.system.session import SessionConfig, run_session
from mpc_privacy_cloud.ros import topics
from mpc_privacy_plant.models import load_model

pytestmark = pytest.mark.ros

STEPS = 30
HORIZON = 5
BAD_INSTANCE = 10_000  # far beyond the session's instances, so a bad one never duplicates a good one


def _session(tmp: Path, mechanism: str) -> Path:
    summary = run_session(SessionConfig(mechanism=mechanism, horizon=HORIZON, steps=STEPS, seed=5,
                                        domain_id=TEST_DOMAIN_ID, progress=False, single_domain=True), tmp)
    assert summary["callback_errors"] == {}  # the bad messages are added to the bag afterwards, not sent
    return tmp / "bag"  # one domain, one bag holding every topic (the two-bag layout: test/system/test_boundary.py)


@pytest.fixture(scope="module")
def session_bag(tmp_path_factory) -> Path:
    return _session(tmp_path_factory.mktemp("session"), "affine_permuted")


def _raw_messages(bag: Path) -> list[tuple[str, int, bytes]]:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=reader.connections)]


def _bad_messages() -> list[tuple[str, bytes, str | None, str]]:
    """(topic, CDR bytes, msgtype or None for the topic's own, expected reason prefix) of each bad message.

    Every float64[] field is given at least one entry: rclpy's ``serialize_message`` (the pip
    wheels here) pads an empty float64[] to 8 bytes, which the wire format of the same rclpy
    publishers does not and rosbags does not accept (ControlInput(u=[]) serialises to 37 bytes,
    rosbags and the recorded wire bytes to 33); such a message would be counted as undecodable
    CDR instead of by the reason each message below is made for.
    """
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from mpc_privacy_msgs.msg import (
        AttackEstimate,
        ControlInput,
        Matrix,
        PlantState,
        QPInstance,
        QPSolution,
        QPStructure,
        SeparateHandshake,
    )

    nan = float("nan")
    one = Matrix(rows=1, cols=1, data=[1.0])
    extra = {"f": Matrix(rows=1, cols=10, data=[1.0] * 10), "o": one, "w": [1.0]}  # QPStructure: c = 1, n = 1
    good_state = serialize_message(PlantState(step=3, x=[0.1, 0.2, 0.3, 0.4], y=[0.05, 0.1]))
    good_instance = serialize_message(QPInstance(instance=BAD_INSTANCE + 9, key_epoch=0, f=[0.0] * 10,
                                                 e=[1.0] * 40, x0=[0.0]))
    handshake_rest = {f: one for f in ("b", "c", "e_z", "m", "p", "ex", "eu", "ez", "cy")}
    handshake_rest |= {f: [0.0] for f in ("c_x", "c_y", "e0", "lo", "hi", "cy0", "y_lo", "y_hi")}
    bad = [
        (topics.PLANT_STATE, serialize_message(PlantState(step=5, x=[1.0, nan, 0.0, 0.0], y=[0.5, nan])),
         None, "x: contains NaN"),
        (topics.PLANT_STATE, serialize_message(PlantState(step=6, x=[1.0, 2.0, 3.0], y=[0.5, 1.0])),
         None, "x, y: 3 and 2 entries, the session's states have 4 and 2"),
        (topics.PLANT_STATE, serialize_message(PlantState(step=7, x=[1.0, 2.0, 3.0, float("inf")], y=[0.5, 1.0])),
         None, "x: contains Inf"),
        (topics.PLANT_STATE, good_state[: len(good_state) // 2], None, "undecodable CDR"),
        (topics.PLANT_STATE, serialize_message(String(data="not a state")), "std_msgs/msg/String",
         "unexpected type std_msgs/msg/String"),
        (topics.PLANT_CONTROL, serialize_message(ControlInput(step=4, u=[nan, 0.0])), None, "u: contains NaN"),
        (topics.PLANT_CONTROL, serialize_message(ControlInput(step=4, u=[0.1, 0.2, 0.3])), None,
         "u: 3 entries, the session's inputs have 2"),
        (topics.QP_STRUCTURE, serialize_message(QPStructure(
            key_epoch=0, mechanism="affine_permuted", horizon=HORIZON, n_vars=10, n_constraints=0,
            h=Matrix(rows=10, cols=10, data=[1.0] * 7), g=Matrix(rows=1, cols=10, data=[1.0] * 10), **extra)),
         None, "h: 10 × 10 needs 100 entries, got 7"),
        (topics.QP_STRUCTURE, serialize_message(QPStructure(
            key_epoch=0, mechanism="affine_permuted", horizon=HORIZON, n_vars=2,
            h=Matrix(rows=2, cols=2, data=[1.0, 0.0, 0.0, nan]), g=Matrix(rows=1, cols=10, data=[1.0] * 10),
            **extra)), None, "h: contains NaN or Inf"),
        (topics.QP_STRUCTURE, serialize_message(QPStructure(
            key_epoch=0, mechanism="affine_permuted", horizon=HORIZON, n_vars=10, n_constraints=2,
            h=Matrix(rows=10, cols=10, data=list(np.eye(10).ravel())),
            g=Matrix(rows=2, cols=3, data=[1.0] * 6), **extra)), None, "g: expected cols = 10, got 3"),
        (topics.QP_INSTANCE, serialize_message(QPInstance(instance=BAD_INSTANCE, key_epoch=0, f=[0.0] * 3,
                                                          e=[1.0] * 40, x0=[0.0])), None, "f, e: 3 and 40 entries"),
        (topics.QP_INSTANCE, serialize_message(QPInstance(instance=BAD_INSTANCE + 1, key_epoch=0,
                                                          f=[nan] * 10, e=[1.0] * 40, x0=[0.0])),
         None, "f: contains NaN"),
        (topics.QP_INSTANCE, good_instance[:-7], None, "undecodable CDR"),
        (topics.QP_SOLUTION, serialize_message(QPSolution(instance=BAD_INSTANCE, key_epoch=0, zeta=[nan] * 10,
                                                          states=[0.0], duals=[0.0], status=0)),
         None, "zeta: contains NaN"),
        (topics.QP_SOLUTION, serialize_message(QPSolution(instance=BAD_INSTANCE + 2, key_epoch=0, zeta=[0.0] * 4,
                                                          states=[0.0], duals=[0.0], status=0)),
         None, "zeta: 4 entries"),
        (topics.SEPARATE_HANDSHAKE, serialize_message(SeparateHandshake(
            key_epoch=0, mechanism="separate", horizon=HORIZON, degree=1,
            a=Matrix(rows=2, cols=2, data=[0.9, 0.1, 0.0]), **handshake_rest)),
         None, "a: 2 × 2 needs 4 entries, got 3"),
        (topics.ATTACK_ESTIMATE, serialize_message(AttackEstimate(
            attack="theorem6", instances_used=3, eig_real=[0.9, 0.8], eig_imag=[0.0], a_hat=one, b_hat=one,
            residual_names=["r"], residuals=[0.0])),
         None, "eig_real, eig_imag: 2 and 1 entries"),
        ("/chatter", serialize_message(String(data="hello")), "std_msgs/msg/String", "not a session topic"),
    ]
    return bad


def _copy(bag: Path, out: Path, bad: list[tuple[str, bytes, str | None, str]] | None = None) -> Path:
    """Rewrite ``bag`` at ``out``; the bad messages go in one after another, early in the session
    (after the first structure, so a skipped structure does not replace the real one)."""
    raw = _raw_messages(bag)
    writer = SessionBagWriter(out)
    try:
        inserted = bad is None
        for i, (topic, t, data) in enumerate(raw):
            writer.write(topic, t, data)
            if not inserted and topic == topics.QP_STRUCTURE and i + 1 < len(raw):
                for j, (btopic, bdata, msgtype, _) in enumerate(bad):
                    writer.write(btopic, t + j + 1, bdata, msgtype=msgtype)
                inserted = True
    finally:
        writer.close()
    return out


def _expected(bad: list[tuple[str, bytes, str | None, str]]) -> dict[str, int]:
    count: dict[str, int] = {}
    for topic, *_ in bad:
        count[topic] = count.get(topic, 0) + 1
    return count


def test_malformed_messages_are_skipped_and_counted(session_bag, tmp_path, capsys):
    model = load_model()
    bad = _bad_messages()
    clean = _copy(session_bag, tmp_path / "clean")
    dirty = _copy(session_bag, tmp_path / "dirty", bad)

    data = read_session(dirty)
    got = {topic: sum(r.values()) for topic, r in data.skipped.items()}
    assert got == _expected(bad), data.skipped
    for topic, _, _, reason in bad:
        assert any(r.startswith(reason) for r in data.skipped[topic]), (topic, reason, data.skipped[topic])
    # Nothing of the session itself was skipped: the clean copy reads identically.
    ref = read_session(clean)
    assert ref.skipped == {}
    assert len(data.states) == len(ref.states) == STEPS
    assert len(data.instances) == len(ref.instances) and len(data.solutions) == len(ref.solutions)
    assert [s["step"] for s in data.states] == [s["step"] for s in ref.states]

    report_clean = analyze_bag(clean, tmp_path / "a_clean", truth=model, figures=False)
    report = analyze_bag(dirty, tmp_path / "a_dirty", truth=model, figures=True)
    # The analysis of the rest is unchanged: the same attacks, estimates, errors and rmse.
    assert report["attacks"].keys() == report_clean["attacks"].keys() and report["attacks"]
    for name, entry in report_clean["attacks"].items():
        assert report["attacks"][name]["eig_est"] == entry["eig_est"], name
        assert report["attacks"][name]["instances_used"] == entry["instances_used"], name
        assert report["attacks"][name]["eig_rel_error"] == entry["eig_rel_error"], name
    assert report["rmse"] == report_clean["rmse"]
    assert report["live_comparison"] == report_clean["live_comparison"]
    assert report["live_comparison"]["matches_live"]
    assert report["replay_errors"] == {}
    assert report["figure_errors"] == {}
    assert report_clean["skipped_messages"] == {}

    on_disk = json.loads((tmp_path / "a_dirty" / "report.json").read_text())
    assert {t: sum(r.values()) for t, r in on_disk["skipped_messages"].items()} == _expected(bad)
    md = (tmp_path / "a_dirty" / "report.md").read_text()
    assert f"skipped {len(bad)} malformed or undecodable messages" in md
    for topic, _, _, reason in bad:
        assert any(line.startswith(f"  - `{topic}`: ") and reason in line for line in md.splitlines()), (topic,
                                                                                                         reason)
    assert "skipped messages: none" in (tmp_path / "a_clean" / "report.md").read_text()

    # The command: exit 0, and it prints the report with the skipped messages.
    assert cli_main(["analyze", str(dirty), "--out", str(tmp_path / "a_cli"), "--truth", "default"]) == 0
    assert f"skipped {len(bad)} malformed" in capsys.readouterr().out


def test_the_installed_command_analyses_a_bag_with_a_bad_state(session_bag, tmp_path):
    """The reported case: one /plant/state of the wrong length crashed ``mpc-privacy analyze``."""
    from rclpy.serialization import serialize_message

    from mpc_privacy_msgs.msg import PlantState

    bad = [(topics.PLANT_STATE, serialize_message(PlantState(step=2, x=[1.0, 2.0], y=[0.5])), None, "x, y")]
    dirty = _copy(session_bag, tmp_path / "dirty", bad)
    exe = Path(sys.executable).parent / "mpc-privacy"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(TEST_DOMAIN_ID))
    proc = subprocess.run([str(exe), "analyze", str(dirty), "--out", str(tmp_path / "a")], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "skipped 1 malformed or undecodable message**" in proc.stdout
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["skipped_messages"] == {
        topics.PLANT_STATE: {"x, y: 2 and 1 entries, the session's states have 4 and 2": 1}}
    assert report["instances"] == STEPS


@pytest.mark.parametrize("mechanism", ["separate", "dense"])
def test_a_healthy_session_of_another_form_skips_nothing(mechanism, tmp_path):
    """The dimension checks accept every message of a real session (separate form: x̃ and ũ sizes)."""
    data = read_session(_session(tmp_path, mechanism))
    assert data.skipped == {}
    assert len(data.states) == STEPS and len(data.instances) == STEPS and len(data.solutions) == STEPS
