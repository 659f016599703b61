"""Every conversion between the protocol dataclasses and the ``mpc_privacy_msgs`` messages, with validation.

One place turns what crosses the wire into the typed vocabulary of :mod:`mpc_privacy_cloud.protocol`
and back: :class:`~mpc_privacy_cloud.protocol.QPStructure`, :class:`~mpc_privacy_cloud.protocol.QPInstance`,
:class:`~mpc_privacy_cloud.protocol.SeparateHandshake`, :class:`~mpc_privacy_cloud.protocol.SeparateInstance`
and :class:`~mpc_privacy_cloud.protocol.CloudAnswer`. The readers take an rclpy message or a message
decoded by rosbags alike (the same field names; ``float64[]`` is an ``array.array('d')`` in rclpy and
an ndarray in rosbags), so the live nodes and the offline analysis of a bag see the same objects.

A malformed message (wrong or inconsistent dimensions, NaN/Inf where they are not allowed, absurd
sizes, an unknown status code) is rejected with a :class:`MessageError` that names the field and
the problem; the receivers count it by that reason.

Speed: ``float64[]`` fields are written as ``array.array('d')`` built from the bytes of a contiguous
float64 array (rclpy stores such an array as it is and serialises it with one copy; a numpy array
or a list would be converted element by element) and read with ``np.frombuffer`` (a view of the
message's buffer, no copy, no Python list).

Size cap: a matrix may hold at most :data:`MAX_MATRIX_ENTRIES` entries (16 million doubles,
128 MB) and a vector at most :data:`MAX_VECTOR_ENTRIES`. No rclpy import (the message classes are
plain Python): the offline tools use this module without ROS.
"""

from __future__ import annotations

import array
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import MessageError  # defined with the project's other errors
from mpc_privacy_cloud.protocol import (
    AnswerStatus,
    CloudAnswer,
    QPInstance,
    QPStructure,
    SeparateHandshake,
    SeparateInstance,
)
from mpc_privacy_msgs.msg import Matrix
from mpc_privacy_msgs.msg import QPInstance as QPInstanceMsg
from mpc_privacy_msgs.msg import QPSolution as QPSolutionMsg
from mpc_privacy_msgs.msg import QPStructure as QPStructureMsg
from mpc_privacy_msgs.msg import SeparateHandshake as SeparateHandshakeMsg

Array = NDArray[np.float64]

MAX_MATRIX_ENTRIES = 16_000_000
MAX_VECTOR_ENTRIES = 4_000_000
MAX_DIMENSION = 100_000
MAX_DEGREE = 4  # polynomial input maps (eq:nonlinear_input) up to this degree

__all__ = [
    "MAX_DIMENSION",
    "MAX_MATRIX_ENTRIES",
    "MAX_VECTOR_ENTRIES",
    "MessageError",
    "answer_from_msg",
    "answer_to_msg",
    "float64_field",
    "handshake_from_msg",
    "handshake_to_msg",
    "instance_from_msg",
    "instance_to_msg",
    "matrix_from_msg",
    "matrix_to_msg",
    "separate_instance",
    "status_code",
    "status_from_code",
    "structure_from_msg",
    "structure_to_msg",
    "vector_from_msg",
    "wire_array",
]


def wire_array(values: ArrayLike) -> array.array:
    """A ``float64[]`` field value: the entries of ``values`` (flattened, row-major) as ``array.array('d')``.

    Built from the bytes of a contiguous float64 array, so rclpy keeps it as it is (its setter
    would convert a numpy array or a list element by element) and serialises it with one copy.
    """
    arr = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    return array.array("d", arr.tobytes())


def float64_field(data: Any) -> NDArray[np.float64]:
    """A ``float64[]`` field as a 1-D float64 array without a Python list.

    rclpy's ``array.array('d')`` is viewed in place (``np.frombuffer``, no copy); a rosbags
    ndarray (possibly of another byte order) or a sequence is converted by ``np.asarray``.
    """
    if isinstance(data, array.array) and data.typecode == "d":
        return np.frombuffer(data, dtype=np.float64)
    return np.asarray(data, dtype=np.float64).reshape(-1)


