"""Parameters safe to change while flying take effect; the others, and bad values, are refused."""

from __future__ import annotations

import pytest
from graph_harness import box_field
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros


def _set(node, name: str, value):
    return node.set_parameters([Parameter(name, value=value)])[0]


def test_the_switching_rule_changes_while_the_supervisor_runs(graph):
    from underground_ros.ros.nodes.supervisor import SupervisorNode

    graph.publish_map(box_field())
    node = graph.add(SupervisorNode, policy="safety", score_all_modes=False)
    assert graph.spin_until(lambda: node.ready)
    result = _set(node, "supervisor.threshold", 4.5)
    assert result.successful
    assert node.params.threshold == 4.5 and node.supervisor.params.threshold == 4.5
    refused = _set(node, "supervisor.hysteresis", -1.0)  # the dataclass's own check
    assert not refused.successful and "hysteresis" in refused.reason
    assert node.supervisor.params.hysteresis == 0.5
    assert not _set(node, "supervisor.stale_after_s", 0.5).successful  # read-only: not safe mid-flight
    assert node.params.stale_after_s == 0.1


def test_cost_weights_change_in_the_running_mppi_controller(graph):
    from underground_ros.ros.nodes.mppi import MppiNode

    graph.publish_map(box_field())
    node = graph.add(MppiNode)
    assert graph.spin_until(lambda: node.ready)
    before = node.controller.rollout_cost._weights.copy()
    assert _set(node, "cost.goal_weight", 5.0).successful
    assert node.controller.rollout_cost.cost_params.goal_weight == 5.0
    assert (node.controller.rollout_cost._weights != before).any()
    refused = _set(node, "cost.barrier_margin", 0.0)
    assert not refused.successful and "barrier_margin" in refused.reason
    assert not _set(node, "cost.goal_term", "euclidean").successful  # shapes the detour fields: fixed
    assert node.controller.rollout_cost.cost_params.goal_term == "geodesic"

