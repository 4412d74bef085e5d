"""A node started with a broken config file of its own exits 2 with one ``error:`` line.

bringup does not respawn a node that exits 2, so a typo in a params file ends the run with the
line that names it, not a loop of restarts or a traceback. (The files the scripts read:
test/unit/test_config_files.py.)
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import yaml

from underground_ros.core.paths import CONFIG_DIR

pytestmark = pytest.mark.ros

NODE_READERS = {
    "nodes.yaml": ("map_server", "diagnostics_period_s"),
    "map_server.yaml": ("map_server", "resolution"),
    "recorder.yaml": ("recorder", "split_mb"),
    "failsafe.yaml": ("simulator", "failsafe.position_weight"),
    "simulator.yaml": ("simulator", "resend_after_s"),
    "supervisor.yaml": ("supervisor", "answer_timeout_s"),
    "tracker.yaml": ("tracker", "replanning.replan_error_m"),
    "viewer.yaml": ("viewer", "discovery_period_s"),
}
"""File -> (a node that reads it, the parameter broken in the test)."""


@pytest.mark.parametrize("value", ["not a number", -1.0], ids=["wrong type", "impossible"])
@pytest.mark.parametrize("file", sorted(NODE_READERS))
def test_a_node_with_a_bad_params_file_exits_2_with_one_error_line(tmp_path, file, value):
    node, parameter = NODE_READERS[file]
    document = yaml.safe_load((CONFIG_DIR / file).read_text())
    values = document["/**"]["ros__parameters"]
    *section, key = parameter.split(".")
    (values[section[0]] if section else values)[key] = value
    bad = tmp_path / file
    bad.write_text(yaml.safe_dump(document))
    # As bringup passes them: nodes.yaml first (rcl keeps a parameter's first type across files).
    files = [CONFIG_DIR / "nodes.yaml", CONFIG_DIR / "quadrotor.yaml", bad] if file != "nodes.yaml" else [bad]
    command = [sys.executable, "-m", f"underground_ros.ros.nodes.{node}", "--ros-args"]
    for path in files:
        command += ["--params-file", str(path)]
    command += ["-p", f"path:={tmp_path / 'bag'}"] if node == "recorder" else []
    environment = {**os.environ, "ROS_DOMAIN_ID": "77"}
    finished = subprocess.run(command, capture_output=True, text=True, timeout=120, env=environment)
    assert finished.returncode == 2, finished.stderr[-2000:]
    errors = [line for line in finished.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and key in errors[0], finished.stderr[-2000:]
    assert "Traceback" not in finished.stderr