def matrix_to_msg(a: ArrayLike | None) -> Matrix:
    """Row-major ``mpc_privacy_msgs/Matrix`` of a 2-D array (``None`` → the empty "not sent" matrix).

    Raises
    ------
    MessageError
        ``a`` is not 2-D.
    """
    if a is None:
        return Matrix(rows=0, cols=0)
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2:
        raise MessageError(f"a Matrix message needs a 2-D array, got shape {arr.shape}")
    return Matrix(rows=int(arr.shape[0]), cols=int(arr.shape[1]), data=wire_array(arr))


def matrix_from_msg(
    msg: Any,
    field: str,
    *,
    shape: tuple[int | None, int | None] | None = None,
    allow_empty: bool = False,
    finite: bool = True,
) -> Array:
    """The 2-D array of a ``Matrix`` message (rclpy or rosbags), validated.

    ``shape`` entries that are not ``None`` must match; ``allow_empty`` accepts a matrix without
    entries (0 × 0 "not sent", or a (q, 0) block, returned with its shape); ``finite`` rejects NaN
    and ±Inf.

    Raises
    ------
    MessageError
        Size cap exceeded, ``rows × cols`` disagreeing with the data, an unexpected shape, an
        empty matrix where one is needed, or non-finite entries.
    """
    rows, cols = int(msg.rows), int(msg.cols)
    if rows > MAX_DIMENSION or cols > MAX_DIMENSION or rows * cols > MAX_MATRIX_ENTRIES:
        raise MessageError(f"{field}: {rows} × {cols} exceeds the size cap ({MAX_MATRIX_ENTRIES} entries)")
    data = float64_field(msg.data)
    if data.size != rows * cols:
        raise MessageError(f"{field}: {rows} × {cols} needs {rows * cols} entries, got {data.size}")
    if rows * cols == 0:
        if not allow_empty:
            raise MessageError(f"{field}: empty matrix ({rows} × {cols})")
        return np.zeros((rows, cols))
    out = data.reshape(rows, cols)
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, out.shape)):
            if want is not None and want != got:
                raise MessageError(f"{field}: expected {'rows' if axis == 0 else 'cols'} = {want}, got {got}")
    if finite and not np.isfinite(out).all():
        raise MessageError(f"{field}: contains NaN or Inf")
    return out


def vector_from_msg(
    data: Any,
    field: str,
    *,
    size: int | None = None,
    finite: bool = True,
    allow_inf: bool = False,
) -> Array:
    """A ``float64[]`` field as an array (:func:`float64_field`), validated: size cap, length
    ``size`` when given, and with ``finite`` no NaN and no ±Inf unless ``allow_inf``.

    Raises
    ------
    MessageError
        The field breaks one of these rules.
    """
    arr = float64_field(data)
    if arr.size > MAX_VECTOR_ENTRIES:
        raise MessageError(f"{field}: {arr.size} entries exceed the size cap ({MAX_VECTOR_ENTRIES})")
    if size is not None and arr.size != size:
        raise MessageError(f"{field}: expected {size} entries, got {arr.size}")
    if finite and not np.isfinite(arr).all():  # one pass over the data; which kind only when it fails
        if np.isnan(arr).any():
            raise MessageError(f"{field}: contains NaN")
        if not allow_inf:
            raise MessageError(f"{field}: contains Inf")
    return arr


# -- separate form: the handshake -----------------------------------------------------------------

#: SeparateHandshake message field → protocol attribute (matrices; the vectors have the same names).
_HANDSHAKE_MATRICES = {"a": "A", "b": "B", "c": "C", "e_z": "E_z", "m": "M", "p": "P", "ex": "Ex", "eu": "Eu",
                       "ez": "EZ", "cy": "Cy"}
#: Bounds that may be ±Inf (a bound that is not there).
_HANDSHAKE_BOUNDS = frozenset({"lo", "hi", "y_lo", "y_hi"})


