"""Per-step cost of the certified backup horizon (:mod:`safety_filter.backup`) at 20 obstacles.

    python -m scripts.bench_backup                     # 20 obstacles, single steps and batches of 64
    python -m scripts.bench_backup --obstacles 10 20 --steps 200 --batch 16
    python -m scripts.bench_backup --clock cpu        # process CPU time: steadier than wall time on a shared machine
    python -m scripts.bench_backup --escape --obstacles 5 20 --steps 1500   # the steps that run the wide escape

Observations come from seeded go-to-goal rollouts of "Proposed (backup)" (sigma 0, reset on termination). Per
obstacle count it runs, ``--repeats`` times in turn, the filter steps of "Proposed (calibrated)" and of
"Proposed (backup)" (the same preset with the layer) on the same observations, single steps and in batches of
``--batch`` envs, and prints medians per step (per env in batches): the two steps, the layer's added cost (the time
inside :func:`safety_filter.backup.apply` / ``apply_batch``, timed in the layered run) and its two parts, the
horizon check (:func:`safety_filter.backup.check`, on every step with obstacles in range) and the search
(:func:`safety_filter.backup.escape`, on the steps whose engine control fails the check; in a batch with
:func:`safety_filter.backup.batch_given`, which builds the inputs of all its searching envs at once), of which the
Python that builds the search inputs (:func:`safety_filter.backup.search_inputs` and ``batch_given``; the rest is
the compiled search and the report), with the share of steps that search (in batches also the mean number of
searching envs per batch step) and the mean cost of one search. The issue's target: <= 0.15 ms added per single
step, <= 0.03 ms per env in batches. The escape preset "Proposed (backup, escape)" runs in the same turns on the
same observations (its step per observation, single and batched).

``--escape``: the steps that run the wide escape (:func:`safety_filter.backup.wide_escape`). Observations come from
``--steps`` steps of rollouts behind "Proposed (backup, escape)"; every wide escape they run is recorded with its
inputs and timed ``--repeats`` times in turn on the numpy reference and on the compiled kernel (checking that both
return the same escape), next to the regular compiled search of the same step (:func:`safety_filter.backup.
escape_compiled`); medians and the largest of the per-escape medians, per call [ms].
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import numpy as np

from safety_filter import SafetyFilter, backup
from scripts.bench_common import CLOCKS, batches_of, bench_parser, filter_all, print_table, rollout

TIMED = ("apply", "apply_batch", "check", "escape", "wide_escape", "batch_given", "search_inputs")
"""The layer's functions whose wall time the layered run adds up."""




