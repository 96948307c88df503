"""Reproduce the paper's evaluation (Tables I and II, Figure 3) or run any sweep, on seeded configurations.

Every method runs on the same seeded configurations (configuration i of a seed range is
``reset(seed=base + i)``: the same obstacles, goals, speeds, radii and noise sequence for every method).
Writes, under ``--out``: ``records.csv`` (one row per episode, keyed by a content hash; reruns reuse
matching rows and say how many), ``table1.md``, ``table2.md``, ``figure3.md`` and their PNGs (deploy
protocol: ``*_deploy.*``). A table that would replace a larger one is refused unless ``--allow-partial``.

    crowd-cvar-benchmark --quick                                          # 30 configurations, Table I
    crowd-cvar-benchmark --experiments table1 table2 --configs 120 --out docs/results
    crowd-cvar-benchmark --experiments table1 --protocol deploy --seeds test
    crowd-cvar-benchmark --sweep sweeps/figure3.toml --out docs/results
    crowd-cvar-benchmark --sweep sweeps/figure3.toml --backend dask --address tcp://scheduler:8786
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from crowd_bench.cli import HelpFormatter, add_run_options, check_run_options, resolved, run_cli
from crowd_bench.engine import Engine
from crowd_bench.experiments import experiment_specs, write_experiment
from crowd_bench.harness import Outcomes, execute
from crowd_bench.methods import METHODS, Method, split_available
from crowd_bench.paper import EXPERIMENTS
from crowd_bench.seeds import seed_range
from crowd_bench.store import PartialTableError, check_table
from crowd_bench.sweep import load_sweep, run_sweep


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``crowd-cvar-benchmark``."""
    parser = argparse.ArgumentParser(prog="crowd-cvar-benchmark", description=__doc__, formatter_class=HelpFormatter,
                                     epilog="methods: " + "; ".join(METHODS))
    what = parser.add_argument_group("what to run")
    what.add_argument("--experiments", nargs="+", choices=list(EXPERIMENTS), default=None,
                      help="the paper's experiments (default: table1)")
    what.add_argument("--sweep", type=Path, default=None, help="a sweep file (TOML) instead of --experiments")
    what.add_argument("--methods", nargs="+", default=None, help="only these method names (see the list below)")
    what.add_argument("--quick", action="store_true", help="Table I on 30 configurations into out/quick")
    what.add_argument("--allow-partial", action="store_true",
                      help="let a table replace one that holds more episodes or rows")
    what.add_argument("--overwrite", action="store_true",
                      help="let a sweep summary replace one that holds more episodes or rows")
    add_run_options(parser, out="out/benchmark")
    return parser


def main(argv: list[str] | None = None) -> Outcomes:
    """Entry point of ``crowd-cvar-benchmark``; returns the run's records."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        args.experiments, args.configs, args.out = ["table1"], 30, Path("out/quick")
    engine = check_run_options(parser, args)
    for name in args.methods or []:
        if name not in METHODS:
            parser.error(f"unknown method {name!r}; valid names: {list(METHODS)}")
    if args.sweep is not None:
        return _main_sweep(parser, args, engine)
    return _main_experiments(parser, args, engine)


def _main_sweep(parser: argparse.ArgumentParser, args: argparse.Namespace, engine: Engine) -> Outcomes:
    """``--sweep FILE``: validate the file against the other options, then run it."""
    if args.experiments is not None or args.quick:
        parser.error("--sweep replaces --experiments and --quick; give one of them")
    if not args.sweep.is_file():
        parser.error(f"--sweep: no such file {args.sweep}")
    try:
        sweep = load_sweep(args.sweep)
    except ValueError as err:
        parser.error(f"--sweep {args.sweep}: {err}")
    if args.methods is not None and not set(args.methods) & set(sweep.methods):
        parser.error(f"--methods {args.methods}: none of them is in the sweep's methods {list(sweep.methods)}")
    return run_sweep(sweep, args, engine)


def _main_experiments(parser: argparse.ArgumentParser, args: argparse.Namespace, engine: Engine) -> Outcomes:
    """``--experiments`` (default Table I): plan the episodes, refuse shrinking tables, run, write the reports."""
    choice = resolved(args)
    configs, seeds_name, protocol = choice.configs, choice.seeds, choice.protocol
    seeds = seed_range(seeds_name, configs)
    plan: dict[str, list[Method]] = {}
    skipped: dict[str, str] = {}
    for name in args.experiments or ["table1"]:
        exp = EXPERIMENTS[name]
        found = split_available([m for m in exp.methods if args.methods is None or m in args.methods])
        plan[name], skipped = found.methods, {**skipped, **found.skipped}
    for name, reason in skipped.items():
        print(f"note: {name} row skipped ({reason})")
    every = [s for name, methods in plan.items() for s in experiment_specs(EXPERIMENTS[name], methods, seeds, protocol)]
    specs = list({s.key: s for s in every}.values())  # Proposed is in Table I and Table II: run it once
    for name, methods in plan.items():
        exp = EXPERIMENTS[name]
        try:
            check_table(args.out / f"{exp.report_stem(protocol)}.md", configs, len(methods) * len(exp.settings),
                        args.allow_partial)
        except PartialTableError as err:
            parser.error(str(err))
    print(f"{len(specs)} episodes: {', '.join(plan)}; {configs} configurations (seeds "
          f"{seeds_name}); {protocol.value} protocol")
    outcomes = execute(specs, args.out, engine, args.retry_failed, not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, methods in plan.items():
        exp = EXPERIMENTS[name]
        if not methods:
            print(f"note: nothing to report for {name} (no method of it can run here)")
            continue
        wanted = {s.key for s in experiment_specs(exp, methods, seeds, protocol)}
        text = write_experiment(exp, [r for r in outcomes.records if r.key in wanted], [m.name for m in methods],
                                args.out, seeds_name, protocol, args.allow_partial)
        print(f"\n{exp.title} ({protocol.value} protocol)\n{text}")
    print(f"outputs in {args.out}/")
    return outcomes


def cli() -> int:
    """Console entry point: run :func:`main` on ``sys.argv``; errors while running are one line (exit 2)."""
    return run_cli("crowd-cvar-benchmark", main)


if __name__ == "__main__":
    sys.exit(cli())
