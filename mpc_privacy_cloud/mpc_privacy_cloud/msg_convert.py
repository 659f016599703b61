"""Conversion between numpy arrays and the ``mpc_privacy_msgs`` interfaces, with validation.

Every subscriber of the workspace turns message fields into arrays through these functions, so
a malformed message (wrong or inconsistent dimensions, NaN/Inf where they are not allowed, absurd
sizes) is rejected in one place with a :class:`MessageError` that names the field and the problem.

Size cap: a matrix may hold at most :data:`MAX_MATRIX_ENTRIES` entries (16 million doubles,
128 MB) and a vector at most :data:`MAX_VECTOR_ENTRIES`; larger messages are refused before any
allocation. No rclpy import (the message classes are plain Python).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

MAX_MATRIX_ENTRIES = 16_000_000
MAX_VECTOR_ENTRIES = 4_000_000
MAX_DIMENSION = 100_000

__all__ = [
    "MAX_DIMENSION",
    "MAX_MATRIX_ENTRIES",
    "MAX_VECTOR_ENTRIES",
    "MessageError",
    "matrix_from_msg",
    "matrix_to_msg",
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
