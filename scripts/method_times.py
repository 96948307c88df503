r"""Where a benchmark run's time went: the episodes' wall time per method, from the records it wrote.

    crowd-cvar-benchmark --experiments table1 table2 fig3 --configs 12 --workers 1 --out out/small
    python -m scripts.method_times out/small/records.csv
    python -m scripts.method_times out/small/records.csv --other out/small_new/records.csv --match "authors' code"

Reads a ``records.csv`` (one row per episode) and prints one row per method: episodes, steps, the sum of the
episodes' ``wall_s`` [s], its share of the run's summed ``wall_s``, the ms per step (``wall_s`` over the steps: env,
policy and filter), the step ms (the records' ``step_ms_mean``, policy and filter, averaged over the steps) and the
engine that decides the method's filter steps today (:func:`safety_filter.engines.select`; "-" without a filter).
With ``--other`` (the same run from another tree) it adds that run's wall time, ms per step and step ms and the
ratio of the wall times (other / this); with ``--match`` it also prints the total of the methods whose name
contains the text. Summed ``wall_s`` is the episodes' own time (a worker's, or a lockstep group's divided among its
scenes), not the run's wall-clock time.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict


def read(path: str) -> dict[str, tuple[int, int, float, float]]:
    """Per method: ``(episodes, steps, summed wall_s [s], step_ms)`` of a ``records.csv``.

    ``step_ms``: the episodes' ``step_ms_mean`` (the policy and filter time per step) averaged over their steps [ms]
    (NaN where no episode recorded one).
    """
    out: dict[str, list[float]] = defaultdict(lambda: [0, 0, 0.0, 0.0, 0])
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            acc = out[row["method"]]
            steps = int(float(row["steps"] or 0))
            acc[0] += 1
            acc[1] += steps
            acc[2] += float(row["wall_s"] or 0.0)
            step_ms = float(row.get("step_ms_mean") or "nan")
            if not math.isnan(step_ms):
                acc[3] += steps * step_ms
                acc[4] += steps
    return {name: (int(e), int(s), w, t / n if n else math.nan) for name, (e, s, w, t, n) in out.items()}


def engine_of(method: str) -> str:
    """The engine that decides ``method``'s filter steps on the compiled path ("-": no filter)."""
    from crowd_bench.methods import get_method
    from safety_filter import engines, make_config

    m = get_method(method)
    if m.filter is None:
        return "-"
    return engines.select(make_config(m.filter, **dict(m.filter_options)), True).name


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", help="a benchmark run's records.csv")
    parser.add_argument("--other", default=None, help="the same run's records.csv from another tree")
    parser.add_argument("--match", default=None, help="also total the methods whose name contains this text")
    args = parser.parse_args(argv)
    rows = read(args.records)
    other = read(args.other) if args.other else {}
    total = sum(r[2] for r in rows.values())
    total_other = sum(r[2] for r in other.values())
    head = f"{'method':<48} | episodes | steps  | wall [s] | share  | ms/step | step ms | engine"
    print(head + (" | other wall [s] | other ms/step | other step ms | ratio" if other else ""))
    for name, (e, s, w, t) in sorted(rows.items(), key=lambda kv: -kv[1][2]):
        line = f"{name:<48} | {e:>8} | {s:>6} | {w:>8.1f} | {w / total:>6.1%} | {1e3 * w / max(s, 1):>7.3f} | "
        line += f"{t:>7.3f} | {engine_of(name)}"
        if other:
            _, s2, w2, t2 = other.get(name, (0, 0, 0.0, math.nan))
            line += f" | {w2:>14.1f} | {1e3 * w2 / max(s2, 1):>13.3f} | {t2:>13.3f} | "
            line += f"{w2 / w if w else float('nan'):>5.2f}"
        print(line)
    print(f"{'total':<48} | {sum(r[0] for r in rows.values()):>8} | {sum(r[1] for r in rows.values()):>6} | "
          f"{total:>8.1f} | 100.0% |" + (f" other {total_other:.1f}" if other else ""))
    if args.match:
        names = [n for n in rows if args.match in n]
        w = sum(rows[n][2] for n in names)
        e = sum(rows[n][0] for n in names)
        line = f"methods containing {args.match!r}: {len(names)}, {e} episodes, {w:.1f} s "
        line += f"({w / total:.1%} of {total:.1f})"
        if other:
            w2 = sum(other.get(n, (0, 0, 0.0))[2] for n in names)
            line += f"; other {w2:.1f} s ({w2 / total_other:.1%} of {total_other:.1f})"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
