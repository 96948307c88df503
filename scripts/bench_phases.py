r"""Where the CPU time of the paper benchmark's lockstep tasks goes: per method, per phase, in one process.

    python -m scripts.bench_phases --configs 16                       # every method of Tables I, II and Figure 3
    python -m scripts.bench_phases --configs 64 --settings "noise_std=0.05;num_obstacles=5" \
        "noise_std=0.0;num_obstacles=20" "noise_std=0.15;num_obstacles=15" --out out/phases/records.csv

Plans the episodes of ``--experiments`` (default: Tables I and II and Figure 3, paper seeds and protocol, as
``crowd-cvar-benchmark --experiments table1 table2 fig3`` does), keeps the settings named by ``--settings`` (the
records' ``settings`` labels; default all) and the methods whose name contains ``--match``, cuts them into the
engine's tasks (:func:`crowd_bench.engine.batches`, ``4 * --vector-envs`` episodes) and runs each task as a worker
would (:func:`crowd_bench.engine.run_task`, lockstep), after the worker's warm-up. Each task's process CPU time
[s] is split by timers around the public calls of the phases (inclusive; "glue" is the rest):

* policy: the policies' ``act`` / ``act_batch``;
* filter: ``SafetyFilter.filter_batch``, and inside it the batch input (``engines.batch_input``), the compiled
  kernels' entries and the reference engine's steps (``SafetyFilter.decide_reference``);
* env: the vector env's ``step`` and ``reset``; build: the method's env, filter and policy (``build``, the vector
  env's construction);
* glue: the lockstep loop itself (the unit maps, the tallies, the records).

Prints one row per method (rows by CPU time) with its steps, then the total and the total per scene step [us].
``--out`` writes the records (``records.csv`` layout) for ``python -m scripts.compare_records``. The timers cost
about a microsecond per call; CPU time is the steadier figure on a shared machine.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

PHASES = ("policy", "filter", "f_input", "f_kernel", "f_reference", "env", "build", "glue")
"""Columns of the table (the ``f_`` ones are parts of ``filter``)."""
TOP = ("policy", "filter", "env", "build")
"""The phases that do not nest; ``glue`` is a task's time outside them."""


def _targets() -> list[tuple[Any, str, str]]:
    """(owner, attribute, phase) of every timed call; raises AttributeError naming a target its owner lacks."""
    import gymnasium as gym

    import crowd_bench.vector_runner as runner
    from agents.nominal import GoToGoal
    from agents.orca import OrcaPolicy
    from crowd_gym.vector_env import CrowdNavVectorEnv
    from safety_filter import engines, kernels
    from safety_filter.filter import SafetyFilter

    out: list[tuple[Any, str, str]] = [(runner, "build", "build"), (gym, "make_vec", "build"),
                                       (CrowdNavVectorEnv, "step", "env"), (CrowdNavVectorEnv, "reset", "env"),
                                       (SafetyFilter, "filter_batch", "filter"),
                                       (SafetyFilter, "decide_reference", "f_reference"),
                                       (engines, "batch_input", "f_input")]
    for name in ("paper", "sound_entry"):
        out.append((kernels.module(name), "decide", "f_kernel"))
    out += [(GoToGoal, "act", "policy"), (GoToGoal, "act_batch", "policy"), (OrcaPolicy, "act", "policy")]
    try:
        from agents.rl import SB3Policy
    except ImportError:  # no torch: no RL rows
        pass
    else:
        out += [(SB3Policy, name, "policy") for name in ("act", "act_batch")]
    missing = [f"{getattr(owner, '__name__', owner)}.{attr}" for owner, attr, _ in out if attr not in vars(owner)]
    if missing:
        raise AttributeError(f"scripts.bench_phases times {', '.join(missing)}, which its owner does not define "
                             "(renamed or moved?): update the timing targets")
    return out


@contextlib.contextmanager
def timed(spent: dict[str, float]) -> Iterator[None]:
    """Within: every call of :func:`_targets` adds its CPU time [s] to ``spent[phase]`` (outermost calls only)."""
    depth: dict[str, int] = defaultdict(int)
    targets = _targets()
    originals = [(owner, attr, vars(owner)[attr]) for owner, attr, _ in targets]

    def wrap(fn: Callable, phase: str) -> Callable:
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> Any:
            depth[phase] += 1
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                depth[phase] -= 1
                if not depth[phase]:  # act calling act_batch, a reference step inside another: counted once
                    spent[phase] += time.process_time() - t0
        return inner

    try:
        for (owner, attr, phase), (_, _, fn) in zip(targets, originals, strict=True):
            setattr(owner, attr, wrap(fn, phase))
        yield
    finally:
        for owner, attr, fn in originals:
            setattr(owner, attr, fn)


