"""Evaluate one policy, with or without a safety-filter preset, on the benchmark's seeded protocol.

    crowd-cvar-evaluate --policy nominal --filter default --protocol deploy --configs 30
    crowd-cvar-evaluate --policy nominal --filter Proposed --configs 120
    crowd-cvar-evaluate --policy crowdnav++ --noise-std 0.0 --configs 120 --seeds test
    crowd-cvar-evaluate --policy orca --robot holonomic
    crowd-cvar-evaluate --policy path/to/model.zip --filter "CVaR(Dist) beta=0.99" --protocol deploy
    crowd-cvar-evaluate --filter Proposed --filter-option h_k_obstacle=current --filter-option linearization_restarts=0

Prints SR, FR, CR and the timeout rate with their 95% Wilson intervals, ATL, ATT, the per-step compute
time and (deploy protocol) the infeasible-step, certified-step, deadlock and fallback-contact rates;
writes the episode records to ``OUT/records.csv`` (a rerun reuses the records whose key matches).

A trained policy describes itself: the robot model and limits it was trained with are read from the
metadata json beside its zip and used for the env (``--robot`` and ``--env max_speed=...`` may
repeat them, not contradict them). The command exits with status 1 when every episode failed.
"""

from __future__ import annotations

import argparse
import sys

from crowd_bench.cli import HelpFormatter, add_run_options, check_run_options, key_value, resolved, run_cli
from crowd_bench.harness import execute
from crowd_bench.methods import POLICIES, ROBOTS, Method, policy_path, unavailable_reason
from crowd_bench.metrics import Metrics, aggregate
from crowd_bench.reports import ACCOUNTING_COLUMNS, accounting_metrics, fmt, fmt_metric, fmt_rate
from crowd_bench.runner import EpisodeSpec
from crowd_bench.schema import Protocol
from crowd_bench.seeds import seed_range

DEFAULT_FILTER = "default"
"""``--filter default`` stands for :data:`safety_filter.DEFAULT_PRESET`, the wrappers' default preset."""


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
    parser.add_argument("--filter", default=None,
                        help=f"a safety_filter preset name, or {DEFAULT_FILTER!r} for safety_filter.DEFAULT_PRESET "
                             "(default: no filter)")
    parser.add_argument("--filter-option", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                        help="override a FilterConfig field of the preset (repeatable)")
    parser.add_argument("--robot", default=None, choices=ROBOTS,
                        help="robot model (default: a trained policy's own, from its metadata json; holonomic for "
                             "orca; else double integrator)")
    parser.add_argument("--num-obstacles", type=int, default=5, help="obstacles N")
    parser.add_argument("--noise-std", type=float, default=0.05, help="sigma [m]")
    parser.add_argument("--scenario", default="circle_crossing", choices=["circle_crossing", "square_crossing"],
                        help="crossing scenario")
    parser.add_argument("--env", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                        help="any other CrowdNavConfig override (repeatable)")
    add_run_options(parser, out="out/evaluate")
    return parser


def weights_env(policy: str) -> dict[str, object]:
    """The ``CrowdNavConfig`` overrides a trained policy's metadata json states (robot, limits); {} otherwise.

    Raises:
        ValueError: ``--policy`` names a model file that does not exist, or an unreadable json.
    """
    if policy in ("nominal", "orca"):
        return {}
    try:
        from agents.metadata import read_metadata, training_env

        path = policy_path(policy)
    except ImportError:  # no rl extra: unavailable_reason says so
        return {}
    except FileNotFoundError as err:
        raise ValueError(f"--policy {policy}: {err}") from None
    if not path.is_file():
        raise ValueError(f"--policy {policy}: no model at {path}")
    return training_env(read_metadata(path))


def robot_and_env(parser: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str, tuple]:
    """The robot model and the method's env options: the command line's, checked against the weights' json."""
    try:
        trained = weights_env(args.policy)
    except ValueError as err:
        parser.error(str(err))
    robot = args.robot or str(trained.get("robot") or ("holonomic" if args.policy == "orca" else "double_integrator"))
    given = {"robot": robot, **dict(args.env)}
    for name, value in trained.items():
        if name in given and given[name] != value:
            option = "--robot" if name == "robot" else f"--env {name}=..."
            parser.error(f"{option}: the policy {args.policy} was trained with {name}={value!r} (its metadata json), "
                         f"not {given[name]!r}; leave the option out to use the policy's own")
    return robot, tuple((k, v) for k, v in trained.items() if k != "robot")


def main(argv: list[str] | None = None) -> Metrics:
    """Entry point of ``crowd-cvar-evaluate``; returns the aggregate."""
    parser = build_parser()
    args = parser.parse_args(argv)
    engine = check_run_options(parser, args)
    choice = resolved(args)
    configs, seeds_name, protocol = choice.configs, choice.seeds, choice.protocol
    robot, env_options = robot_and_env(parser, args)
    if args.filter == DEFAULT_FILTER:
        from safety_filter import DEFAULT_PRESET

        args.filter = DEFAULT_PRESET
    if args.filter_option and not args.filter:
        parser.error("--filter-option needs --filter")
    options = tuple(sorted(args.filter_option))
    name = args.policy + (f" + {args.filter}" if args.filter else "")
    name += "".join(f" [{k}={v}]" for k, v in options)
    settings = {"num_obstacles": args.num_obstacles, "noise_std": args.noise_std, "scenario": args.scenario,
                **dict(args.env)}
    try:
        method = Method(name, args.policy, args.filter, robot, options, env_options)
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


def exit_status(m: Metrics) -> int:
    """0 when some episode ran to its end, 1 when every episode failed (nothing was measured; says so on stderr)."""
    if getattr(m, "failed", 0) and not getattr(m, "episodes", 0):
        print(f"crowd-cvar-evaluate: error: every one of the {m.failed} episodes failed, nothing was measured "
              "(the errors are printed above and stored in records.csv)", file=sys.stderr)
        return 1
    return 0


def cli() -> int:
    """Console entry point: run :func:`main` on ``sys.argv``; exit 1 when every episode failed, else 0."""
    return run_cli("crowd-cvar-evaluate", main, exit_status)


if __name__ == "__main__":
    sys.exit(cli())
