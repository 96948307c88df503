"""Deploy-protocol study of the sound filter against the paper's Proposed filter.

Deploy protocol: a go-to-goal robot (double integrator, ``agents.GoToGoal``) behind
``SafetyFilterWrapper(env, preset, **overrides)``; episodes continue through infeasible steps with
the configured fallback and stop on collision, success or the time limit. Configurations are
``reset(seed=seed_start + i)``; the default ``--seed-start 20000`` is the DEVELOPMENT range (the
reporting seeds 10000.. are never used here).

Per (setting, variant) the script prints: SR, CR, timeout rate, infeasible-step rate, certified-step
rate over feasible steps, feasible steps whose own samples predict contact (``min_i cvar_dist_i < 0``),
collisions on a feasible step, contacts within 10 steps after a fallback, episodes with a deadlock
(speed < 0.05 m/s for > 2 s farther than 0.5 m from the goal) and the mean ms per filter call.

    python scripts/sound_filter_study.py --episodes 40
    python scripts/sound_filter_study.py --episodes 120 --settings n5_s0.05 n20_s0.05 --variants sound "sound 1st order"
    python scripts/sound_filter_study.py --timing --settings n5_s0.05 n20_s0.05   # ms per call, same observations

Dense-crowd candidates against the first-order formulation (braking look-ahead, second-order discrete CBF;
docs/PROTOCOL.md 2b):

    python scripts/sound_filter_study.py --episodes 40 --settings n20_s0.05 \
        --variants "sound 1st order" "sound braking" "sound 2nd order" "sound 2nd order gamma2=0.3"
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from crowd_bench.methods import EARLIER_NOMINAL_RULES
from safety_filter import SafetyFilter, SafetyFilterWrapper

SETTINGS: dict[str, dict[str, Any]] = {
    "n5_s0.05": {"num_obstacles": 5, "noise_std": 0.05},
    "n20_s0.05": {"num_obstacles": 20, "noise_std": 0.05},
    "n15_s0": {"num_obstacles": 15, "noise_std": 0.0},
    "n15_s0.15": {"num_obstacles": 15, "noise_std": 0.15},
}
"""Env settings of the study, by name."""

SOUND = "Proposed (sound)"


def _variant(second_order: bool, overrides: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """A variant of the sound preset with the nominal rules the study ran with: (preset, overrides)."""
    return SOUND, {"second_order": second_order, **dict(EARLIER_NOMINAL_RULES), **(overrides or {})}


def _first(overrides: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """A first-order variant (:func:`_variant`)."""
    return _variant(False, overrides)


def _second(overrides: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """A second-order variant (:func:`_variant`)."""
    return _variant(True, overrides)


VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "Proposed": ("Proposed", {}),
    "Proposed current": ("Proposed", {"h_k_obstacle": "current"}),
    "sound": (SOUND, {}),
    "sound 1st order": _first(),
    "sound zone": _first({"barrier": "zone"}),
    "sound closing": _first({"barrier": "closing_zone"}),
    "sound distance": _first({"barrier": "distance"}),
    "sound endpoint": _first({"lookahead_mode": "endpoint"}),
    "sound zone T=1.5": _first({"barrier": "zone", "lookahead": 1.5}),
    "sound zone T=2": _first({"barrier": "zone", "lookahead": 2.0}),
    "sound zone gamma=0.15": _first({"barrier": "zone", "gamma": 0.15}),
    "sound T=0": _first({"lookahead": 0.0}),
    "sound T=0.5": _first({"lookahead": 0.5}),
    "sound T=1.5": _first({"lookahead": 1.5}),
    "sound T=2": _first({"lookahead": 2.0}),
    "sound distance T=0.5": _first({"barrier": "distance", "lookahead": 0.5}),
    "sound closing T=0.5": _first({"barrier": "closing_zone", "lookahead": 0.5}),
    "sound closing gamma=0.3": _first({"barrier": "closing_zone", "gamma": 0.3}),
    "sound distance gamma=0.3": _first({"barrier": "distance", "gamma": 0.3}),
    "sound zone gamma=0.3": _first({"barrier": "zone", "gamma": 0.3}),
    "sound closing gamma=0.5": _first({"barrier": "closing_zone", "gamma": 0.5}),
    "sound zone gamma=0.5": _first({"barrier": "zone", "gamma": 0.5}),
    "sound zone gamma=0.2": _first({"barrier": "zone", "gamma": 0.2}),
    "sound gamma=0.15": _first({"gamma": 0.15}),
    "sound gamma=0.2": _first({"gamma": 0.2}),
    "sound no liveness": _first({"liveness": False}),
    "sound no guarantee": _first({"explicit_guarantee": False}),
    "sound no polish": _first({"relinearize_iters": 0}),
    "sound brake fallback": _first({"fallback": "brake"}),
    "sound least-violating": _first({"fallback": "least_violating"}),
    "sound braking": _first({"lookahead_mode": "braking"}),
    "sound braking T=0.5": _first({"lookahead_mode": "braking", "lookahead": 0.5}),
    "sound braking T=2": _first({"lookahead_mode": "braking", "lookahead": 2.0}),
    "sound braking gamma=0.3": _first({"lookahead_mode": "braking", "gamma": 0.3}),
    "sound braking gamma=0.5": _first({"lookahead_mode": "braking", "gamma": 0.5}),
    "sound braking gamma=1": _first({"lookahead_mode": "braking", "gamma": 1.0}),
    "sound braking distance gamma=0.5": _first({"lookahead_mode": "braking", "barrier": "distance", "gamma": 0.5}),
    "sound 2nd order": _second({"second_order_gamma": 0.1}),
    "sound 2nd order T=1.5": _second({"second_order_gamma": 0.1, "lookahead": 1.5}),
    "sound 2nd order T=2": _second({"second_order_gamma": 0.1, "lookahead": 2.0}),
    "sound 2nd order T=3": _second({"second_order_gamma": 0.1, "lookahead": 3.0}),
    "sound 2nd order T=0": _second({"second_order_gamma": 0.1, "lookahead": 0.0}),
    "sound 2nd order braking": _second({"second_order_gamma": 0.1, "lookahead_mode": "braking"}),
    "sound 2nd order gamma2=0.15": _second({"second_order_gamma": 0.15}),
    "sound 2nd order gamma2=0.2": _second({"second_order_gamma": 0.2}),
    "sound 2nd order gamma2=0.3": _second({"second_order_gamma": 0.3}),
    "sound 2nd order gamma2=0.5": _second({"second_order_gamma": 0.5}),
    "sound 2nd order gamma=0.2": _second({"second_order_gamma": 0.1, "gamma": 0.2}),
    "sound 2nd order gamma=0.05": _second({"second_order_gamma": 0.1, "gamma": 0.05}),
}
"""Filter variants: (preset, FilterConfig overrides). "sound" is the preset as shipped (second order,
gamma_2 = 0.15); the other "sound ..." names without "2nd order" are the first-order formulation with the
named change, the "sound 2nd order ..." names the second-order one at gamma_2 = 0.1 unless named."""

STALL_SPEED = 0.05  # m/s
STALL_STEPS = 20  # 2 s at dt = 0.1 s
GOAL_DISTANCE = 0.5  # m
AFTER_FALLBACK = 10  # steps


@dataclass
class Tally:
    """Counts over the episodes of one (setting, variant)."""

    episodes: int = 0
    success: int = 0
    collision: int = 0
    timeout: int = 0
    steps: int = 0
    infeasible: int = 0
    feasible: int = 0
    certified_feasible: int = 0
    feasible_contact: int = 0
    collision_feasible: int = 0
    contact_after_fallback: int = 0
    fallback_episodes: int = 0
    deadlock: int = 0
    filter_time: list[float] = field(default_factory=list)

    def row(self) -> dict[str, float]:
        """Rates of the table."""
        e, f = max(self.episodes, 1), max(self.feasible, 1)
        return {
            "SR": self.success / e, "CR": self.collision / e, "TO": self.timeout / e,
            "infeas": self.infeasible / max(self.steps, 1), "cert/feas": self.certified_feasible / f,
            "feas_contact": self.feasible_contact, "coll_feas": self.collision_feasible,
            "coll<=10 after fb": self.contact_after_fallback, "deadlock": self.deadlock / e,
            "ms/call": 1e3 * float(np.mean(self.filter_time)) if self.filter_time else 0.0,
        }


def run_episode(env: SafetyFilterWrapper, policy: GoToGoal, seed: int, tally: Tally) -> None:
    """One deploy-protocol episode, counted into ``tally``."""
    obs, _ = env.reset(seed=seed)
    env.safety_filter.reset()
    policy.reset()
    stall = 0
    deadlock = False
    last_fallback = -10**9
    any_fallback = False
    for k in range(10**6):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        f = info["safety_filter"]
        tally.steps += 1
        tally.filter_time.append(f["solve_time"])
        if f["feasible"]:
            tally.feasible += 1
            tally.certified_feasible += bool(f["certified"])
            cd = f["cvar_dist"][f["in_range"]]
            tally.feasible_contact += bool(cd.size and np.min(cd) < 0.0)
        else:
            tally.infeasible += 1
        if f["fallback"]:
            last_fallback = k
            any_fallback = True
        robot = obs["robot"]
        slow = np.linalg.norm(robot[2:4]) < STALL_SPEED and np.linalg.norm(robot[4:6] - robot[0:2]) > GOAL_DISTANCE
        stall = stall + 1 if slow else 0
        deadlock = deadlock or stall > STALL_STEPS
        if terminated or truncated:
            break
    tally.episodes += 1
    tally.success += bool(info["is_success"])
    tally.collision += bool(info["collision"])
    tally.timeout += bool(info["timeout"]) and not info["is_success"] and not info["collision"]
    tally.collision_feasible += bool(info["collision"]) and bool(f["feasible"])
    tally.contact_after_fallback += bool(info["collision"]) and k - last_fallback <= AFTER_FALLBACK
    tally.fallback_episodes += any_fallback
    tally.deadlock += deadlock


def study(setting: str, variant: str, episodes: int, seed_start: int) -> Tally:
    """Run ``episodes`` deploy-protocol episodes of one (setting, variant)."""
    preset, overrides = VARIANTS[variant]
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", **SETTINGS[setting]), preset, record_time=True,
                              **overrides)
    policy = GoToGoal.for_env(env)
    tally = Tally()
    for i in range(episodes):
        run_episode(env, policy, seed_start + i, tally)
    env.close()
    return tally


def timing(setting: str, variants: list[str], episodes: int, seed_start: int, steps: int = 150) -> dict[str, float]:
    """Mean time per ``SafetyFilter.filter`` call [ms] of each variant on the SAME observations.

    The observations are those of a "Proposed" deploy rollout, up to ``steps`` per episode; the
    variants are interleaved call by call so that a shared machine's load affects them alike.
    """
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", **SETTINGS[setting]), "Proposed")
    policy = GoToGoal.for_env(env)
    observations = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed_start + i)
        for _ in range(steps):
            observations.append(obs)
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            if terminated or truncated:
                break
    dyn = env.safety_filter.dynamics
    filters = {v: SafetyFilter(VARIANTS[v][0], dyn, **{**VARIANTS[v][1], "liveness": False}) for v in variants}
    total = dict.fromkeys(variants, 0.0)
    for obs in observations:
        u_nom = policy.act(obs)
        for v, sf in filters.items():
            t0 = time.perf_counter()
            sf.filter(obs, u_nom)
            total[v] += time.perf_counter() - t0
    return {v: 1e3 * t / len(observations) for v, t in total.items()}


def main(argv: list[str] | None = None) -> None:
    """Print one table row per (setting, variant)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed-start", type=int, default=20000)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--variants", nargs="+", default=["Proposed", "Proposed current", "sound"], choices=list(VARIANTS))
    ap.add_argument("--timing", action="store_true", help="only time the variants on the same observations")
    args = ap.parse_args(argv)
    if args.timing:
        n = min(args.episodes, 5)
        print(f"ms per filter call on the observations of {n} 'Proposed' rollouts (liveness off: same inputs)")
        for setting in args.settings:
            ms = timing(setting, args.variants, n, args.seed_start)
            print(f"{setting}: " + ", ".join(f"{v} {t:.2f} ms" for v, t in ms.items())
                  + f"; ratio to the first {', '.join(f'{t / next(iter(ms.values())):.2f}' for t in ms.values())}")
        return
    cols = ["SR", "CR", "TO", "infeas", "cert/feas", "feas_contact", "coll_feas", "coll<=10 after fb", "deadlock",
            "ms/call"]
    print(f"deploy protocol, go-to-goal, {args.episodes} episodes from seed {args.seed_start}")
    print(f"| setting | variant | {' | '.join(cols)} |")
    print("|" + "---|" * (len(cols) + 2))
    for setting in args.settings:
        for variant in args.variants:
            t0 = time.perf_counter()
            row = study(setting, variant, args.episodes, args.seed_start).row()
            cells = [f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c]) for c in cols]
            print(f"| {setting} | {variant} | {' | '.join(cells)} |  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