def plan(experiments: list[str], configs: int, settings: list[str] | None, match: str | None) -> list:
    """The benchmark's unique episode specs, in the engine's order, restricted to ``settings`` and ``match``."""
    from crowd_bench.experiments import experiment_specs
    from crowd_bench.methods import split_available
    from crowd_bench.paper import EXPERIMENTS
    from crowd_bench.schema import Protocol
    from crowd_bench.seeds import seed_range

    seeds = seed_range("paper", configs)
    every = []
    for name in experiments:
        exp = EXPERIMENTS[name]
        found = split_available([m for m in exp.methods if match is None or match in m])
        every += experiment_specs(exp, found.methods, seeds, Protocol.PAPER)
    specs = [s for s in {s.key: s for s in every}.values() if settings is None or s.label in settings]
    return sorted(specs, key=lambda s: (s.method.name, s.label, s.protocol.value, s.seed))


def run(specs: list, vector_envs: int) -> tuple[dict[str, dict[str, float]], dict[str, int], list]:
    """Every task of ``specs``: per method, CPU time [s] by phase (and "total"), steps, and the records."""
    from crowd_bench.engine import batches, run_task, warm_up

    warm_up()
    times: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    steps: dict[str, int] = defaultdict(int)
    records = []
    for task in batches(specs, 4 * vector_envs):
        spent: dict[str, float] = defaultdict(float)
        t0 = time.process_time()
        with timed(spent):
            out = run_task(task, vector_envs)
        row = times[task[0].method.name]
        row["total"] += time.process_time() - t0
        for phase, value in spent.items():
            row[phase] += value
        steps[task[0].method.name] += sum(r.steps for r in out)
        records += out
    for row in times.values():
        row["glue"] = row["total"] - sum(row[p] for p in TOP)
    return times, steps, records


def table(times: dict[str, dict[str, float]], steps: dict[str, int]) -> str:
    """The printed table: one row per method, the total, and the total per scene step [us]."""
    head = f"{'method':<44} | {'steps':>7} | {'CPU [s]':>7} | " + " | ".join(f"{p:>11}" for p in PHASES)
    lines = [head]
    for name in sorted(times, key=lambda n: -times[n]["total"]):
        row = times[name]
        lines.append(f"{name:<44} | {steps[name]:>7} | {row['total']:>7.2f} | "
                     + " | ".join(f"{row[p]:>11.2f}" for p in PHASES))
    total = {p: sum(times[n][p] for n in times) for p in ("total", *PHASES)}
    count = sum(steps.values())
    lines.append(f"{'total':<44} | {count:>7} | {total['total']:>7.2f} | "
                 + " | ".join(f"{total[p]:>11.2f}" for p in PHASES))
    lines.append(f"{'per scene step [us]':<44} | {'':>7} | {1e6 * total['total'] / max(count, 1):>7.1f} | "
                 + " | ".join(f"{1e6 * total[p] / max(count, 1):>11.1f}" for p in PHASES))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, run, print the table (and write the records with ``--out``)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiments", nargs="+", default=["table1", "table2", "fig3"])
    parser.add_argument("--configs", type=int, default=16, help="seeded configurations per method and setting")
    parser.add_argument("--settings", nargs="+", default=None, help="only these settings labels")
    parser.add_argument("--match", default=None, help="only the methods whose name contains this text")
    parser.add_argument("--vector-envs", type=int, default=16, help="scenes in lockstep (default 16)")
    parser.add_argument("--out", type=Path, default=None, help="write the records here (csv)")
    args = parser.parse_args(argv)
    specs = plan(args.experiments, args.configs, args.settings, args.match)
    if not specs:
        parser.error("no episode left: check --settings and --match")
    times, steps, records = run(specs, args.vector_envs)
    print(f"{len(records)} episodes, {args.vector_envs} scenes in lockstep, process CPU time [s]")
    print(table(times, steps))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        rows = [dataclasses.asdict(r) for r in records]
        with open(args.out, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
