"""The world scripts keep the command-line contract: one JSON object, exit codes 0 / 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_world_info_prints_one_json_object():
    result = _run("world_info.py", "--world", "block", "--resolution", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["world"] == "block" and info["extents_m"] == [30.0, 30.0, 30.0]
    assert info["free_volume_m3"] == pytest.approx(30**3 - 14**3, rel=0.01)
    assert {"resolution_m", "shape", "build_s", "cached"} <= set(info)


def test_world_info_loads_a_real_scan():
    tile = ROOT / "maps" / "subt_cave_tiles" / "cavestraight02.obj"
    result = _run("world_info.py", "--world", str(tile), "--up-axis", "y", "--resolution", "0.5", "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["free_volume_m3"] > 10_000 and info["world"] == "cavestraight02"


@pytest.mark.parametrize(
    "args",
    [["--world", "atlantis"], ["--world", "block", "--resolution", "-1"], ["--world", "nothing.obj"],
     ["--world", "block", "--resolution", "abc"]],
)
def test_bad_input_is_one_line_and_exit_code_2(args):
    result = _run("world_info.py", *args, "--json")
    assert result.returncode == 2
    assert result.stdout == ""
    assert "Traceback" not in result.stderr


def test_render_world_writes_a_png(tmp_path):
    out = tmp_path / "pillars.png"
    result = _run("render_world.py", "--world", "pillars", "--resolution", "0.5", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(result.stdout)["tasks"] == 100
