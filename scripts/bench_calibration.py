"""Per-step cost of the online calibration against the filter step it serves.

    python -m scripts.bench_calibration                      # 5 and 20 obstacles, single steps and batches of 64
    python -m scripts.bench_calibration --obstacles 20 --steps 100 --batch 16

Observations come from seeded go-to-goal rollouts (sigma 0). Per obstacle count it times, best of
``--repeats``: the calibration alone (:func:`safety_filter.calibration.calibrate_observation`, a batch of one),
the filter step of "Proposed (sound)" on the same observations, and the filter step of
"Proposed (calibrated)" (calibration included); then the same in batches of ``--batch`` envs per env. It prints
the calibration's share of the filter step (the issue's target: <= 10%).
"""

from __future__ import annotations

import argparse

from safety_filter import SafetyFilter
from safety_filter.calibration import CalibrationSettings, Calibrator, calibrate_observation
from scripts.bench_common import batches_of, bench_parser, best_of, filter_all, print_table, rollout


def time_cells(n: int, args: argparse.Namespace) -> list[str]:
    """The table rows of ``n`` obstacles: single steps, then batches (per env)."""
    observations, controls = rollout(n, args.steps, args.seed, "Proposed (sound)")
    plain = SafetyFilter("Proposed (sound)")
    calibrated = SafetyFilter("Proposed (calibrated)")
    settings = CalibrationSettings.from_config(calibrated.config)
    for sf in (plain, calibrated):  # compile and warm up
        sf.filter(observations[0], controls[0])
    b = args.batch
    batches, u_batches = batches_of(observations, controls, b)

    def calibrate(items: list[dict], batched: bool) -> None:
        cal = Calibrator(settings)
        for obs in items:
            calibrate_observation(cal, obs, batched=batched)

    data = {False: (observations, controls), True: (batches, u_batches)}

    def run(sf: SafetyFilter, batched: bool) -> None:
        filter_all(sf, *data[batched], batched=batched)

    rows = []
    for batched, per, label in ((False, 1e3 / len(observations), "single"),
                                (True, 1e3 / (len(batches) * b), f"batch of {b}, per env")):
        items = batches if batched else observations
        t_cal = best_of(args.repeats, lambda items=items, batched=batched: calibrate(items, batched)) * per
        t_plain = best_of(args.repeats, lambda batched=batched: run(plain, batched)) * per
        t_full = best_of(args.repeats, lambda batched=batched: run(calibrated, batched)) * per
        rows.append(f"| {n} | {label} | {t_cal:.4f} | {t_plain:.4f} | {t_full:.4f} | {t_cal / t_plain:.1%} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    """Time and print."""
    parser = bench_parser(__doc__.split("\n\n")[0], [5, 20])
    args = parser.parse_args(argv)
    header = ["N", "mode", "calibration [ms/step]", "sound step [ms/step]", "calibrated step [ms/step]", "share"]
    return print_table(header, args.obstacles, lambda n: time_cells(n, args))


if __name__ == "__main__":
    raise SystemExit(main())
