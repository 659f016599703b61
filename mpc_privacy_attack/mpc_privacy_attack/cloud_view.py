"""What the cloud sees, as plain dicts of arrays, from either an rclpy message or a message
decoded by rosbags (both have the same field names). Used by the live eavesdropper and by the
offline analysis, so both feed :class:`~mpc_privacy_attack.eavesdropper_core.EavesdropperCore` identically.

Every view carries ``key_id``, the key's random identifier (0 when none: messages recorded before
the field existed decode without it).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _arr(values: Any) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def _key_id(msg: Any) -> int:
    """``msg.key_id`` (uint64), 0 when the message type has no such field (older bags)."""
    return int(getattr(msg, "key_id", 0) or 0)


def _mat(msg: Any, field: str) -> np.ndarray:
    from mpc_privacy_cloud.ros.msg_convert import matrix_from_msg

    return matrix_from_msg(msg, field, allow_empty=True)


def structure_view(msg: Any) -> dict[str, Any]:
    """``QPStructure`` → {epoch, key_id, mechanism, horizon, H, G, F, O, W}."""
    return {"epoch": int(msg.key_epoch), "key_id": _key_id(msg), "mechanism": str(msg.mechanism),
            "horizon": int(msg.horizon),
            "H": _mat(msg.h, "h"), "G": _mat(msg.g, "g"), "F": _mat(msg.f, "f"), "O": _mat(msg.o, "o"),
            "W": _arr(msg.w)}


def instance_view(msg: Any) -> dict[str, Any]:
    """``QPInstance`` → {instance, epoch, key_id, f, e, x0}."""
    return {"instance": int(msg.instance), "epoch": int(msg.key_epoch), "key_id": _key_id(msg),
            "f": _arr(msg.f), "e": _arr(msg.e), "x0": _arr(msg.x0)}


def solution_view(msg: Any) -> dict[str, Any]:
    """``QPSolution`` → {instance, epoch, key_id, zeta, status, solve_time}."""
    return {"instance": int(msg.instance), "epoch": int(msg.key_epoch), "key_id": _key_id(msg), "zeta": _arr(msg.zeta),
            "status": int(msg.status), "solve_time": float(msg.solve_time)}


def handshake_view(msg: Any) -> dict[str, Any]:
    """``SeparateHandshake`` → {epoch, key_id, mechanism, horizon, handshake (separate_mpc.SeparateHandshake)}."""
    from mpc_privacy_cloud.ros.msg_convert import handshake_from_msg

    hs, horizon = handshake_from_msg(msg)
    return {"epoch": hs.epoch, "key_id": _key_id(msg), "mechanism": hs.mechanism, "horizon": horizon,
            "handshake": hs}
