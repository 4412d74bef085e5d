"""``pip install .`` into an empty prefix gives a package that runs from any directory.

The installed copy finds its config, maps and models in ``<prefix>/share/underground_ros``,
and its scripts are console commands; world_info, fly and bringup run from a directory that is
not the source tree, with the source tree out of the import path.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from graph_processes import fresh_domain

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _source_copy(destination: Path) -> Path:
    """The files git tracks, and the untracked ones it does not ignore, as they are in the tree."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = REPO / name
        if source.is_file():
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return destination


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("needs a git checkout to copy the package from")
    root = tmp_path_factory.mktemp("install")
    source = _source_copy(root / "source")
    prefix = root / "prefix"
    # --ignore-installed: without it pip would first uninstall this checkout's own (editable) install.
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--ignore-installed",
                    "--prefix", str(prefix), str(source)], check=True, capture_output=True, timeout=600)
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    environment = {**os.environ, "PYTHONPATH": str(site), "UNDERGROUND_ROS_CACHE": str(root / "cache")}
    environment.pop("UNDERGROUND_ROS_CONFIG_DIR", None)
    shutil.rmtree(source)  # nothing may come from the copy it was built from
    (root / "elsewhere").mkdir()
    return prefix, environment


def _command(prefix: Path, environment: dict[str, str], name: str, *args: str, timeout: float = 600):
    return subprocess.run([str(prefix / "bin" / f"underground_ros_{name}"), *args], capture_output=True, text=True,
                          env=environment, cwd=prefix.parent / "elsewhere", timeout=timeout)


def test_the_installed_package_imports_from_its_prefix_and_reads_its_share_directory(installed):
    prefix, environment = installed
    probe = ("import json, underground_ros, underground_ros.core.paths as p;"
             "print(json.dumps([underground_ros.__file__, str(p.CONFIG_DIR), str(p.MODELS_DIR), str(p.TASKS_DIR)]))")
    finished = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=environment,
                              cwd=prefix.parent / "elsewhere", check=True)
    module, config, models, tasks = (Path(path) for path in json.loads(finished.stdout))
    share = prefix / "share" / "underground_ros"
    assert module.is_relative_to(prefix) and config == share / "config" and models == share / "models"
    assert (config / "quadrotor.yaml").is_file() and (models / "block" / "manifest.json").is_file()
    assert (tasks / "block.json").is_file()


def test_world_info_fly_and_bringup_run_from_another_directory(installed):
    prefix, environment = installed
    world = _command(prefix, environment, "world_info", "--world", "block", "--json")
    assert world.returncode == 0, world.stderr[-2000:]
    assert json.loads(world.stdout)["free_volume_m3"] > 0

    flight = _command(prefix, environment, "fly", "--world", "block", "--task", "0", "--controller", "flowmppi",
                      "--time-limit", "0.5", "--json")
    assert flight.returncode == 1, flight.stderr[-2000:]  # it ran, and timed out as asked
    assert json.loads(flight.stdout)["outcome"] == "timed_out"

    domain = fresh_domain()
    graph = _command(prefix, environment, "bringup", "--world", "block", "--task", "0", "--controller", "safety",
                     "--exit-on-done", "--time-limit", "0.5", "--domain-id", str(domain), "--json", timeout=300)
    assert graph.returncode == 1, graph.stderr[-2000:]
    result = json.loads(graph.stdout.splitlines()[-1])
    assert result["outcome"] == "timed_out" and result["steps"] == 20