class LayerTimer:
    """Adds up the time of the layer's functions (:data:`TIMED`) on ``clock`` while installed; counts the calls."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.total = dict.fromkeys(TIMED, 0.0)
        self.calls = dict.fromkeys(TIMED, 0)
        self._originals: dict[str, Callable[..., Any]] = {}

    def _wrap(self, name: str) -> Callable[..., Any]:
        inner = self._originals[name]

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = self.clock()
            try:
                return inner(*args, **kwargs)
            finally:
                self.total[name] += self.clock() - t0
                self.calls[name] += 1

        return timed

    def __enter__(self) -> LayerTimer:
        for name in TIMED:
            self._originals[name] = getattr(backup, name)
            setattr(backup, name, self._wrap(name))
        return self

    def __exit__(self, *exc: object) -> None:
        for name, fn in self._originals.items():
            setattr(backup, name, fn)


def time_cells(n: int, args: argparse.Namespace) -> list[str]:
    """The table rows of ``n`` obstacles: single steps, then batches (per env)."""
    observations, controls = rollout(n, args.steps, args.seed, "Proposed (backup)")
    plain = SafetyFilter("Proposed (calibrated)")
    layered = SafetyFilter("Proposed (backup)")
    wide = SafetyFilter("Proposed (backup, escape)")
    for sf in (plain, layered, wide):  # compile and warm up
        sf.filter(observations[0], controls[0])
    b = args.batch
    batches, u_batches = batches_of(observations, controls, b)
    data = {False: (observations, controls), True: (batches, u_batches)}
    rows = []
    for batched, per, label in ((False, 1e3 / len(observations), "single"),
                                (True, 1e3 / (len(batches) * b), f"batch of {b}, per env")):
        cells: dict[str, list[float]] = {key: [] for key in ("plain", "full", "added", "check", "search", "setup",
                                                             "one", "escape")}
        share = float("nan")
        clock = CLOCKS[args.clock]
        for _ in range(args.repeats):
            t0 = clock()
            filter_all(plain, *data[batched], batched=batched)
            t1 = clock()
            with LayerTimer(clock) as timer:
                filter_all(layered, *data[batched], batched=batched)
            t2 = clock()
            filter_all(wide, *data[batched], batched=batched)
            cells["escape"].append((clock() - t2) * per)
            cells["plain"].append((t1 - t0) * per)
            cells["full"].append((t2 - t1) * per)
            cells["added"].append(timer.total["apply_batch" if batched else "apply"] * per)
            cells["check"].append(timer.total["check"] * per)
            search = timer.total["escape"] + timer.total["batch_given"]  # a batch builds its envs' inputs at once
            cells["search"].append(search * per)
            cells["setup"].append((timer.total["search_inputs"] + timer.total["batch_given"]) * per)
            share = timer.calls["escape"] / (len(batches) * b if batched else len(observations))
            cells["one"].append(1e3 * search / max(timer.calls["escape"], 1))
        med = {key: float(np.median(values)) for key, values in cells.items()}
        searching = f"{share:.1%}" + (f" ({share * b:.1f} per batch)" if batched else "")
        rows.append(f"| {n} | {label} | {med['plain']:.4f} | {med['full']:.4f} | {med['added']:.4f} "
                    f"| {med['check']:.4f} | {med['search']:.4f} | {med['setup']:.4f} | {searching} "
                    f"| {med['one']:.2f} | {med['escape']:.4f} |")
    return rows


def same_escape(a: backup.Escape, b: backup.Escape) -> bool:
    """Every field of the two escapes equal, to the bit."""
    return all(np.array_equal(getattr(a, name), getattr(b, name)) for name in a.__dataclass_fields__)


def escape_steps(n: int, args: argparse.Namespace) -> list[tuple[Any, Any, Any]]:
    """``(filter, settings, inputs)`` of every wide escape the rollouts behind the escape preset run."""
    calls = []
    original = backup.wide_escape

    def record(sf: Any, settings: Any, inputs: Any, compiled: bool | None = None) -> Any:
        calls.append((sf, settings, inputs))
        return original(sf, settings, inputs, compiled)

    backup.wide_escape = record
    try:
        rollout(n, args.steps, args.seed, "Proposed (backup, escape)")
    finally:
        backup.wide_escape = original
    return calls


def escape_cells(n: int, args: argparse.Namespace) -> list[str]:
    """The row of ``n`` obstacles of the ``--escape`` table."""
    calls = escape_steps(n, args)
    if not calls:
        return [f"| {n} | 0 | | | | | |"]
    clock = CLOCKS[args.clock]
    fns = {"numpy": backup.wide_escape_reference, "compiled": backup.wide_escape_compiled,
           "search": backup.escape_compiled}
    times: dict[str, np.ndarray] = {key: np.empty((len(calls), args.repeats)) for key in fns}
    for r in range(args.repeats):
        for c, (sf, settings, inputs) in enumerate(calls):
            for key, fn in fns.items():
                t0 = clock()
                out = fn(sf, settings, inputs)
                times[key][c, r] = clock() - t0
                if key == "compiled" and not same_escape(out, backup.wide_escape_reference(sf, settings, inputs)):
                    raise AssertionError(f"the compiled wide escape differs from the numpy one at {n} obstacles")
    per_call = {key: 1e3 * np.median(value, axis=1) for key, value in times.items()}
    med = {key: float(np.median(value)) for key, value in per_call.items()}
    return [f"| {n} | {len(calls)} | {med['numpy']:.2f} | {med['compiled']:.3f} | {per_call['compiled'].max():.2f} "
            f"| {med['search']:.3f} | {med['numpy'] / med['compiled']:.0f}x |"]


def main(argv: list[str] | None = None) -> int:
    """Time and print."""
    parser = bench_parser(__doc__.split("\n\n")[0], [20])
    parser.set_defaults(repeats=7)
    parser.add_argument("--clock", choices=list(CLOCKS), default="wall", help="wall time or process CPU time")
    parser.add_argument("--escape", action="store_true", help="time the steps that run the wide escape")
    args = parser.parse_args(argv)
    if args.escape:
        header = ["N", "wide escapes", "numpy escape [ms]", "compiled escape [ms]", "compiled, largest [ms]",
                  "regular search [ms]", "speed-up"]
        return print_table(header, args.obstacles, lambda n: escape_cells(n, args))
    header = ["N", "mode", "calibrated step [ms]", "backup step [ms]", "added [ms]", "of which horizon check [ms]",
              "of which search [ms]", "of which search inputs [ms]", "steps searched", "mean search [ms]",
              "escape preset step [ms]"]
    return print_table(header, args.obstacles, lambda n: time_cells(n, args))


if __name__ == "__main__":
    raise SystemExit(main())
