"""bringup passes the user's own params files and ``-p`` values to every node, after its own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from graph_processes import fresh_domain

REPO = Path(__file__).resolve().parents[2]
BRINGUP = REPO / "scripts" / "bringup.py"

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _bringup(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BRINGUP), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


def test_a_params_file_and_p_values_reach_the_nodes(tmp_path):
    own = tmp_path / "mine.yaml"
    own.write_text("/**:\n  ros__parameters:\n    compression: lz4\n")  # the recorder's
    bag = tmp_path / "bag"
    domain = fresh_domain()
    result = _bringup("--world", "block", "--task", "0", "--controller", "safety", "--exit-on-done",
                      "--record", str(bag), "--params-file", str(own), "-p", "rules.time_limit_s:=0.5",
                      "-p", "executor:=single_threaded",  # the other executor flies too (the default is events)
                      "--domain-id", str(domain))
    assert result.returncode == 1, result.stderr[-3000:]  # it flew, and timed out as -p said
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["outcome"] == "timed_out" and report["steps"] == 20  # -p won over --time-limit's default
    from mcap.reader import make_reader

    compressions = set()
    for path in bag.glob("*.mcap"):
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
            compressions |= {index.compression for index in summary.chunk_indexes}
    assert compressions == {"lz4"}  # the recorder read the user's file


@pytest.mark.parametrize(("args", "message"), [
    (["-p", "threshold"], "-p takes NAME:=VALUE"),
    (["--params-file", "/nonexistent/params.yaml"], "not found"),
])
def test_bad_params_are_one_line_errors(args, message):
    result = _bringup("--world", "block", *args, timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], result.stderr
