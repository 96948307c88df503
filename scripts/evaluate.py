"""Evaluate one policy, with or without a safety-filter preset, on the benchmark's seeded protocol.

    python -m scripts.evaluate --policy nominal --filter Proposed --configs 120
    python -m scripts.evaluate --policy crowdnav++ --noise-std 0.0 --configs 120
    python -m scripts.evaluate --policy orca --robot holonomic
    python -m scripts.evaluate --policy path/to/model.zip --filter "CVaR(Dist) beta=0.99"
    python -m scripts.evaluate --filter Proposed --filter-option h_k_obstacle=current --filter-option linearization_restarts=0

Prints SR, FR, CR, timeout rate, ATL, ATT and the per-step compute time, and writes the episode
records to ``--out`` (CSV; a rerun resumes from it).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

from agents.methods import Method, build
from crowd_gym.evaluation import Task, aggregate, run_tasks
from scripts.benchmark import _fmt
from scripts.cli import key_value


def _build_custom(method: Method, name: str, settings: dict):
    return build(method, settings)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="nominal",
                        help="nominal | orca | crowdnav | crowdnav++ | path of a trained model zip")
    parser.add_argument("--filter", default=None, help="a safety_filter preset name (default: no filter)")
    parser.add_argument("--filter-option", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                        help="override a FilterConfig field of the preset (repeatable)")
    parser.add_argument("--robot", default=None, choices=["double_integrator", "holonomic"],
                        help="robot model (default: holonomic for orca, else double integrator)")
    parser.add_argument("--num-obstacles", type=int, default=5)
    parser.add_argument("--noise-std", type=float, default=0.05)
    parser.add_argument("--scenario", default="circle_crossing", choices=["circle_crossing", "square_crossing"])
    parser.add_argument("--configs", type=int, default=120)
    parser.add_argument("--base-seed", type=int, default=10_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("out/evaluate/episodes.csv"))
    args = parser.parse_args(argv)

    robot = args.robot or ("holonomic" if args.policy == "orca" else "double_integrator")
    if args.filter_option and not args.filter:
        parser.error("--filter-option needs --filter")
    options = tuple(sorted(args.filter_option))
    name = args.policy + (f" + {args.filter}" if args.filter else "")
    name += "".join(f" [{k}={v}]" for k, v in options)
    if args.filter:
        from safety_filter import make_config

        make_config(args.filter, **dict(options))  # fail early, with the list of valid fields
    method = Method(name, args.policy, args.filter, robot, options)
    settings = {"num_obstacles": args.num_obstacles, "noise_std": args.noise_std, "scenario": args.scenario}
    tasks = [Task(name, tuple(sorted(settings.items())), args.base_seed + i) for i in range(args.configs)]
    records = run_tasks(tasks, functools.partial(_build_custom, method), args.out, workers=args.workers)
    m = aggregate(records)
    print(f"{name} on {settings} over {m.episodes} configurations:")
    print(f"  SR {_fmt(m.sr)}  FR {_fmt(m.fr)}  CR {_fmt(m.cr)}  timeout {_fmt(m.timeout_rate)}  "
          f"ATL {_fmt(m.atl)} m  ATT {_fmt(m.att)} s  step {_fmt(m.step_ms_mean, 2)} ms (p95 {_fmt(m.step_ms_p95, 2)})")
    print(f"records in {args.out}")


if __name__ == "__main__":
    main()
