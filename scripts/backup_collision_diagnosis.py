"""Why the backup preset still collides: each contact of a few development episodes, taken apart step by step.

The env and the filter wrapper are stepped by hand (the benchmark's env and policy, ``crowd_bench.methods.build``).
A deep copy of the env before each step, carried forward with the robot parked, gives the obstacles' TRUE positions
over the next steps (the obstacles of these settings do not react to the robot). For each collision the table
prints:

* ``infeas``: steps from the first infeasible step of the last 20 before the contact to the contact step (-1: none)
  and ``n_inf`` the infeasible steps among those 20;
* ``speed``: the robot's speed [m/s] at the contact step; ``passive``: below 0.05 m/s (hit at rest);
* ``repl`` / ``margin``: whether the backup layer replaced the engine's control at the contact step and its horizon
  margin [m] there;
* ``true1`` / ``trueH``: whether ANY control of a dense grid over the box kept clear of the TRUE obstacles for one
  step / for the horizon (1.5 s; the first control, then any of a set of escape targets: brake, hold, and full or
  half speed along 32 headings) at the contact step;
* ``pred``: the same horizon check against the filter's own prediction (constant velocity, calibrated radius);
* ``last_ok``: how many steps before the contact the state was last avoidable over the horizon (TRUE obstacles),
  and ``filt_ok`` whether the filter's step there passed both its checks (a certified, horizon-clear step whose
  successor was already unavoidable: the prediction was wrong) or was infeasible (an escape existed but was not
  found).

``python -m scripts.backup_collision_diagnosis`` (the listed seeds, a few minutes on one core; ``--trace`` prints every
analysed step, ``--method "Proposed (backup, escape)"`` the same seeds under the escape preset).
"""

from __future__ import annotations

import argparse
import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

HORIZON_STEPS = 15
"""Steps of the avoidability check (1.5 s at dt 0.1 s, the preset's ``backup_horizon``)."""
GRID = 31
"""Points per axis of the first-control grid."""
HEADINGS = 32
"""Escape headings of the avoidability check."""
WINDOW = 20
"""Steps before a contact that are analysed."""

SETTINGS: dict[str, tuple[dict[str, Any], dict[str, Any], tuple[int, ...]]] = {
    # label: (env overrides, filter overrides, the dev seeds among the first 200 whose episode ends in contact under
    # the default preset, sweeps/dev_backup_escape.toml; none at 15 obstacles and sigma 0.05: --configs scans)
    "linear 20/0": ({"num_obstacles": 20, "noise_std": 0.0, "obstacle_policy": "linear"}, {},
                    (20010, 20034, 20037, 20060, 20076, 20088, 20102, 20118, 20122, 20132, 20143, 20153, 20161, 20163,
                     20168)),
    "sfm 20/0": ({"num_obstacles": 20, "noise_std": 0.0}, {}, (20032, 20075, 20118, 20136, 20152, 20158, 20174)),
    "15/0.05": ({"num_obstacles": 15, "noise_std": 0.05}, {}, ()),
    "diffcvar": ({"preset": "diffcvar", "robot": "holonomic"}, {"gamma": 0.25, "lookahead": 0.75},
                 (20018, 20058, 20110, 20113, 20152, 20155)),
}


@dataclass
class StepLog:
    """What one step of an episode left behind (the state before it)."""

    snapshot: Any
    obs: dict[str, np.ndarray]
    sf: dict[str, Any]
    action: np.ndarray


def true_future(snapshot: Any, steps: int) -> np.ndarray:
    """The obstacles' true positions over ``steps`` steps after the snapshot's state, (steps, N, 2) [m]."""
    return parked_future(snapshot, steps)[0]


def parked_future(snapshot: Any, steps: int) -> tuple[np.ndarray, Any]:
    """:func:`true_future` (steps, N, 2) [m] and the env copy it leaves after the last step (the robot parked)."""
    env = copy.deepcopy(snapshot)
    out = []
    for _ in range(steps):
        env._state.robot[0, 2:] = 0.0
        env._needs_reset = False
        env.step(np.zeros(2))
        out.append(env._state.crowd.positions[0].copy())
    return np.stack(out), env


def escape_targets(model: Any) -> np.ndarray:
    """The fixed escape velocities [m/s] (2 * HEADINGS + 1, 2): rest, then full and half speed along each heading."""
    ang = 2 * np.pi * np.arange(HEADINGS) / HEADINGS
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    vmax = float(model.max_speed)
    return np.concatenate([np.zeros((1, 2)), vmax * dirs, 0.5 * vmax * dirs])


