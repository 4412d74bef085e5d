"""Nodes that run no network do not import torch (each would otherwise carry its few hundred MB)."""

from __future__ import annotations

import subprocess
import sys

import pytest

LIGHT_NODES = ("simulator", "map_server", "recorder", "planner", "tracker", "supervisor")


@pytest.mark.parametrize("node", LIGHT_NODES)
def test_a_node_without_networks_does_not_import_torch(node: str) -> None:
    probe = f"import sys, underground_ros.ros.nodes.{node}; print(sorted({{'torch', 'rclpy'}} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "['rclpy']"  # rclpy is there, so the probe imported the node for real
