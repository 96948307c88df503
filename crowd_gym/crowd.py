"""Obstacle (pedestrian) motion: the Social Force Model and straight-line walkers, as array functions.

Every function takes a leading batch axis B of independent scenes (the single env passes B = 1, the
vector env B = num_envs): positions (B, N, 2) [m], velocities (B, N, 2) [m/s], radii and speeds
(B, N). There is no Python loop over scenes or obstacles (the pair passes, the social forces and the
contact resolution, are compiled loops in :mod:`crowd_gym.kernels`); every element is computed
exactly as it would be for one scene alone, so results do not depend on B (tested bit for bit). ORCA obstacles
(``crowd_gym.orca``) step agents one by one through the RVO2 binding and exist in the single env only.

A policy gives a *commanded* velocity (B, N, 2); :func:`move` then applies the speed limit (per axis, or
on the norm), the true-motion noise (by default on the position, ``p_{k+1} = p_k + dt v_k + w_k`` with
``w_k ~ N(0, noise_std^2 I)``; or on the velocity, :class:`VelocityNoise`), the contact resolution, the
arena walls and the goal switching (an obstacle that reaches its goal walks back to its start, so the
crowd keeps moving for the whole episode; with the outer-circle spawn the caller draws a new goal instead,
:func:`crowd_gym.scenarios.renew_goals`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GOAL_REACHED = 0.3  # m: an obstacle closer than this to its goal turns around
QUIET_RADII = 2.0  # the velocity noise is off within this many radii of the obstacle's goal
_SMALL = 64  # elements: below this, fewer numpy calls beat better inner loops


@dataclass
class CrowdArrays:
    """Obstacle state of B scenes in the world frame.

    Positions [m], velocities (last commanded, capped; with velocity noise the noisy executed ones) [m/s],
    goals and starts [m] are (B, N, 2);
    radii [m] and per-axis max_speeds [m/s] are (B, N).
    """

    positions: np.ndarray
    velocities: np.ndarray
    goals: np.ndarray
    starts: np.ndarray
    radii: np.ndarray
    max_speeds: np.ndarray


@dataclass(frozen=True)
class VelocityNoise:
    """One step's velocity noise of B scenes: rotation (B, N) [rad] and offset (B, N, 2) [m/s] per obstacle.

    :func:`move` turns the capped commanded velocity v into ``R(rotation) v + offset`` (then caps it again),
    except for obstacles within ``QUIET_RADII`` radii of their goal; the obstacle keeps that velocity.
    """

    rotation: np.ndarray
    offset: np.ndarray


def preferred_velocity(pos: np.ndarray, goals: np.ndarray, max_speeds: np.ndarray) -> np.ndarray:
    """Velocity (..., N, 2) towards the goal at the obstacle's preferred speed, slowing within 1 m of it."""
    offset = goals - pos
    dist = np.sqrt(squared_norm(offset))
    scale = max_speeds * np.minimum(dist, 1.0) / np.maximum(dist, 1e-9)
    return offset * scale[..., None]


def squared_norm(v: np.ndarray) -> np.ndarray:
    """Return x^2 + y^2 (...,) of vectors (..., 2).

    The same sum either way: small arrays reduce in one call, large ones add the two components
    (numpy's reduction over a trailing axis of 2 is slow on them).
    """
    if v.size <= _SMALL:
        return np.add.reduce(v * v, axis=-1)
    x, y = v[..., 0], v[..., 1]
    return x * x + y * y


