"""What the filter benchmark scripts share: seeded observations to time on, and best-of timing."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import SafetyFilter, kernels

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
"""The clocks of ``--clock``: wall time, or the CPU time of the process (what other processes take is left out)."""

# A timing must never straddle the switch from the reference to the compiled engine: the benchmark scripts
# compile in the process (safety_filter.kernels.background), as the harness does.
kernels.set_compile_mode("block")


def rollout(num_obstacles: int, steps: int, seed: int, preset: str) -> tuple[list[dict], list[np.ndarray]]:
    """Observations and go-to-goal controls of seeded episodes behind ``preset`` (sigma 0, reset on termination).

    Args:
        num_obstacles: N of the env.
        steps: observations to collect.
        seed: first reset seed (later episodes: ``seed + steps so far``).
        preset: the filter preset the robot moves behind.
    """
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, noise_std=0.0)
    policy = GoToGoal.for_env(env)
    sf = SafetyFilter.for_env(env, preset)
    obs, _ = env.reset(seed=seed)
    observations, controls = [], []
    while len(observations) < steps:
        u = policy.act(obs)
        observations.append(obs)
        controls.append(u)
        u_safe, _ = sf.filter(obs, u)
        obs, _, term, trunc, _ = env.step(u_safe)
        if term or trunc:
            sf.reset()
            obs, _ = env.reset(seed=seed + len(observations))
    return observations, controls


def best_of(repeats: int, fn: Callable[[], object]) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` [s]."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def batches_of(observations: list[dict], controls: list[np.ndarray], size: int,
               count: int = 10) -> tuple[list[dict], list[np.ndarray]]:
    """About ``count`` batches of ``size`` consecutive observations (wrapping around) and their controls."""
    stride = max(1, len(observations) // count)
    starts = range(0, len(observations), stride)
    n = len(observations)
    batches = [{k: np.stack([observations[(i + j) % n][k] for j in range(size)]) for k in observations[0]}
               for i in starts]
    u_batches = [np.stack([controls[(i + j) % n] for j in range(size)]) for i in starts]
    return batches, u_batches


def filter_all(sf: SafetyFilter, items: list[dict], controls: list[np.ndarray], batched: bool) -> None:
    """Filter every observation (or batch, ``batched``) of ``items`` from a reset filter."""
    sf.reset()
    step = sf.filter_batch if batched else sf.filter
    for obs, u in zip(items, controls, strict=True):
        step(obs, u)


def bench_parser(description: str, obstacles: list[int]) -> argparse.ArgumentParser:
    """The options the filter benchmarks share (obstacle counts, observations, batch size, repeats, seed)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--obstacles", type=int, nargs="+", default=obstacles)
    parser.add_argument("--steps", type=int, default=200, help="observations per obstacle count")
    parser.add_argument("--batch", type=int, default=64, help="envs per batch")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (best of)")
    parser.add_argument("--seed", type=int, default=20000, help="first reset seed of the rollouts")
    return parser


def print_table(header: list[str], obstacles: list[int], cells: Callable[[int], list[str]]) -> int:
    """Print a markdown table: ``header``, then the rows ``cells(n)`` of every obstacle count; returns 0."""
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for n in obstacles:
        for row in cells(n):
            print(row, flush=True)
    return 0