def handshake_to_msg(hs: SeparateHandshake) -> SeparateHandshakeMsg:
    """``SeparateHandshake`` message of the cloud-visible handshake ``hs`` (Section 3)."""
    msg = SeparateHandshakeMsg(key_epoch=hs.epoch, key_id=hs.key_id, mechanism=hs.mechanism, horizon=hs.horizon,
                               degree=hs.degree)
    for name, attr in _HANDSHAKE_MATRICES.items():
        setattr(msg, name, matrix_to_msg(getattr(hs, attr)))  # (q, 0) blocks keep their row count
    for name in SeparateHandshake.VECTORS:
        setattr(msg, name, wire_array(getattr(hs, name)))
    return msg


def handshake_from_msg(msg: Any) -> SeparateHandshake:
    """The :class:`~mpc_privacy_cloud.protocol.SeparateHandshake` of a message, validated.

    Checks that the blocks fit together (``Ã`` square and non-empty, ``B̃`` with ``ñ`` rows, the
    cost matrices of the feature dimension, the bound maps of the bound rows, ``E_z`` of the
    monomial count that ``degree`` gives) and that the data are finite (bounds may be ±Inf).
    Missing bound blocks (0 × 0) are read as blocks without entries of the right shape.

    Raises
    ------
    MessageError
        A field is malformed or the blocks do not fit together.
    """
    mats = {attr: matrix_from_msg(getattr(msg, name), name, allow_empty=True)
            for name, attr in _HANDSHAKE_MATRICES.items()}
    vecs = {name: vector_from_msg(getattr(msg, name), name, allow_inf=name in _HANDSHAKE_BOUNDS)
            for name in SeparateHandshake.VECTORS}
    n = mats["A"].shape[0]
    if mats["A"].shape != (n, n) or n == 0:
        raise MessageError(f"a: Ã must be square and non-empty, got {mats['A'].shape}")
    m = mats["B"].shape[1] if mats["B"].size else 0
    if mats["B"].shape != (n, m) or m == 0:
        raise MessageError(f"b: B̃ must be {n} × m̃, got {mats['B'].shape}")
    z = mats["E_z"].shape[1] if mats["E_z"].size else 0
    if not mats["E_z"].size:
        mats["E_z"] = np.zeros((n, 0))
    q = vecs["lo"].size
    for name, shape in (("M", (n + m + z + 1,) * 2), ("P", (n + 1, n + 1))):
        if mats[name].shape != shape:
            raise MessageError(f"{name.lower()}: expected shape {shape}, got {mats[name].shape}")
    for name, cols in (("Ex", n), ("Eu", m), ("EZ", z)):
        if not mats[name].size:
            mats[name] = np.zeros((q, cols))
        if mats[name].shape != (q, cols):
            raise MessageError(f"{name.lower()}: expected shape {(q, cols)}, got {mats[name].shape}")
    for name in ("e0", "hi"):
        if vecs[name].size != q:
            raise MessageError(f"{name}: expected {q} entries, got {vecs[name].size}")
    r = vecs["y_lo"].size
    if not mats["Cy"].size:
        mats["Cy"] = np.zeros((r, n))
    if mats["Cy"].shape != (r, n) or vecs["cy0"].size != r or vecs["y_hi"].size != r:
        raise MessageError(f"cy: output bounds need Cy ({r} × {n}), cy0 and y_hi of {r} entries")
    p = mats["C"].shape[0]
    if mats["C"].shape != (p, n) or vecs["c_x"].size != n or vecs["c_y"].size != p:
        raise MessageError("c, c_x, c_y: inconsistent with Ã")
    degree, horizon = int(msg.degree), int(msg.horizon)
    expected_z = math.comb(n + degree, degree) - 1 - n if degree >= 2 else 0
    if degree < 1 or degree > MAX_DEGREE or z != expected_z:
        raise MessageError(f"degree: {degree} needs {expected_z} monomials of the {n} states, E_z has {z} "
                           f"(degrees 1 … {MAX_DEGREE} are accepted)")
    if not 1 <= horizon or horizon * (n + 1 + m) > MAX_DIMENSION:
        raise MessageError(f"horizon: {horizon} must be >= 1 and keep the condensed QP within the size cap")
    return SeparateHandshake(mechanism=str(msg.mechanism), epoch=int(msg.key_epoch), degree=degree, horizon=horizon,
                             key_id=int(msg.key_id), **mats, **vecs)


