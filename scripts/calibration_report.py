"""The default filter (calibrated prediction sets) against the sound preset, and the out-of-model matrix, from records.

    crowd-cvar-benchmark --sweep sweeps/deploy_figure3.toml --out docs/results/deploy --vector-envs 16
    crowd-cvar-benchmark --sweep sweeps/deploy_calibrated_figure3.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_backup_figure3.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_out_of_model.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_table1.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_calibrated_rl.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_backup_out_of_model.toml --out docs/results/deploy
    crowd-cvar-benchmark --sweep sweeps/deploy_backup_rl.toml --out docs/results/deploy
    python -m scripts.calibration_report                 # the three tables of docs/results.md

Reads ``docs/results/deploy/records.csv`` (no episode is run) and prints, with 95% Wilson intervals:

1. per Figure 3 setting, "Proposed (calibrated)" beside "Proposed (sound)" and "Proposed (backup)"
   (``sweeps/deploy_backup_figure3.toml``) on the same test configurations (seeds 30000..30059): SR, CR,
   timeouts, and the calibrated preset's episodes whose collision came within 10 steps after a fallback
   (``fallback_contact``);
2. the out-of-model matrix (``sweeps/deploy_out_of_model.toml``): per cell SR, CR, timeouts and the pooled
   miscoverage of the calibrated set, and the backup-horizon preset (``sweeps/deploy_backup_out_of_model.toml``);
3. the shipped holonomic RL policies behind the calibrated, the sound and the backup-horizon filter at Table I's
   setting (``sweeps/deploy_calibrated_rl.toml``, ``sweeps/deploy_table1.toml``, ``sweeps/deploy_backup_rl.toml``;
   120 test configurations).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

from crowd_bench.methods import HOLONOMIC_RL_POLICIES, get_method
from crowd_bench.metrics import wilson_interval
from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import EpisodeSpec
from crowd_bench.schema import Protocol
from crowd_bench.seeds import seed_range
from crowd_bench.store import read_records

ROOT = Path(__file__).resolve().parents[1]
CALIBRATED, SOUND, BACKUP = "Proposed (calibrated)", "Proposed (sound)", "Proposed (backup)"
FIGURE3 = [(n, s) for s in (0.0, 0.05) for n in (5, 10, 15, 20)] + [(15, s) for s in (0.025, 0.075, 0.15)]
MOTIONS = ("sfm", "orca", "linear", "mixed")


def _rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.3f} [{lo:.3f}, {hi:.3f}]" if n else "-"


def _records(by_key: dict[str, EpisodeRecord], method: str, env: dict[str, object],
             configs: int) -> list[EpisodeRecord]:
    """The stored deploy-protocol records of ``method`` at ``env`` on the first ``configs`` test seeds.

    Looked up by the episode key (method fingerprint, full env config, seed, protocol), so a record of another
    filter configuration under the same method name never counts.
    """
    m = get_method(method)
    env_pairs = tuple(sorted(env.items()))
    keys = [EpisodeSpec(m, env_pairs, seed, Protocol.DEPLOY).key for seed in seed_range("test", configs)]
    return [by_key[k] for k in keys if k in by_key and not by_key[k].error]


def _summary(recs: list[EpisodeRecord]) -> tuple[str, str, str, str]:
    n = len(recs)
    count = defaultdict(int)
    for r in recs:
        count[r.outcome] += 1
    after_fallback = sum(r.fallback_contact > 0 for r in recs)
    return (_rate(count["success"], n), _rate(count["collision"], n), _rate(count["timeout"], n),
            _rate(after_fallback, n))


def figure3_table(by_key: dict[str, EpisodeRecord], configs: int) -> str:
    """Table 1 of the module docstring (and the backup-horizon preset where its records exist)."""
    lines = ["| N | sigma | episodes | calibrated SR | calibrated CR | calibrated timeout | calibrated: collision "
             "<= 10 steps after a fallback | sound SR | sound CR | sound timeout | backup SR | backup CR "
             "| backup timeout |", "|" + "---|" * 13]
    for n, sigma in FIGURE3:
        env = {"noise_std": sigma, "num_obstacles": n}
        cal = _records(by_key, CALIBRATED, env, configs)
        if not cal:
            continue
        c = _summary(cal)
        s, b = (_summary(r) if r else ("-",) * 4 for r in (_records(by_key, SOUND, env, configs),
                                                           _records(by_key, BACKUP, env, configs)))
        lines.append(f"| {n} | {sigma:g} | {len(cal)} | {c[0]} | {c[1]} | {c[2]} | {c[3]} | {s[0]} | {s[1]} | {s[2]} "
                     f"| {b[0]} | {b[1]} | {b[2]} |")
    return "\n".join(lines)


def _matrix_cells() -> list[tuple[str, dict[str, object]]]:
    """(row label, env overrides) of every cell of ``sweeps/deploy_out_of_model.toml``."""
    cells = []
    for n in (5, 20):
        for sigma in (0.0, 0.05):
            for motion in MOTIONS:
                cells.append((f"{motion}", {"num_obstacles": n, "noise_std": sigma, "obstacle_policy": motion}))
            cells.append(("cooperative SFM", {"num_obstacles": n, "noise_std": sigma, "cooperative": True}))
            if sigma > 0:
                for spread in (0.025, 0.1):
                    cells.append((f"prediction spread {spread / sigma:g}x the noise",
                                  {"num_obstacles": n, "noise_std": sigma, "prediction_std": spread}))
            cells.append(("predictor under-estimates speed by 0.2 m/s",
                          {"num_obstacles": n, "noise_std": sigma, "prediction_bias": 0.2}))
    return cells


def matrix_table(by_key: dict[str, EpisodeRecord], configs: int) -> str:
    """Table 2 of the module docstring (and the backup-horizon preset where its records exist)."""
    lines = ["| N | sigma | crowd / predictor | episodes | SR | CR | timeout | miscoverage (scored obstacle-steps) "
             "| backup SR | backup CR | backup timeout |", "|" + "---|" * 11]
    for row, env in _matrix_cells():
        recs = _records(by_key, CALIBRATED, env, configs)
        if not recs:
            continue
        sr, cr, timeout, _ = _summary(recs)
        scored = sum(r.coverage_scored for r in recs)
        misses = sum(r.coverage_misses for r in recs)
        coverage = f"{misses / scored:.4f} ({scored})" if scored else "-"
        backup = _records(by_key, BACKUP, env, configs)
        b = _summary(backup) if backup else ("-",) * 4
        lines.append(f"| {env['num_obstacles']} | {env['noise_std']:g} | {row} | {len(recs)} | {sr} | {cr} | "
                     f"{timeout} | {coverage} | {b[0]} | {b[1]} | {b[2]} |")
    return "\n".join(lines)


def rl_table(by_key: dict[str, EpisodeRecord], configs: int) -> str:
    """Table 3 of the module docstring (and the backup-horizon preset where its records exist)."""
    lines = ["| policy | episodes | calibrated SR | calibrated CR | sound SR | sound CR | backup SR | backup CR |",
             "|" + "---|" * 8]
    env = {"noise_std": 0.05, "num_obstacles": 5}
    for name, _ in HOLONOMIC_RL_POLICIES:
        cal = _records(by_key, f"{name} + calibrated filter", env, configs)
        if not cal:
            continue
        c = _summary(cal)
        d, b = (_summary(r) if r else ("-",) * 4 for r in (_records(by_key, f"{name} + sound filter", env, configs),
                                                           _records(by_key, f"{name} + backup filter", env, configs)))
        lines.append(f"| {name} | {len(cal)} | {c[0]} | {c[1]} | {d[0]} | {d[1]} | {b[0]} | {b[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print the three tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", type=Path, default=ROOT / "docs" / "results" / "deploy" / "records.csv")
    parser.add_argument("--figure3-configs", type=int, default=60)
    parser.add_argument("--matrix-configs", type=int, default=40)
    parser.add_argument("--rl-configs", type=int, default=120)
    args = parser.parse_args(argv)
    by_key = {r.key: r for r in read_records(args.records)}
    print(figure3_table(by_key, args.figure3_configs))
    print()
    print(matrix_table(by_key, args.matrix_configs))
    print()
    print(rl_table(by_key, args.rl_configs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
