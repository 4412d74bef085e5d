#!/usr/bin/env python3
"""Entry point: see underground_ros/cli/hold_goal.py (run with --help)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from underground_ros.cli.hold_goal import run  # noqa: E402

if __name__ == "__main__":
    run()
