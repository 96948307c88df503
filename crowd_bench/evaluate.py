"""Evaluate one policy, with or without a safety-filter preset, on the benchmark's seeded protocol.

    crowd-cvar-evaluate --policy nominal --filter Proposed --configs 120
    crowd-cvar-evaluate --policy crowdnav++ --noise-std 0.0 --configs 120 --seeds test
    crowd-cvar-evaluate --policy orca --robot holonomic
    crowd-cvar-evaluate --policy path/to/model.zip --filter "CVaR(Dist) beta=0.99" --protocol deploy
    crowd-cvar-evaluate --filter Proposed --filter-option h_k_obstacle=current --filter-option linearization_restarts=0

Prints SR, FR, CR and the timeout rate with their 95% Wilson intervals, ATL, ATT, the per-step compute
time and (deploy protocol) the infeasible-step, certified-step, deadlock and fallback-contact rates;
writes the episode records to ``OUT/records.csv`` (a rerun reuses the records whose key matches).
"""

from __future__ import annotations

import argparse

from crowd_bench.cli import HelpFormatter, add_run_options, check_run_options, key_value, resolved
from crowd_bench.harness import execute
from crowd_bench.methods import POLICIES, ROBOTS, Method, unavailable_reason
from crowd_bench.metrics import Metrics, aggregate
from crowd_bench.reports import ACCOUNTING_COLUMNS, accounting_metrics, fmt, fmt_metric, fmt_rate
from crowd_bench.runner import EpisodeSpec
from crowd_bench.schema import Protocol
from crowd_bench.seeds import seed_range


def summary(m: Metrics, protocol: Protocol) -> str:
    """The metrics as printed lines (collision, freeze and coverage accounting where the records have it)."""
    text = (f"  SR {fmt_rate(m.sr)}  FR {fmt_rate(m.fr)}  CR {fmt_rate(m.cr)}  timeout {fmt_rate(m.timeout)}\n"
            f"  ATL {fmt(m.atl)} m  ATT {fmt(m.att)} s  step {fmt(m.step_ms_mean, 2)} ms (p95 {fmt(m.step_ms_p95, 2)})")
    if protocol is Protocol.DEPLOY:
        text += (f"\n  infeasible steps {fmt_rate(m.infeasible_steps)}  certified steps {fmt_rate(m.certified_steps)}"
                 f"  deadlock episodes {fmt_rate(m.deadlock)}  fallback contacts {fmt_rate(m.fallback_contact)}")
    extras = accounting_metrics([m])
    if extras:
        text += "\n  " + "  ".join(f"{ACCOUNTING_COLUMNS[k]} {fmt_metric(m, k)}" for k in extras)
    if m.failed:
        text += f"\n  {m.failed} failed episodes (see records.csv; rerun with --retry-failed)"
    return text


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``crowd-cvar-evaluate``."""
    from safety_filter import PRESETS

    parser = argparse.ArgumentParser(prog="crowd-cvar-evaluate", description=__doc__, formatter_class=HelpFormatter,
                                     epilog="filter presets: " + "; ".join(PRESETS))
    parser.add_argument("--policy", default="nominal", help=f"{' | '.join(POLICIES)} | path of a trained model zip")
    parser.add_argument("--filter", default=None, help="a safety_filter preset name (default: no filter)")
    parser.add_argument("--filter-option", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                        help="override a FilterConfig field of the preset (repeatable)")
    parser.add_argument("--robot", default=None, choices=ROBOTS,
                        help="robot model (default: holonomic for orca, else double integrator)")
    parser.add_argument("--num-obstacles", type=int, default=5, help="obstacles N")
    parser.add_argument("--noise-std", type=float, default=0.05, help="sigma [m]")
    parser.add_argument("--scenario", default="circle_crossing", choices=["circle_crossing", "square_crossing"],
                        help="crossing scenario")
    parser.add_argument("--env", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                        help="any other CrowdNavConfig override (repeatable)")
    add_run_options(parser, out="out/evaluate")
    return parser


def main(argv: list[str] | None = None) -> Metrics:
    """Entry point of ``crowd-cvar-evaluate``; returns the aggregate."""
    parser = build_parser()
    args = parser.parse_args(argv)
    engine = check_run_options(parser, args)
    choice = resolved(args)
    configs, seeds_name, protocol = choice.configs, choice.seeds, choice.protocol
    robot = args.robot or ("holonomic" if args.policy == "orca" else "double_integrator")
    if args.filter_option and not args.filter:
        parser.error("--filter-option needs --filter")
    options = tuple(sorted(args.filter_option))
    name = args.policy + (f" + {args.filter}" if args.filter else "")
    name += "".join(f" [{k}={v}]" for k, v in options)
    settings = {"num_obstacles": args.num_obstacles, "noise_std": args.noise_std, "scenario": args.scenario,
                **dict(args.env)}
    try:
        method = Method(name, args.policy, args.filter, robot, options)
        method.filter_config()  # fail early, with the list of valid fields
        specs = [EpisodeSpec.make(method, settings, s, protocol) for s in seed_range(seeds_name, configs)]
        specs[0].env_config()
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    reason = unavailable_reason(method)
    if reason:
        parser.error(f"{name} {reason}")
    outcomes = execute(specs, args.out, engine, args.retry_failed, not args.no_progress)
    m = aggregate(outcomes.records)
    print(f"{name} on {settings} over {m.episodes} configurations (seeds {seeds_name}), {protocol.value} protocol:")
    print(summary(m, protocol))
    print(f"records in {args.out / 'records.csv'}")
    return m


def cli() -> int:
    """Console entry point: run :func:`main` on ``sys.argv`` and exit 0 (its return value is for callers in Python)."""
    main()
    return 0


if __name__ == "__main__":
    main()
