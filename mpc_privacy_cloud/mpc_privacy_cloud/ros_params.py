"""Declared, described and validated ROS parameters (the ros2/demos pattern).

``ParameterSet`` declares every parameter with a default and a description, and registers one
on-set callback that runs each parameter's validator, so an invalid value is refused with a
reason (``SetParametersResult(successful=False)``) instead of being discovered later.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Validator = Callable[[Any], str | None]  # returns an error text, or None when valid

#: Marks a parameter that may be changed while the node runs (4th element of a spec entry).
DYNAMIC = object()


def positive(value: Any) -> str | None:
    """Validator: a number > 0."""
    return None if isinstance(value, int | float) and value > 0 else "must be > 0"


def non_negative(value: Any) -> str | None:
    """Validator: a number ≥ 0."""
    return None if isinstance(value, int | float) and value >= 0 else "must be >= 0"


def fraction(value: Any) -> str | None:
    """Validator: a number in [0, 1)."""
    return None if isinstance(value, int | float) and 0 <= value < 1 else "must be in [0, 1)"


def one_of(*choices: str) -> Validator:
    """Validator: one of the given strings."""
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(choices)}"
    return check


class ParameterSet:
    """Declare parameters on ``node`` and validate every later change.

    ``spec`` maps a name to ``(default, description, validator)`` or ``(default, description,
    validator, DYNAMIC)``. Parameters are read-only after start-up (a params file or overrides
    still set them) unless marked :data:`DYNAMIC`, because the node reads them once; a dynamic
    one is read at every use, so a change takes effect.
    """

    def __init__(self, node, spec: dict[str, tuple]) -> None:
        from rcl_interfaces.msg import ParameterDescriptor

        self._node = node
        self._validators = {name: entry[2] for name, entry in spec.items() if entry[2] is not None}
        for name, entry in spec.items():
            default, description = entry[0], entry[1]
            dynamic = len(entry) > 3 and entry[3] is DYNAMIC
            node.declare_parameter(name, default, ParameterDescriptor(description=description,
                                                                      read_only=not dynamic))
        for name, check in self._validators.items():
            error = check(node.get_parameter(name).value)
            if error:
                raise ValueError(f"parameter {name!r}: {error}")
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for p in params:
            check = self._validators.get(p.name)
            error = check(p.value) if check else None
            if error:
                return SetParametersResult(successful=False, reason=f"{p.name}: {error}")
        return SetParametersResult(successful=True)

    def __getitem__(self, name: str) -> Any:
        return self._node.get_parameter(name).value
