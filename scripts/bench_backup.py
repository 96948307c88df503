"""Per-step cost of the certified backup horizon (:mod:`safety_filter.backup`) at 20 obstacles.

    python -m scripts.bench_backup                     # 20 obstacles, single steps and batches of 64
    python -m scripts.bench_backup --obstacles 10 20 --steps 200 --batch 16

Observations come from seeded go-to-goal rollouts of "Proposed (backup)" (sigma 0, reset on termination). Per
obstacle count it times, best of ``--repeats``: the filter step of "Proposed (calibrated)" and of
"Proposed (backup)" (the same preset with the layer) on the same observations, single steps and in batches of
``--batch`` envs (per env); the difference is the layer's added cost. It also times the horizon check alone (the
part that runs on every step with obstacles in range: :func:`safety_filter.backup.check`, per step or env) and
prints the share of
steps on which the engine's control failed and the layer searched the candidates
(:func:`safety_filter.backup.escape`), with the mean cost of such a step. The issue's target: <= 0.15 ms added per
single step, <= 0.03 ms per env in batches.
"""

from __future__ import annotations

import argparse

import numpy as np

from safety_filter import SafetyFilter, backup
from scripts.bench_common import batches_of, bench_parser, best_of, filter_all, print_table, rollout


def check_only(sf: SafetyFilter, observations: list[dict], infos: list, batched: bool) -> None:
    """The horizon check of the engine's controls on every observation (or batch; single: a batch of one)."""
    settings = backup.settings_of(sf)
    keys = ("robot", "obstacles", "prediction_samples", "prediction_weights")
    for obs, info in zip(observations, infos, strict=True):
        if batched:
            arrays = [np.asarray(obs[k], dtype=float) for k in keys]
            backup.check(sf, settings, *arrays, info.in_range, info.r_safe, info.u_safe)
        else:
            arrays = [np.asarray(obs[k], dtype=float)[None] for k in keys]
            backup.check(sf, settings, *arrays, info.in_range[None], info.r_safe[None], info.u_safe[None])


def time_cells(n: int, args: argparse.Namespace) -> list[str]:
    """The table rows of ``n`` obstacles: single steps, then batches (per env)."""
    observations, controls = rollout(n, args.steps, args.seed, "Proposed (backup)")
    plain = SafetyFilter("Proposed (calibrated)")
    layered = SafetyFilter("Proposed (backup)")
    for sf in (plain, layered):  # compile and warm up
        sf.filter(observations[0], controls[0])
    b = args.batch
    batches, u_batches = batches_of(observations, controls, b)
    plain.reset()
    infos = [plain.filter(obs, u)[1] for obs, u in zip(observations, controls, strict=True)]
    plain.reset()
    batch_infos = [plain.filter_batch(obs, u)[1] for obs, u in zip(batches, u_batches, strict=True)]
    layered.reset()
    searched = [layered.filter(obs, u)[1].backup_replaced for obs, u in zip(observations, controls, strict=True)]

    data = {False: (observations, controls), True: (batches, u_batches)}

    def run(sf: SafetyFilter, batched: bool) -> None:
        filter_all(sf, *data[batched], batched=batched)

    rows = []
    share = float(np.mean(searched))
    for batched, per, label in ((False, 1e3 / len(observations), "single"),
                                (True, 1e3 / (len(batches) * b), f"batch of {b}, per env")):
        t_plain = best_of(args.repeats, lambda batched=batched: run(plain, batched)) * per
        t_full = best_of(args.repeats, lambda batched=batched: run(layered, batched)) * per
        items, item_infos = (batches, batch_infos) if batched else (observations, infos)
        t_check = best_of(args.repeats, lambda items=items, item_infos=item_infos, batched=batched: check_only(
            layered, items, item_infos, batched)) * per
        search = (t_full - t_plain - t_check) / share if share > 0 and not batched else float("nan")
        rows.append(f"| {n} | {label} | {t_plain:.4f} | {t_full:.4f} | {t_full - t_plain:.4f} | {t_check:.4f} "
                    f"| {share:.1%} | {search:.2f} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Time and print."""
    parser = bench_parser(__doc__.split("\n\n")[0], [20])
    args = parser.parse_args(argv)
    header = ["N", "mode", "calibrated step [ms]", "backup step [ms]", "added [ms]", "horizon check [ms]",
              "steps searched", "mean search [ms]"]
    return print_table(header, args.obstacles, lambda n: time_cells(n, args))


if __name__ == "__main__":
    raise SystemExit(main())
