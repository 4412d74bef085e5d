"""Every config file against its dataclasses: no unknown key, no missing or unused field, one value.

Each ``config/*.yaml`` holds sections (``quadrotor: {...}``), each one a core dataclass, and
bare values, which are the node's own settings class (``underground_ros/ros/settings.py``). The
file's values are the settings every entry point flies; the dataclass defaults mirror them for
code that builds a dataclass directly, and this test holds the two equal. A field that no code
reads is a setting that does nothing, and fails here too. A bad value in any file is one line
naming the file, the section and the field.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.failsafe import FailsafeParams
from underground_ros.core.control.flow_mppi import FlowMppiParams
from underground_ros.core.control.learned import CombinedSettings
from underground_ros.core.control.mppi import MppiParams
from underground_ros.core.control.righting import RightingParams
from underground_ros.core.control.safety import SafetySettings
from underground_ros.core.control.supervisor import SupervisorParams
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import EpisodeRules
from underground_ros.core.params import (
    ROS_BUILT_IN_PARAMETERS,
    QuadrotorParams,
    ScpParams,
    TaskSetParams,
    TrackerParams,
    from_mapping,
    load_params,
)
from underground_ros.core.paths import CONFIG_DIR, REPO_ROOT
from underground_ros.core.worlds import _RECIPES
from underground_ros.ros.settings import (
    FlowMppiNodeSettings,
    MapServerSettings,
    NodeSettings,
    PlannerSettings,
    PluginControllerSettings,
    RecorderSettings,
    SamplingControllerSettings,
    SimulatorSettings,
    SupervisorNodeSettings,
    TrackerSettings,
    ViewerSettings,
)

SECTIONS: dict[str, dict[str, type]] = {
    "quadrotor.yaml": {"quadrotor": QuadrotorParams},
    "failsafe.yaml": {"failsafe": FailsafeParams},
    "nodes.yaml": {"": NodeSettings},
    "map_server.yaml": {"": MapServerSettings},
    "simulator.yaml": {"": SimulatorSettings, "rules": EpisodeRules},
    "planner.yaml": {"": PlannerSettings, "scp": ScpParams},
    "tracker.yaml": {"": TrackerSettings, "tracker": TrackerParams, "replanning": SafetySettings, "righting": RightingParams},
    "mppi.yaml": {"": SamplingControllerSettings, "mppi": MppiParams, "cost": CostParams},
    "flow_mppi.yaml": {"": FlowMppiNodeSettings, "flow_mppi": FlowMppiParams},
    "supervisor.yaml": {"": SupervisorNodeSettings, "supervisor": SupervisorParams, "combined": CombinedSettings},
    "recorder.yaml": {"": RecorderSettings},
    "plugin_controller.yaml": {"": PluginControllerSettings},
    "viewer.yaml": {"": ViewerSettings},
    "tasks.yaml": {"tasks": TaskSetParams},
}
"""File -> section ("" = the bare values) -> the dataclass it fills. worlds.yaml: WORLD_RECIPES."""

CASES = [(file, section, cls) for file, sections in SECTIONS.items() for section, cls in sections.items()]
PACKAGE_SOURCE = "\n".join(path.read_text() for path in sorted((REPO_ROOT / "underground_ros").rglob("*.py")))


def _parameters(file: str) -> dict:
    return yaml.safe_load((CONFIG_DIR / file).read_text())["/**"]["ros__parameters"]


def _read(cls: type, name: str) -> bool:
    """Whether the package reads field ``name`` of ``cls``: a static search for ``.name`` anywhere in
    the package, so it catches a setting no code touches, not one read only for another object."""
    return re.search(rf"\.{name}\b", PACKAGE_SOURCE) is not None


def test_every_config_file_is_mapped():
    files = {path.name for path in CONFIG_DIR.glob("*.yaml")}
    assert files == set(SECTIONS) | {"worlds.yaml"}
    for file, sections in SECTIONS.items():
        document = _parameters(file)
        named = {key for key, value in document.items() if isinstance(value, dict)}
        assert named == set(sections) - {""}, file
        bare = {key for key, value in document.items() if not isinstance(value, dict)} - set(ROS_BUILT_IN_PARAMETERS)
        assert bool(bare) == ("" in sections), file


@pytest.mark.parametrize(("file", "section", "cls"), CASES, ids=[f"{f}:{s or 'top'}" for f, s, _ in CASES])
def test_file_keys_are_the_dataclass_fields_and_its_values_the_defaults(file, section, cls):
    document = _parameters(file)
    values = ({key: value for key, value in document.items()
               if not isinstance(value, dict) and key not in ROS_BUILT_IN_PARAMETERS}
              if section == "" else document[section])
    fields = {field.name for field in dataclasses.fields(cls)}
    assert set(values) == fields, f"{file} [{section}]: unknown {set(values) - fields}, missing {fields - set(values)}"
    loaded, defaults = from_mapping(cls, values), cls()
    for name in sorted(fields):
        expected, got = getattr(defaults, name), getattr(loaded, name)
        same = got == expected or (isinstance(got, tuple) and len(got) == len(expected)
                                   and all(a == b or (a != a and b != b) for a, b in zip(got, expected, strict=True)))
        assert same, f"{file} [{section}] {name}: file {got!r}, dataclass default {expected!r}"
    unused = sorted(name for name in fields if not _read(cls, name))
    assert not unused, f"{cls.__name__} fields no code reads: {unused}"


@pytest.mark.parametrize("world", sorted(_RECIPES))
def test_world_recipes_match_their_dataclasses(world):
    recipe_class = _RECIPES[world]
    values = _parameters("worlds.yaml")["worlds"][world]
    fields = {field.name for field in dataclasses.fields(recipe_class)}
    assert set(values) <= fields, f"unknown keys {set(values) - fields}"
    assert from_mapping(recipe_class, values) is not None
    unused = sorted(name for name in fields if not _read(recipe_class, name))
    assert not unused, f"{recipe_class.__name__} fields no code reads: {unused}"


def _first_number(values: dict) -> str:
    return next(key for key, value in values.items() if isinstance(value, (int, float)) and not isinstance(value, bool))


@pytest.mark.parametrize(("file", "section", "cls"), CASES, ids=[f"{f}:{s or 'top'}" for f, s, _ in CASES])
def test_a_bad_value_is_one_line_naming_file_section_and_field(tmp_path, file, section, cls):
    document = yaml.safe_load((CONFIG_DIR / file).read_text())
    values = document["/**"]["ros__parameters"]
    target = values if section == "" else values[section]
    numeric = [key for key, value in target.items() if isinstance(value, (int, float)) and not isinstance(value, bool)]
    key = numeric[0] if numeric else next(iter(target))
    target[key] = "not a number" if numeric else 12.5
    bad = tmp_path / file
    bad.write_text(yaml.safe_dump(document))
    with pytest.raises(InputError) as raised:
        load_params(cls, section, bad)
    message = str(raised.value)
    assert "\n" not in message and file in message and key in message


def test_impossible_values_are_refused_in_every_section():
    """A negative or non-finite number: each component's own checks, not only the types."""
    for cls, field in ((MppiParams, "samples"), (FlowMppiParams, "temperature"), (CostParams, "goal_weight"),
                       (ScpParams, "max_iterations"), (TrackerParams, "horizon_steps"), (EpisodeRules, "time_limit_s"),
                       (SupervisorNodeSettings, "resend_after_s"), (RecorderSettings, "flush_period_s"),
                       (FailsafeParams, "control_weight"), (SafetySettings, "replan_error_m")):
        with pytest.raises(InputError, match=field):
            from_mapping(cls, {field: -1})
        with pytest.raises(InputError, match=field):
            from_mapping(cls, {field: float("nan")})


