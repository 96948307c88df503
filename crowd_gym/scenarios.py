"""Seeded scenario generation: robot start and goal, obstacle starts, goals, speeds and radii.

Two placement methods share one set of guarantees (tested for every accepted ``num_obstacles``):

* obstacle starts keep a surface gap > ``MIN_SPAWN_CLEARANCE`` from each other (goals likewise), and
  a surface gap > ``ROBOT_CLEARANCE - SPAWN_CLEARANCE`` from the robot's start (goals: from its goal);
* every start and goal lies inside the arena (centre at least a radius from the walls).

**Sequential sampling** (up to ``SEQUENTIAL_MAX_OBSTACLES`` obstacles, the protocol's settings):
each obstacle's start is drawn as in CrowdNav and redrawn until it keeps ``r_i + r_j +
SPAWN_CLEARANCE`` from every placed one (the clearance is halved after every 50 rejected draws).
If an obstacle finds no valid draw in ``_MAX_TRIES`` the scene is redrawn with slots.

**Jittered slots** (more obstacles, or the rare sequential failure): a hexagonal lattice of slots
spaced so that jittered discs of the largest radius keep ``SPAWN_CLEARANCE``; ``num_obstacles``
slots are drawn at once without replacement (circle crossing prefers slots near the circle) and
jittered by U(-SLOT_JITTER, SLOT_JITTER) per axis. The number of usable slots is the scenario's
capacity (:func:`crowd_gym.layout.capacity`), which :class:`crowd_gym.config.CrowdNavConfig` checks at construction.

**Outer circle** (``obstacle_spawn="outer_circle"``): the obstacles start outside the arena, on the circle of
radius R = arena_size / sqrt(2) (through the arena's corners), jittered by U(-1, 1) m per axis, each goal the
antipodal point; each obstacle takes the first of ``OUTER_TRIES`` candidates whose start keeps
r_i + r_j + ``OUTER_CLEARANCE`` from the placed ones' starts and goals and is at least R / 2 from the robot's
start and goal (none: the first candidate). An obstacle within its radius + ``GOAL_SWITCH`` of its goal draws a new
goal (:func:`renew_goals`): the first of ``OUTER_TRIES`` points of the circle jittered by U(-0.5, 0.5) v_max per
axis that keeps r + robot radius + ``OUTER_CLEARANCE`` from the robot and its goal and r_i + r_j +
``OUTER_CLEARANCE`` from the other obstacles and their goals (none: it keeps its goal). Centres stay within
+-(R + ``OUTER_MARGIN``) (:func:`outer_bound`).

**Robot spawn** ``"circle_random"``: the robot starts at a uniform angle on the circle of radius arena_size / 2;
its goal is the first of ``OUTER_TRIES`` uniform points of the arena at least ``robot_goal_min_distance`` from
the start (none: the antipodal point).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from crowd_gym import kernels
from crowd_gym.layout import ROBOT_CLEARANCE, SLOT_JITTER, SPAWN_CLEARANCE, capacity, layout_for

if TYPE_CHECKING:
    from crowd_gym.config import CrowdNavConfig

SCENARIO_NAMES = ("circle_crossing", "square_crossing")
# Smallest clearance [m] the sequential sampler relaxes to (three halvings of SPAWN_CLEARANCE).
MIN_SPAWN_CLEARANCE = SPAWN_CLEARANCE / 8
# Largest num_obstacles drawn by sequential sampling; more are placed in jittered slots.
SEQUENTIAL_MAX_OBSTACLES = 20
# Width [m] of the preference of circle-crossing slots for the circle (Gaussian in |slot| - radius).
RING_WIDTH = 1.0
_MAX_TRIES = 200
OUTER_TRIES = 100  # candidates per outer-circle start, new goal or random robot goal
OUTER_JITTER = 1.0  # m: per-axis jitter U(-1, 1) of an outer-circle start
OUTER_CLEARANCE = 0.25  # m: clearance beyond touching discs between outer-circle starts (goals)
OUTER_MARGIN = 2.0  # m: obstacle centres stay within +-(R + OUTER_MARGIN) of the arena's centre
GOAL_SWITCH = 0.1  # m: an outer-circle obstacle within its radius + this of its goal draws a new one
GOAL_JITTER = 0.5  # per-axis jitter U(-0.5, 0.5) v_max [m] of a new outer-circle goal


@dataclass(frozen=True)
class Scenario:
    """One episode's initial conditions. Arrays: positions (N, 2) [m], speeds and radii (N,)."""

    name: str
    robot_start: np.ndarray
    robot_goal: np.ndarray
    starts: np.ndarray
    goals: np.ndarray
    max_speeds: np.ndarray
    radii: np.ndarray


