"""``recover_bag.py DIR [--json]``: make a bag cut short readable again.

A recorder killed with SIGKILL (or a machine that lost power) leaves MCAP files without their
summary, which ``rosbags`` and ``ros2 bag`` refuse. The recorder flushes every second, so all but
the last second is in complete chunks: this reads every file up to its last complete record,
writes the bag again with its summary and a rebuilt ``metadata.yaml``, and keeps the files as
found in ``DIR.cut/``. A bag that reads whole already is left alone. Exit 0 when the bag reads,
2 when it is not a bag or holds no complete message.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from underground_ros.cli.common import EXIT_OK, emit

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Recover the bag folder given; print what was done."""
    from underground_ros.core.errors import InputError
    from underground_ros.ros.bag import recover_bag

    parser = argparse.ArgumentParser(prog="recover_bag.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path, help="the bag folder (holding metadata.yaml and *.mcap)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if not args.bag.is_dir():
        raise InputError(f"{args.bag} is not a folder")
    emit({"bag": str(args.bag), **recover_bag(args.bag)}, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/recover_bag.py``, ``python -m underground_ros.cli.recover_bag`` and the installed
    ``underground_ros_recover_bag``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
