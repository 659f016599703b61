"""The protocol's one vocabulary (issue 13, item 1): every dataclass the cloud sees or sends goes to
its message and back unchanged, in rclpy and through CDR as rosbags decodes it, and a malformed
message is refused with the field named.

Round trips are exact (``np.array_equal``, bit for bit): a float64 travels as its 8 bytes in CDR,
so no tolerance applies.
"""

from __future__ import annotations

import array
import dataclasses

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from mpc_privacy_attack.bag import session_typestore
from mpc_privacy_cloud.protocol import (
    AnswerStatus,
    CloudAnswer,
    ProtocolError,
    QPInstance,
    QPStructure,
    SeparateHandshake,
    SeparateInstance,
    cloud_qp_data,
)
from mpc_privacy_cloud.qp import QPStatus
from mpc_privacy_cloud.ros.msg_convert import (
    MessageError,
    answer_from_msg,
    answer_to_msg,
    float64_field,
    handshake_from_msg,
    handshake_to_msg,
    instance_from_msg,
    instance_to_msg,
    separate_instance,
    status_code,
    status_from_code,
    structure_from_msg,
    structure_to_msg,
    wire_array,
)
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_msgs.msg import Matrix
from mpc_privacy_msgs.msg import QPInstance as QPInstanceMsg
from mpc_privacy_msgs.msg import QPSolution as QPSolutionMsg
from mpc_privacy_msgs.msg import QPStructure as QPStructureMsg
from mpc_privacy_msgs.msg import SeparateHandshake as SeparateHandshakeMsg
from mpc_privacy_plant.mechanisms import DenseMechanism, make_mechanism
from mpc_privacy_plant.models import load_model

N = 5
MODEL = load_model()
X = np.array([1.0, -2.0, 0.5, 3.0])
#: Dense-form variants with distinct shapes of what travels: f̃ and ẽ; F and x0 (send_F); the
#: whole dense problem (dense_full: F, W, O, x0 only); no constraints at all.
DENSE_CASES = {
    "affine_permuted": {},
    "dense_send_F": {"name": "dense", "send_F": True},
    "dense_full": {},
    "affine_unconstrained": {"name": "affine", "constrained": False},
}
SEPARATE_CASES = ("separate", "separate_affine", "separate_lifted", "polynomial")
MSG_TYPES = {QPStructureMsg: "mpc_privacy_msgs/msg/QPStructure", QPInstanceMsg: "mpc_privacy_msgs/msg/QPInstance",
             QPSolutionMsg: "mpc_privacy_msgs/msg/QPSolution",
             SeparateHandshakeMsg: "mpc_privacy_msgs/msg/SeparateHandshake"}


@pytest.fixture(scope="module")
def typestore():
    return session_typestore()


def _dense(case: str) -> DenseMechanism:
    opts = dict(DENSE_CASES[case])
    name = opts.pop("name", case)
    return DenseMechanism(name, MODEL.dense(N), seed=3, **opts)


def _separate(name: str):
    return make_mechanism(name, MODEL, N, seed=3)


