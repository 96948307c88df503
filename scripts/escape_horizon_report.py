"""The default preset against the wide escape over 3 s (and ranked near-clear first), per setting and pooled.

Reads the tidy results of ``sweeps/dev_backup_after_fallback.toml`` (``docs/results/dev_backup``; ``--results``
those of ``sweeps/dev_backup_escape_rank.toml``, which adds the 3 s escape ranked ``"near_clear"``), and prints per
setting and pooled over the settings SR, CR, timeouts and the share of infeasible steps with their 95% Wilson
intervals and the seeds that ended in contact, for each point (the escape horizon and rank), then, against the
first point (the default), the episodes whose outcome differs (same seed and setting). ``--fields`` names other
swept fields that tell the points apart in place of the escape's two (e.g. ``filter.beta_min``), ``--env-fields`` env
fields besides N and sigma that tell the settings apart (e.g. ``env.obstacle_policy``), ``--metrics`` other columns;
only the settings that every point has are tabulated.

``python -m scripts.escape_horizon_report`` (needs pyarrow; seconds; ``--results`` another sweep's table with the
same points per setting, or several tables read as one: e.g. the TEST sweeps
``docs/results/deploy/deploy_backup_escape_figure3_400_results.parquet`` and
``docs/results/deploy/deploy_escape_rank_figure3_400_results.parquet``, the same seeds for both points).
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
FIELDS = ("filter.backup_escape_horizon", "filter.backup_escape_rank")
"""The swept fields that tell the points apart (None, or absent from a table: the preset's value)."""
SETTING = ("env.num_obstacles", "env.noise_std")
METRICS = ("sr", "cr", "timeout", "infeasible_steps")
"""The default columns: fields of :class:`crowd_bench.metrics.Metrics`."""
HEADERS = {"sr": "SR", "cr": "CR", "timeout": "timeout", "infeasible_steps": "infeasible steps"}


def point(row: dict[str, Any], fields: tuple[str, ...] = FIELDS) -> tuple[Any, ...]:
    """A row's point: its values of ``fields`` (None where the preset's)."""
    return tuple(row.get(f) for f in fields)


def setting_of(row: dict[str, Any], fields: tuple[str, ...] = SETTING) -> tuple[Any, ...]:
    """A row's setting: its values of ``fields`` (N, sigma and any other env fields; None where absent)."""
    return tuple(row.get(f) for f in fields)


def point_cells(p: tuple[Any, ...]) -> str:
    """A point as table cells (``-``: the preset's value)."""
    return " | ".join("-" if v is None else str(v) for v in p)


def point_label(p: tuple[Any, ...], fields: tuple[str, ...] = FIELDS) -> str:
    """A point as one cell, e.g. ``backup_escape_horizon=3.0`` (``the preset`` where every value is the preset's)."""
    named = [f"{f.split('.', 1)[1]}={v}" for f, v in zip(fields, p, strict=True) if v is not None]
    return ", ".join(named) or "the preset"


def row_cells(rows: list[dict[str, Any]], metrics: tuple[str, ...] = METRICS) -> str:
    """Episodes, the ``metrics`` (default: SR, CR, timeouts, infeasible-step share) and the contact seeds, as cells."""
    m = aggregate(EpisodeRecord.from_row(r) for r in rows)
    contacts = sorted(r["seed"] for r in rows if r["outcome"] == "collision")
    cells = [str(len(rows))] + [fmt_metric(m, name, 4) for name in metrics]
    return " | ".join(cells + [", ".join(map(str, contacts)) or "-"])


def main(argv: list[str] | None = None) -> dict[tuple[Any, Any], int]:
    """Print the tables; returns the outcome changes (default's outcome, last point's outcome) -> episodes."""
    import pyarrow.parquet as pq

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, nargs="+", default=[RESULTS], help="tidy results, read as one table")
    parser.add_argument("--fields", nargs="+", default=list(FIELDS), help="the swept fields that tell points apart")
    parser.add_argument("--metrics", nargs="+", default=list(METRICS),
                        help="the columns: Metrics fields (e.g. freeze fallback_contact at_fault_cr)")
    parser.add_argument("--env-fields", nargs="*", default=[], help="more env fields that tell the settings apart")
    args = parser.parse_args(argv)
    fields, metrics, setting_fields = tuple(args.fields), tuple(args.metrics), (*SETTING, *args.env_fields)
    read = [row for path in args.results for row in pq.read_table(path).to_pylist()]
    values = sorted({point(r, fields) for r in read}, key=lambda p: tuple((v is not None, str(v)) for v in p))
    shared = set.intersection(*({setting_of(r, setting_fields) for r in read if point(r, fields) == v} for v in values))
    table = [r for r in read if setting_of(r, setting_fields) in shared]
    settings = sorted(shared, key=lambda s: (s[1], s[0], *map(str, s[2:])))
    names = " | ".join(HEADERS.get(m, m) for m in metrics)
    print(f"| {' | '.join(['N', 'sigma', *args.env_fields, *fields])} | episodes | {names} | contact seeds |")
    print("|---|---|" + "---|" * (len(args.env_fields) + len(fields) + len(metrics) + 2))
    for setting in [*settings, None]:
        for value in values:
            rows = [r for r in table if point(r, fields) == value
                    and (setting is None or setting_of(r, setting_fields) == setting)]
            where = " | ".join(["all"] * len(setting_fields) if setting is None else map(str, setting))
            print(f"| {where} | {point_cells(value)} | {row_cells(rows, metrics)} |")
    outcome = {(setting_of(r, setting_fields), r["seed"], point(r, fields)): r["outcome"] for r in table}
    base = values[0]
    changes: Counter = Counter()
    for other in values[1:]:
        changes = Counter((outcome[(s, seed, base)], outcome[(s, seed, other)])
                          for (s, seed, v) in outcome if v == base and (s, seed, other) in outcome)
        labels = point_label(base, fields), point_label(other, fields)
        print(f"\n| outcome at {labels[0]} | at {labels[1]} | episodes |\n|---|---|---|")
        for (a, b), n in sorted(changes.items()):
            print(f"| {a} | {b} | {n} |")
    return dict(changes)


if __name__ == "__main__":
    main()
