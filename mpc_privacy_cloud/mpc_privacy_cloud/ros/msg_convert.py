"""Conversion between numpy arrays and the ``mpc_privacy_msgs`` interfaces, with validation.

Every subscriber of the workspace turns message fields into arrays through these functions, so
a malformed message (wrong or inconsistent dimensions, NaN/Inf where they are not allowed, absurd
sizes) is rejected in one place with a :class:`MessageError` that names the field and the problem.
Every publisher builds its messages here too: the QP structure, instance, solution and the
separate-form handshake, each with the public key identifier ``key_id`` of the key it belongs to.

Size cap: a matrix may hold at most :data:`MAX_MATRIX_ENTRIES` entries (16 million doubles,
128 MB) and a vector at most :data:`MAX_VECTOR_ENTRIES`; larger messages are refused before any
allocation. No rclpy import (the message classes are plain Python).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

MAX_MATRIX_ENTRIES = 16_000_000
MAX_VECTOR_ENTRIES = 4_000_000
MAX_DIMENSION = 100_000
MAX_DEGREE = 4  # polynomial input maps (eq:nonlinear_input) up to this degree

__all__ = [
    "MAX_DIMENSION",
    "MAX_MATRIX_ENTRIES",
    "MAX_VECTOR_ENTRIES",
    "InstanceData",
    "MessageError",
    "StructureData",
    "answer_to_msg",
    "handshake_from_msg",
    "handshake_to_msg",
    "instance_from_msg",
    "instance_to_msg",
    "matrix_from_msg",
    "matrix_to_msg",
    "structure_from_msg",
    "structure_to_msg",
    "vector_from_msg",
]


class MessageError(ValueError):
    """A message field is malformed; the text names the field and the problem."""


def matrix_to_msg(a: ArrayLike | None):
    """Row-major ``mpc_privacy_msgs/Matrix`` of a 2-D array (``None`` → the empty "not sent" matrix)."""
    from mpc_privacy_msgs.msg import Matrix

    if a is None:
        return Matrix(rows=0, cols=0, data=[])
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2:
        raise MessageError(f"a Matrix message needs a 2-D array, got shape {arr.shape}")
    msg = Matrix(rows=int(arr.shape[0]), cols=int(arr.shape[1]))
    msg.data = np.ascontiguousarray(arr).ravel()  # rosidl accepts numpy arrays for float64[]
    return msg


def matrix_from_msg(
    msg,
    field: str,
    *,
    shape: tuple[int | None, int | None] | None = None,
    allow_empty: bool = False,
    finite: bool = True,
) -> Array:
    """The 2-D array of a ``Matrix`` message, validated.

    ``shape`` entries that are not ``None`` must match; ``allow_empty`` accepts the 0 × 0 "not
    sent" matrix; ``finite`` rejects NaN and ±Inf.
    """
    rows, cols = int(msg.rows), int(msg.cols)
    if rows > MAX_DIMENSION or cols > MAX_DIMENSION or rows * cols > MAX_MATRIX_ENTRIES:
        raise MessageError(f"{field}: {rows} × {cols} exceeds the size cap ({MAX_MATRIX_ENTRIES} entries)")
    data = np.asarray(msg.data, dtype=np.float64)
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
    data: Sequence[float] | ArrayLike,
    field: str,
    *,
    size: int | None = None,
    finite: bool = True,
    allow_inf: bool = False,
) -> Array:
    """A float64 vector field as an array, validated (length, NaN, and ±Inf unless ``allow_inf``)."""
    arr = np.asarray(data, dtype=np.float64).reshape(-1)
    if arr.size > MAX_VECTOR_ENTRIES:
        raise MessageError(f"{field}: {arr.size} entries exceed the size cap ({MAX_VECTOR_ENTRIES})")
    if size is not None and arr.size != size:
        raise MessageError(f"{field}: expected {size} entries, got {arr.size}")
    if finite:
        if np.isnan(arr).any():
            raise MessageError(f"{field}: contains NaN")
        if not allow_inf and np.isinf(arr).any():
            raise MessageError(f"{field}: contains Inf")
    return arr


#: SeparateHandshake message field → SeparateHandshake attribute (matrices, then vectors).
_HANDSHAKE_MATRICES = {"a": "A", "b": "B", "c": "C", "e_z": "E_z", "m": "M", "p": "P", "ex": "Ex", "eu": "Eu",
                       "ez": "EZ", "cy": "Cy"}
_HANDSHAKE_VECTORS = ("c_x", "c_y", "e0", "lo", "hi", "cy0", "y_lo", "y_hi")


def handshake_to_msg(hs, horizon: int):
    """``SeparateHandshake`` message of the cloud-visible handshake ``hs`` (separate_mpc.SeparateHandshake)."""
    from mpc_privacy_msgs.msg import SeparateHandshake

    msg = SeparateHandshake(key_epoch=int(hs.epoch), key_id=int(getattr(hs, "key_id", 0)), mechanism=hs.mechanism,
                            horizon=int(horizon), degree=int(hs.degree))
    for field, attr in _HANDSHAKE_MATRICES.items():
        setattr(msg, field, matrix_to_msg(getattr(hs, attr)))  # (q, 0) blocks keep their row count
    for field in _HANDSHAKE_VECTORS:
        setattr(msg, field, np.asarray(getattr(hs, field), dtype=np.float64))
    return msg


def handshake_from_msg(msg):
    """``(SeparateHandshake, horizon)`` from a message, validated (shapes consistent, finite data)."""
    from mpc_privacy_cloud.mpc.separate import SeparateHandshake

    mats = {attr: matrix_from_msg(getattr(msg, field), field, allow_empty=True)
            for field, attr in _HANDSHAKE_MATRICES.items()}
    vecs = {field: vector_from_msg(getattr(msg, field), field, allow_inf=field in ("lo", "hi", "y_lo", "y_hi"))
            for field in _HANDSHAKE_VECTORS}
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
    hs = SeparateHandshake(mechanism=str(msg.mechanism), epoch=int(msg.key_epoch), degree=degree,
                           key_id=int(msg.key_id), **mats, **vecs)
    return hs, horizon


# -- dense form: structure and instance ---------------------------------------------------------


def structure_to_msg(structure: Any, horizon: int):
    """``QPStructure`` message of what the cloud may see (no key material exists in it).

    ``structure``: a ``mpc_privacy_plant.mechanisms.dense.QPStructure`` (``mechanism``, ``epoch``,
    ``key_id``, ``H``, ``G`` and the optional ``F``, ``W``, ``O``).
    """
    from mpc_privacy_msgs.msg import QPStructure

    return QPStructure(key_epoch=int(structure.epoch), key_id=int(getattr(structure, "key_id", 0)),
                       mechanism=structure.mechanism, horizon=int(horizon),
                       n_vars=int(structure.H.shape[0]), n_constraints=int(structure.G.shape[0]),
                       h=matrix_to_msg(structure.H), g=matrix_to_msg(structure.G),
                       f=matrix_to_msg(structure.F), o=matrix_to_msg(structure.O),
                       w=[] if structure.W is None else np.asarray(structure.W, dtype=np.float64))


@dataclass(frozen=True)
class StructureData:
    """A validated ``QPStructure`` message: what :meth:`CloudService.set_structure` takes.

    ``H`` ``(n_vars, n_vars)``, ``G`` ``(n_constraints, n_vars)``; ``F``, ``O`` may be 0 × 0 and ``W``
    empty ("not sent").
    """

    key_epoch: int
    key_id: int
    mechanism: str
    horizon: int
    H: Array
    G: Array
    F: Array
    W: Array
    O: Array


def structure_from_msg(msg) -> StructureData:
    """The arrays of a ``QPStructure`` message, validated (shapes against ``n_vars``/``n_constraints``, finite)."""
    n = int(msg.n_vars)
    if n > MAX_DIMENSION or int(msg.n_constraints) > MAX_DIMENSION:
        raise MessageError(f"n_vars, n_constraints: {n}, {msg.n_constraints} exceed {MAX_DIMENSION}")
    return StructureData(
        key_epoch=int(msg.key_epoch), key_id=int(msg.key_id), mechanism=str(msg.mechanism), horizon=int(msg.horizon),
        H=matrix_from_msg(msg.h, "h", shape=(n, n)),
        G=matrix_from_msg(msg.g, "g", shape=(int(msg.n_constraints), n), allow_empty=True),
        F=matrix_from_msg(msg.f, "f", allow_empty=True),
        W=vector_from_msg(msg.w, "w"),
        O=matrix_from_msg(msg.o, "o", allow_empty=True),
    )


def instance_to_msg(instance: Any):
    """``QPInstance`` message of one cloud-visible instance: a dense ``QPInstance`` (``f``, ``e``,
    ``x0``, each possibly ``None``) or a separate-form ``SeparateInstance`` whose transformed state
    ``x̃_k`` travels in ``x0``; both labelled with ``key_epoch`` and ``key_id``."""
    from mpc_privacy_msgs.msg import QPInstance

    msg = QPInstance(instance=int(instance.index), key_epoch=int(instance.epoch),
                     key_id=int(getattr(instance, "key_id", 0)))
    if hasattr(instance, "x_tilde"):
        msg.x0 = np.asarray(instance.x_tilde, dtype=np.float64)
        return msg
    for name in ("f", "e", "x0"):
        value = getattr(instance, name)
        if value is not None:
            setattr(msg, name, np.asarray(value, dtype=np.float64))
    return msg


@dataclass(frozen=True)
class InstanceData:
    """A validated ``QPInstance`` message (``e`` may hold +Inf: a bound that is not there)."""

    instance: int
    key_epoch: int
    key_id: int
    f: Array
    e: Array
    x0: Array


def instance_from_msg(msg) -> InstanceData:
    """The vectors of a ``QPInstance`` message, validated: no NaN anywhere, ±Inf only in ``e`` (the cloud
    itself refuses −Inf there, an empty feasible set)."""
    return InstanceData(instance=int(msg.instance), key_epoch=int(msg.key_epoch), key_id=int(msg.key_id),
                        f=vector_from_msg(msg.f, "f"), e=vector_from_msg(msg.e, "e", allow_inf=True),
                        x0=vector_from_msg(msg.x0, "x0"))


# -- the cloud's answer ---------------------------------------------------------------------------


@cache
def _status_codes() -> dict[object, int]:
    """QPStatus (and the service's "no structure") → the ``QPSolution.STATUS_*`` constant."""
    from mpc_privacy_cloud.qp import QPStatus
    from mpc_privacy_cloud.service import NO_STRUCTURE
    from mpc_privacy_msgs.msg import QPSolution as S

    return {
        QPStatus.SOLVED: S.STATUS_SOLVED, QPStatus.ALMOST_SOLVED: S.STATUS_ALMOST_SOLVED,
        QPStatus.PRIMAL_INFEASIBLE: S.STATUS_PRIMAL_INFEASIBLE, QPStatus.DUAL_INFEASIBLE: S.STATUS_DUAL_INFEASIBLE,
        QPStatus.MAX_ITERATIONS: S.STATUS_MAX_ITERATIONS, QPStatus.MAX_TIME: S.STATUS_MAX_TIME,
        QPStatus.NUMERICAL_ERROR: S.STATUS_NUMERICAL_ERROR, QPStatus.INVALID_INPUT: S.STATUS_INVALID_INPUT,
        NO_STRUCTURE: S.STATUS_NO_STRUCTURE,
    }


def answer_to_msg(answer: Any):
    """``QPSolution`` message of a :class:`~mpc_privacy_cloud.service.CloudAnswer` (its ``key_id`` echoed)."""
    from mpc_privacy_msgs.msg import QPSolution

    msg = QPSolution(instance=int(answer.instance), key_epoch=int(answer.key_epoch),
                     key_id=int(getattr(answer, "key_id", 0)), status=_status_codes()[answer.status],
                     message=answer.message, objective=float(answer.objective), iterations=int(answer.iterations),
                     solve_time=float(answer.solve_time), primal_residual=float(answer.primal_residual),
                     dual_residual=float(answer.dual_residual), solver=answer.solver)
    msg.zeta = np.asarray(answer.zeta, dtype=np.float64)
    msg.states = np.asarray(answer.states, dtype=np.float64)
    # issue 15: the multipliers of the constraints the cloud solved (empty when it has none)
    msg.duals = np.asarray(getattr(answer, "duals", np.zeros(0)), dtype=np.float64)
    return msg
