"""Time one full safety-filter step (Proposed preset, adaptive beta, L = 20) and every backend.

Observations are realistic and seeded: states visited by a go-to-goal robot behind the Proposed
filter in ``CrowdNav-CVaR-v0`` (with the sensor range widened so that exactly the requested number of
obstacles is in range), or, with ``--synthetic`` / without ``crowd_gym``, seeded synthetic crowds
(:func:`safety_filter.synthetic.random_observation`). For each obstacle count the script prints the
median and p95 time of ``SafetyFilter.filter`` (whole step: parsing, barriers, beta_bar_u, search,
fallback), and then the same steps with each backend.

    python scripts/bench_filter.py                 # 5 and 20 obstacles, all backends
    python scripts/bench_filter.py --steps 300 --backends exact piqp
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from safety_filter import SafetyFilter, available_solvers, make_dynamics
from safety_filter.synthetic import go_to_goal, random_observation


def env_observations(num_obstacles: int, steps: int, seed: int) -> tuple[list[dict], object]:
    """Observations visited by a filtered go-to-goal robot with ``num_obstacles`` all in range."""
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from safety_filter import SafetyFilterWrapper

    env = SafetyFilterWrapper(
        gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, sensor_range=50.0, noise_std=0.05), "Proposed"
    )
    out: list[dict] = []
    episode = 0
    obs, _ = env.reset(seed=seed)
    while len(out) < steps:
        if int(np.sum(obs["obstacle_mask"])) == num_obstacles:
            out.append({k: np.array(v) for k, v in obs.items()})
        obs, _, terminated, truncated, info = env.step(go_to_goal(obs))
        if terminated or truncated or not info["safety_filter"]["feasible"]:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    config = env.unwrapped.config
    env.close()
    return out, config


def synthetic_observations(num_obstacles: int, steps: int, seed: int) -> list[dict]:
    """Seeded synthetic crowds with every obstacle in range."""
    rng = np.random.default_rng(seed)
    return [random_observation(rng, num_obstacles, num_obstacles) for _ in range(steps)]


def time_filter(sf: SafetyFilter, observations: list[dict], repeats: int) -> tuple[np.ndarray, dict]:
    """Per-step wall times [s] (best of ``repeats`` for each step) and summary statistics."""
    nominal = [go_to_goal(o) for o in observations]
    times = np.full(len(observations), np.inf)
    feasible = intervened = solves = 0
    for r in range(repeats):
        for i, (o, u) in enumerate(zip(observations, nominal)):
            t0 = time.perf_counter()
            _, info = sf.filter(o, u)
            times[i] = min(times[i], time.perf_counter() - t0)
            if r == 0:
                feasible += info.feasible
                intervened += info.intervened
                solves += info.num_solves
    n = len(observations)
    return times, {"feasible": feasible / n, "intervened": intervened / n, "solves": solves / n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--steps", type=int, default=400, help="observations per obstacle count")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (best of) for the exact path")
    parser.add_argument("--backends", nargs="+", default=None, help="default: every available backend")
    parser.add_argument("--backend-steps", type=int, default=100, help="observations timed per QP backend")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--synthetic", action="store_true", help="synthetic crowds instead of env rollouts")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    backends = args.backends or available_solvers()
    print("one filter step, Proposed preset (zone barrier, adaptive beta by bisection to 1e-3, L = 20)")
    for n in args.obstacles:
        config = None
        source = "synthetic"
        if not args.synthetic:
            try:
                obs, config = env_observations(n, args.steps, args.seed)
                source = "CrowdNav-CVaR-v0 rollouts"
            except ImportError:
                obs = synthetic_observations(n, args.steps, args.seed)
        else:
            obs = synthetic_observations(n, args.steps, args.seed)
        dynamics = make_dynamics(config if config is not None else {})
        print(f"\n{n} obstacles in range ({len(obs)} observations, {source})")
        print(f"  {'backend':10s} {'steps':>6s} {'median':>9s} {'p95':>9s} {'feasible':>9s} {'intervened':>11s} {'solves':>7s}")
        runs = [("exact", obs)] + [(b, obs[: args.backend_steps]) for b in backends]  # exact also on the QP subset
        for backend, sub in runs:
            sf = SafetyFilter("Proposed", dynamics, solver=backend)
            times, stats = time_filter(sf, sub, args.repeats if backend == "exact" else 1)
            print(
                f"  {backend:10s} {len(sub):6d} {np.median(times) * 1e3:7.3f}ms {np.percentile(times, 95) * 1e3:7.3f}ms "
                f"{stats['feasible']:9.2f} {stats['intervened']:11.2f} {stats['solves']:7.2f}"
            )


if __name__ == "__main__":
    main()
