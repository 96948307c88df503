"""PPO training throughput (env steps/s) with a safety filter in the loop, as ``crowd-cvar-train`` trains.

    python scripts/bench_train.py                                        # default preset vs Proposed vs none
    python scripts/bench_train.py --presets Proposed --n-envs 64 128 --timesteps 40000

For each preset and number of envs: the model of ``crowd-cvar-train --policy crowdnav --filter PRESET --n-envs
N`` (native vector env behind the batched filter, SB3 PPO, 1 torch thread), ``model.learn`` for about
``--timesteps`` env steps after one warm-up rollout; printed: env steps/s of the whole ``learn`` (rollouts and
updates; also per second of this process's CPU time, the steadier figure on a shared machine), and of the
rollouts alone (``collect_rollouts``: env + filter + policy forward), best of ``--repeats``. "none" is the env
without a filter.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch as th

from crowd_bench.train import build_model, build_parser, env_overrides
from safety_filter.config import DEFAULT_PRESET


def rates(preset: str, n_envs: int, timesteps: int) -> tuple[float, float, float]:
    """(learn, learn per CPU second, rollouts) env steps/s of one ``model.learn``; ``preset`` "none": no filter."""
    argv = ["--policy", "crowdnav", "--n-envs", str(n_envs), "--no-progress"]
    if preset != "none":
        argv += ["--filter", preset]
    args = build_parser().parse_args(argv)
    with tempfile.TemporaryDirectory() as out:
        model = build_model(args, env_overrides(args), Path(out))
        model.tensorboard_log = None
        rollout_s = 0.0
        collect = model.collect_rollouts

        def timed_collect(*a, **k):
            nonlocal rollout_s
            t0 = time.perf_counter()
            result = collect(*a, **k)
            rollout_s += time.perf_counter() - t0
            return result

        model.learn(n_envs * args.n_steps)  # warm-up: compiled kernels, first rollout
        model.collect_rollouts = timed_collect
        rollout_s = 0.0
        start, cpu0, steps0 = time.perf_counter(), time.process_time(), model.num_timesteps
        model.learn(timesteps, reset_num_timesteps=False)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
        steps = model.num_timesteps - steps0
        model.get_env().close()
    return steps / wall, steps / cpu, steps / rollout_s


def main() -> None:
    """Parse the command line and print one row per preset and number of envs."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=[DEFAULT_PRESET, "Proposed", "none"],
                        help=f"filter presets ('none': no filter; default: {DEFAULT_PRESET!r}, Proposed, none)")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[64], help="training envs (default 64)")
    parser.add_argument("--timesteps", type=int, default=30000, help="env steps per run (default 30000)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per figure, best kept (default 1)")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"PPO crowdnav, 5 obstacles, native vector env; ~{args.timesteps} env steps per run, best of "
          f"{args.repeats}; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start")
    print(f"{'preset':<22} | n_envs | learn [env steps/s] | learn [env steps/CPU s] | rollouts only [env steps/s]")
    for preset in args.presets:
        for n in args.n_envs:
            runs = [rates(preset, n, args.timesteps) for _ in range(args.repeats)]
            learn, per_cpu, rollout = (max(r[i] for r in runs) for i in range(3))
            print(f"{preset:<22} | {n:>6} | {learn:>19,.0f} | {per_cpu:>23,.0f} | {rollout:>27,.0f}", flush=True)


if __name__ == "__main__":
    main()
