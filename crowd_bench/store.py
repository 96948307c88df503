"""Results on disk: an append-only record log keyed by content hash, and guarded table writing.

``records.csv`` (in an output folder) holds one :class:`~crowd_bench.records.EpisodeRecord` per row,
appended as each episode finishes, so an interrupted run resumes. A rerun reuses a stored record only
when its ``key`` (the content hash of method, filter config, env config, weights, version, protocol
and seed) matches, and says how many it reused. Files of the first release (``episodes.csv``, without
keys) stay readable through :func:`read_records` but are never reused. A log written before a record
field was added (its header is the current one with columns missing) stays reusable: its rows read the
missing fields as their defaults (NaN: not recorded), and the first append rewrites the file with the
current header, the old rows' new cells left empty (read back as the same defaults).
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path

from crowd_bench.records import FIELDS, EpisodeRecord

RECORDS_FILE = "records.csv"
TABLE_MARKER = re.compile(r"<!-- episodes per row: (\d+); rows: (\d+) -->")
LEGACY_PATTERNS = (re.compile(r"(\d+) seeded configurations per method"), re.compile(r"(\d+) configurations per point"))


def read_records(path: Path | str) -> list[EpisodeRecord]:
    """Every record in a CSV written by this package or by the first release (empty if no file)."""
    path = Path(path)
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [EpisodeRecord.from_row(row) for row in csv.DictReader(f)]


@dataclass(frozen=True)
class Reuse:
    """What a resume found: the reusable records by key, and the counts reported to the user.

    Attributes:
        found: stored records whose key is wanted (failed ones left out when retrying them).
        ignored: stored records with other keys.
        retried: stored failed records that will be rerun.
    """

    found: dict[str, EpisodeRecord]
    ignored: int
    retried: int

    @property
    def reused(self) -> int:
        """Records reused."""
        return len(self.found)

    def message(self, path: Path, wanted: int) -> str:
        """One line for the user."""
        text = f"reused {self.reused} of {wanted} episodes from {path}"
        if self.ignored:
            text += f" ({self.ignored} stored records with other keys ignored)"
        if self.retried:
            text += f"; rerunning {self.retried} failed episodes"
        return text


class RecordStore:
    """The append-only record log of one output folder.

    Args:
        folder: output folder; the log is ``folder / RECORDS_FILE``.
    """

    def __init__(self, folder: Path | str) -> None:
        self.path = Path(folder) / RECORDS_FILE
        self._check_header()

    def _header(self) -> tuple[str, ...] | None:
        """The log's header (None without a file or an empty one)."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return None
        with self.path.open(newline="") as f:
            return tuple(next(csv.reader(f), []))

    def _check_header(self) -> None:
        header = self._header()
        if header is not None and not is_older_schema(header):
            raise ValueError(
                f"{self.path} was written with another record schema; move it away (it stays readable with "
                "crowd_bench.store.read_records) or choose another --out folder"
            )

    def stored(self) -> dict[str, EpisodeRecord]:
        """Stored records by key (the last one written wins)."""
        return {r.key: r for r in read_records(self.path) if r.key}

    def resume(self, keys: list[str], retry_failed: bool) -> Reuse:
        """Stored records for ``keys`` (failed ones left out when ``retry_failed``) and what else was found."""
        stored = self.stored()
        wanted = set(keys)
        found = {k: r for k, r in stored.items() if k in wanted}
        retried = sum(r.failed for r in found.values()) if retry_failed else 0
        if retry_failed:
            found = {k: r for k, r in found.items() if not r.failed}
        return Reuse(found, len(set(stored) - wanted), retried)

    def append(self, records: list[EpisodeRecord]) -> None:
        """Append ``records`` and flush (the header is written with the first row)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        header = self._header()
        if header is not None and header != FIELDS:
            self._migrate()
        new_file = header is None
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(FIELDS))
            if new_file:
                writer.writeheader()
            for r in records:
                writer.writerow(r.as_row())

    def _migrate(self) -> None:
        """Rewrite a log of an older schema with the current header (missing cells empty), atomically."""
        with self.path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(FIELDS), restval="")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.path)


def is_older_schema(header: tuple[str, ...]) -> bool:
    """Whether ``header`` is the current record header, or it with some columns (never ``key``) missing."""
    known = set(header) <= set(FIELDS) and "key" in header
    return known and list(header) == [f for f in FIELDS if f in set(header)]


class PartialTableError(ValueError):
    """Writing a table would replace one that holds more episodes or more rows."""


def table_size(text: str) -> tuple[int, int] | None:
    """(episodes per row, rows) of a table written by :func:`write_table` or by the first release."""
    marker = TABLE_MARKER.search(text)
    if marker:
        return int(marker.group(1)), int(marker.group(2))
    for pattern in LEGACY_PATTERNS:
        found = pattern.search(text)
        if found:
            rows = sum(1 for line in text.splitlines() if line.startswith("| ") and not line.startswith("| Method"))
            return int(found.group(1)), rows
    return None


def check_table(path: Path, episodes_per_row: int, rows: int, allow_partial: bool = False) -> None:
    """Refuse to replace the table at ``path`` by a smaller one (fewer episodes per row or fewer rows).

    Raises:
        PartialTableError: ``path`` holds a larger table and ``allow_partial`` is False.
    """
    if path.exists() and not allow_partial:
        old = table_size(path.read_text())
        if old is not None and (episodes_per_row < old[0] or rows < old[1]):
            raise PartialTableError(
                f"{path} holds {old[1]} rows of {old[0]} episodes; the new table has {rows} rows of "
                f"{episodes_per_row} episodes. Refusing to overwrite it with a partial table: rerun the full "
                "experiment, choose another --out, or pass --allow-partial"
            )


def write_table(path: Path, text: str, episodes_per_row: int, rows: int, allow_partial: bool = False) -> None:
    """Write a markdown table with its size marker, after :func:`check_table`."""
    check_table(path, episodes_per_row, rows, allow_partial)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"{text.rstrip()}\n\n<!-- episodes per row: {episodes_per_row}; rows: {rows} -->\n")
