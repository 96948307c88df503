"""The contacts of the default preset after fallback (infeasible) steps, at Social-Force settings, step by step.

For each listed development seed whose episode ends in contact, the env and the filter wrapper are stepped by hand
(``scripts.backup_collision_diagnosis.run_logged``) and the table prints:

* ``since_inf``: steps from the first infeasible step of the run of steps before the contact in which no more than
  :data:`GAP` consecutive steps passed (the "fallback episode" the contact ends) to the contact; ``n_inf``: the
  infeasible steps of the whole episode; ``last_inf``: steps from the last infeasible step to the contact;
* ``speed``: the robot's speed at the contact step [m/s];
* ``exec``: what the layer executed at the contact step: ``engine`` (the engine's control passed both checks),
  ``candidate`` (a regular candidate passed both) or ``escape`` (none passed: the wide escape), and ``margin`` its
  predicted horizon margin [m];
* ``last_ok``: steps before the contact of the last state from which some control of a dense grid (31 x 31 first
  controls, then braking, holding or full / half speed along 32 headings) keeps clear of the TRUE obstacles over
  1.5 s; ``ok_exec`` / ``ok_margin`` what the layer executed there and its predicted margin, ``ok_pred`` whether
  the same grid finds a clear control against the filter's own prediction there (constant velocity, calibrated
  radius), ``ok_speed`` the robot's speed there, and ``ok_replay`` whether the grid's best control, replayed in a
  copy of the env with the robot driven (so the Social-Force obstacles react to it), stays contact free;
* ``class``: ``prediction`` (the last avoidable step passed both checks: the prediction said it was safe),
  ``search`` (it was a fallback step and the grid finds a control clear of the prediction: the layer's escape did
  not take one), ``prediction+fallback`` (a fallback step from which only the true obstacles leave an escape: the
  constant-velocity prediction showed none), ``unavoidable`` (no analysed state was avoidable: the robot entered
  the window already committed).

The TRUE future of the avoidability check is the env copy carried forward with the robot parked at its position
(velocity zeroed each step): Social-Force obstacles react to the robot, so it is approximate for a moving robot;
``ok_replay`` checks the one control it proposes with the robot driven.

``python -m scripts.fallback_contact_diagnosis --sweep sweeps/dev_backup_after_fallback.toml --records
docs/results/dev_backup/records.csv`` diagnoses every contact of a sweep's points (each rerun by hand; a row whose run
does not end as its record did is flagged); ``--setting 20/0 --seeds 20168`` named episodes instead (the default
preset; ``--method`` another, ``--filter name=value`` overrides, ``--env name=value`` env overrides on top of the
setting's, e.g. ``--env "obstacle_policy='linear'"``, ``--configs N`` the first N configurations of ``--seed-range``,
default ``dev``; ``--seeds`` takes any seeds, test ones included, for diagnosis only); ``--trace`` prints every
analysed step; ``--cause`` adds the obstacle the robot touches (the nearest at the contact step):

* ``hit_speed``: its speed on the contact step [m/s]; ``robot_in`` / ``hit_in``: the robot's and its velocity on
  that step along the line towards the other [m/s] (positive: moving into the contact);
* ``hit_err``: its largest constant-velocity prediction error over the 1.5 s horizon from the last avoidable state
  (the observed position and velocity carried forward, against the true future) [m], nan where it was not in
  range there; ``hit_turned``: whether it reached its goal and turned around from the step into that state to the
  end of the horizon (the obstacles turn back towards their start within 0.3 m of their goal, slowing within 1 m of
  it; the observed velocity of a turn on the step into the state is still the old one).
"""

from __future__ import annotations

import argparse
import copy
from typing import Any

import numpy as np

from scripts.backup_collision_diagnosis import (
    HORIZON_STEPS,
    StepLog,
    avoidable,
    grid,
    parked_future,
    run_logged,
    target_gaps,
    trace_step,
    true_future,
)

GAP = 10
"""Consecutive passing steps that end a run of fallback steps (``since_inf``)."""
WINDOW = 40
"""Steps before a contact that are analysed."""


def setting(label: str) -> dict[str, Any]:
    """The env overrides of a setting label ``N/sigma`` (Social-Force obstacles)."""
    n, sigma = label.split("/")
    return {"num_obstacles": int(n), "noise_std": float(sigma)}


def executed(sf: dict[str, Any]) -> str:
    """What the backup layer executed on a step (module docstring, ``exec``)."""
    if not sf["backup_replaced"]:
        return "engine"
    return "candidate" if sf["feasible"] else "escape"


def best_control(env: Any, log: StepLog) -> tuple[np.ndarray, np.ndarray, float]:
    """The grid's best first control (2,) and escape target (2,) against the parked-robot true future, its gap [m]."""
    model = env.unwrapped._params.robot
    robot = np.asarray(log.obs["robot"], float)
    future = true_future(log.snapshot, HORIZON_STEPS)
    radii = log.snapshot._state.crowd.radii[0] + float(model.radius)
    first = grid(model)
    _, low, targets = target_gaps(model, robot, first, future, radii)
    g, k = np.unravel_index(int(np.argmax(low)), low.shape)
    return first[g], targets[g, k], float(low[g, k])


