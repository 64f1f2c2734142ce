"""Node parameters: declared with descriptors (type, range, choices, read-only), checked.

Parameters are read-only unless declared live (:class:`NodeParameters`): live ones change
at run time through ``set_parameters`` (``ros2 param set``), each request checked and a bad
value refused with the reason. An int is accepted for a float parameter.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from fmap_vpr.errors import StartupError

_TYPE_OF = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
            float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}
#: Array parameters (unset unless given): the element type of each.
_ARRAYS: dict[str, type] = {'int[]': int, 'float[]': float, 'str[]': str}


@dataclass(frozen=True)
class ParameterSpec:
    """A parameter: name, default, description and what it accepts.

    The type is the default's (or ``'int[]'``, ``'float[]'``, ``'str[]'``: an array,
    unset unless given, of one of the ``length`` sizes); ``choices``, ``minimum`` /
    ``maximum`` and ``positive`` (> 0) constrain it; ``live`` ones change at run time.
    The nodes' tables of them are in :mod:`fmap_vpr.ros.node_parameters`.
    """

    name: str
    default: Any
    description: str = ''
    choices: Sequence[str] | None = None
    minimum: float | None = None
    maximum: float | None = None
    live: bool = False
    positive: bool = False
    length: Sequence[int] | None = None

    def check(self, value: Any) -> tuple[Any, str | None]:
        """Return ``(value coerced to the parameter's type, None)`` or ``(value, reason)``.

        An int is accepted for a float parameter (``-p position_sigma:=30``).
        """
        kind = type(self.default)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return value, (f'parameter {self.name} must be a {kind.__name__}, got '
                           f'{value!r} ({type(value).__name__})')
        if self.choices and value not in self.choices:
            return value, (f'parameter {self.name} must be one of {", ".join(self.choices)}, '
                           f'got {value!r}')
        if kind in (int, float):
            if self.minimum is not None and value < self.minimum:
                return value, f'parameter {self.name} must be >= {self.minimum}, got {value}'
            if self.maximum is not None and value > self.maximum:
                return value, f'parameter {self.name} must be <= {self.maximum}, got {value}'
            if self.positive and not value > 0:
                return value, f'parameter {self.name} must be > 0, got {value}'
        return value, None


def check_array(name: str, kind: str, value: Any,
                length: Sequence[int] | None = None) -> list[Any] | None:
    """Return array parameter ``value`` as a list of ``kind`` (``'float[]'``...); None if unset.

    Integers are accepted for ``float[]`` (YAML ``[1, 2]``); raises StartupError with the
    reason otherwise, and when the list has none of the ``length`` sizes.
    """
    if value is None:
        return None
    element = _ARRAYS[kind]
    noun = {int: 'integers', float: 'numbers', str: 'strings'}[element]
    items = list(value) if isinstance(value, list | tuple) or hasattr(value, 'tolist') else None
    ok = items is not None and all(
        isinstance(v, element) and not isinstance(v, bool)
        or element is float and isinstance(v, int) and not isinstance(v, bool)
        for v in items)
    if not ok or items is None:
        raise StartupError(f'parameter {name} must be a list of {noun}, got {value!r}')
    if length and len(items) not in length:
        sizes = ' or '.join(str(n) for n in length)
        raise StartupError(f'parameter {name} must hold {sizes} values, got {len(items)}: '
                           f'{items}')
    return [element(v) for v in items]


class NodeParameters:
    """A node's parameters: declared with descriptors, checked, some changeable live.

    :meth:`declare` declares one (read-only unless ``live``) and returns its value;
    :meth:`on_change` registers what to do when live ones change: the callbacks check every
    requested value (type, range, choices; an int for a float is turned into a float) and
    refuse a bad one with the reason, and apply accepted ones. Read-only parameters are
    refused by rclpy ("Trying to set a read-only parameter").
    """

    def __init__(self, node: Node) -> None:
        """Serve ``node``."""
        self.node = node
        self.specs: dict[str, ParameterSpec] = {}
        self.values: dict[str, Any] = {}
        self._apply: Callable[[dict[str, Any]], None] | None = None

    def __getitem__(self, name: str) -> Any:
        """Return the current value of ``name``."""
        return self.values[name]

    def declare(self, name: str, default: bool | int | float | str, description: str, *,
                live: bool = False, choices: Sequence[str] | None = None,
                minimum: float | None = None, maximum: float | None = None,
                positive: bool = False, length: Sequence[int] | None = None) -> Any:
        """Declare a parameter with a descriptor and return its (checked) value.

        ``default`` is a bool/int/float/str, or one of ``'int[]'``, ``'float[]'``,
        ``'str[]'`` for an array parameter that is unset (None) unless given, with
        ``length`` its allowed sizes. ``positive``: the value must be > 0.
        """
        value = declare(self.node, name, default, description, read_only=not live,
                        choices=choices, minimum=minimum, maximum=maximum, positive=positive,
                        length=length)
        if not (isinstance(default, str) and default in _ARRAYS):
            self.specs[name] = ParameterSpec(name, default, description, choices, minimum,
                                             maximum, live, positive)
        self.values[name] = value
        return value

    def declare_all(self, specs: Sequence[ParameterSpec]) -> None:
        """Declare each of ``specs`` (a node's table) in order."""
        for s in specs:
            self.declare(s.name, s.default, s.description, live=s.live, choices=s.choices,
                         minimum=s.minimum, maximum=s.maximum, positive=s.positive,
                         length=s.length)

    def on_change(self, apply: Callable[[dict[str, Any]], None]) -> None:
        """Call ``apply({name: value})`` after live parameters were set (checked first)."""
        self._apply = apply
        self.node.add_pre_set_parameters_callback(self._coerce)
        self.node.add_on_set_parameters_callback(self._validate)
        self.node.add_post_set_parameters_callback(self._applied)

    def _coerce(self, parameters: list[Parameter]) -> list[Parameter]:
        out = []
        for p in parameters:
            spec = self.specs.get(p.name)
            if (spec is not None and type(spec.default) is float
                    and p.type_ == Parameter.Type.INTEGER):
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            out.append(p)
        return out

    def _validate(self, parameters: list[Parameter]) -> SetParametersResult:
        for p in parameters:
            spec = self.specs.get(p.name)
            if spec is None or not spec.live:
                continue  # read-only ones are refused by rclpy itself
            _, reason = spec.check(p.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _applied(self, parameters: list[Parameter]) -> None:
        changed = {}
        for p in parameters:
            spec = self.specs.get(p.name)
            if spec is not None and spec.live:
                changed[p.name] = spec.check(p.value)[0]
        if changed:
            self.values.update(changed)
            if self._apply is not None:
                self._apply(changed)


def declare(node: Node, name: str, default: bool | int | float | str, description: str, *,
            read_only: bool = True, choices: Sequence[str] | None = None,
            minimum: float | None = None, maximum: float | None = None,
            positive: bool = False, length: Sequence[int] | None = None) -> Any:
    """Declare a parameter with a descriptor and return its value.

    ``default`` is a bool/int/float/str, or one of ``'int[]'``, ``'float[]'``, ``'str[]'``
    for an array parameter that is unset (None) unless given (checked by
    :func:`check_array`, so YAML integers are accepted for ``float[]``). ``choices`` and
    ``minimum``/``maximum`` become the descriptor's constraints and are checked. A float
    parameter is declared with dynamic typing so that an int (``-p sigma:=30``) is
    accepted at start-up; it is checked here and returned as a float (and stored as one
    unless read-only).
    """
    desc = ParameterDescriptor(description=description, read_only=read_only)
    if isinstance(default, str) and default in _ARRAYS:
        # Dynamic typing: rclpy refuses an INTEGER_ARRAY for a DOUBLE_ARRAY parameter;
        # check_array takes it and says what is wrong in our words.
        desc.dynamic_typing = True
        desc.additional_constraints = f'{default}' + (
            f' of {" or ".join(str(n) for n in length)} values' if length else '')
        try:
            value = node.declare_parameter(name, None, desc).value
        except rclpy.exceptions.ParameterException as exc:
            raise StartupError(f'parameter {name}: {exc}') from None
        return check_array(name, default, value, length)
    desc.type = _TYPE_OF[type(default)]
    if choices:
        desc.additional_constraints = 'one of: ' + ', '.join(choices)
    if minimum is not None or maximum is not None:
        if isinstance(default, int) and not isinstance(default, bool):
            desc.integer_range = [IntegerRange(
                from_value=int(minimum if minimum is not None else -2 ** 63),
                to_value=int(maximum if maximum is not None else 2 ** 63 - 1), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(minimum if minimum is not None else -1e300),
                to_value=float(maximum if maximum is not None else 1e300), step=0.0)]
    if isinstance(default, float):
        # rclpy refuses an INTEGER for a DOUBLE parameter at declare time; dynamic typing
        # lets it in, and the value is checked and converted here instead.
        desc.dynamic_typing = True
        desc.type = ParameterType.PARAMETER_NOT_SET
    try:
        declared = node.declare_parameter(name, default, desc)
    except rclpy.exceptions.ParameterException as exc:
        # rclpy says 'out of range. Min: 1, Max: 9223372036854775807': say it as we do at
        # run time, from the value given (rclpy keeps the overrides in a private dict).
        override = getattr(node, '_parameter_overrides', {}).get(name)
        if override is not None and (minimum is not None or maximum is not None):
            _, reason = ParameterSpec(name, default, choices=choices, minimum=minimum,
                                      maximum=maximum, positive=positive).check(override.value)
            if reason:  # the range in our words, not the descriptor's
                raise StartupError(reason) from None
        raise StartupError(f'parameter {name}: {exc}') from None
    value, reason = ParameterSpec(name, default, choices=choices, minimum=minimum,
                                  maximum=maximum, positive=positive).check(declared.value)
    if reason:
        raise StartupError(reason)
    if isinstance(default, float) and declared.type_ != Parameter.Type.DOUBLE and not read_only:
        node.set_parameters([Parameter(name, Parameter.Type.DOUBLE, value)])
    return value
