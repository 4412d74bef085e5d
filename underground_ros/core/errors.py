"""Exceptions that mean "the input is bad", reported as a one-line error with exit code 2."""

from __future__ import annotations

__all__ = ["InputError", "format_point"]


class InputError(ValueError):
    """The caller asked for something impossible: unknown world, corrupt file, point in rock.

    The message is one line meant for a person; command-line tools print it and exit 2.
    """


def format_point(point) -> str:
    """A position for an error message: ``(1.000, -2.500, 3.000)``."""
    return "(" + ", ".join(f"{float(value):.3f}" for value in point) + ")"
