"""The default preset against the wide escape rolled out over 3 s, on the same DEVELOPMENT configurations.

Reads the tidy results of ``sweeps/dev_backup_after_fallback.toml`` (``docs/results/dev_backup``), and prints per
setting and pooled over the settings SR, CR, timeouts and the share of infeasible steps with their 95% Wilson
intervals and the seeds that ended in contact, then the episodes whose outcome differs between the two (same seed
and setting).

``python -m scripts.escape_horizon_report`` (needs pyarrow; seconds; ``--results`` another sweep's table with the
same two points per setting).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

from crowd_bench.metrics import aggregate
from crowd_bench.records import EpisodeRecord
from crowd_bench.reports import fmt_metric

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs/results/dev_backup/dev_backup_after_fallback_results.parquet"
FIELD = "filter.backup_escape_horizon"
"""The swept field that tells the two points apart (None: the preset's value)."""
SETTING = ("env.num_obstacles", "env.noise_std")


def row_cells(rows: list[dict[str, Any]]) -> str:
    """Episodes, SR, CR, timeouts, infeasible-step share and the contact seeds of some episodes, as table cells."""
    m = aggregate(EpisodeRecord.from_row(r) for r in rows)
    contacts = sorted(r["seed"] for r in rows if r["outcome"] == "collision")
    cells = [str(len(rows))] + [fmt_metric(m, name, 4) for name in ("sr", "cr", "timeout", "infeasible_steps")]
    return " | ".join(cells + [", ".join(map(str, contacts)) or "-"])


def main(argv: list[str] | None = None) -> dict[tuple[Any, Any], int]:
    """Print the two tables; returns the outcome changes (default's outcome, 3 s escape's outcome) -> episodes."""
    import pyarrow.parquet as pq

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    table = pq.read_table(args.results).to_pylist()
    settings = sorted({tuple(r[f] for f in SETTING) for r in table}, key=lambda s: (s[1], s[0]))
    values = sorted({r[FIELD] for r in table}, key=lambda v: -1.0 if v is None else v)
    print(f"| N | sigma | {FIELD} | episodes | SR | CR | timeout | infeasible steps | contact seeds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for setting in [*settings, None]:
        for value in values:
            rows = [r for r in table
                    if r[FIELD] == value and (setting is None or tuple(r[f] for f in SETTING) == setting)]
            where = "all | all" if setting is None else f"{setting[0]} | {setting[1]}"
            print(f"| {where} | {'-' if value is None else value} | {row_cells(rows)} |")
    outcome = {(tuple(r[f] for f in SETTING), r["seed"], r[FIELD]): r["outcome"] for r in table}
    base, other = values[0], values[-1]
    changes = Counter((outcome[(s, seed, base)], outcome[(s, seed, other)])
                      for (s, seed, v) in outcome if v == base and (s, seed, other) in outcome)
    print(f"\n| outcome at {FIELD} = {base} | at {other} | episodes |\n|---|---|---|")
    for (a, b), n in sorted(changes.items()):
        print(f"| {a} | {b} | {n} |")
    return dict(changes)


if __name__ == "__main__":
    main()
