"""Why the default preset times out at 15 obstacles and sigma 0.15: where the robot is, and what the filter does.

Development configurations only (seeds 20000.., deploy protocol, go-to-goal). The env behind the filter wrapper is
stepped by hand (the benchmark's env and policy, ``crowd_bench.methods.build``) and every step's
``info["safety_filter"]`` is kept. Three tables:

1. **Episodes** (by outcome): the start-to-goal distance and the free-path time (the go-to-goal controller alone,
   no obstacle, until the goal tolerance), the distance to the goal at the end, the path length, the mean speed,
   the fraction of the time at near-zero speed (< 0.05 m/s: frozen), slow (< 0.5 m/s) and moving away from the
   goal (velocity component toward the goal < 0).
2. **Filter steps** (by episode outcome; steps farther than 0.5 m from the goal): the infeasible rate, the
   median beta_k and the fraction at the search's floor (beta_k <= 0.002, the most conservative level), the mean
   ||u_safe - u_nominal|| [m/s^2] and the fraction of steps where it exceeds 1 m/s^2, the engine's intervention
   rate, the backup layer's replacement rate, the rate of steps with the deadlock bias on, the mean calibration
   radius [m] over the in-range obstacles, the sample spread [m] (the largest distance of a prediction sample
   from its obstacle's sample mean, averaged over the in-range obstacles: what the worst sample adds at the
   floor level), the mean number of in-range obstacles and the mean surface gap [m] to
   the nearest obstacle.
3. **Changes** (the same seeds, one layer or the risk level of the preset changed at a time): SR, CR, timeouts,
   and how many of the preset's timeouts end in success under the change.

``python -m scripts.dense_freeze_diagnosis`` (40 configurations, 240 episodes: about ten minutes on one core;
``--configs``, ``--no-layers``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PRESET = "Proposed (backup)"
SETTING = {"num_obstacles": 15, "noise_std": 0.15}
FROZEN_SPEED = 0.05
"""Speed [m/s] below which the robot counts as frozen (the benchmark's deadlock speed)."""
SLOW_SPEED = 0.5
"""Speed [m/s] below which the robot counts as slow."""
BETA_FLOOR = 0.002
"""beta_k at or below this is the adaptive search's floor (bisection tolerance 1e-3)."""
NEAR_GOAL = 0.5
"""Filter steps closer than this to the goal [m] are left out of table 2 (the final approach)."""
LAYERS: dict[str, dict[str, Any]] = {
    "the preset": {},
    "no calibration": {"calibration": False},
    "no backup layer": {"backup": False},
    "no deadlock rule": {"liveness": False},
    "risk level fixed at 0.35": {"risk": "fixed", "beta": 0.35},
    "risk level fixed at beta_u = 0.5": {"risk": "fixed", "beta": 0.5},
}
"""Table 3's changes of the preset (FilterConfig overrides)."""


@dataclass
class Episode:
    """One episode's outcome and per-step logs."""

    seed: int
    outcome: str
    start_goal: float
    free_time: float
    end_goal: float
    path: float
    speeds: np.ndarray
    toward: np.ndarray
    goal_dist: np.ndarray
    steps: list[dict[str, Any]] = field(default_factory=list)


def free_path_time(env: Any, policy: Any, robot: np.ndarray, limit: float) -> float:
    """Time [s] the go-to-goal controller alone takes from ``robot`` (the reset observation row) to the goal."""
    from crowd_gym.robot import robot_step

    cfg = env.unwrapped.config
    model = env.unwrapped._params.robot
    r = np.array(robot, dtype=np.float64)
    t = 0.0
    while np.hypot(*(r[4:6] - r[:2])) >= cfg.goal_tolerance and t < limit:
        u = policy.physical_action({"robot": r})
        r[:4] = robot_step(model, r[None, :4], u[None])[0]
        t += float(model.dt)
    return t


def run_episode(overrides: dict[str, Any], seed: int, keep_steps: bool) -> Episode:
    """Step one episode of the preset (with ``overrides``) by hand."""
    from crowd_bench.methods import Method, build

    method = Method("diagnosis", "nominal", filter=PRESET, filter_options=tuple(overrides.items()))
    built = build(method, dict(SETTING))
    env, policy = built.env, built.policy
    obs, _ = env.reset(seed=seed)
    policy.reset()
    cfg = env.unwrapped.config
    r0 = np.asarray(obs["robot"], float)
    free = free_path_time(env, policy, r0, cfg.time_limit)
    speeds, toward, dist, steps = [], [], [], []
    path = 0.0
    while True:
        r = np.asarray(obs["robot"], float)
        e = r[4:6] - r[:2]
        d = float(np.hypot(*e))
        speeds.append(float(np.hypot(*r[2:4])))
        toward.append(float(r[2:4] @ e / max(d, 1e-9)))
        dist.append(d)
        o = np.asarray(obs["obstacles"], float)
        samples = np.asarray(obs["prediction_samples"], float)
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        path += float(np.hypot(*(np.asarray(obs["robot"], float)[:2] - r[:2])))
        if keep_steps:
            sf = info["safety_filter"]
            rows = np.asarray(sf["in_range"], bool)
            gap = np.hypot(o[:, 0] - r[0], o[:, 1] - r[1]) - o[:, 4] - r[6]
            steps.append({
                "goal": d, "feasible": bool(sf["feasible"]), "beta": float(sf["beta_k"]),
                "du": float(np.hypot(*(np.asarray(sf["u_safe"]) - np.asarray(sf["u_nominal"])))),
                "intervened": bool(sf["intervened"]), "replaced": bool(sf["backup_replaced"]),
                "bias": bool(np.nan_to_num(np.hypot(*np.asarray(sf["liveness_bias"], float))) > 0),
                "cal": float(np.mean(np.asarray(sf["calibration_radius"], float)[rows])) if rows.any() else np.nan,
                "spread": float(np.mean(np.hypot(*np.moveaxis(samples[rows] - samples[rows].mean(1, keepdims=True),
                                                              -1, 0)).max(-1))) if rows.any() else np.nan,
                "in_range": int(rows.sum()), "gap": float(gap[o[:, 4] > 0].min()) if (o[:, 4] > 0).any() else np.nan,
            })
        if terminated or truncated:
            break
    outcome = "success" if info.get("is_success") else "collision" if info.get("collision") else "timeout"
    return Episode(seed, outcome, float(np.hypot(*(r0[4:6] - r0[:2]))), free, dist[-1], path,
                   np.array(speeds), np.array(toward), np.array(dist), steps)


def _med(values: list[float]) -> str:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "-"
    return f"{np.median(v):.2f} [{np.percentile(v, 25):.2f}, {np.percentile(v, 75):.2f}]"


def episode_table(episodes: list[Episode]) -> None:
    """Print table 1 (medians [quartiles] over the episodes of each outcome)."""
    print("| outcome | episodes | start-goal [m] | free-path time [s] | goal distance at end [m] | path [m] | "
          "mean speed [m/s] | time frozen | time slow | time moving away |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for outcome in ("timeout", "success", "collision"):
        group = [e for e in episodes if e.outcome == outcome]
        if not group:
            continue
        print(f"| {outcome} | {len(group)} | {_med([e.start_goal for e in group])} | "
              f"{_med([e.free_time for e in group])} | {_med([e.end_goal for e in group])} | "
              f"{_med([e.path for e in group])} | {_med([e.speeds.mean() for e in group])} | "
              f"{_med([np.mean(e.speeds < FROZEN_SPEED) for e in group])} | "
              f"{_med([np.mean(e.speeds < SLOW_SPEED) for e in group])} | "
              f"{_med([np.mean(e.toward < 0.0) for e in group])} |")


def step_table(episodes: list[Episode]) -> None:
    """Print table 2 (rates over the filter steps farther than :data:`NEAR_GOAL` from the goal)."""
    print("| outcome | steps | infeasible | beta_k median | beta_k at floor | mean du | du > 1 | engine intervened | "
          "backup replaced | deadlock bias on | calibration radius [m] | sample spread [m] | in range | "
          "nearest gap [m] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for outcome in ("timeout", "success", "collision"):
        steps = [s for e in episodes if e.outcome == outcome for s in e.steps if s["goal"] > NEAR_GOAL]
        if not steps:
            continue

        def col(key: str, steps: list[dict[str, Any]] = steps) -> np.ndarray:
            return np.array([s[key] for s in steps], float)

        beta = col("beta")
        print(f"| {outcome} | {len(steps)} | {1 - col('feasible').mean():.3f} | {np.nanmedian(beta):.3f} | "
              f"{np.mean(beta <= BETA_FLOOR):.3f} | {col('du').mean():.2f} | {np.mean(col('du') > 1.0):.3f} | "
              f"{col('intervened').mean():.3f} | {col('replaced').mean():.3f} | {col('bias').mean():.3f} | "
              f"{np.nanmean(col('cal')):.3f} | {np.nanmean(col('spread')):.2f} | "
              f"{col('in_range').mean():.1f} | {np.nanmean(col('gap')):.2f} |")


def layer_table(seeds: list[int], preset: list[Episode]) -> None:
    """Print table 3: the same seeds with one layer of the preset changed at a time."""
    timed_out = {e.seed for e in preset if e.outcome == "timeout"}
    print("| change | SR | CR | timeouts | preset's timeouts now successes |")
    print("|---|---|---|---|---|")
    for label, overrides in LAYERS.items():
        eps = preset if not overrides else [run_episode(overrides, s, keep_steps=False) for s in seeds]
        rate = {o: sum(e.outcome == o for e in eps) / len(eps) for o in ("success", "collision", "timeout")}
        rescued = sum(e.outcome == "success" for e in eps if e.seed in timed_out)
        print(f"| {label} | {rate['success']:.3f} | {rate['collision']:.3f} | {rate['timeout']:.3f} | "
              f"{rescued} of {len(timed_out)} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    """Print the tables."""
    from crowd_bench.seeds import seed_range

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=int, default=40, help="development configurations")
    parser.add_argument("--no-layers", action="store_true", help="skip table 3")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in seed_range("dev", args.configs)]
    episodes = [run_episode({}, s, keep_steps=True) for s in seeds]
    print(f"{PRESET}, {SETTING['num_obstacles']} obstacles, sigma {SETTING['noise_std']}, deploy protocol, "
          f"dev seeds {seeds[0]}..{seeds[-1]}; medians [quartiles] over episodes\n")
    episode_table(episodes)
    print()
    step_table(episodes)
    if not args.no_layers:
        print()
        layer_table(seeds, episodes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
