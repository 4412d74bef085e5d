"""Episodes flown as Ray tasks on a local instance give the same records as local worker processes."""

from __future__ import annotations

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
