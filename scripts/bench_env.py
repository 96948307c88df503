"""Env steps per second with random actions in one process, at 5 and 20 obstacles.

    python scripts/bench_env.py [--steps 20000]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym

import crowd_gym  # noqa: F401  (registers the env)


def steps_per_second(num_obstacles: int, steps: int, seed: int = 0) -> float:
    env = gym.make(crowd_gym.ENV_ID, num_obstacles=num_obstacles)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    args = parser.parse_args()
    for n in (5, 20):
        best = max(steps_per_second(n, args.steps, seed) for seed in range(3))
        print(f"{n:2d} obstacles: {best:8.0f} env steps/s (best of 3 runs of {args.steps} random-action steps)")


if __name__ == "__main__":
    main()
