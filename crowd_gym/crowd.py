"""Obstacle (pedestrian) motion: the Social Force Model, straight-line walkers and ORCA.

All obstacles are stepped together with numpy arrays; there is no Python loop over obstacles except
inside the optional ORCA binding, which steps agents one by one by design.

Every policy returns a *commanded* velocity (N, 2); :class:`Crowd` then applies the per-axis speed
limit, the true-motion noise ``p_{k+1} = p_k + dt v_k + w_k`` with ``w_k ~ N(0, noise_std^2 I)``,
the arena walls and the goal switching (an obstacle that reaches its goal walks back to its start,
so the crowd keeps moving for the whole episode).
"""

from __future__ import annotations

import numpy as np

from crowd_gym.config import CrowdNavConfig
from crowd_gym.scenarios import Scenario

GOAL_REACHED = 0.3  # m: an obstacle closer than this to its goal turns around


def preferred_velocity(pos: np.ndarray, goals: np.ndarray, max_speeds: np.ndarray) -> np.ndarray:
    """Velocity (N, 2) towards the goal at the obstacle's preferred speed, slowing within 1 m of it."""
    offset = goals - pos
    dist = np.sqrt((offset * offset).sum(axis=1))
    scale = max_speeds * np.minimum(dist, 1.0) / np.maximum(dist, 1e-9)
    return offset * scale[:, None]


def social_forces(
    pos: np.ndarray, radii: np.ndarray, strength: float, force_range: float, exclude_self: bool = True
) -> np.ndarray:
    """Sum over j of A exp((r_i + r_j - d_ij) / B) n_ij for the agents in ``pos`` (M, 2); returns (M, 2) [m/s^2]."""
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    magnitude = strength * np.exp((radii[:, None] + radii[None, :] - dist) / force_range)
    if exclude_self:
        np.fill_diagonal(magnitude, 0.0)
    return np.einsum("ij,ijk->ik", magnitude / np.maximum(dist, 1e-9), diff)


def separate_overlaps(pos: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """One symmetric contact-resolution pass: each overlapping pair is pushed apart along the line of
    centres by half the overlap each (vectorised over pairs). Pedestrians do not walk through each
    other; the SFM alone cannot stop two fast obstacles meeting head-on within one 0.1 s step."""
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt((diff * diff).sum(axis=2))
    overlap = radii[:, None] + radii[None, :] - dist
    np.fill_diagonal(overlap, 0.0)
    if not (overlap > 0).any():
        return pos
    push = np.where(overlap > 0, 0.5 * overlap / np.maximum(dist, 1e-9), 0.0)
    return pos + np.einsum("ij,ijk->ik", push, diff)


class Crowd:
    """State of N obstacles and one step of their motion.

    Attributes (world frame): ``positions`` (N, 2) [m], ``velocities`` (N, 2) [m/s] (the last commanded,
    noise-free velocity), ``radii`` (N,), ``max_speeds`` (N,) per axis, ``goals`` and ``starts`` (N, 2).
    """

    def __init__(self, config: CrowdNavConfig) -> None:
        self.config = config
        self._orca = None

    def reset(self, scenario: Scenario) -> None:
        self.positions = scenario.starts.copy()
        self.velocities = np.zeros_like(self.positions)
        self.goals = scenario.goals.copy()
        self.starts = scenario.starts.copy()
        self.radii = scenario.radii.astype(float)
        self.max_speeds = scenario.max_speeds.astype(float)
        self._wall = self.config.arena_size / 2 - self.radii[:, None]
        if self.config.obstacle_policy == "orca":
            from crowd_gym.orca import OrcaCrowd  # optional dependency

            self._orca = OrcaCrowd(self.config, self.radii, self.max_speeds)

    def commanded_velocity(self, robot_pos: np.ndarray, robot_vel: np.ndarray) -> np.ndarray:
        """Velocity (N, 2) each obstacle wants to move with next, before the speed limit and noise."""
        cfg = self.config
        v_pref = preferred_velocity(self.positions, self.goals, self.max_speeds)
        if cfg.obstacle_policy == "linear":
            return v_pref
        if cfg.obstacle_policy == "orca":
            return self._orca.velocities(self.positions, self.velocities, v_pref, robot_pos, robot_vel)
        if cfg.cooperative:
            pos = np.vstack([self.positions, robot_pos])
            radii = np.append(self.radii, cfg.robot_radius)
            force = social_forces(pos, radii, cfg.sfm_strength, cfg.sfm_range)[:-1]
        else:
            force = social_forces(self.positions, self.radii, cfg.sfm_strength, cfg.sfm_range)
        accel = (v_pref - self.velocities) / cfg.sfm_relaxation + force
        return self.velocities + cfg.dt * accel

    def step(self, robot_pos: np.ndarray, robot_vel: np.ndarray, rng: np.random.Generator) -> None:
        """Move every obstacle one step (uses the robot's state only if ``cooperative`` or ORCA)."""
        cfg = self.config
        limit = self.max_speeds[:, None]
        self.velocities = np.minimum(np.maximum(self.commanded_velocity(robot_pos, robot_vel), -limit), limit)
        moved = self.positions + cfg.dt * self.velocities
        if cfg.noise_std > 0:
            moved += rng.normal(0.0, cfg.noise_std, moved.shape)
        if cfg.obstacle_policy != "linear":
            moved = separate_overlaps(moved, self.radii)
        self.positions = np.minimum(np.maximum(moved, -self._wall), self._wall)
        offset = self.goals - self.positions
        turned = (offset * offset).sum(axis=1) < GOAL_REACHED**2
        if turned.any():
            self.goals[turned], self.starts[turned] = self.starts[turned], self.goals[turned].copy()
