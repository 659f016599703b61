"""Declared, described and validated ROS parameters (the ros2/demos pattern).

``ParameterSet`` declares every parameter with a default and a descriptor, and registers one
on-set callback that runs each parameter's rule, so an invalid value is refused with a reason
(``SetParametersResult(successful=False)``) instead of being discovered later.

A rule (:class:`Rule`, made by :func:`in_range`, :func:`one_of`, …) is structured: it holds the
check *and* what it allows, so the same object validates a value, words the error ("must be in
[0, 1)"), and fills the descriptor that ``ros2 param describe`` shows (``integer_range`` /
``floating_point_range``, ``additional_constraints``, the choices in the description). A value
refused at start-up raises :class:`ParameterError`, which names the parameter, the value and what is
allowed; :func:`mpc_privacy_cloud.ros.main.run_node` prints it as one ERROR line and exits non-zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

from mpc_privacy_cloud.errors import ParameterError  # defined with the project's other errors

#: A plain validator: returns an error text, or None when the value is valid.
Validator = Callable[[Any], str | None]

#: Marks a parameter that may be changed while the node runs (4th element of a spec entry).
DYNAMIC = object()
#: Marks a parameter of a lifecycle node that may be changed while the node is *unconfigured* and
#: is applied on the next configure (4th element of a spec entry; see ``ParameterSet(configurable=…)``).
CONFIGURABLE = object()

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and not math.isnan(value)


@dataclass(frozen=True)
class Rule:
    """A structured validator: the check, what it allows in words, and the descriptor it implies.

    Calling a rule with a value returns ``None`` (valid) or the error text ``"must be <allowed>"``,
    so a rule is also a :data:`Validator`. ``low``/``high`` (with ``low_open``/``high_open``) give
    the numeric interval; ``choices`` the allowed strings.
    """

    allowed: str
    check: Callable[[Any], bool]
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()

    def __call__(self, value: Any) -> str | None:
        """``None`` if ``value`` is allowed, else ``"must be <allowed>"``."""
        try:
            ok = bool(self.check(value))
        except (TypeError, ValueError):
            ok = False
        return None if ok else f"must be {self.allowed}"

    def describe(self, descriptor: Any, default: Any) -> None:
        """Fill ``descriptor`` (a ``ParameterDescriptor``) with this rule's range or choices.

        An integer parameter gets an ``IntegerRange`` (open ends moved to the next integer), a
        floating-point one a ``FloatingPointRange`` (rclpy's ranges are closed: an open end is
        kept in the range and refused by the rule, and ``additional_constraints`` says so).
        """
        descriptor.additional_constraints = f"must be {self.allowed}"
        if self.choices:
            descriptor.description += f" (one of: {', '.join(repr(c) for c in self.choices)})"
        if self.low is None and self.high is None:
            return
        lo = -math.inf if self.low is None else float(self.low)
        hi = math.inf if self.high is None else float(self.high)
        if isinstance(default, bool):
            return
        if isinstance(default, int):
            ilo = _INT64_MIN if math.isinf(lo) else math.ceil(lo) + int(self.low_open and lo == math.ceil(lo))
            ihi = _INT64_MAX if math.isinf(hi) else math.floor(hi) - int(self.high_open and hi == math.floor(hi))
            descriptor.integer_range = [IntegerRange(from_value=int(ilo), to_value=int(ihi), step=0)]
        elif isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


def _interval_text(lo: float, hi: float, low_open: bool, high_open: bool) -> str:
    if math.isinf(hi):
        return f"{'>' if low_open else '>='} {lo:g}"
    if math.isinf(lo):
        return f"{'<' if high_open else '<='} {hi:g}"
    return f"in {'(' if low_open else '['}{lo:g}, {hi:g}{')' if high_open else ']'}"


def in_range(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
             high_open: bool = False) -> Rule:
    """Rule: a number (not a bool, not NaN) in the interval from ``low`` to ``high``.

    The ends are included unless ``low_open`` / ``high_open``; an infinite end is no bound.
    """
    def check(value: Any) -> bool:
        if not _is_number(value):
            return False
        above = value > low if low_open else value >= low
        below = value < high if high_open else value <= high
        return above and below

    return Rule(allowed=_interval_text(low, high, low_open, high_open), check=check, low=low, high=high,
                low_open=low_open, high_open=high_open)


def one_of(*choices: str) -> Rule:
    """Rule: one of the given strings (listed in the descriptor's description)."""
    return Rule(allowed="one of " + ", ".join(repr(c) for c in choices), check=lambda v: v in choices,
                choices=tuple(choices))


def absent_path() -> Rule:
    """Rule: '' or a file-system path that does not exist yet (an output that must not overwrite)."""
    return Rule(allowed="'' or a path that does not exist yet (nothing is overwritten)",
                check=lambda v: isinstance(v, str) and (v == "" or not Path(v).exists()))


#: A number > 0.
positive = in_range(0, low_open=True)
#: A number ≥ 0.
non_negative = in_range(0)
#: A number in [0, 1).
fraction = in_range(0, 1, high_open=True)


class ParameterSet:
    """Declare parameters on ``node`` and validate every later change.

    ``spec`` maps a name to ``(default, description, rule)`` or ``(default, description, rule,
    DYNAMIC | CONFIGURABLE)``; ``rule`` is a :class:`Rule`, a plain :data:`Validator` or ``None``.
    Parameters are read-only after start-up (a params file or overrides still set them) unless
    marked :data:`DYNAMIC` (read at every use, so a change takes effect at once) or
    :data:`CONFIGURABLE` (writable while ``configurable()`` holds — a lifecycle node passes "I am
    unconfigured" — and applied by its next configure).

    Raises :class:`ParameterError` if a start-up value (default, params file, ``-p``) is refused by
    its rule or has the wrong type.
    """

    def __init__(self, node: Any, spec: dict[str, tuple], *,
                 configurable: Callable[[], bool] | None = None) -> None:
        self._node = node
        self._configurable = configurable
        self._rules: dict[str, Validator] = {name: entry[2] for name, entry in spec.items() if entry[2] is not None}
        self._configurable_names = {name for name, entry in spec.items()
                                    if len(entry) > 3 and entry[3] is CONFIGURABLE}
        for name, entry in spec.items():
            default, description, rule = entry[0], entry[1], entry[2]
            mode = entry[3] if len(entry) > 3 else None
            if mode is CONFIGURABLE:
                description += " [writable while unconfigured; applied on configure]"
            descriptor = ParameterDescriptor(description=description,
                                             read_only=mode is not DYNAMIC and mode is not CONFIGURABLE)
            if isinstance(rule, Rule):
                rule.describe(descriptor, default)
            try:
                node.declare_parameter(name, default, descriptor)
            except (InvalidParameterTypeException, InvalidParameterValueException):
                value = self._start_value(name, default)
                if not isinstance(rule, Rule):
                    allowed = _type_word(default)
                elif type(value) is type(default):  # rclpy's range check refused it
                    allowed = rule.allowed
                else:
                    allowed = f"{_type_word(default)} {rule.allowed}"
                raise ParameterError(name, value, allowed, node_name=node.get_name()) from None
        for name, check in self._rules.items():
            error = check(node.get_parameter(name).value)
            if error:
                allowed = check.allowed if isinstance(check, Rule) else error.removeprefix("must be ")
                raise ParameterError(name, node.get_parameter(name).value, allowed, node_name=node.get_name())
        node.add_on_set_parameters_callback(self._on_set)

    def _start_value(self, name: str, default: Any) -> Any:
        """The value given at start for ``name`` (override or params file), else its default."""
        # rclpy keeps the overrides (``-p``, ``--params-file``, ``parameter_overrides``) here;
        # there is no public accessor for a value that failed to declare.
        overrides = getattr(self._node, "_parameter_overrides", {}) or {}
        return overrides[name].value if name in overrides else default

    def _on_set(self, params: list) -> Any:
        for p in params:
            if p.name in self._configurable_names and self._configurable is not None and not self._configurable():
                return SetParametersResult(successful=False, reason=(
                    f"{p.name}: can be changed only while the node is unconfigured (cleanup first); "
                    "it is applied on configure"))
            check = self._rules.get(p.name)
            error = check(p.value) if check else None
            if error:
                return SetParametersResult(successful=False, reason=f"{p.name}: {error}")
        return SetParametersResult(successful=True)

    def __getitem__(self, name: str) -> Any:
        return self._node.get_parameter(name).value


def _type_word(default: Any) -> str:
    """'a boolean' / 'an integer' / 'a number' / 'a string' for the type of ``default``."""
    if isinstance(default, bool):
        return "a boolean"
    if isinstance(default, int):
        return "an integer"
    if isinstance(default, float):
        return "a floating-point number"
    if isinstance(default, str):
        return "a string"
    return f"of type {type(default).__name__}"