def assert_same(a: object, b: object) -> None:
    """Field-by-field equality of two protocol objects (arrays bit for bit, ``None`` as ``None``)."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), f.name
            assert x.dtype == y.dtype == np.float64 and x.shape == y.shape, f.name
            assert np.array_equal(x, y, equal_nan=True), f.name
        else:
            assert x == y or (x != x and y != y), (f.name, x, y)  # NaN floats equal NaN


def _received(msg, typestore) -> list:
    """``msg`` as each receiver gets it: the rclpy message itself, its CDR (rclpy) decoded by
    rosbags (a bag reader), and rosbags' re-serialisation of that decoded by rclpy (the CDR round
    trip both ways).

    rclpy's buffer may run past the message (seen: 12 bytes beyond its end; the alignment padding
    is not zeroed), so the rosbags decoder of the type reads it from the front and must stay
    within the buffer.
    """
    name = MSG_TYPES[type(msg)]
    raw = bytes(serialize_message(msg))
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR, little endian
    msgdef = typestore.get_msgdef(name)
    decoded, used = msgdef.deserialize_cdr_le(raw[4:], 0, msgdef.cls, typestore)
    assert used <= len(raw) - 4
    return [msg, decoded, deserialize_message(bytes(typestore.serialize_cdr(decoded, name)), type(msg))]


# -- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("case", DENSE_CASES)
def test_dense_structure_and_instance_round_trip(case, typestore):
    mech = _dense(case)
    structure, instance = mech.structure(), mech.instance(0, X)
    assert structure.horizon == N and structure.key_id == mech.key_id
    for sent, to_msg, from_msg in ((structure, structure_to_msg, structure_from_msg),
                                   (instance, instance_to_msg, instance_from_msg)):
        for msg in _received(to_msg(sent), typestore):
            assert_same(from_msg(msg), sent)


def test_what_is_not_sent_stays_none_in_both_directions():
    full = _dense("dense_full")
    s, i = full.structure(), full.instance(0, X)
    assert s.F is not None and s.W is not None and s.O is not None
    assert i.f is None and i.e is None and i.x0 is not None
    s2, i2 = structure_from_msg(structure_to_msg(s)), instance_from_msg(instance_to_msg(i))
    assert (s2.W is not None, i2.f, i2.e) == (True, None, None)
    plain = _dense("affine_permuted").structure()
    assert (plain.F, plain.W, plain.O) == (None, None, None)
    free = _dense("affine_unconstrained")
    fs, fi = free.structure(), free.instance(0, X)
    assert fs.G.shape == (0, fs.n_variables) and fi.e is None  # no rows, all the columns
    back = structure_from_msg(structure_to_msg(fs))
    assert back.G.shape == (0, fs.n_variables)
    _, q, _, b = cloud_qp_data(back, instance_from_msg(instance_to_msg(fi)))
    assert b.shape == (0,) and np.array_equal(q, fi.f)


@pytest.mark.parametrize("name", SEPARATE_CASES)
def test_separate_handshake_and_instance_round_trip(name, typestore):
    mech = _separate(name)
    hs, inst = mech.handshake(), mech.instance(0, X)
    assert isinstance(hs, SeparateHandshake) and isinstance(inst, SeparateInstance)
    assert hs.horizon == N
    for msg in _received(handshake_to_msg(hs), typestore):
        assert_same(handshake_from_msg(msg), hs)
    # x̃_k travels in QPInstance.x0; the receiver reads it back as the separate instance
    for msg in _received(instance_to_msg(inst), typestore):
        received = instance_from_msg(msg)
        assert received.f is None and received.e is None
        assert_same(separate_instance(received), inst)


def _answers() -> list[CloudAnswer]:
    """Answers of a real cloud for both forms, and one of every status."""
    dense = _dense("affine_permuted")
    cloud = CloudService()
    cloud.adopt(dense.structure())
    out = [cloud.answer(dense.instance(0, X))]
    sep = _separate("separate")
    cloud.adopt(sep.handshake())
    out.append(cloud.answer(sep.instance(0, X)))
    out.append(cloud.answer(QPInstance(index=7, epoch=3, f=np.zeros(2), key_id=12345)))  # no structure
    out += [CloudAnswer(instance=9, key_epoch=1, status=s, message=s.value, key_id=2**64 - 1) for s in AnswerStatus]
    return out


def test_answers_round_trip(typestore):
    answers = _answers()
    assert answers[0].ok and answers[0].duals.size and answers[1].ok and answers[1].states.size
    assert answers[2].status is AnswerStatus.NO_STRUCTURE and answers[2].key_id == 12345
    for answer in answers:
        # certified and refine_time are the cloud's own: they do not travel
        expected = dataclasses.replace(answer, certified=False, refine_time=0.0)
        for msg in _received(answer_to_msg(answer), typestore):
            assert_same(answer_from_msg(msg), expected)


def test_the_cloud_answers_the_same_from_the_messages(typestore):
    """What the cloud node does (message → dataclass → service) gives the answer the in-process
    service gives on the mechanism's own objects."""
    mech = _dense("affine_permuted")
    direct, received = CloudService(), CloudService()
    direct.adopt(mech.structure())
    received.adopt(structure_from_msg(_received(structure_to_msg(mech.structure()), typestore)[1]))
    for k in range(3):
        inst = mech.instance(k, X * (1.0 - 0.2 * k))
        a = direct.answer(inst)
        b = received.answer(instance_from_msg(_received(instance_to_msg(inst), typestore)[1]))
        assert a.ok and np.array_equal(a.zeta, b.zeta) and np.array_equal(a.duals, b.duals)


# -- one status enum ---------------------------------------------------------------------------