# -- dense form: structure and instance ---------------------------------------------------------


def structure_to_msg(structure: QPStructure) -> QPStructureMsg:
    """``QPStructure`` message of what the cloud may see (no key material exists in it); the
    fields not sent (``F``, ``W``, ``O`` = ``None``) stay empty."""
    return QPStructureMsg(key_epoch=structure.epoch, key_id=structure.key_id, mechanism=structure.mechanism,
                          horizon=structure.horizon, n_vars=structure.n_variables,
                          n_constraints=structure.n_constraints,
                          h=matrix_to_msg(structure.H), g=matrix_to_msg(structure.G),
                          f=matrix_to_msg(structure.F), o=matrix_to_msg(structure.O),
                          w=wire_array(np.zeros(0) if structure.W is None else structure.W))


def structure_from_msg(msg: Any) -> QPStructure:
    """The :class:`~mpc_privacy_cloud.protocol.QPStructure` of a message, validated.

    ``H̃`` square of ``n_vars`` rows, non-empty, with the horizon ``N ≥ 1`` dividing its rows
    (``n_vars = N·m``); ``G̃`` of ``n_constraints`` rows and ``n_vars`` columns (or none);
    ``F`` with ``n_vars`` columns; ``W`` and ``O`` together, with ``G̃``'s rows, and ``O`` with
    ``F``'s rows as columns (eq:LQ_merged); every entry finite.

    Raises
    ------
    MessageError
        A field is malformed or the blocks do not fit together.
    """
    n, c, N = int(msg.n_vars), int(msg.n_constraints), int(msg.horizon)
    if n > MAX_DIMENSION or c > MAX_DIMENSION:
        raise MessageError(f"n_vars, n_constraints: {n}, {c} exceed {MAX_DIMENSION}")
    if n == 0:
        raise MessageError("n_vars: a structure without variables")
    H = matrix_from_msg(msg.h, "h", shape=(n, n))
    if N < 1 or n % N:
        raise MessageError(f"horizon: N = {N} does not divide the {n} variables")
    G = matrix_from_msg(msg.g, "g", shape=(c, n), allow_empty=True)
    if G.shape[0] != c:  # an empty g of an unconstrained structure
        raise MessageError(f"g: expected {c} rows, got {G.shape[0]}")
    F = matrix_from_msg(msg.f, "f", allow_empty=True)
    W = vector_from_msg(msg.w, "w")
    O = matrix_from_msg(msg.o, "o", allow_empty=True)
    if F.size and F.shape[1] != n:
        raise MessageError(f"f: F has {F.shape[1]} columns, H̃ has {n}")
    if bool(W.size) != bool(O.size):
        raise MessageError(f"w, o: W ({W.size} entries) and O {O.shape} are sent together")
    if (W.size and W.size != c) or (O.size and O.shape[0] != c) or (F.size and O.size and F.shape[0] != O.shape[1]):
        raise MessageError(f"f, o, w: F {F.shape}, O {O.shape}, W ({W.size}) do not fit G̃ {G.shape}")
    return QPStructure(mechanism=str(msg.mechanism), epoch=int(msg.key_epoch), horizon=N, H=H,
                       G=G if c else np.zeros((0, n)), F=F, W=W, O=O, key_id=int(msg.key_id))


def instance_to_msg(instance: QPInstance | SeparateInstance) -> QPInstanceMsg:
    """``QPInstance`` message of one cloud-visible instance: a dense :class:`QPInstance` (``f``, ``e``,
    ``x0``; those not sent stay empty) or a :class:`SeparateInstance`, whose transformed state
    ``x̃_k`` travels in ``x0``; both labelled with ``key_epoch`` and ``key_id``."""
    msg = QPInstanceMsg(instance=instance.index, key_epoch=instance.epoch, key_id=instance.key_id)
    if isinstance(instance, SeparateInstance):
        msg.x0 = wire_array(instance.x_tilde)
        return msg
    for name in ("f", "e", "x0"):
        value = getattr(instance, name)
        if value is not None:
            setattr(msg, name, wire_array(value))
    return msg


