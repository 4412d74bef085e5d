"""A child that ignores its parent's death is still ended within the grace period."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# The parent starts a child that calls die_with_parent, then blocks SIGTERM and hangs, as a
# node whose shutdown never returns would; the parent prints the child's pid and waits.
_PARENT = textwrap.dedent("""
    import subprocess, sys
    child = subprocess.Popen([sys.executable, "-c", sys.argv[1]])
    print(child.pid, flush=True)
    child.wait()
""")
_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    from underground_ros.core.processes import die_with_parent
    die_with_parent(os.getppid(), grace_s={grace})
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    open({ready!r}, "w").close()
    while True:
        time.sleep(0.05)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
@pytest.mark.parametrize("grace_s", [1.0, 3.0])
def test_an_orphan_that_ignores_sigterm_is_gone_after_the_grace(tmp_path, grace_s):
    ready = tmp_path / "ready"
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD.format(grace=grace_s, ready=str(ready))],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    child = int(parent.stdout.readline())
    deadline = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ready.exists(), "the child never started"
    parent.kill()
    parent.wait()
    killed = time.monotonic()
    time.sleep(grace_s * 0.5)
    assert _alive(child), "ended before its grace: SIGTERM was meant to be ignored"
    while _alive(child) and time.monotonic() - killed < grace_s + 10:
        time.sleep(0.05)
    assert not _alive(child), "the orphan outlived its grace"
