"""docs/RESULTS.md's Table I is the one ``benchmark.py --report-only`` rebuilds from the committed records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from underground_ros.cli import benchmark

ROOT = Path(__file__).resolve().parents[2]
RECORDS = ROOT / "docs" / "results" / "table1"
BEGIN, END = "<!-- table1: begin (benchmark.py --report-only writes it) -->", "<!-- table1: end -->"


def _report_argv(settings: dict, out: Path) -> list[str]:
    """The ``--report-only`` command of the run the committed table.json describes."""
    return ["--suite", settings["suite"], "--methods", *settings["methods"], "--episodes", str(settings["episodes"]),
            "--time-limit", str(settings["time_limit_s"]), "--resolution", str(settings["resolution_m"]),
            "--threads", str(settings["threads"]), "--seed", str(settings["seed"]),
            "--flow-precision", settings["flow_precision"],
            "--out", str(out), "--report-only", "--no-plots", "--json"]


@pytest.mark.slow
def test_the_committed_table_is_the_one_rebuilt_from_the_committed_records(tmp_path, capsys):
    settings = json.loads((RECORDS / "table.json").read_text())["settings"]
    assert settings["models"] is None, "the table is of the shipped models"
    shutil.copy(RECORDS / "episodes.jsonl", tmp_path / "episodes.jsonl")
    assert benchmark.main(_report_argv(settings, tmp_path)) == 0
    report = json.loads(capsys.readouterr().out)
    # Every committed record is in the table: those of a model retrained since they were flown
    # would not be (a learned method's spec carries its model's digest), and the table would be stale.
    stored = len((RECORDS / "episodes.jsonl").read_text().splitlines())
    assert sum(row["episodes"] for row in report["rows"]) == stored
    rebuilt = (tmp_path / "table.md").read_text()
    assert rebuilt == (RECORDS / "table.md").read_text()
    results = (ROOT / "docs" / "RESULTS.md").read_text()
    assert results.count(BEGIN) == 1 and results.count(END) == 1
    embedded = results.split(BEGIN, 1)[1].split(END, 1)[0]
    assert embedded.strip() == rebuilt.strip()
