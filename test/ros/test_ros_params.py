"""Dataclass parameter sets declared on a real node (private rclpy context)."""

from __future__ import annotations

import dataclasses

import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import Parameter

from underground_ros.core.params import QuadrotorParams, TrackerParams
from underground_ros.ros.params import declare_dataclass, field_docstrings


@pytest.fixture
def context():
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


def make_node(context, overrides=()):
    return Node("params_test", context=context, parameter_overrides=list(overrides))


def test_docstrings_are_read_from_source():
    docs = field_docstrings(QuadrotorParams)
    assert docs["mass"] == "Vehicle mass m [kg]."
    assert set(docs) == {field.name for field in dataclasses.fields(QuadrotorParams)}


def test_every_field_declared_with_description(context):
    node = make_node(context)
    try:
        params = declare_dataclass(node, "quadrotor", QuadrotorParams)
        assert params == QuadrotorParams()
        for field in dataclasses.fields(QuadrotorParams):
            name = f"quadrotor.{field.name}"
            assert node.has_parameter(name)
            descriptor = node.describe_parameter(name)
            assert descriptor.description.strip()
            assert descriptor.type == ParameterType.PARAMETER_DOUBLE
            assert descriptor.read_only
    finally:
        node.destroy_node()


def test_override_arrives_in_dataclass(context):
    overrides = [
        Parameter("quadrotor.mass", value=1.2),
        Parameter("quadrotor.radius", value=1),  # integer for a float field, as `radius: 1` in YAML
        Parameter("tracker.horizon_steps", value=25),
    ]
    node = make_node(context, overrides)
    try:
        params = declare_dataclass(node, "quadrotor", QuadrotorParams)
        assert params.mass == 1.2 and params.radius == 1.0 and isinstance(params.radius, float)
        tracker = declare_dataclass(node, "tracker", TrackerParams, TrackerParams(position_weight=7.0))
        assert tracker.horizon_steps == 25 and tracker.position_weight == 7.0
        assert node.describe_parameter("tracker.horizon_steps").type == ParameterType.PARAMETER_INTEGER
    finally:
        node.destroy_node()


@pytest.mark.parametrize("text", ["5", "true", "1e3", "[1, 2]", "it's", "block", "~/bags/2026"])
def test_a_launch_string_value_reaches_a_string_parameter_as_that_text(text):
    """bringup passes --task 5 and paths to nodes as ``-p name:=value``; rcl would read 5 as an int."""
    from underground_ros.ros.launch import string_value

    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "-p", f"task:={string_value(text)}"], context=context)
    try:
        node = Node("launch_value_test", context=context, use_global_arguments=True)
        try:
            assert node.declare_parameter("task", "").value == text
        finally:
            node.destroy_node()
    finally:
        context.try_shutdown()
