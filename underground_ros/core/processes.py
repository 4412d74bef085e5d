"""Child processes that do not outlive their parent."""

from __future__ import annotations

import ctypes
import faulthandler
import os
import signal
import sys
import threading

__all__ = ["die_with_parent", "ORPHAN_GRACE_S"]

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.25
ORPHAN_GRACE_S = 10.0
"""Seconds an orphan gets for its own clean shutdown before it is ended without one."""


def die_with_parent(parent_pid: int, grace_s: float = ORPHAN_GRACE_S) -> None:
    """End this process when its parent ``parent_pid`` dies, even when the parent was SIGKILLed.

    Two layers, because the first only asks: the kernel sends SIGTERM at the parent's death
    (Linux ``PR_SET_PDEATHSIG``), which lets a node close its bag and leave the graph cleanly;
    and a daemon thread that sees the parent gone arms faulthandler's watchdog, a C thread that
    needs no GIL, to dump every thread's stack to stderr and ``_exit(1)`` after ``grace_s``
    seconds [s]. So a process whose shutdown hangs (a blocked middleware call, a long build that
    ignores the signal) is still gone within ``grace_s`` plus a poll interval.

    Exits at once if the parent has already died; does nothing off Linux.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        sys.exit(0)

    def watch() -> None:
        while os.getppid() == parent_pid:
            threading.Event().wait(_POLL_S)
        faulthandler.dump_traceback_later(grace_s, exit=True)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
