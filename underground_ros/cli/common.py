"""What every command-line tool shares: logging to stderr, JSON on stdout, exit codes.

Exit codes (docs/DESIGN.md, "Command-line contract"): 0 success, 1 the job ran but failed, 2 bad input (one-line error).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from underground_ros.core.errors import InputError
from underground_ros.core.params import DEFAULT_RESOLUTION_M

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_BAD_INPUT", "add_world_arguments", "load_world_from_args", "emit", "run_main",
           "checked_namespace", "field_overrides"]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _without_non_finite(value: Any) -> Any:
    """``value`` with every non-finite float (also numpy's, in lists, tuples and dicts) replaced by None."""
    if isinstance(value, dict):
        return {key: _without_non_finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_without_non_finite(item) for item in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return _without_non_finite(value.tolist())
    return value


def emit(result: dict[str, Any], as_json: bool) -> None:
    """Print ``result`` as one JSON object (``--json``) or as aligned ``key: value`` lines.

    NaN and infinities become ``null``: JSON has no such numbers, and a reader's parser would fail.
    """
    result = _without_non_finite(result)
    if as_json:
        print(json.dumps(result, default=_jsonable, allow_nan=False))
    else:
        for key, value in result.items():
            print(f"{key:>22}: {json.dumps(value, default=_jsonable, allow_nan=False)}")
    sys.stdout.flush()


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """--world, --resolution, --free-point, --up-axis, --no-cache."""
    parser.add_argument("--world", required=True, help="block, pillars, tunnels, chamber, or a mesh/point-cloud file")
    parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION_M,
                        help=f"voxel edge [m] (default {DEFAULT_RESOLUTION_M}, as the stored tasks)")
    parser.add_argument("--free-point", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="for scans: a point in free space, in the file's own coordinates")
    parser.add_argument("--up-axis", choices=("z", "y"), default="z", help="for scans: the file's up axis (default z)")
    parser.add_argument("--no-cache", action="store_true", help="build the map from scratch and do not cache it")


def add_time_limit_argument(parser: argparse.ArgumentParser) -> None:
    """--time-limit, defaulting to ``config/simulator.yaml``'s ``rules.time_limit_s``."""
    from underground_ros.core.evaluation.episode import configured_rules

    limit = configured_rules().time_limit_s
    parser.add_argument("--time-limit", type=float, default=limit,
                        help=f"sim-time limit of a flight [s] (default {limit:g}: config/simulator.yaml, rules)")


def field_overrides(cls: type, items: Sequence[str], excluded: Sequence[str] = ()) -> dict[str, Any]:
    """``--set KEY=VALUE`` items as overrides of the dataclass ``cls``'s fields (numbers converted
    to the field default's type, ``true``/``false`` for a flag, anything else kept as text).

    Raises:
        InputError: an unknown or ``excluded`` key, an empty value, or a number or flag that does not parse.
    """
    import dataclasses

    fields = {field.name: field for field in dataclasses.fields(cls) if field.name not in excluded}
    overrides: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in fields or not value:
            raise InputError(f"--set {item}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        default = fields[key].default
        if isinstance(default, bool):  # before int: bool is one
            if value not in ("true", "false"):
                raise InputError(f"--set {item}: expected true or false")
            overrides[key] = value == "true"
            continue
        try:
            overrides[key] = type(default)(float(value)) if isinstance(default, (int, float)) else value
        except ValueError as error:
            raise InputError(f"--set {item}: {error}") from None
    return overrides


def checked_namespace(name: str | None) -> str:
    """A ``--namespace`` value: ``""`` for none, else one ROS name token (a letter, then letters,
    digits or ``_``).

    Raises:
        InputError: anything else (slashes, a leading digit, punctuation).
    """
    import re

    from underground_ros.core.errors import InputError

    if not name:
        return ""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name):
        raise InputError(f"--namespace must be a ROS name (a letter, then letters, digits or _), got {name!r}")
    return name


def load_world_from_args(args: argparse.Namespace):
    """The world named by :func:`add_world_arguments`'s options."""
    from underground_ros.core.mapping.world import load_world

    return load_world(args.world, resolution=args.resolution, free_point=args.free_point,
                      up_axis=args.up_axis, use_cache=not args.no_cache)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run_main(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> None:
    """Run ``main`` with logging set up; turn bad input into one line on stderr and exit 2."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    # SIGTERM unwinds like Ctrl-C, so a job's finally blocks stop what it started (worker
    # processes, a Ray connection) and flush what it wrote. Scripts with their own handling
    # (bringup) install theirs inside main.
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        code = main(argv)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        code = EXIT_BAD_INPUT
    except MemoryError:
        print("error: out of memory: use a coarser --resolution", file=sys.stderr)
        code = EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        code = 130
    sys.exit(code)