def target_gaps(model: Any, robot: np.ndarray, first: np.ndarray, obstacles: np.ndarray,
                radii: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each first control (G, 2) followed by tracking each escape target, against positions (H, N, 2) at steps 1..H.

    Returns:
        The one-step gap [m] (G,), the smallest gap over the horizon [m] (G, K) and the target velocities [m/s]
        (G, K, 2) (:func:`escape_targets`, then holding the first step's velocity).
    """
    from crowd_gym.robot import robot_step

    g = first.shape[0]
    s1 = robot_step(model, np.repeat(robot[None, :4], g, axis=0), first)
    gap1 = (np.sqrt(((s1[:, None, :2] - obstacles[0][None]) ** 2).sum(-1)) - radii).min(-1)
    targets = escape_targets(model)
    k = targets.shape[0] + 1  # + hold
    s = np.repeat(s1[:, None], k, axis=1).reshape(-1, 4)
    tgt = np.concatenate([np.repeat(targets[None], g, 0), s1[:, None, 2:]], axis=1).reshape(-1, 2)
    low = np.repeat(gap1, k)
    for j in range(1, obstacles.shape[0]):
        v = s[:, 2:]
        u = (tgt - v) / float(model.dt) if model.double_integrator else tgt
        s = robot_step(model, s, u)
        gap = (np.sqrt(((s[:, None, :2] - obstacles[j][None]) ** 2).sum(-1)) - radii).min(-1)
        low = np.minimum(low, gap)
    return gap1, low.reshape(g, k), tgt.reshape(g, k, 2)


def rollouts(model: Any, robot: np.ndarray, first: np.ndarray, obstacles: np.ndarray,
             radii: np.ndarray) -> np.ndarray:
    """Smallest surface gap [m] of each first control (G, 2) over one step (column 0) and the horizon (column 1).

    The first control, then the best of the escape targets (:func:`target_gaps`); ``obstacles`` (H, N, 2)
    positions at steps 1..H.
    """
    gap1, low, _ = target_gaps(model, robot, first, obstacles, radii)
    return np.stack([gap1, low.max(axis=1)], axis=1)


def grid(model: Any) -> np.ndarray:
    """The first controls of the avoidability check: a GRID x GRID grid over the box (GRID**2, 2)."""
    lim = float(np.max(model.action_limit))
    axis = np.linspace(-lim, lim, GRID)
    return np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)


def avoidable(env: Any, log: StepLog, predicted: bool) -> tuple[bool, bool]:
    """Whether some grid control keeps clear one step and over the horizon from the state before ``log``'s step."""
    model = env.unwrapped._params.robot
    obs = log.obs
    robot = np.asarray(obs["robot"], float)
    if predicted:
        o = np.asarray(obs["obstacles"], float)
        r_safe = np.asarray(log.sf["r_safe"], float)
        rows = np.asarray(log.sf["in_range"], bool)
        j = np.arange(1, HORIZON_STEPS + 1)[:, None, None] * float(model.dt)
        future = o[None, rows, :2] + j * o[None, rows, 2:4]
        radii = r_safe[rows]
    else:
        future = true_future(log.snapshot, HORIZON_STEPS)
        c = log.snapshot._state.crowd
        radii = c.radii[0] + float(model.radius)
    if future.shape[1] == 0:
        return True, True
    best = rollouts(model, robot, grid(model), future, radii).max(axis=0)
    return bool(best[0] > 0.0), bool(best[1] > 0.0)


def run_logged(method: Any, env_overrides: dict[str, Any], seed: int,
               window: int = WINDOW) -> tuple[Any, list[StepLog], list[bool], bool]:
    """Step the episode by hand.

    Returns:
        The env, the logs of the last ``window`` + 1 steps, every step's ``feasible`` flag, whether it collided.
    """
    from crowd_bench.methods import build

    built = build(method, env_overrides)
    env, policy = built.env, built.policy
    obs, _ = env.reset(seed=seed)
    policy.reset()
    logs: list[StepLog] = []
    feasible: list[bool] = []
    while True:
        snapshot = copy.deepcopy(env.unwrapped)
        action = policy.act(obs)
        before = {k: np.array(v, copy=True) for k, v in obs.items()}
        obs, _, terminated, truncated, info = env.step(action)
        sf = dict(info["safety_filter"])
        feasible.append(bool(sf["feasible"]))
        logs.append(StepLog(snapshot, before, sf, np.asarray(action, float)))
        logs = logs[-(window + 1):]
        if terminated or truncated:
            return env, logs, feasible, bool(info.get("collision", False))


def run_episode(method: Any, env_overrides: dict[str, Any], seed: int) -> tuple[Any, list[StepLog], bool]:
    """Step the episode by hand; the env, the logs of the last :data:`WINDOW` + 1 steps, whether it collided."""
    env, logs, _, collided = run_logged(method, env_overrides, seed)
    return env, logs, collided


def diagnose(env: Any, logs: list[StepLog]) -> dict[str, Any]:
    """One table row for a collided episode (the last log is the contact step)."""
    last = logs[-1]
    feasible = [bool(lg.sf["feasible"]) for lg in logs]
    inf = [i for i, f in enumerate(feasible) if not f]
    speed = float(np.hypot(*np.asarray(last.obs["robot"], float)[2:4]))
    true1, true_h = avoidable(env, last, predicted=False)
    _, pred_h = avoidable(env, last, predicted=True)
    last_ok, filt_ok = -1, "-"
    for back in range(len(logs)):
        lg = logs[-1 - back]
        if avoidable(env, lg, predicted=False)[1]:
            last_ok = back
            filt_ok = "pass" if lg.sf["feasible"] else "infeasible"
            break
    return {
        "infeas": len(logs) - 1 - inf[0] if inf else -1, "n_inf": len(inf), "speed": speed,
        "passive": speed < 0.05, "repl": bool(last.sf["backup_replaced"]), "margin": float(last.sf["backup_margin"]),
        "true1": true1, "trueH": true_h, "pred": pred_h, "last_ok": last_ok, "filt_ok": filt_ok,
    }


def trace_step(env: Any, lg: StepLog) -> tuple[bool, bool, bool, np.ndarray, float]:
    """One analysed step of a trace.

    Returns:
        Avoidable over one step and over the horizon (true obstacles), over the horizon (the prediction), the
        observed robot row (7,) and the observed nearest surface gap [m].
    """
    t1, th = avoidable(env, lg, predicted=False)
    _, ph = avoidable(env, lg, predicted=True)
    r, o = np.asarray(lg.obs["robot"], float), np.asarray(lg.obs["obstacles"], float)
    gap = float((np.hypot(o[:, 0] - r[0], o[:, 1] - r[1]) - o[:, 4] - r[6]).min()) if o.size else np.inf
    return t1, th, ph, r, gap


def trace(env: Any, logs: list[StepLog]) -> None:
    """Print the analysed steps of a collided episode, oldest first (``--trace``)."""
    for back in range(len(logs) - 1, -1, -1):
        lg = logs[-1 - back]
        t1, th, ph, r, gap = trace_step(env, lg)
        print(f"    -{back:2d} feasible={int(lg.sf['feasible'])} replaced={int(lg.sf['backup_replaced'])} "
              f"policy={int(lg.sf['backup_policy']):2d} margin={float(lg.sf['backup_margin']):+.3f} "
              f"v=({r[2]:+.2f},{r[3]:+.2f}) gap={gap:.3f} true1={int(t1)} trueH={int(th)} pred={int(ph)}")


def main(argv: list[str] | None = None) -> None:
    """Print the table."""
    from crowd_bench.methods import get_method
    from crowd_bench.seeds import seed_range

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="Proposed (backup)")
    parser.add_argument("--configs", type=int, default=0,
                        help="scan the first N dev configurations of each setting instead of its listed seeds")
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--trace", action="store_true", help="also print the analysed steps of each contact")
    args = parser.parse_args(argv)
    base = get_method(args.method)
    print(f"method {args.method!r}; " + (f"dev configurations 0..{args.configs - 1}" if args.configs
                                         else "the listed dev seeds") + " per setting")
    head = ("setting", "seed", "steps", "infeas", "n_inf", "speed", "passive", "repl", "margin", "true1", "trueH",
            "pred", "last_ok", "filt_ok")
    print(" | ".join(head))
    for label in args.settings:
        env_overrides, filter_overrides, seeds = SETTINGS[label]
        method = base.with_filter_options(**filter_overrides) if filter_overrides else base
        for seed in seed_range("dev", args.configs) if args.configs else seeds:
            env, logs, collided = run_episode(method, env_overrides, seed)
            if not collided:
                continue
            row = diagnose(env, logs)
            steps = env.unwrapped.steps
            cells = [label, str(seed), str(steps)] + [
                f"{v:.3f}" if isinstance(v, float) else str(v) for v in row.values()]
            print(" | ".join(cells), flush=True)
            if args.trace:
                trace(env, logs)


if __name__ == "__main__":
    main()
