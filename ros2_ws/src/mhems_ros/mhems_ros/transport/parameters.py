"""ROS parameter declarations and set-parameter results of the nodes."""

from __future__ import annotations

from typing import Iterable

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult,
)


def descriptor(description: str, kind: int, *, lo: float | None = None, hi: float | None = None,
               read_only: bool = False, choices: Iterable[str] | None = None) -> ParameterDescriptor:
    """A parameter descriptor with type, range (enforced by rclpy) and description."""
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if choices is not None:
        d.additional_constraints = "one of: " + ", ".join(choices)
    if lo is not None and hi is not None:
        if kind == ParameterType.PARAMETER_INTEGER:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


P_STR = ParameterType.PARAMETER_STRING
P_DOUBLE = ParameterType.PARAMETER_DOUBLE
P_INT = ParameterType.PARAMETER_INTEGER
P_BOOL = ParameterType.PARAMETER_BOOL


def reject(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def accept() -> SetParametersResult:
    return SetParametersResult(successful=True)


def check_choice(name: str, value: str, choices: Iterable[str]) -> str | None:
    """None if ``value`` is one of ``choices``, else the rejection reason."""
    choices = tuple(choices)
    if value not in choices:
        return f"{name}: unknown value {value!r}; expected one of {', '.join(choices)}"
    return None


