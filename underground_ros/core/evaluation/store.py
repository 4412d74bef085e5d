"""The resumable record of a benchmark run: one JSON line per finished episode.

Each record is appended, flushed and synced as soon as its episode finishes, so an interrupted
run loses only the episodes in flight; a rerun reads the file and flies only the specs that have
no record yet. A line cut short by a crash (the last one) is ignored and flown again.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.spec import EpisodeSpec

__all__ = ["ResultStore", "RECORD_FORMAT"]

LOG = logging.getLogger(__name__)
RECORD_FORMAT = 1
"""Version of the record layout; records of another version are not reused."""


def _spec_key(spec: dict[str, Any]) -> str:
    return json.dumps(spec, sort_keys=True)


class ResultStore:
    """Episode records in ``<directory>/episodes.jsonl``.

    Args:
        directory: the run's output directory (created when missing).
    """

    FILE_NAME = "episodes.jsonl"

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.path = self.directory / self.FILE_NAME
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot create output directory {self.directory}: {error.strerror}") from None
        self._records: dict[str, dict[str, Any]] = {}
        self._read()

    def _read(self) -> None:
        if not self.path.exists():
            return
        lines = self.path.read_text().splitlines()
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                key = _spec_key(record["spec"])
            except (ValueError, KeyError, TypeError):
                # Only a last line cut short by an interruption is expected; anything else is
                # worth a warning, and the episode is flown again either way.
                if number != len(lines):
                    LOG.warning("%s line %d is not a record; ignoring it", self.path.name, number)
                continue
            if record.get("format") == RECORD_FORMAT and "metrics" in record:
                self._records[key] = record
        self._repair_tail()

    def _repair_tail(self) -> None:
        """End the file with a newline, so the next record never joins a half-written line."""
        with self.path.open("rb+") as handle:
            handle.seek(0, os.SEEK_END)
            if handle.tell() == 0:
                return
            handle.seek(-1, os.SEEK_END)
            if handle.read(1) != b"\n":
                handle.write(b"\n")

    def __len__(self) -> int:
        return len(self._records)

    def get(self, spec: EpisodeSpec) -> dict[str, Any] | None:
        """The stored record of ``spec``, or None."""
        return self._records.get(_spec_key(spec.as_dict()))

    def missing(self, specs: Iterable[EpisodeSpec]) -> list[EpisodeSpec]:
        """The specs with no stored record, in the given order."""
        return [spec for spec in specs if self.get(spec) is None]

    def records(self, specs: Iterable[EpisodeSpec]) -> list[dict[str, Any]]:
        """The stored records of ``specs`` (those that have one), in the given order."""
        found = (self.get(spec) for spec in specs)
        return [record for record in found if record is not None]

    def append(self, record: dict[str, Any]) -> None:
        """Store one finished episode's record and make it durable before returning.

        Raises:
            ValueError: the record has no metrics (errors are not stored: they are flown again).
        """
        if "metrics" not in record:
            raise ValueError("only flown episodes are stored")
        record = {"format": RECORD_FORMAT, **record}
        line = json.dumps(record, sort_keys=True) + "\n"
        with self.path.open("a") as handle:
            handle.write(line)
            handle.flush()
            os.fsync(handle.fileno())
        self._records[_spec_key(record["spec"])] = record