def replay(env: Any, log: StepLog, first: np.ndarray, target: np.ndarray) -> bool:
    """Whether ``first`` then tracking ``target`` stays contact free over the horizon, the robot driven in a copy."""
    model = env.unwrapped._params.robot
    sim = copy.deepcopy(log.snapshot)
    u = first
    for _ in range(HORIZON_STEPS):
        lim = np.asarray(model.action_limit, float)
        _, _, terminated, _, info = sim.step(np.clip(u, -lim, lim))
        if info.get("collision", False):
            return False
        if terminated:
            return True
        v = sim._state.robot[0, 2:4]
        u = (target - v) / float(model.dt) if model.double_integrator else target
    return True


def since_first_infeasible(feasible: list[bool]) -> tuple[int, int]:
    """Steps from the first infeasible step of the contact's fallback run to the contact, and from the last one."""
    last = len(feasible) - 1
    inf = [i for i, f in enumerate(feasible) if not f]
    if not inf:
        return -1, -1
    first = inf[-1]
    for i in reversed(inf[:-1]):
        if first - i > GAP:
            break
        first = i
    return last - first, last - inf[-1]


def diagnose(env: Any, logs: list[StepLog], feasible: list[bool]) -> dict[str, Any]:
    """One table row for a collided episode (the last log is the contact step)."""
    last = logs[-1]
    since, last_inf = since_first_infeasible(feasible)
    row: dict[str, Any] = {
        "since_inf": since, "last_inf": last_inf, "n_inf": int(np.sum(~np.asarray(feasible))),
        "speed": float(np.hypot(*np.asarray(last.obs["robot"], float)[2:4])), "exec": executed(last.sf),
        "margin": float(last.sf["backup_margin"]),
        "last_ok": -1, "ok_exec": "-", "ok_margin": float("nan"), "ok_pred": "-", "ok_speed": float("nan"),
        "ok_replay": "-", "class": "unavoidable",
    }
    for back in range(len(logs)):
        lg = logs[-1 - back]
        if not avoidable(env, lg, predicted=False)[1]:
            continue
        pred = avoidable(env, lg, predicted=True)[1]
        first, target, _ = best_control(env, lg)
        kind = executed(lg.sf)
        row.update(last_ok=back, ok_exec=kind, ok_margin=float(lg.sf["backup_margin"]), ok_pred=pred,
                   ok_speed=float(np.hypot(*np.asarray(lg.obs["robot"], float)[2:4])),
                   ok_replay=replay(env, lg, first, target))
        row["class"] = "prediction" if lg.sf["feasible"] else ("search" if pred else "prediction+fallback")
        break
    return row


def contact_cause(env: Any, logs: list[StepLog], last_ok: int) -> dict[str, Any]:
    """The obstacle the robot touches and what it did (``--cause``, module docstring); ``logs`` end at the contact."""
    state, model = env.unwrapped._state, env.unwrapped._params.robot
    c = state.crowd
    robot = state.robot[0]
    rel = c.positions[0] - robot[None, :2]
    hit = int(np.argmin(np.sqrt((rel * rel).sum(-1)) - c.radii[0]))
    toward = rel[hit] / max(float(np.hypot(*rel[hit])), 1e-12)
    at = len(logs) - 1 - last_ok if last_ok >= 0 else 0
    lg, before = logs[at], logs[max(at - 1, 0)]  # the state before: a turn on the step into it is not observed yet
    future, after = parked_future(lg.snapshot, HORIZON_STEPS)
    o = np.asarray(lg.obs["obstacles"], float)[hit]
    t = float(model.dt) * np.arange(1, HORIZON_STEPS + 1)[:, None]
    err = np.sqrt(((o[None, :2] + t * o[None, 2:4] - future[:, hit]) ** 2).sum(-1)).max()
    seen = bool(np.asarray(lg.sf["in_range"], bool)[hit])
    return {"hit_speed": float(np.hypot(*c.velocities[0, hit])), "robot_in": float(robot[2:4] @ toward),
            "hit_in": float(-c.velocities[0, hit] @ toward), "hit_err": float(err) if seen else float("nan"),
            "hit_turned": bool(np.any(after._state.crowd.goals[0, hit] != before.snapshot._state.crowd.goals[0, hit]))}


def trace(env: Any, logs: list[StepLog]) -> None:
    """Print the analysed steps of a collided episode, oldest first (``--trace``)."""
    for back in range(len(logs) - 1, -1, -1):
        lg = logs[-1 - back]
        _, th, ph, r, gap = trace_step(env, lg)
        u = np.asarray(lg.sf["u_safe"], float)
        print(f"    -{back:2d} {executed(lg.sf):9s} feasible={int(lg.sf['feasible'])} "
              f"margin={float(lg.sf['backup_margin']):+.3f} v=({r[2]:+.2f},{r[3]:+.2f}) |v|={np.hypot(r[2], r[3]):.2f} "
              f"u=({u[0]:+.2f},{u[1]:+.2f}) gap={gap:.3f} trueH={int(th)} pred={int(ph)}")


