"""The preset "Proposed (dense)" against the escape preset on the same TEST configurations (committed records only).

Reads the tidy results of ``sweeps/deploy_dense.toml`` and ``deploy_dense_100.toml`` under
``docs/results/deploy_dense`` and of ``sweeps/deploy_backup_escape_figure3_400.toml`` under ``docs/results/deploy``,
keeps the escape preset's episodes of the same seeds, and prints SR, CR and timeouts with
their 95% Wilson intervals per setting, and the seeds that ended in contact.

``python -m scripts.dense_report`` (needs pyarrow; seconds).
"""

from __future__ import annotations

from pathlib import Path

from crowd_bench.metrics import wilson_interval

ROOT = Path(__file__).resolve().parents[1]
DENSE = ("deploy_dense", "deploy_dense_100")
ESCAPE = ROOT / "docs/results/deploy/deploy_backup_escape_figure3_400_results.parquet"


def _rows(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _rate(rows: list[dict], outcome: str) -> str:
    k = sum(r["outcome"] == outcome for r in rows)
    lo, hi = wilson_interval(k, len(rows))
    return f"{k / len(rows):.3f} [{lo:.3f}, {hi:.3f}]"


def main() -> int:
    """Print the table."""
    escape = _rows(ESCAPE)
    print("| sweep | N | sigma | episodes | method | SR | CR | timeout | contact seeds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in DENSE:
        path = ROOT / f"docs/results/deploy_dense/{name}_results.parquet"
        if not path.exists():
            continue
        dense = _rows(path)
        for setting in sorted({(r["env.num_obstacles"], r["env.noise_std"]) for r in dense}, reverse=True):
            mine = [r for r in dense if (r["env.num_obstacles"], r["env.noise_std"]) == setting]
            seeds = {r["seed"] for r in mine}
            other = [r for r in escape
                     if (r["env.num_obstacles"], r["env.noise_std"]) == setting and r["seed"] in seeds]
            for label, rows in (("Proposed (dense)", mine), ("Proposed (backup, escape)", other)):
                if len(rows) != len(seeds):
                    continue
                contacts = sorted(r["seed"] for r in rows if r["outcome"] == "collision")
                print(f"| {name} | {setting[0]} | {setting[1]} | {len(rows)} | {label} | {_rate(rows, 'success')} | "
                      f"{_rate(rows, 'collision')} | {_rate(rows, 'timeout')} | {contacts} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