def social_forces(pos: np.ndarray, radii: np.ndarray, strength: float, force_range: float) -> np.ndarray:
    """Sum over j != i of A exp((r_i + r_j - d_ij) / B) n_ij for agents ``pos`` (B, M, 2); (B, M, 2) [m/s^2].

    One pass over the pairs of each scene (:mod:`crowd_gym.kernels`), the exponentials by ``numpy.exp``.
    """
    from crowd_gym import kernels

    pos = np.ascontiguousarray(pos, dtype=np.float64)
    batch, m = radii.shape
    dist = np.empty((batch, m * (m - 1) // 2))
    exponent = np.empty_like(dist)
    kernels.force_exponents(pos, np.ascontiguousarray(radii, dtype=np.float64), force_range, dist, exponent)
    np.exp(exponent, out=exponent)
    force = np.empty((batch, m, 2))
    kernels.force_sums(pos, dist, exponent, strength, np.zeros((m, m)), force)
    return force


def separate_overlaps(pos: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """One symmetric contact-resolution pass over positions ``pos`` (B, N, 2) [m] with ``radii`` (B, N).

    Each overlapping pair is pushed apart along the line of centres by half the overlap each
    (one pass over the pairs of each scene, :mod:`crowd_gym.kernels`). Pedestrians do not walk
    through each other; the SFM alone cannot stop two fast obstacles meeting head-on within one step.
    """
    from crowd_gym import kernels

    pos = np.ascontiguousarray(pos, dtype=np.float64)
    out = np.empty_like(pos)
    radii = np.ascontiguousarray(radii, dtype=np.float64)
    n = radii.shape[1]
    return out if kernels.separate(pos, radii, np.zeros((n, n)), out) else pos


def sfm_velocity(
    crowd: CrowdArrays, robot_pos: np.ndarray | None, robot_radius: float,
    strength: float, force_range: float, relaxation: float, dt: float,
) -> np.ndarray:
    """Commanded velocity (B, N, 2) of the Social Force Model; the robot (B, 2) is an agent if given."""
    v_pref = preferred_velocity(crowd.positions, crowd.goals, crowd.max_speeds)
    if robot_pos is None:
        force = social_forces(crowd.positions, crowd.radii, strength, force_range)
    else:
        pos = np.concatenate([crowd.positions, robot_pos[:, None, :]], axis=1)
        radii = np.concatenate([crowd.radii, np.full((len(pos), 1), robot_radius)], axis=1)
        force = social_forces(pos, radii, strength, force_range)[:, :-1]
    accel = (v_pref - crowd.velocities) / relaxation + force
    return crowd.velocities + dt * accel


def move(
    crowd: CrowdArrays, commanded: np.ndarray, noise: np.ndarray | VelocityNoise | None, dt: float,
    arena_half: float, resolve_contacts: bool, speed_norm: bool = False, outer_bound: float | None = None,
) -> CrowdArrays:
    """Return the crowd one step later.

    Applies the speed limit (per axis, or on the norm if ``speed_norm``), the velocity noise (a
    :class:`VelocityNoise`), motion plus position ``noise`` (B, N, 2) [m] (None: noiseless), contact resolution
    (if ``resolve_contacts``), walls (``+-outer_bound`` [m] if given, else the arena less a radius) and goal
    switching (none with ``outer_bound``: the caller renews reached goals).
    """
    velocities = _capped(commanded, crowd.max_speeds, speed_norm)
    if isinstance(noise, VelocityNoise):
        c, s = np.cos(noise.rotation), np.sin(noise.rotation)
        vx, vy = velocities[..., 0], velocities[..., 1]
        noisy = np.stack([c * vx - s * vy, s * vx + c * vy], axis=-1) + noise.offset
        quiet = squared_norm(crowd.goals - crowd.positions) < (QUIET_RADII * crowd.radii) ** 2
        velocities = _capped(np.where(quiet[..., None], velocities, noisy), crowd.max_speeds, speed_norm)
        noise = None
    moved = crowd.positions + dt * velocities
    if noise is not None:
        moved += noise
    if resolve_contacts:
        moved = separate_overlaps(moved, crowd.radii)
    goals, starts = crowd.goals, crowd.starts
    if outer_bound is not None:
        positions = np.minimum(np.maximum(moved, -outer_bound), outer_bound)
        return CrowdArrays(positions, velocities, goals, starts, crowd.radii, crowd.max_speeds)
    wall = arena_half - crowd.radii[..., None]
    positions = np.minimum(np.maximum(moved, -wall), wall)
    turned = (squared_norm(crowd.goals - positions) < GOAL_REACHED**2)[..., None]
    if turned.any():
        goals, starts = np.where(turned, starts, goals), np.where(turned, goals, starts)
    return CrowdArrays(positions, velocities, goals, starts, crowd.radii, crowd.max_speeds)


def _capped(velocities: np.ndarray, max_speeds: np.ndarray, norm: bool) -> np.ndarray:
    """Velocities (B, N, 2) [m/s] within ``max_speeds`` (B, N): per axis, or scaled down to it in norm."""
    limit = max_speeds[..., None]
    if not norm:
        return np.minimum(np.maximum(velocities, -limit), limit)
    speed = np.sqrt(squared_norm(velocities))[..., None]
    return np.where(speed > limit, velocities * (limit / np.maximum(speed, 1e-12)), velocities)
