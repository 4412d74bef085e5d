"""The command-line contract: --help exits 0, bad input is one line and exit 2, --json is strict JSON."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from underground_ros.cli.common import emit

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = sorted(path.name for path in (REPO / "scripts").glob("*.py"))


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=REPO, timeout=120)


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_prints_its_help_and_exits_0(script):
    result = run(str(REPO / "scripts" / script), "--help")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "usage:" in result.stdout and "Traceback" not in result.stderr


@pytest.mark.parametrize("args, message", [
    (("1", "2"), "required"),
    (("nan", "2", "3", "--json"), "finite"),
    (("1", "inf", "3"), "finite"),
    (("1", "2", "3", "--timeout", "-1"), "--timeout"),
])
def test_send_goal_refuses_bad_goals_in_one_line(args, message):
    result = run(str(REPO / "scripts" / "send_goal.py"), *args)
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr
    assert result.stdout == ""


def test_bringup_names_an_unknown_world():
    result = run(str(REPO / "scripts" / "bringup.py"), "--world", "nosuch")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("error: unknown world 'nosuch'")


@pytest.mark.parametrize("value", ["-1", "nan"])
def test_bringup_refuses_a_bad_discovery_wait_before_starting_anything(value):
    result = run(str(REPO / "scripts" / "bringup.py"), "--world", "block", "--discovery-wait", value)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("error: --discovery-wait must be")
    assert "[launch] started" not in result.stderr


def test_json_output_has_no_nan_or_infinity(capsys):
    emit({"a": math.nan, "b": [1.0, math.inf, np.float32(-np.inf)], "c": {"d": np.array([np.nan, 2.0])}, "e": 3}, True)
    printed = capsys.readouterr().out
    assert json.loads(printed, parse_constant=lambda name: pytest.fail(f"{name} in JSON")) == {
        "a": None, "b": [1.0, None, None], "c": {"d": [None, 2.0]}, "e": 3}


@pytest.mark.parametrize("args, message", [
    (("--controller", "safety", "--samples", "64"), "--samples applies to"),
    (("--controller", "mppi", "--samples", "0"), "--samples must be at least 1"),
])
def test_fly_refuses_a_sample_count_it_cannot_use(args, message):
    result = run(str(REPO / "scripts" / "fly.py"), "--world", "block", "--task", "0", *args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("args, message", [
    (("--controller", "mppi", "--set", "warm_std=0.5"), "flowmppi only"),
    (("--controller", "mppi", "--together"), "flowmppi only"),
    (("--set", "samples=64"), "expected KEY=VALUE"),
    (("--hops", "0"), "at least 1"),
])
def test_fly_hops_refuses_bad_settings_in_one_line(args, message):
    result = run(str(REPO / "scripts" / "fly_hops.py"), "--world", "block", *args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("args, message", [
    (("--tasks", "999"), "has tasks 0-"),
    (("--tasks", "5", "--set", "warm_std=0.3"), "expected KEY=VALUE"),  # a FlowMPPI field, for MPPI
    (("--tasks", "5", "--set", "goal_term=euclidean"), "expected KEY=VALUE"),  # fixed once the cost is built
    (("--tasks", "5", "--model", "models/block"), "flowmppi only"),
    (("--tasks", "5", "--seconds", "0"), "--seconds"),
])
def test_hold_goal_refuses_bad_settings_in_one_line(args, message):
    result = run(str(REPO / "scripts" / "hold_goal.py"), "--world", "tunnels", *args)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


def test_hold_goal_holds_a_goal_near_rock_only_with_the_settling_rules():
    """Tunnels task 5's goal lies 2r from rock: MPPI holds it with the shipped settings, and not with
    the plain barrier and the paper's sigma = 1 up to the goal (the mutation check)."""
    shown = {}
    for name, settings in (("shipped", ()), ("old", ("--set", "settle_radius=0", "goal_relative_barrier=false"))):
        result = run(str(REPO / "scripts" / "hold_goal.py"), "--world", "tunnels", "--tasks", "5", "--seconds", "5",
                     "--json", *settings)
        assert result.returncode == 0, result.stderr[-2000:]
        shown[name] = json.loads(result.stdout)["tasks"][0]
    assert shown["shipped"]["held_3s"] and shown["shipped"]["mean_distance_m"] < 0.1 and not shown["shipped"]["collided"]
    assert not shown["old"]["held_3s"] and shown["old"]["mean_distance_m"] > 0.2


def test_set_overrides_take_the_fields_type_and_refuse_unknown_keys():
    from underground_ros.cli.common import field_overrides
    from underground_ros.core.control.flow_mppi import FlowMppiParams
    from underground_ros.core.errors import InputError
    from underground_ros.core.learning.training import TrainingConfig

    assert field_overrides(TrainingConfig, ["episodes=12", "target_std=0.3"]) == {"episodes": 12, "target_std": 0.3}
    assert type(field_overrides(TrainingConfig, ["episodes=12"])["episodes"]) is int
    assert field_overrides(FlowMppiParams, ["sampling_dtype=float32"]) == {"sampling_dtype": "float32"}
    from underground_ros.core.control.costs import CostParams

    assert field_overrides(CostParams, ["brake_lookahead=true", "tilt_weight=2"]) == {"brake_lookahead": True, "tilt_weight": 2.0}
    with pytest.raises(InputError, match="true or false"):
        field_overrides(CostParams, ["brake_lookahead=1"])
    for items, excluded in ((["nosuch=1"], ()), (["samples=64"], ("samples",)), (["episodes="], ()), (["episodes=x"], ())):
        with pytest.raises(InputError, match="--set"):
            field_overrides(FlowMppiParams if "samples" in items[0] else TrainingConfig, items, excluded)
