"""Frozen parameter dataclasses <-> ROS 2 parameters (every field declared, with a description).

A node calls :func:`declare_dataclass` once per parameter set in its ``__init__``::

    self.quadrotor = declare_dataclass(self, "quadrotor", QuadrotorParams)

which declares ``quadrotor.mass``, ``quadrotor.thrust_coefficient``, ... with the field's
attribute docstring as the description and the default's type as the parameter type, and
returns the values that arrived (``--params-file config/quadrotor.yaml``, ``-p``, or
``parameter_overrides``) as a validated frozen dataclass (via ``core.params.from_mapping``).
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
from collections.abc import Callable, Collection
from typing import Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node

from underground_ros.core.errors import InputError
from underground_ros.core.params import from_mapping

__all__ = ["field_docstrings", "parameter_type", "declare_dataclass", "watch_dataclass"]

T = TypeVar("T")

_SCALAR_TYPES = (
    (bool, ParameterType.PARAMETER_BOOL, ParameterType.PARAMETER_BOOL_ARRAY),
    (int, ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_INTEGER_ARRAY),
    (float, ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_DOUBLE_ARRAY),
    (str, ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_STRING_ARRAY),
)


@functools.cache
def field_docstrings(cls: type) -> dict[str, str]:
    """Attribute docstrings (the string literal right after ``name: type = default``) of a class.

    Python does not keep them at runtime, so they are read from the source with ``ast``; base
    classes are included (a subclass's docstring wins). Classes without source give ``{}``.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(source)
        node = next((item for item in tree.body if isinstance(item, ast.ClassDef)), None)
        if node is None:
            continue
        for statement, following in zip(node.body, node.body[1:], strict=False):
            if (
                isinstance(statement, ast.AnnAssign)
                and isinstance(statement.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[statement.target.id] = inspect.cleandoc(following.value.value)
    return docs


def parameter_type(value: Any) -> int:
    """The ``rcl_interfaces/ParameterType`` of a default value (scalars and homogeneous tuples).

    Raises:
        TypeError: the value has no ROS parameter type (None, dict, mixed or empty sequence).
    """
    if isinstance(value, (tuple, list)):
        for python_type, _, array_type in _SCALAR_TYPES:
            if value and all(type(item) is python_type for item in value):
                return array_type
        if value and all(isinstance(item, (int, float)) and not isinstance(item, bool) for item in value):
            return ParameterType.PARAMETER_DOUBLE_ARRAY
        raise TypeError(f"no ROS parameter type for sequence {value!r} (must be non-empty and homogeneous)")
    for python_type, scalar_type, _ in _SCALAR_TYPES:
        if type(value) is python_type:
            return scalar_type
    raise TypeError(f"no ROS parameter type for {type(value).__name__} value {value!r}")


def _default_value(field: dataclasses.Field, defaults_instance: Any) -> Any:
    if defaults_instance is not None:
        return getattr(defaults_instance, field.name)
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    raise TypeError(f"field {field.name} has no default; pass defaults_instance")


def _ros_value(value: Any, kind: int) -> Any:
    """A default in the form rclpy wants for ``kind`` (lists for arrays, floats for doubles)."""
    if kind == ParameterType.PARAMETER_DOUBLE_ARRAY:
        return [float(item) for item in value]
    if isinstance(value, tuple):
        return list(value)
    return value


def declare_dataclass(
    node: Node, prefix: str, cls: type[T], defaults_instance: T | None = None, *, read_only: bool = True,
    writable: Collection[str] = (),
) -> T:
    """Declare every field of dataclass ``cls`` as parameter ``prefix.field`` and read them back.

    Each parameter gets a ``ParameterDescriptor`` whose description is the field's attribute
    docstring and whose type is that of the default (from ``defaults_instance`` when given,
    else the dataclass defaults). An integer override of a float field (``mass: 1`` in YAML) is
    accepted as that float. ``read_only`` (default) marks the parameters as read at start-up
    only, which is what the returned frozen instance means. rclpy must already be initialised
    for ``node``; this function never calls ``rclpy.init``.

    Args:
        node: the node that owns the parameters.
        prefix: parameter namespace, e.g. ``"quadrotor"``; ``""`` declares bare field names.
        cls: a dataclass type whose fields all have defaults (or pass ``defaults_instance``).
        defaults_instance: default values; ``None`` uses the dataclass defaults.
        read_only: declare the parameters read-only.
        writable: fields declared writable all the same (see :func:`watch_dataclass`).

    Returns:
        A ``cls`` built with ``from_mapping`` from the declared values.

    Raises:
        TypeError: ``cls`` is not a dataclass or a default has no ROS parameter type.
        underground_ros.core.errors.InputError: an override has the wrong type, or the values fail
            the dataclass's validation (one line naming the parameter).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    docs = field_docstrings(cls)
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy keeps them privately
    values: dict[str, Any] = {}
    for field in dataclasses.fields(cls):
        if not field.init:
            continue
        name = f"{prefix}.{field.name}" if prefix else field.name
        default = _default_value(field, defaults_instance)
        kind = parameter_type(default)
        description = docs.get(field.name) or f"{cls.__name__}.{field.name} ({type(default).__name__})"
        descriptor = ParameterDescriptor(name=name, type=kind, description=description,
                                         read_only=read_only and field.name not in writable)
        value = _ros_value(default, kind)
        ignore_override = False
        override = overrides.get(name)
        if (
            override is not None
            and kind == ParameterType.PARAMETER_DOUBLE
            and override.type_ == override.Type.INTEGER
        ):
            value, ignore_override = float(override.value), True
        try:
            parameter = node.declare_parameter(name, value, descriptor, ignore_override=ignore_override)
        except InvalidParameterTypeException:  # a params file or -p gave another type: one line, exit 2
            given = overrides[name].value if name in overrides else None
            raise InputError(f"parameter {name} must be of the type of {default!r}, got {given!r}") from None
        values[field.name] = parameter.value
    return from_mapping(cls, values)


def watch_dataclass(node: Node, prefix: str, current: Callable[[], T], apply: Callable[[T], None]) -> None:
    """Take changes of the writable parameters ``prefix.*`` while the node runs (``ros2 param set``).

    A change is validated as a whole new ``T`` (``dataclasses.replace`` of ``current()`` through
    :func:`~underground_ros.core.params.from_mapping`, so the dataclass's own checks hold); a
    refused value leaves everything as it was and the setter gets the one-line reason. An
    accepted one is handed to ``apply``, which puts it into effect (from the next step on).
    Which fields are writable is :func:`declare_dataclass`'s ``writable``; rclpy refuses the rest.
    """

    def on_set(parameters) -> SetParametersResult:
        changes = {parameter.name[len(prefix) + 1:]: parameter.value for parameter in parameters
                   if parameter.name.startswith(prefix + ".")}
        if not changes:
            return SetParametersResult(successful=True)
        settings = current()
        values = {field.name: getattr(settings, field.name) for field in dataclasses.fields(settings)}
        try:
            updated = from_mapping(type(settings), {**values, **changes})
        except InputError as error:
            return SetParametersResult(successful=False, reason=str(error))
        apply(updated)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
