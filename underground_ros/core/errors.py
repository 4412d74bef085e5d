"""Exceptions that mean "the input is bad", reported as a one-line error with exit code 2."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """The caller asked for something impossible: unknown world, corrupt file, point in rock.

    The message is one line meant for a person; command-line tools print it and exit 2.
    """
