"""Env steps per second with random actions in one process, at 5 and 20 obstacles.

Three columns: the single env, Gymnasium's SyncVectorEnv over single envs, and the native vector env.

    python scripts/bench_env.py [--num-envs 64] [--steps 20000] [--repeats 3] [--clock wall|cpu]

Each figure is the best of ``--repeats`` runs of about ``--steps`` env steps (autoresets included);
the native vector env's figure counts every sub-env step (num_envs per call). ``--clock cpu`` divides by the
process's CPU time (``time.process_time``) instead of the wall time: on a machine shared with other work it
leaves out the time the process waits for a core.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from functools import partial

import gymnasium as gym
import numpy as np

import crowd_gym

NUM_OBSTACLES = (5, 20)
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


def single_env_rate(num_obstacles: int, steps: int, seed: int, clock: Callable[[], float] = time.perf_counter) -> float:
    """Env steps/s of one ``gym.make`` env (reset by hand at each episode end), timed by ``clock`` [s]."""
    env = gym.make(crowd_gym.ENV_ID, num_obstacles=num_obstacles)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-3.0, 3.0, (steps, 2))
    start = clock()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (clock() - start)


def vector_env_rate(mode: str, num_obstacles: int, num_envs: int, steps: int, seed: int,
                    clock: Callable[[], float] = time.perf_counter) -> float:
    """Env steps/s (sub-env steps) of ``gym.make_vec`` in ``mode`` ("sync" or "vector_entry_point"), by ``clock``."""
    envs = gym.make_vec(crowd_gym.ENV_ID, num_envs=num_envs, vectorization_mode=mode, num_obstacles=num_obstacles)
    envs.reset(seed=seed)
    calls = max(1, steps // num_envs)
    actions = np.random.default_rng(seed).uniform(-3.0, 3.0, (calls, num_envs, 2))
    start = clock()
    for action in actions:
        envs.step(action)
    rate = calls * num_envs / (clock() - start)
    envs.close()
    return rate


def best(run: Callable[[int], float], repeats: int) -> float:
    """Return the highest rate [steps/s] of ``run(seed)`` over seeds 0 ... ``repeats - 1``."""
    return max(run(seed) for seed in range(repeats))


def main() -> None:
    """Parse the command line and print one table row of rates [env steps/s] per obstacle count."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=64, help="sub-envs of the vector envs (default 64)")
    parser.add_argument("--steps", type=int, default=20000, help="env steps per run (default 20000)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per figure, best kept (default 3)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall time (default) or the process's CPU time")
    args = parser.parse_args()
    if args.num_envs < 1 or args.steps < 1 or args.repeats < 1:
        parser.error("--num-envs, --steps and --repeats must be >= 1")
    clock = CLOCKS[args.clock]
    print(f"env steps/s ({args.clock} clock), random actions, best of {args.repeats} runs of ~{args.steps} steps; "
          f"vector envs: {args.num_envs} sub-envs; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} "
          "at start (other processes slow every column alike)")
    print(f"{'obstacles':>9} | {'single env':>10} | {'SyncVectorEnv':>13} | {'native vector env':>17} | "
          "native / single")
    for n in NUM_OBSTACLES:
        single = best(partial(single_env_rate, n, args.steps, clock=clock), args.repeats)
        sync = best(partial(vector_env_rate, "sync", n, args.num_envs, args.steps, clock=clock), args.repeats)
        native = best(partial(vector_env_rate, "vector_entry_point", n, args.num_envs, args.steps, clock=clock),
                      args.repeats)
        print(f"{n:>9} | {single:>10,.0f} | {sync:>13,.0f} | {native:>17,.0f} | {native / single:>7.1f}x")


if __name__ == "__main__":
    main()
