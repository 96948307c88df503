"""What the filter benchmark scripts share: seeded observations to time on, and best-of timing."""

from __future__ import annotations

import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import SafetyFilter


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
