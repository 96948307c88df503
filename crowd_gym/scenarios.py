"""Seeded scenario generation: robot start and goal, obstacle starts, goals, speeds and radii."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowd_gym.config import CrowdNavConfig

# Extra clearance [m] kept between sampled starts (and between goals) beyond touching discs.
SPAWN_CLEARANCE = 0.2
# Clearance [m] between an obstacle's start (goal) and the robot's start (goal): the robot starts at
# rest, so an obstacle spawned next to it would make every method fail in the first steps.
ROBOT_CLEARANCE = 1.0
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

    Obstacle starts keep ``r_i + r_j + SPAWN_CLEARANCE`` from each other and ``ROBOT_CLEARANCE`` (surface
    gap) from the robot's start; goals likewise from each other and from the robot's goal. Circle crossing: start on the circle of
    radius ``circle_radius`` at a uniform angle, jittered by U(-1, 1) m per axis, goal antipodal.
    Square crossing: start on one half of the arena, goal on the other (left/right).
    """
    name = scenario or config.scenario
    if name not in ("circle_crossing", "square_crossing"):
        raise ValueError(f"scenario {name!r} is not allowed; choose 'circle_crossing' or 'square_crossing'")
    n = config.num_obstacles
    half = config.arena_size / 2
    robot_start = np.array([0.0, -config.robot_start_distance / 2])
    robot_goal = np.array([0.0, config.robot_start_distance / 2])
    radii = rng.choice(np.asarray(config.obstacle_radii), size=n)
    max_speeds = rng.choice(np.asarray(config.obstacle_speeds), size=n)

    starts = np.zeros((n, 2))
    goals = np.zeros((n, 2))
    placed_s = [robot_start]
    placed_g = [robot_goal]
    placed_r = [config.robot_radius + ROBOT_CLEARANCE - SPAWN_CLEARANCE]
    for i in range(n):
        r = radii[i]
        clearance = SPAWN_CLEARANCE
        for attempt in range(_MAX_TRIES):
            if attempt and attempt % 50 == 0:  # crowded arena: relax the clearance, never the overlap
                clearance *= 0.5
            start, goal = _draw(name, config, rng, r, half)
            need = np.asarray(placed_r) + r + clearance
            if np.all(np.linalg.norm(np.asarray(placed_s) - start, axis=1) > need) and np.all(
                np.linalg.norm(np.asarray(placed_g) - goal, axis=1) > need
            ):
                break
        starts[i], goals[i] = start, goal
        placed_s.append(start)
        placed_g.append(goal)
        placed_r.append(r)
    return Scenario(name, robot_start, robot_goal, starts, goals, max_speeds, radii)


def _draw(name: str, config: CrowdNavConfig, rng: np.random.Generator, r: float, half: float):
    lim = half - r
    if name == "circle_crossing":
        angle = rng.uniform(0.0, 2 * np.pi)
        start = config.circle_radius * np.array([np.cos(angle), np.sin(angle)]) + rng.uniform(-1.0, 1.0, 2)
        start = np.clip(start, -lim, lim)
        goal = -start
    else:
        side = rng.choice([-1.0, 1.0])
        start = np.array([side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)])
        goal = np.array([-side * rng.uniform(0.5, lim), rng.uniform(-lim, lim)])
    return start, goal
