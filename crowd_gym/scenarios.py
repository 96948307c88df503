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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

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
    largest = capacity(config, name)
    if n > largest:
        raise ValueError(f"num_obstacles={n} does not fit scenario {name!r}; at most {largest} with these radii")
    robot_start = np.array([0.0, -config.robot_start_distance / 2])
    robot_goal = np.array([0.0, config.robot_start_distance / 2])
    radii = rng.choice(np.asarray(config.obstacle_radii), size=n)
    max_speeds = rng.choice(np.asarray(config.obstacle_speeds), size=n)
    placed = _sequential(name, config, rng, radii, robot_start, robot_goal) if n <= SEQUENTIAL_MAX_OBSTACLES else None
    starts, goals = placed if placed is not None else _slots(name, config, rng, n, robot_start, robot_goal)
    return Scenario(name, robot_start, robot_goal, starts, goals, max_speeds, radii)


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
            start, goal = _draw(name, config, rng, r, half)
            need = placed_r[: i + 1] + r + clearance
            if (_distances(placed_s[: i + 1], start) > need).all() and (
                _distances(placed_g[: i + 1], goal) > need
            ).all():
                break
        else:
            return None
        placed_s[i + 1], placed_g[i + 1], placed_r[i + 1] = start, goal, r
    return placed_s[1:].copy(), placed_g[1:].copy()


def _distances(points: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Euclidean distances (M,) from ``points`` (M, 2) to ``point`` (2,) (``np.linalg.norm``'s sum)."""
    d = points - point
    return np.sqrt(np.add.reduce(d * d, axis=1))


def _draw(name: str, config: CrowdNavConfig, rng: np.random.Generator, r: float, half: float):
    """One candidate (start, goal) of shape (2,) each for an obstacle of radius ``r``."""
    lim = half - r
    if name == "circle_crossing":
        angle = rng.uniform(0.0, 2 * np.pi)
        start = config.circle_radius * np.array([np.cos(angle), np.sin(angle)]) + rng.uniform(-1.0, 1.0, 2)
        start = np.minimum(np.maximum(start, -lim), lim)
        goal = -start
    else:
        side = rng.choice([-1.0, 1.0])
        start = np.array([side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)])
        goal = np.array([-side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)])
    return start, goal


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
