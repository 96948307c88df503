"""The dense-crowd options against the escape preset on the same TEST configurations (committed records only).

Three rows per setting, each read from the tidy results of committed sweeps:

* ``"Proposed (backup, escape)"``: ``sweeps/deploy_backup_escape_figure3_400.toml`` and
  ``deploy_backup_escape_30_400.toml`` (``docs/results/deploy``);
* ``"Proposed (dense)"`` (the level fixed at 0.35): ``sweeps/deploy_dense.toml``, ``deploy_dense_100.toml``,
  ``deploy_dense_400.toml`` and ``deploy_dense_30_400.toml`` (``docs/results/deploy_dense``);
* the escape preset with the adaptive search floored at ``beta_min = 0.4``: ``sweeps/deploy_beta_min_figure3_400.toml``
  (``docs/results/deploy``).

Per setting and per sample size n (the sizes the rows have there, largest first), every row with at least n
episodes is printed on the same n seeds (the first n test seeds: each sweep runs the first ``configs`` of the range):
SR, CR and timeouts with their 95% Wilson intervals, and the seeds that ended in contact. A sweep whose results file
is missing is skipped.

``python -m scripts.dense_report`` (needs pyarrow; seconds).
"""

from __future__ import annotations

from pathlib import Path

from crowd_bench.metrics import wilson_interval

ROOT = Path(__file__).resolve().parents[1]
SOURCES: dict[str, tuple[str, ...]] = {
    "Proposed (backup, escape)": ("deploy/deploy_backup_escape_figure3_400", "deploy/deploy_backup_escape_30_400"),
    "Proposed (dense)": ("deploy_dense/deploy_dense", "deploy_dense/deploy_dense_100", "deploy_dense/deploy_dense_400",
                         "deploy_dense/deploy_dense_30_400"),
    "escape, beta_min 0.4": ("deploy/deploy_beta_min_figure3_400",),
}
"""Row label -> the sweeps' results files (under docs/results, without ``_results.parquet``)."""

Setting = tuple[int, float]


def episodes(label: str) -> dict[Setting, dict[int, dict]]:
    """The committed episodes of one row: setting (N, sigma) -> seed -> record (a seed in several sweeps once)."""
    import pyarrow.parquet as pq

    out: dict[Setting, dict[int, dict]] = {}
    for name in SOURCES[label]:
        path = ROOT / "docs" / "results" / f"{name}_results.parquet"
        if path.exists():
            for r in pq.read_table(path).to_pylist():
                out.setdefault((int(r["env.num_obstacles"]), float(r["env.noise_std"])), {})[int(r["seed"])] = r
    return out


def _rate(rows: list[dict], outcome: str) -> str:
    k = sum(r["outcome"] == outcome for r in rows)
    lo, hi = wilson_interval(k, len(rows))
    return f"{k / len(rows):.3f} [{lo:.3f}, {hi:.3f}]"


def table(rows_by_label: dict[str, dict[Setting, dict[int, dict]]]) -> list[str]:
    """The report's Markdown lines: per setting and sample size, each row on the same seeds."""
    lines = ["| N | sigma | episodes | method | SR | CR | timeout | contact seeds |",
             "|---|---|---|---|---|---|---|---|"]
    settings = sorted({s for by_setting in rows_by_label.values() for s in by_setting}, key=lambda s: (-s[1], -s[0]))
    for setting in settings:
        present = {label: by[setting] for label, by in rows_by_label.items() if setting in by}
        for n in sorted({len(seeds) for seeds in present.values()}, reverse=True):
            for label, by_seed in present.items():
                if len(by_seed) < n:
                    continue
                rows = [by_seed[seed] for seed in sorted(by_seed)[:n]]
                contacts = ", ".join(str(r["seed"]) for r in rows if r["outcome"] == "collision") or "-"
                lines.append(f"| {setting[0]} | {setting[1]} | {n} | {label} | {_rate(rows, 'success')} | "
                             f"{_rate(rows, 'collision')} | {_rate(rows, 'timeout')} | {contacts} |")
    return lines


def main() -> int:
    """Print the table."""
    rows_by_label = {label: episodes(label) for label in SOURCES}
    seeds = {s for by in rows_by_label.values() for by_seed in by.values() for s in by_seed}
    if not seeds:
        raise SystemExit("dense_report: no committed results found under docs/results")
    print("\n".join(table(rows_by_label)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
