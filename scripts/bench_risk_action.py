"""Env steps per second behind the risk-action wrappers, one process, and where the batched step spends its time.

``RiskActionWrapper`` on one env against ``RiskActionVectorWrapper`` on the native vector env:

    python scripts/bench_risk_action.py [--num-envs 64] [--num-obstacles 5] [--steps 2048] [--repeats 2]

Actions: the control toward the goal; the (beta, margin) components either "one level" (beta_u and no
margin for every env, the shipped policy's usual choice) or "exploring" (normal around 0 with the
standard deviation 0.61 of a fresh ``--risk-action`` PPO policy, ``exp(--log-std-init -0.5)``), which
spreads the envs over many quantised levels. Printed per mode: env steps/s (best of ``--repeats``),
``filter_batch`` calls per step, and for one single-level batch of ``--num-envs`` observations the time
of each phase of ``SafetyFilter.filter_batch`` (``BatchInfo.phase_time``).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import crowd_gym
from safety_filter import kernels
from safety_filter.risk_action import RiskActionVectorWrapper, RiskActionWrapper

MODES = ("one level", "exploring")
EXPLORATION_STD = float(np.exp(-0.5))


def risk_actions(obs: dict[str, np.ndarray], mode: str, rng: np.random.Generator) -> np.ndarray:
    """Actions (B, 4) for a batch of observations: unit control toward the goal, (beta, margin) by ``mode``."""
    robot = np.atleast_2d(obs["robot"])
    d = robot[:, 4:6] - robot[:, 0:2]
    control = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-9)
    if mode == "one level":
        risk = np.tile([1.0, -1.0], (robot.shape[0], 1))
    else:
        risk = rng.normal(0.0, EXPLORATION_STD, (robot.shape[0], 2))
    return np.concatenate([control, risk], axis=1).astype(np.float32)


def single_rate(num_obstacles: int, mode: str, steps: int, seed: int) -> float:
    """Env steps/s of ``RiskActionWrapper`` on one env."""
    env = RiskActionWrapper(gym.make(crowd_gym.ENV_ID, num_obstacles=num_obstacles), "Proposed")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(risk_actions(obs, mode, rng)[0])
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


def vector_rate(num_obstacles: int, num_envs: int, mode: str, steps: int, seed: int) -> tuple[float, float]:
    """(env steps/s, filter_batch calls per step) of ``RiskActionVectorWrapper`` on the native vector env."""
    venv = gym.make_vec(crowd_gym.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        num_obstacles=num_obstacles)
    envs = RiskActionVectorWrapper(venv, "Proposed")
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    calls = max(1, steps // num_envs)
    start = time.perf_counter()
    for _ in range(calls):
        obs, *_ = envs.step(risk_actions(obs, mode, rng))
    rate = calls * num_envs / (time.perf_counter() - start)
    return rate, envs.filter_calls / calls


def phase_times(num_obstacles: int, num_envs: int, seed: int) -> dict[str, float]:
    """``BatchInfo.phase_time`` [s] of one batch of ``num_envs`` observations at the policy's level beta_u."""
    venv = gym.make_vec(crowd_gym.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        num_obstacles=num_obstacles)
    envs = RiskActionVectorWrapper(venv, "Proposed")
    obs, _ = envs.reset(seed=seed)
    sf = envs.policy_filter(envs.mapping.beta_levels - 1, 0)
    u = envs.nominal_control(risk_actions(obs, "one level", np.random.default_rng(seed)))
    sf.filter_batch(obs, u)  # first call: caches
    _, info = sf.filter_batch(obs, u)
    return dict(info.phase_time)


def main() -> None:
    """Print the figures (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=64, help="sub-envs of the vector env (default 64)")
    parser.add_argument("--num-obstacles", type=int, default=5, help="obstacles per scene (default 5)")
    parser.add_argument("--steps", type=int, default=2048, help="env steps per run (default 2048)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per figure, best kept (default 2)")
    args = parser.parse_args()
    kernels.warmup()
    n, b = args.num_obstacles, args.num_envs
    print(f"{n} obstacles, preset Proposed, env steps/s (best of {args.repeats}):")
    for mode in MODES:
        single = max(single_rate(n, mode, max(1, args.steps // 4), seed) for seed in range(args.repeats))
        runs = [vector_rate(n, b, mode, args.steps, seed) for seed in range(args.repeats)]
        rate, calls = max(runs)
        print(f"  {mode:9s}: RiskActionWrapper (1 env) {single:8,.0f}   RiskActionVectorWrapper ({b} envs) "
              f"{rate:8,.0f}   filter_batch calls per step {calls:5.1f}")
    phases = phase_times(n, b, 0)
    total = sum(phases.values())
    shares = ", ".join(f"{k} {v * 1e3:.2f} ms ({v / total:.0%})" for k, v in phases.items())
    print(f"one filter_batch call of {b} envs at beta_u: {total * 1e3:.2f} ms: {shares}")


if __name__ == "__main__":
    main()
