"""Episodes flown as Ray tasks on a local instance give the same records as local worker processes."""

from __future__ import annotations

import json

import pytest

from underground_ros.core.evaluation.methods import get_suite
from underground_ros.core.evaluation.runner import iter_records
from underground_ros.core.evaluation.spec import RunSettings, plan_episodes

ray = pytest.importorskip("ray")


def _by_spec(records):
    assert all("metrics" in record for record in records), records
    return {tuple(sorted(record["spec"].items())): record["metrics"] for record in records}


@pytest.mark.slow
def test_ray_results_equal_local_worker_results():
    # Two short MPPI episodes (10 steps each) on the two small-suite worlds.
    specs = plan_episodes(get_suite("small"), ["mppi"], 1, RunSettings(time_limit_s=0.25))
    local = _by_spec(list(iter_records(specs, workers=2)))
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = _by_spec(list(iter_records(specs, use_ray=True)))
    finally:
        ray.shutdown()
    assert len(local) == 2 and on_ray == local
    # The sampling controller really moved the vehicle, so equality is not vacuous.
    assert all(metrics["path_length_m"] > 0.0 and metrics["steps"] == 10 for metrics in local.values())
    # And a different seed flies differently.
    shifted = plan_episodes(get_suite("small"), ["mppi"], 1, RunSettings(time_limit_s=0.25, base_seed=1))
    assert _by_spec(list(iter_records(shifted[:1])))[tuple(sorted(shifted[0].as_dict().items()))] != \
        local[tuple(sorted(specs[0].as_dict().items()))]


def _stored_metrics(directory):
    lines = (directory / "episodes.jsonl").read_text().splitlines()
    return _by_spec([json.loads(line) for line in lines])


@pytest.mark.slow
def test_the_benchmark_on_a_two_node_cluster_equals_local_workers(tmp_path, capsys):
    # A head that schedules but flies nothing (0 CPUs) and a worker node with 2 CPUs, each its own
    # processes (GCS and raylet on the head, a raylet on the worker), as BENCHMARK.md's
    # `ray start --head` / `ray start --address`: every episode flies on the worker node.
    from ray.cluster_utils import Cluster

    from underground_ros.cli import benchmark

    tiny = ["--suite", "small", "--methods", "mppi", "--episodes", "1", "--time-limit", "0.25", "--no-plots", "--json"]
    assert benchmark.main([*tiny, "--workers", "2", "--out", str(tmp_path / "local")]) == 0
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=2)
        cluster.wait_for_nodes()
        assert benchmark.main([*tiny, "--ray", cluster.address, "--out", str(tmp_path / "cluster")]) == 0
    finally:
        cluster.shutdown()
    capsys.readouterr()
    local, on_cluster = _stored_metrics(tmp_path / "local"), _stored_metrics(tmp_path / "cluster")
    assert len(local) == 2 and on_cluster == local
    assert all(metrics["steps"] == 10 and metrics["path_length_m"] > 0.0 for metrics in local.values())
