r"""Whether a rerun's episode records equal committed ones: every field but the wall times, episode by episode.

    python -m crowd_bench.benchmark --sweep sweeps/dev_backup_escape.toml --methods "Proposed (backup, escape)" \
        --configs 20 --out out/dev_escape_check --no-progress --workers 1
    python -m scripts.compare_records out/dev_escape_check/dev_backup_escape_results.parquet \
        docs/results/dev_backup/dev_backup_escape_results.parquet

Reads two tidy result tables (the ``*_results.parquet`` a sweep writes, the ``parquet`` extra; or the ``records.csv``
the benchmark writes, whose values are compared as written), matches the first's episodes to the second's by setting,
method and seed, and prints how many are identical in every field but :data:`TIMING` (NaN equal to NaN; a field the
second table lacks, as an older table's, is named and not compared), the fields that differ in the others, and the
first table's outcomes. Exits 1 where an episode differs or has no match. ``--list outcome steps`` also prints each
episode whose outcome or steps differ; ``--match "authors' code"`` compares only the methods whose name contains the
text.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter
from typing import Any

TIMING = ("wall_s", "step_ms_mean", "step_ms_p95", "error")
"""Fields that depend on the machine or the run, not on the episode."""
KEY = ("settings", "method", "seed")
"""The fields an episode is matched by."""


def read(path: str) -> list[dict[str, Any]]:
    """The rows of a tidy result table (parquet), or of a ``records.csv`` (its values as strings)."""
    if path.endswith(".csv"):
        import csv

        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def equal(a: Any, b: Any) -> bool:
    """Equal values, NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def main(argv: list[str] | None = None) -> int:
    """Compare and print."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rerun", help="the rerun's results table")
    parser.add_argument("committed", help="the committed results table")
    parser.add_argument("--list", nargs="+", default=(), metavar="FIELD",
                        help="also list the episodes where these fields differ, with both values")
    parser.add_argument("--match", default=None, help="only the first table's methods whose name contains this text")
    args = parser.parse_args(argv)
    committed = {tuple(row[k] for k in KEY): row for row in read(args.committed)}
    rows = [row for row in read(args.rerun) if args.match is None or args.match in row["method"]]
    identical, fields, missing, absent = 0, Counter(), 0, set()
    for row in rows:
        other = committed.get(tuple(row[k] for k in KEY))
        if other is None:
            missing += 1
            continue
        absent.update(name for name in row if name not in other)
        differ = [name for name in row if name not in TIMING and name in other and not equal(row[name], other[name])]
        identical += not differ
        fields.update(differ)
        for name in (n for n in args.list if n in differ):
            print(f"{name} differs: {', '.join(f'{k}={row[k]}' for k in KEY)}: {row[name]} (was {other[name]})")
    print(f"{identical} of {len(rows)} episodes identical but for {', '.join(TIMING)}; {missing} without a match")
    if absent:
        print("fields the second table lacks (not compared): " + ", ".join(sorted(absent)))
    if fields:
        print("fields that differ (episodes): " + ", ".join(f"{k} ({v})" for k, v in fields.most_common()))
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(r["outcome"] for r in rows).items())))
    counts = (float(r["fallback_steps"] or 0) for r in rows)
    print(f"fallback steps: {sum(int(c) for c in counts if not math.isnan(c))}")
    return 0 if identical == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
