"""A controller from a package outside underground_ros flies through fly.py, bringup and the benchmark.

The package is written here, in a temporary directory on ``PYTHONPATH``, with the metadata an
installed distribution has (a ``.dist-info`` with ``entry_points.txt``): nothing in this
repository names it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from graph_processes import fresh_domain

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = REPO / "scripts"
START = ["28.7", "23.5", "2.1"]  # [m; map frame] block's default start
GOAL = ["25.7", "23.5", "2.1"]  # 3 m away
FIGURES = ("success", "collision", "outcome", "t_done_s", "mean_speed", "path_length_m", "mean_thrust_n", "steps")

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

PLUGIN = '''
"""A small MPPI, defined outside underground_ros: fewer, shorter samples than the built-in one."""

import dataclasses

import torch

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.mppi import MppiController, MppiParams
from underground_ros.core.control.plugins import ControllerPlugin
from underground_ros.core.params import load_params
from underground_ros.core.paths import CONFIG_DIR


def build(sdf, quadrotor, seed):
    params = dataclasses.replace(load_params(MppiParams, "mppi", CONFIG_DIR / "mppi.yaml"), samples=256, horizon=40)
    cost = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    return MppiController(sdf, quadrotor, params, cost, torch.Generator().manual_seed(seed))


PLUGIN = ControllerPlugin(name="tiny_mppi", label="Tiny MPPI (K = 256, H = 40)", build=build)
'''


@pytest.fixture(scope="module")
def plugin_environment(tmp_path_factory) -> dict[str, str]:
    site = tmp_path_factory.mktemp("plugin_site")
    (site / "tiny_controller").mkdir()
    (site / "tiny_controller" / "__init__.py").write_text(textwrap.dedent(PLUGIN))
    metadata = site / "tiny_controller-0.1.dist-info"
    metadata.mkdir()
    (metadata / "METADATA").write_text("Metadata-Version: 2.1\nName: tiny-controller\nVersion: 0.1\n")
    (metadata / "entry_points.txt").write_text("[underground_ros.controllers]\ntiny_mppi = tiny_controller:PLUGIN\n")
    path = os.pathsep.join(filter(None, [str(site), os.environ.get("PYTHONPATH", "")]))
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


def _script(environment: dict[str, str], name: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPTS / name), *args], capture_output=True, text=True,
                          env=environment, timeout=timeout, cwd=REPO)


def test_without_the_package_the_name_is_unknown():
    result = _script({**os.environ}, "fly.py", "--world", "block", "--task", "0", "--controller", "tiny_mppi")
    assert result.returncode == 2 and "invalid choice: 'tiny_mppi'" in result.stderr


def test_the_plugin_flies_in_process_and_through_the_graph_alike(plugin_environment, tmp_path):
    in_process = _script(plugin_environment, "fly.py", "--world", "block", "--start", *START, "--goal", *GOAL,
                         "--controller", "tiny_mppi", "--json")
    assert in_process.returncode == 0, in_process.stderr[-2000:]
    reference = json.loads(in_process.stdout)
    assert reference["success"]

    domain = fresh_domain()
    graph = _script(plugin_environment, "bringup.py", "--world", "block", "--controller", "tiny_mppi",
                    "--goal", *GOAL, "--record", str(tmp_path / "bag"), "--exit-on-done", "--timeout", "600",
                    "--domain-id", str(domain))
    assert graph.returncode == 0, graph.stderr[-3000:]
    flown = json.loads(graph.stdout.strip().splitlines()[-1])
    assert {key: flown[key] for key in FIGURES} == {key: reference[key] for key in FIGURES}
    assert flown["mode_fractions"] == {"tiny_mppi": 1.0}
    # The recorder found the plugin's topics without being told of them.
    analysis = _script(plugin_environment, "analyze_bag.py", str(tmp_path / "bag"), "--json")
    assert analysis.returncode == 0, analysis.stderr[-2000:]
    assert json.loads(analysis.stdout)["mode_fractions"] == {"tiny_mppi": 1.0}
    topics = yaml_topics(tmp_path / "bag" / "metadata.yaml")
    assert "/controller/tiny_mppi/cmd" in topics and "/controller/tiny_mppi/request" in topics


def yaml_topics(metadata: Path) -> set[str]:
    import yaml

    info = yaml.safe_load(metadata.read_text())["rosbag2_bagfile_information"]
    return {entry["topic_metadata"]["name"] for entry in info["topics_with_message_count"]}


def test_the_benchmark_flies_the_plugin_as_a_method(plugin_environment, tmp_path):
    result = _script(plugin_environment, "benchmark.py", "--suite", "small", "--methods", "tiny_mppi", "mppi",
                     "--episodes", "1", "--time-limit", "1", "--out", str(tmp_path / "run"), "--no-plots", "--json")
    assert result.returncode in (0, 1), result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert not report.get("errors") and report["flown"] == 4
    assert {row["method"] for row in report["rows"]} == {"tiny_mppi", "mppi"}
    assert "Tiny MPPI (K = 256, H = 40)" in (tmp_path / "run" / "table.md").read_text()