def instance_from_msg(msg: Any) -> QPInstance:
    """The :class:`~mpc_privacy_cloud.protocol.QPInstance` of a message, validated: no NaN anywhere,
    ±Inf only in ``e`` (a bound that is not there; the cloud itself refuses −Inf, an empty feasible
    set). A separate-form instance is a ``QPInstance`` with ``x̃_k`` in ``x0`` (:func:`separate_instance`).

    Raises
    ------
    MessageError
        A vector is too long or holds NaN (or Inf outside ``e``).
    """
    return QPInstance(index=int(msg.instance), epoch=int(msg.key_epoch), key_id=int(msg.key_id),
                      f=vector_from_msg(msg.f, "f"), e=vector_from_msg(msg.e, "e", allow_inf=True),
                      x0=vector_from_msg(msg.x0, "x0"))


def separate_instance(instance: QPInstance) -> SeparateInstance:
    """The separate-form reading of a received instance: ``x̃_k`` is its ``x0`` (empty when not sent)."""
    return SeparateInstance(index=instance.index, epoch=instance.epoch, key_id=instance.key_id,
                            x_tilde=np.zeros(0) if instance.x0 is None else instance.x0)


# -- the cloud's answer ---------------------------------------------------------------------------

#: AnswerStatus → the ``QPSolution.STATUS_*`` constant of the same name (and back).
_STATUS_CODES: dict[AnswerStatus, int] = {s: int(getattr(QPSolutionMsg, f"STATUS_{s.name}")) for s in AnswerStatus}
_CODE_STATUS: dict[int, AnswerStatus] = {code: s for s, code in _STATUS_CODES.items()}


def status_code(status: AnswerStatus) -> int:
    """The ``QPSolution.STATUS_*`` code of an answer status."""
    return _STATUS_CODES[AnswerStatus.of(status)]


def status_from_code(code: int) -> AnswerStatus:
    """The answer status of a ``QPSolution.status`` code.

    Raises
    ------
    MessageError
        ``code`` is not one of the ``STATUS_*`` constants.
    """
    try:
        return _CODE_STATUS[int(code)]
    except KeyError:
        raise MessageError(f"status: unknown code {int(code)}") from None


def answer_to_msg(answer: CloudAnswer) -> QPSolutionMsg:
    """``QPSolution`` message of a :class:`~mpc_privacy_cloud.protocol.CloudAnswer` (its ``key_id`` echoed;
    ``certified`` and ``refine_time`` are the cloud's own and do not travel)."""
    return QPSolutionMsg(instance=answer.instance, key_epoch=answer.key_epoch, key_id=answer.key_id,
                         status=_STATUS_CODES[answer.status], message=answer.message,
                         objective=float(answer.objective), iterations=int(answer.iterations),
                         solve_time=float(answer.solve_time), primal_residual=float(answer.primal_residual),
                         dual_residual=float(answer.dual_residual), solver=answer.solver,
                         zeta=wire_array(answer.zeta), states=wire_array(answer.states),
                         duals=wire_array(answer.duals))


def answer_from_msg(msg: Any) -> CloudAnswer:
    """The :class:`~mpc_privacy_cloud.protocol.CloudAnswer` of a ``QPSolution`` message, validated:
    a known status code and finite ``zeta``, ``states`` and ``duals``.

    Raises
    ------
    MessageError
        An unknown status code, a vector too long or not finite.
    """
    return CloudAnswer(instance=int(msg.instance), key_epoch=int(msg.key_epoch), key_id=int(msg.key_id),
                       status=status_from_code(msg.status), message=str(msg.message),
                       objective=float(msg.objective), iterations=int(msg.iterations),
                       solve_time=float(msg.solve_time), primal_residual=float(msg.primal_residual),
                       dual_residual=float(msg.dual_residual), solver=str(msg.solver),
                       zeta=vector_from_msg(msg.zeta, "zeta"), states=vector_from_msg(msg.states, "states"),
                       duals=vector_from_msg(msg.duals, "duals"))