def test_one_status_enum_matches_the_wire_constants():
    codes = {name[len("STATUS_"):]: getattr(QPSolutionMsg, name) for name in dir(QPSolutionMsg)
             if name.startswith("STATUS_")}
    assert codes == {s.name: status_code(s) for s in AnswerStatus}
    assert {status_from_code(c) for c in codes.values()} == set(AnswerStatus)
    for qp in QPStatus:  # every solver outcome is an answer status of the same name and value
        assert AnswerStatus.of(qp).name == qp.name and AnswerStatus.of(qp).qp_status is qp
        assert AnswerStatus.of(qp).ok == qp.ok
    assert AnswerStatus.NO_STRUCTURE.qp_status is None and not AnswerStatus.NO_STRUCTURE.ok
    # a QPStatus given to CloudAnswer is stored as the answer status (one type in the field)
    assert CloudAnswer(instance=0, key_epoch=0, status=QPStatus.SOLVED).status is AnswerStatus.SOLVED
    with pytest.raises(TypeError):
        CloudAnswer(instance=0, key_epoch=0, status="no_structure")
    with pytest.raises(MessageError, match="status: unknown code 200"):
        status_from_code(200)


# -- validation ---------------------------------------------------------------------------------


def _structure_msg(**changes) -> QPStructureMsg:
    msg = structure_to_msg(_dense("dense_full").structure())
    for name, value in changes.items():
        setattr(msg, name, value)
    return msg


@pytest.mark.parametrize(("changes", "field"), [
    ({"h": Matrix(rows=3, cols=3, data=[1.0, 2.0])}, "h"),            # rows × cols ≠ data
    ({"horizon": 3}, "horizon"),                                      # N = 3 does not divide 10 variables
    ({"horizon": 0}, "horizon"),
    ({"n_vars": 0}, "n_vars"),
    ({"w": []}, "w, o"),                                              # O without W
    ({"f": Matrix(rows=4, cols=3, data=[0.0] * 12)}, "f"),            # F with the wrong columns
    ({"o": Matrix(rows=1, cols=4, data=[0.0] * 4)}, "f, o, w"),       # O with the wrong rows
])
def test_malformed_structures_are_refused_with_the_field(changes, field, typestore):
    for msg in _received(_structure_msg(**changes), typestore):
        with pytest.raises(MessageError, match=f"^{field}"):
            structure_from_msg(msg)


def test_non_finite_or_wrong_sized_data_is_refused(typestore):
    inst = _dense("affine_permuted").instance(0, X)
    bad = instance_to_msg(inst)
    bad.f[0] = float("nan")
    inf_e = instance_to_msg(inst)
    inf_e.e[0] = float("inf")  # a bound that is not there: allowed
    assert np.isinf(instance_from_msg(inf_e).e[0])
    answer = answer_to_msg(_answers()[0])
    answer.zeta[1] = float("inf")
    hs = handshake_to_msg(_separate("separate").handshake())
    hs.e0 = wire_array(np.zeros(1))
    for msg, read, field in ((bad, instance_from_msg, "f"), (answer, answer_from_msg, "zeta"),
                             (hs, handshake_from_msg, "e0")):
        for m in _received(msg, typestore):
            with pytest.raises(MessageError, match=f"^{field}"):
                read(m)


def test_protocol_objects_check_what_they_are_given():
    with pytest.raises(ProtocolError, match="matrix"):
        QPStructure(mechanism="x", epoch=0, horizon=1, H=np.ones(3), G=np.zeros((0, 3)))
    s = _dense("affine_permuted").structure()
    other = dataclasses.replace(_dense("affine_permuted").instance(0, X), key_id=s.key_id ^ 1)
    with pytest.raises(ProtocolError, match="key"):
        cloud_qp_data(s, other)


# -- the fast path for float64[] -----------------------------------------------------------------


def test_float64_fields_travel_as_their_bytes_and_are_read_in_place():
    """Written as array.array('d') of the array's bytes (rclpy keeps it and serialises it with one
    copy), read as a view of the message's buffer (no copy, no Python list)."""
    structure = _dense("affine_permuted").structure()
    msg = structure_to_msg(structure)
    for data, source in ((msg.h.data, structure.H), (msg.g.data, structure.G)):
        assert isinstance(data, array.array) and data.typecode == "d"
        assert data.tobytes() == np.ascontiguousarray(source).tobytes()
    back = structure_from_msg(msg)
    assert np.shares_memory(back.H, float64_field(msg.h.data)) and np.shares_memory(back.G, float64_field(msg.g.data))
    inst = instance_to_msg(_dense("affine_permuted").instance(0, X))
    assert isinstance(inst.f, array.array) and np.shares_memory(instance_from_msg(inst).f, float64_field(inst.f))
    # a rosbags-decoded field is an ndarray already: read without conversion either
    raw = np.arange(4.0)
    assert float64_field(raw) is raw or np.shares_memory(float64_field(raw), raw)