def test_a_node_executor_is_one_of_the_two_known():
    for kind in ("events", "single_threaded"):
        assert from_mapping(NodeSettings, {"executor": kind}).executor == kind
    with pytest.raises(InputError, match="executor"):
        from_mapping(NodeSettings, {"executor": "multi_threaded"})


SCRIPT_READERS = {
    "quadrotor.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "mppi"),
    "mppi.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "mppi"),
    "flow_mppi.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "flowmppi"),
    "simulator.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "mppi"),
    "supervisor.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "combined"),
    "tracker.yaml": ("fly.py", "--world", "block", "--task", "0", "--controller", "safety"),
    "planner.yaml": ("plan.py", "--world", "block", "--task", "0"),
    "worlds.yaml": ("world_info.py", "--world", "block", "--no-cache"),
    "tasks.yaml": ("make_tasks.py", "--world", "block", "--check"),
}
"""A script that reads each file the scripts read (the nodes' own files: test/ros/test_config_errors.py)."""


def _config_copy(tmp_path: Path, file: str) -> tuple[Path, str]:
    """A copy of config/ whose ``file`` has its first number in its first section replaced by text."""
    copy = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, copy)
    document = yaml.safe_load((copy / file).read_text())
    values = document["/**"]["ros__parameters"]
    section = next(value for value in values.values() if isinstance(value, dict))
    if file == "worlds.yaml":
        section = section["block"]
    key = _first_number(section)
    section[key] = "not a number"
    (copy / file).write_text(yaml.safe_dump(document))
    return copy, key


@pytest.mark.parametrize("file", sorted(SCRIPT_READERS))
def test_a_script_with_a_bad_config_file_exits_2_with_one_error_line(tmp_path, file):
    """``error: ...`` naming the file and the field, exit code 2, no traceback, nothing flown or written."""
    copy, key = _config_copy(tmp_path, file)
    script, *arguments = SCRIPT_READERS[file]
    finished = subprocess.run(
        [sys.executable, str(REPO_ROOT / "scripts" / script), *arguments, "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "UNDERGROUND_ROS_CONFIG_DIR": str(copy)},
    )
    assert finished.returncode == 2, finished.stderr[-2000:]
    errors = [line for line in finished.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and file in errors[0] and key in errors[0], finished.stderr[-2000:]
    assert "Traceback" not in finished.stderr and finished.stdout == ""
