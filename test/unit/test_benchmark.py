"""benchmark.py end to end on tiny inputs: rows, the JSON-lines record, resuming, errors, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from underground_ros.cli import benchmark
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.methods import METHODS, Method

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "benchmark.py"
# MPPI is the cheapest controller to build; 10 steps (0.25 s of sim time) time out, a failure.
TINY = ["--suite", "small", "--methods", "mppi", "--episodes", "1", "--time-limit", "0.25", "--json"]


def _run(capsys, argv):
    code = benchmark.main(argv)
    return code, json.loads(capsys.readouterr().out)


@pytest.mark.slow
def test_benchmark_writes_every_cell_then_resumes_without_flying(tmp_path, capsys):
    code, first = _run(capsys, [*TINY, "--out", str(tmp_path)])
    assert code == 0 and first["flown"] == 2 and first["resumed"] == 0 and first["errors"] == {}
    assert [(row["method"], row["world"]) for row in first["rows"]] == [("mppi", "block"), ("mppi", "pillars")]
    row = first["rows"][0]
    assert row["episodes"] == 1 and row["sr"] == 0.0 and row["timeouts"] == 1 and row["t_done_s"] is None
    assert row["paper"]["sr"] == 98 and len(row["sr_ci"]) == 2
    wall = {(item["method"], item["world"]): item for item in first["wall_time"]}
    assert set(wall) == {("mppi", "block"), ("mppi", "pillars"), ("mppi", "all")}
    assert wall[("mppi", "all")]["episodes"] == 2 and wall[("mppi", "block")]["wall_s"] > 0
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 and {json.loads(line)["spec"]["world"] for line in lines} == {"block", "pillars"}
    for name in ("table.md", "table_small.csv", "table.json", "sr_vs_t_done.png", "completion_times.png"):
        assert (tmp_path / name).is_file()

    code, again = _run(capsys, [*TINY, "--out", str(tmp_path), "--no-plots"])
    assert code == 0 and again["flown"] == 0 and again["resumed"] == 2 and again["rows"] == first["rows"]
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2

    # --report-only with more episodes than stored: the table of what is there, nothing flown.
    code, report = _run(capsys, [*TINY, "--episodes", "3", "--out", str(tmp_path), "--no-plots", "--report-only"])
    assert code == 0 and report["flown"] == 0 and report["resumed"] == 2
    assert [row["episodes"] for row in report["rows"]] == [1, 1] and report["rows"][0]["sr_ci"] == first["rows"][0]["sr_ci"]
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2
    with pytest.raises(InputError, match="report-only"):
        benchmark.main([*TINY, "--out", str(tmp_path), "--report-only", "--workers", "2"])


FAKE_BRINGUP = '''
import json, os, sys
args = sys.argv[1:]
value = lambda flag: args[args.index(flag) + 1]
assert "--exit-on-done" in args and "--json" in args and value("--controller") == "mppi"
with open(os.environ["FAKE_BRINGUP_LOG"], "a") as log:
    log.write(json.dumps(args) + "\\n")
print("not json, a log line")
print(json.dumps(json.load(open(os.environ["FAKE_BRINGUP_METRICS"]))[value("--world") + "/" + value("--task")]))
sys.exit(1)  # the flight timed out: bringup's "ran but failed"
'''


@pytest.mark.slow
def test_through_ros_flies_bringup_with_the_episode_seed_and_compares(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    code, _ = _run(capsys, [*TINY, "--out", str(out), "--no-plots"])
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    graph = {f"{r['spec']['world']}/{r['spec']['task']}": dict(r["metrics"]) for r in records}
    graph["pillars/0"]["path_length_m"] += 1.0  # one flight through the graph disagrees
    (tmp_path / "metrics.json").write_text(json.dumps(graph))
    script = tmp_path / "bringup.py"
    script.write_text(FAKE_BRINGUP)
    monkeypatch.setattr(benchmark, "bringup_command", lambda: [sys.executable, str(script)])
    monkeypatch.setenv("FAKE_BRINGUP_METRICS", str(tmp_path / "metrics.json"))
    monkeypatch.setenv("FAKE_BRINGUP_LOG", str(tmp_path / "calls.log"))

    code, result = _run(capsys, [*TINY, "--out", str(out), "--no-plots", "--through-ros", "2"])
    assert code == 1 and result["flown"] == 0
    checks = {entry["world"]: entry for entry in result["through_ros"]["episodes"]}
    assert result["through_ros"]["checked"] == 2 and result["through_ros"]["matched"] == 1
    assert checks["block"]["match"] and not checks["pillars"]["match"]
    assert list(checks["pillars"]["differences"]) == ["path_length_m"]
    calls = [json.loads(line) for line in (tmp_path / "calls.log").read_text().splitlines()]
    seeds = {r["spec"]["world"]: str(r["spec"]["seed"]) for r in records}
    assert {call[call.index("--world") + 1]: call[call.index("--seed") + 1] for call in calls} == seeds


@pytest.mark.slow
def test_a_method_that_cannot_be_built_is_a_clean_error_for_that_method(tmp_path, capsys, monkeypatch):
    # A method whose controller the factory does not know (as the learned ones were before they landed).
    monkeypatch.setitem(METHODS, "future", Method("future", "not-in-the-factory", "Future", False))
    code, result = _run(capsys, [*TINY, "--methods", "mppi", "future", "--out", str(tmp_path), "--no-plots"])
    assert code == 1
    assert set(result["errors"]) == {"future"} and "unknown controller 'not-in-the-factory'" in result["errors"]["future"]
    assert {row["method"] for row in result["rows"]} == {"mppi"} and result["flown"] == 2
    assert "future: not run" in (tmp_path / "table.md").read_text()


def test_a_learned_method_without_its_model_is_reported_not_flown(tmp_path, capsys):
    models = tmp_path / "models"
    models.mkdir()
    code, result = _run(capsys, [*TINY, "--methods", "flowmppi", "--models", str(models), "--out", str(tmp_path / "run"),
                                 "--no-plots"])
    assert code == 1 and result["rows"] == [] and result["flown"] == 0
    assert "does not exist" in result["errors"]["flowmppi"]


@pytest.mark.parametrize("args, message", [
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--episodes", "101"], "fewer than the 101 episodes"),
    (["--methods", "pid"], "unknown method 'pid'"),
    (["--workers", "2", "--ray", "auto"], "exclude each other"),
    (["--time-limit", "-1"], "--time-limit must be a positive"),
    (["--ray", "127.0.0.1:1"], "cannot reach the Ray cluster"),
    (["--ray", "nonsense"], "Ray address must be"),
])
def test_bad_input_is_rejected_before_anything_flies(tmp_path, args, message):
    with pytest.raises(InputError, match=message):
        benchmark.main([*TINY, "--out", str(tmp_path), *args])
    assert not (tmp_path / "episodes.jsonl").exists()


def test_script_exits_2_with_one_error_line(tmp_path):
    finished = subprocess.run([sys.executable, str(SCRIPT), *TINY, "--episodes", "0", "--out", str(tmp_path)],
                              capture_output=True, text=True, timeout=120)
    assert finished.returncode == 2 and finished.stdout == ""
    assert finished.stderr.strip().splitlines()[-1].startswith("error: --episodes must be at least 1")


def _children(pid: int) -> set[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    children = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                children.add(int(entry.name))
    return children


def _alive(pids: set[int]) -> set[int]:
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(pid)
    return alive


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGKILL"])
def test_stopping_the_benchmark_stops_its_worker_processes(tmp_path, signal_name):
    import signal
    import time

    # Two 300 s flights on two workers: far longer than the test waits.
    argv = [sys.executable, str(SCRIPT), "--suite", "small", "--methods", "mppi", "--episodes", "1",
            "--workers", "2", "--out", str(tmp_path), "--no-plots"]
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        workers: set[int] = set()
        deadline = time.monotonic() + 120.0
        while len(workers) < 3 and time.monotonic() < deadline:  # two workers and the resource tracker
            time.sleep(0.5)
            workers = _children(process.pid)
        assert len(workers) >= 3, f"workers did not start: {process.stderr.read() if process.poll() is not None else ''}"
        time.sleep(2.0)  # let them take their episodes
        process.send_signal(getattr(signal, signal_name))
        process.wait(timeout=60)
        deadline = time.monotonic() + 30.0
        while _alive(workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(workers), "worker processes outlived the benchmark"
        if signal_name == "SIGTERM":
            assert process.returncode == 130 and "interrupted" in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
        for pid in _alive(_children(process.pid)):
            os.kill(pid, 9)


def test_a_method_with_its_own_k_and_flow_share_flies_with_them(monkeypatch):
    from underground_ros.core.control.flow_mppi import warm_sample_count
    from underground_ros.core.evaluation import episode, runner
    from underground_ros.core.evaluation.spec import EpisodeSpec

    flown = {}

    def fly(controller, *args, **kwargs):
        sampler = getattr(controller, "learned", controller)
        flown["samples"] = sampler.params.samples
        flown["warm"] = warm_sample_count(sampler.params)
        flown["precision"] = (sampler.sampler.matmul_dtype, sampler.params.sampling_dtype)
        raise RuntimeError("flown no further")

    monkeypatch.setattr(episode, "fly_episode", fly)
    assert METHODS["flowmppi-k128"].samples == 128 and METHODS["flowmppi"].samples is None
    # (K, samples about the warm start): the configured half from the flow, or none at all; the spec's flow precision
    for method, controller, precision, expected in (
            ("flowmppi-k128", "flowmppi", "bfloat16", (128, 64)), ("flowmppi", "flowmppi", "float32", (1024, 512)),
            ("flowmppi-k128-no-flow", "flowmppi", "bfloat16", (128, 128)), ("combined", "combined", "bfloat16", (1024, 512))):
        spec = EpisodeSpec(method=method, controller=controller, world="block", task=0, seed=0, time_limit_s=1.0,
                           resolution=0.2, threads=1, flow_precision=precision)
        record = runner.run_episode(spec)
        assert (flown.pop("samples"), flown.pop("warm")) == expected and record["error_kind"] == "crash"
        assert flown.pop("precision") == (getattr(torch, precision), precision)


def test_a_flow_share_applies_to_flow_controllers_only_and_within_0_and_1():
    from underground_ros.core.control.factory import (
        build_controller,
        set_proposal_fraction,
        set_samples,
        set_sampling_dtype,
    )
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, load_params

    world = load_world("block")
    mppi = build_controller("mppi", world.sdf, load_params(QuadrotorParams, "quadrotor"), world_name="block")
    with pytest.raises(InputError, match="flow share applies"):
        set_proposal_fraction(mppi, 0.0)
    with pytest.raises(InputError, match=r"in \[0, 1\]"):
        set_proposal_fraction(mppi, 1.5)
    with pytest.raises(InputError, match="sample count applies to mppi, flowmppi and the combined controllers, not object"):
        set_samples(object(), 128)
    set_samples(mppi, 64)  # the field of MPPI's own parameters
    assert mppi.params.samples == 64
    with pytest.raises(InputError, match="flow precision applies to flowmppi and the combined controllers"):
        set_sampling_dtype(mppi, "bfloat16")


@pytest.mark.slow
def test_worlds_flies_only_those_and_the_table_keeps_the_rest_as_stored(tmp_path, capsys):
    code, first = _run(capsys, [*TINY, "--out", str(tmp_path), "--worlds", "pillars"])
    assert code == 0 and first["flown"] == 1
    rows = {row["world"]: row for row in first["rows"]}
    assert rows["pillars"]["episodes"] == 1 and rows.get("block", {}).get("episodes", 0) == 0
    code, second = _run(capsys, [*TINY, "--out", str(tmp_path), "--worlds", "block"])
    assert code == 0 and second["flown"] == 1
    assert {row["world"]: row["episodes"] for row in second["rows"]} == {"block": 1, "pillars": 1}
    with pytest.raises(InputError, match="--worlds tunnels"):
        benchmark.main([*TINY, "--out", str(tmp_path), "--worlds", "tunnels"])
