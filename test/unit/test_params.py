"""Parameter files load into typed dataclasses and refuse typos and impossible values."""

from __future__ import annotations

import pytest

from underground_ros.core.errors import InputError
from underground_ros.core.params import QuadrotorParams, ScpParams, TrackerParams, from_mapping, load_params


def test_defaults_match_the_config_files():
    assert load_params(QuadrotorParams, "quadrotor") == QuadrotorParams()
    assert QuadrotorParams().hover_command == pytest.approx(2.4525)


def test_unknown_key_and_bad_values_are_refused(tmp_path):
    with pytest.raises(InputError, match="unknown"):
        from_mapping(QuadrotorParams, {"mas": 1.0})
    with pytest.raises(InputError, match="positive"):
        from_mapping(QuadrotorParams, {"mass": -1.0})
    with pytest.raises(InputError, match="hover"):
        from_mapping(QuadrotorParams, {"mass": 10.0})  # hover would need u > 4
    bad = tmp_path / "bad.yaml"
    bad.write_text("quadrotor: [1, 2\n")
    with pytest.raises(InputError, match="YAML"):
        load_params(QuadrotorParams, "quadrotor", bad)
    with pytest.raises(InputError, match="not found"):
        load_params(QuadrotorParams, "quadrotor", tmp_path / "missing.yaml")


def test_table_two_defaults():
    scp = ScpParams()
    assert (scp.state_trust_radius, scp.state_trust_decay, scp.max_dynamics_slack_decay) == (1.0, 0.95, 0.5)
    assert (scp.weight_distance, scp.weight_control, scp.weight_navigation, scp.weight_dynamics) == (0.1, 0.1, 0.01, 100.0)
    tracker = TrackerParams()
    assert (tracker.position_weight, tracker.final_position_weight, tracker.control_weight) == (5.0, 100.0, 1.0)
