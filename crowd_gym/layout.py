"""Jittered slot layouts of the scenarios and their capacity (the most obstacles a scenario can place).

A hexagonal lattice of slots spaced so that jittered discs of the largest radius keep ``SPAWN_CLEARANCE``,
minus the slots too close to the robot's start or goal (see :mod:`crowd_gym.scenarios`). This module
depends on no other module of the package: :class:`crowd_gym.config.CrowdNavConfig` checks its
``num_obstacles`` against :func:`capacity` at construction and :mod:`crowd_gym.scenarios` draws from
:func:`layout_for`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# Extra clearance [m] kept between sampled starts (and between goals) beyond touching discs.
SPAWN_CLEARANCE = 0.2
# Clearance [m] between an obstacle's start (goal) and the robot's start (goal): the robot starts at
# rest, so an obstacle spawned next to it would make every method fail in the first steps.
ROBOT_CLEARANCE = 1.0
# Per-axis jitter [m] of a slot.
SLOT_JITTER = 0.05
_SQRT2 = float(np.sqrt(2.0))


class LayoutFields(Protocol):
    """The configuration fields a layout depends on (a ``CrowdNavConfig`` has them) [m]."""

    arena_size: float
    obstacle_radii: tuple[float, ...]
    robot_radius: float
    robot_start_distance: float


@dataclass(frozen=True)
class SlotLayout:
    """Usable slot centres (M, 2) [m] of one scenario.

    Circle crossing uses ``starts`` (goals are their negatives); square crossing uses ``left``/``right``
    starts and ``left_goals``/``right_goals``.
    """

    starts: np.ndarray
    left: np.ndarray
    right: np.ndarray
    left_goals: np.ndarray
    right_goals: np.ndarray


def layout_for(config: LayoutFields) -> SlotLayout:
    """The slot layout of ``config`` (cached per arena size, largest radius, robot radius and start distance)."""
    return _layout(config.arena_size, max(config.obstacle_radii), config.robot_radius, config.robot_start_distance)


def capacity(config: LayoutFields, scenario: str) -> int:
    """Largest number of obstacles scenario ``scenario`` places under ``config`` (the slot count)."""
    layout = layout_for(config)
    if scenario == "circle_crossing":
        return len(layout.starts)
    return 2 * min(len(layout.left), len(layout.right), len(layout.left_goals), len(layout.right_goals))


@functools.lru_cache(maxsize=64)
def _layout(arena_size: float, r_max: float, robot_radius: float, robot_start_distance: float) -> SlotLayout:
    """Hexagonal lattice, symmetric about both axes, minus the slots too close to the robot's start/goal."""
    spacing = 2 * r_max + SPAWN_CLEARANCE + 2 * _SQRT2 * SLOT_JITTER + 1e-9
    bound = arena_size / 2 - r_max - SLOT_JITTER
    row = spacing * np.sqrt(3.0) / 2
    rows = np.arange(-np.floor(bound / row), np.floor(bound / row) + 1)
    points = []
    for k in rows:
        offset = 0.5 * spacing if int(k) % 2 else 0.0
        count = np.floor((bound - offset) / spacing)
        xs = offset + spacing * np.arange(0, count + 1)
        xs = np.concatenate([-xs[::-1], xs[1:] if offset == 0.0 else xs])
        points.append(np.column_stack([xs, np.full(len(xs), k * row)]))
    lattice = np.concatenate(points)
    keep_out = robot_radius + r_max + ROBOT_CLEARANCE + _SQRT2 * SLOT_JITTER
    start = np.array([0.0, -robot_start_distance / 2])
    ok_start = np.linalg.norm(lattice - start, axis=1) > keep_out
    ok_goal = np.linalg.norm(lattice + start, axis=1) > keep_out  # the goal is -start
    left, right = lattice[:, 0] < -1e-9, lattice[:, 0] > 1e-9
    return SlotLayout(
        starts=lattice[ok_start],  # goal = -start keeps the same distance to the robot's goal
        left=lattice[ok_start & left],
        right=lattice[ok_start & right],
        left_goals=lattice[ok_goal & left],
        right_goals=lattice[ok_goal & right],
    )
