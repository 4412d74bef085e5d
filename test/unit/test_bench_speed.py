"""bench_speed's report of the machine it ran on, and the graph section's parameters."""

import argparse
import json
import subprocess

import pytest

from underground_ros.cli import bench_graph
from underground_ros.cli.bench_speed import machine_description

_CPUINFO = """processor\t: 0
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse2 avx2 fma
processor\t: 1
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse2 avx2 fma
"""


def test_the_machine_is_described_by_its_model_and_extensions(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(_CPUINFO)
    machine = machine_description(str(cpuinfo))
    assert machine["cpu_model"] == "AMD EPYC 9B14"
    assert machine["cpu_flags"] == {"avx2": True, "avx512f": False, "avx512_bf16": False, "amx_bf16": False}
    assert machine["cpus"] >= 1


def test_without_cpuinfo_only_the_count_is_given(tmp_path):
    assert set(machine_description(str(tmp_path / "missing"))) == {"cpus"}


def test_graph_parameters_reach_every_flight_and_the_report(monkeypatch):
    """--graph-param NAME:=VALUE goes to each flight's bringup as -p, and the report names it."""
    commands = []

    def fake_run(command, **kwargs):
        commands.append(command)
        report = {"success": True, "steps": 10, "wall_s": 0.1, "real_time_factor": 2.5}
        return subprocess.CompletedProcess(command, 0, stdout=json.dumps(report) + "\n", stderr="")

    monkeypatch.setattr(bench_graph.subprocess, "run", fake_run)
    parser = argparse.ArgumentParser()
    bench_graph.add_graph_arguments(parser)
    args = parser.parse_args(["--graph-modes", "safety", "mppi", "--graph-param", "score_all_modes:=true",
                              "--graph-param", "supervisor.threshold:=4.0"])
    out = bench_graph.bench_graph(args)
    assert out["params"] == ["score_all_modes:=true", "supervisor.threshold:=4.0"]
    assert len(commands) == 2 and out["safety"]["wall_ms_per_step"] == 10.0
    for command in commands:
        pairs = [command[i + 1] for i, word in enumerate(command) if word == "-p"]
        assert pairs[-2:] == ["score_all_modes:=true", "supervisor.threshold:=4.0"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--graph-param", "score_all_modes"])