def generate(config: CrowdNavConfig, rng: np.random.Generator, scenario: str | None = None) -> Scenario:
    """Draw a scenario of type ``scenario`` (default ``config.scenario``) from ``rng``.

    Circle crossing: start near the circle of radius ``circle_radius`` (sequential: uniform angle,
    jittered by U(-1, 1) m per axis), goal antipodal. Square crossing: start on one half of the arena,
    goal on the other (left/right). See the module docstring for the clearances.

    Raises:
        ValueError: unknown scenario name, or more obstacles than :func:`capacity` allows for it.
    """
    name = scenario or config.scenario
    if name not in SCENARIO_NAMES:
        raise ValueError(f"scenario {name!r} is not allowed; choose one of {list(SCENARIO_NAMES)}")
    n = config.num_obstacles
    outer = config.obstacle_spawn == "outer_circle"
    largest = capacity(config, name)
    if n > largest and not outer:
        raise ValueError(f"num_obstacles={n} does not fit scenario {name!r}; at most {largest} with these radii")
    if config.robot_spawn == "circle_random":
        robot_start, robot_goal = _random_robot(config, rng)
    else:
        robot_start = np.array([0.0, -config.robot_start_distance / 2])
        robot_goal = np.array([0.0, config.robot_start_distance / 2])
    radii = rng.choice(np.asarray(config.obstacle_radii), size=n)
    if config.obstacle_speed_draw == "uniform":
        max_speeds = rng.uniform(min(config.obstacle_speeds), max(config.obstacle_speeds), size=n)
    else:
        max_speeds = rng.choice(np.asarray(config.obstacle_speeds), size=n)
    if outer:
        starts, goals = _outer_circle(config, rng, radii, robot_start, robot_goal)
        return Scenario(name, robot_start, robot_goal, starts, goals, max_speeds, radii)
    placed = _sequential(name, config, rng, radii, robot_start, robot_goal) if n <= SEQUENTIAL_MAX_OBSTACLES else None
    starts, goals = placed if placed is not None else _slots(name, config, rng, n, robot_start, robot_goal)
    return Scenario(name, robot_start, robot_goal, starts, goals, max_speeds, radii)


# ------------------------------------------------------------------------------------- outer circle
def outer_radius(config: CrowdNavConfig) -> float:
    """Radius R [m] of the outer circle: arena_size / sqrt(2), through the arena's corners."""
    return config.arena_size / np.sqrt(2.0)


def outer_bound(config: CrowdNavConfig) -> float:
    """Bound [m] of the outer-circle obstacles' centres per axis: R + ``OUTER_MARGIN``."""
    return float(outer_radius(config) + OUTER_MARGIN)


def _circle_points(config: CrowdNavConfig, rng: np.random.Generator, jitter: float | np.ndarray) -> np.ndarray:
    """``OUTER_TRIES`` candidates (K, 2) [m]: uniform angles on the outer circle plus U(-jitter, jitter) per axis."""
    angles = rng.uniform(0.0, 2 * np.pi, OUTER_TRIES)
    noise = rng.uniform(-1.0, 1.0, (OUTER_TRIES, 2)) * jitter
    return outer_radius(config) * np.column_stack([np.cos(angles), np.sin(angles)]) + noise