HEAD = ("point", "seed", "steps", "since_inf", "last_inf", "n_inf", "speed", "exec", "margin", "last_ok", "ok_exec",
        "ok_margin", "ok_pred", "ok_speed", "ok_replay", "class")
"""The table's columns."""
CAUSE_HEAD = ("hit_speed", "robot_in", "hit_in", "hit_err", "hit_turned")
"""The columns ``--cause`` adds (:func:`contact_cause`)."""


def sweep_contacts(sweep_path: str, records_path: str) -> list[tuple[str, Any, dict[str, Any], int, int]]:
    """Every episode of a sweep's points that ended in contact in ``records_path``.

    Returns:
        (point label, method, env overrides, seed, recorded steps) per contact, in the sweep's order.
    """
    import csv

    from crowd_bench.methods import get_method
    from crowd_bench.seeds import seed_range
    from crowd_bench.sweep import load_sweep, sweep_specs

    sweep = load_sweep(sweep_path)
    with open(records_path, newline="") as f:
        steps = {r["key"]: int(r["steps"]) for r in csv.DictReader(f) if r["outcome"] == "collision"}
    pairs = sweep_specs(sweep, [get_method(m) for m in sweep.methods], seed_range(sweep.seeds, sweep.configs))
    return [(";".join(f"{k}={v}" for k, v in point.values), spec.method, dict(spec.env), spec.seed, steps[spec.key])
            for point, spec in pairs if spec.key in steps]


def assignments(items: list[str]) -> dict[str, Any]:
    """``name=value`` items (the value a Python literal) as a dict."""
    import ast

    return {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in items)}


def listed_contacts(args: argparse.Namespace) -> list[tuple[str, Any, dict[str, Any], int, int]]:
    """The episodes named on the command line (``--setting``, ``--env``, ``--seeds`` or ``--configs``, ``--filter``)."""
    from crowd_bench.methods import get_method
    from crowd_bench.seeds import seed_range

    method = get_method(args.method)
    if args.filter:
        method = method.with_filter_options(**assignments(args.filter))
    label = ";".join([args.setting, *args.env, *args.filter])
    seeds = seed_range(args.seed_range, args.configs) if args.configs else args.seeds
    env = {**setting(args.setting), **assignments(args.env)}
    return [(label, method, env, seed, -1) for seed in seeds]


def build_parser() -> argparse.ArgumentParser:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", default=None, help="diagnose every contact of this sweep's points (with --records)")
    parser.add_argument("--records", default=None, help="the records.csv the sweep wrote")
    parser.add_argument("--method", default="Proposed (backup, escape)")
    parser.add_argument("--setting", default="20/0", help="N/sigma, Social-Force obstacles")
    parser.add_argument("--seeds", type=int, nargs="*", default=[])
    parser.add_argument("--configs", type=int, default=0, help="scan the first N of --seed-range instead")
    parser.add_argument("--seed-range", default="dev", help="the seed range of --configs (crowd_bench.seeds)")
    parser.add_argument("--filter", nargs="*", default=[], help="filter options name=value (Python literals)")
    parser.add_argument("--env", nargs="*", default=[], help="env overrides name=value (Python literals)")
    parser.add_argument("--trace", action="store_true")
    parser.add_argument("--cause", action="store_true", help="add the contact obstacle's columns (contact_cause)")
    return parser


def main(argv: list[str] | None = None) -> dict[str, dict[str, int]]:
    """Print the table (Markdown) and, per point, the contacts of each class; returns those counts."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.sweep is None) != (args.records is None):
        parser.error("--sweep and --records go together")
    jobs = sweep_contacts(args.sweep, args.records) if args.sweep else listed_contacts(args)
    head = HEAD + CAUSE_HEAD if args.cause else HEAD
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    counts: dict[str, dict[str, int]] = {}
    for label, method, env_overrides, seed, recorded in jobs:
        env, logs, feasible, collided = run_logged(method, env_overrides, seed, WINDOW)
        steps = env.unwrapped.steps
        if not collided or recorded not in (-1, steps):
            print(f"| {label} | {seed} | {steps} | no contact |" if not collided else
                  f"| {label} | {seed} | {steps} | the record ended at step {recorded} |", flush=True)
            continue
        row = diagnose(env, logs, feasible)
        if args.cause:
            row.update(contact_cause(env, logs, row["last_ok"]))
        counts.setdefault(label, {})
        counts[label][row["class"]] = counts[label].get(row["class"], 0) + 1
        cells = [label, str(seed), str(steps)] + [f"{v:.3f}" if isinstance(v, float) else str(v) for v in row.values()]
        print("| " + " | ".join(cells) + " |", flush=True)
        if args.trace:
            trace(env, logs)
    print()
    for label, per_class in counts.items():
        print(f"- {label}: " + ", ".join(f"{k} {v}" for k, v in sorted(per_class.items())))
    return counts


if __name__ == "__main__":
    main()