def _first_valid(candidates: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    """The first row of ``candidates`` (K, 2) where ``valid`` (K,) holds, or None."""
    hits = np.flatnonzero(valid)
    return candidates[hits[0]].copy() if hits.size else None


def _clear(candidates: np.ndarray, points: np.ndarray, need: np.ndarray | float) -> np.ndarray:
    """Whether each candidate (K, 2) keeps at least ``need`` (M,) [m] from every point (M, 2); (K,)."""
    if len(points) == 0:
        return np.ones(len(candidates), dtype=bool)
    d = candidates[:, None, :] - points[None, :, :]
    return (np.sqrt(np.add.reduce(d * d, axis=-1)) >= need).all(axis=1)


def _outer_circle(
    config: CrowdNavConfig, rng: np.random.Generator, radii: np.ndarray, robot_start: np.ndarray,
    robot_goal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (N, 2) on the outer circle, obstacle after obstacle (module docstring)."""
    n = len(radii)
    starts, goals = np.empty((n, 2)), np.empty((n, 2))
    robot_keep = outer_radius(config) / 2
    robot_points = np.stack([robot_start, robot_goal])
    for i in range(n):
        candidates = _circle_points(config, rng, OUTER_JITTER)
        need = radii[:i] + radii[i] + OUTER_CLEARANCE
        valid = (_clear(candidates, starts[:i], need) & _clear(candidates, goals[:i], need)
                 & _clear(candidates, robot_points, robot_keep))
        chosen = _first_valid(candidates, valid)
        starts[i] = candidates[0] if chosen is None else chosen
        goals[i] = -starts[i]
    return starts, goals


def renew_goals(
    config: CrowdNavConfig, rng: np.random.Generator, positions: np.ndarray, goals: np.ndarray, radii: np.ndarray,
    max_speeds: np.ndarray, robot_position: np.ndarray, robot_goal: np.ndarray,
) -> None:
    """Give every outer-circle obstacle within its radius + ``GOAL_SWITCH`` of its goal a new goal, in place.

    One scene: positions, goals (N, 2) [m], radii, max_speeds (N,), robot position and goal (2,) [m]. Draws
    from ``rng`` only for such obstacles, in index order (module docstring).
    """
    d = goals - positions
    reached = np.flatnonzero(np.sqrt(np.add.reduce(d * d, axis=1)) <= radii + GOAL_SWITCH)
    robot_points = np.stack([robot_position, robot_goal])
    for i in reached:
        candidates = _circle_points(config, rng, GOAL_JITTER * max_speeds[i])
        others = np.arange(len(radii)) != i
        need = radii[others] + radii[i] + OUTER_CLEARANCE
        valid = (_clear(candidates, robot_points, radii[i] + config.robot_radius + OUTER_CLEARANCE)
                 & _clear(candidates, positions[others], need) & _clear(candidates, goals[others], need))
        chosen = _first_valid(candidates, valid)
        if chosen is not None:
            goals[i] = chosen


def _random_robot(config: CrowdNavConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The "circle_random" robot start and goal (2,) [m] (module docstring)."""
    half = config.arena_size / 2
    angle = rng.uniform(0.0, 2 * np.pi)
    start = half * np.array([np.cos(angle), np.sin(angle)])
    candidates = rng.uniform(-half, half, (OUTER_TRIES, 2))
    far = _clear(candidates, start[None], config.robot_goal_min_distance)
    goal = _first_valid(candidates, far)
    return start, (-start if goal is None else goal)


# ---------------------------------------------------------------------------------------- sequential
def _sequential(
    name: str, config: CrowdNavConfig, rng: np.random.Generator, radii: np.ndarray,
    robot_start: np.ndarray, robot_goal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Starts and goals (N, 2) by rejection, obstacle after obstacle; None if one finds no valid draw."""
    n = len(radii)
    half = config.arena_size / 2
    placed_s = np.empty((n + 1, 2))
    placed_g = np.empty((n + 1, 2))
    placed_r = np.empty(n + 1)
    placed_s[0], placed_g[0] = robot_start, robot_goal
    placed_r[0] = config.robot_radius + ROBOT_CLEARANCE - SPAWN_CLEARANCE
    for i in range(n):
        r = radii[i]
        clearance = SPAWN_CLEARANCE
        for attempt in range(_MAX_TRIES):
            if attempt and attempt % 50 == 0:  # crowded arena: relax the clearance, never the overlap
                clearance *= 0.5
            candidate = _draw(name, config, rng, r, half)
            if kernels.place(placed_s, placed_g, placed_r, i + 1, r, clearance, *candidate):
                break
        else:
            return None
        placed_r[i + 1] = r
    return placed_s[1:].copy(), placed_g[1:].copy()


def _draw(
    name: str, config: CrowdNavConfig, rng: np.random.Generator, r: float, half: float
) -> tuple[float, float, float, float]:
    """One candidate start and goal (x, y, x, y) [m] for an obstacle of radius ``r``."""
    lim = half - r
    if name == "circle_crossing":
        angle = rng.uniform(0.0, 2 * np.pi)
        jitter = rng.uniform(-1.0, 1.0, 2)
        x = min(max(config.circle_radius * np.cos(angle) + jitter[0], -lim), lim)
        y = min(max(config.circle_radius * np.sin(angle) + jitter[1], -lim), lim)
        return x, y, -x, -y
    side = rng.choice([-1.0, 1.0])
    start = side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)
    return start[0], start[1], -side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)


# --------------------------------------------------------------------------------------------- slots
def _slots(
    name: str, config: CrowdNavConfig, rng: np.random.Generator, n: int,
    robot_start: np.ndarray, robot_goal: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (n, 2) in jittered slots, all drawn at once."""
    layout = layout_for(config)
    if name == "circle_crossing":
        ring = np.linalg.norm(layout.starts, axis=1) - config.circle_radius
        weight = np.exp(-0.5 * (ring / RING_WIDTH) ** 2)
        pick = rng.choice(len(layout.starts), size=n, replace=False, p=weight / weight.sum())
        starts = layout.starts[pick] + rng.uniform(-SLOT_JITTER, SLOT_JITTER, (n, 2))
        return starts, -starts
    half_cap = capacity(config, name) // 2
    n_left = int(np.clip(rng.binomial(n, 0.5), n - half_cap, half_cap))
    starts = np.concatenate([_pick(rng, layout.left, n_left), _pick(rng, layout.right, n - n_left)])
    goals = np.concatenate([_pick(rng, layout.right_goals, n_left), _pick(rng, layout.left_goals, n - n_left)])
    order = rng.permutation(n)
    jitter = rng.uniform(-SLOT_JITTER, SLOT_JITTER, (2, n, 2))
    return starts[order] + jitter[0], goals[order] + jitter[1]


def _pick(rng: np.random.Generator, slots: np.ndarray, k: int) -> np.ndarray:
    """``k`` distinct rows of ``slots`` (M, 2), uniformly."""
    return slots[rng.choice(len(slots), size=k, replace=False)]
