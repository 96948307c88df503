"""Obstacle (pedestrian) motion: the Social Force Model and straight-line walkers, as array functions.

Every function takes a leading batch axis B of independent scenes (the single env passes B = 1, the
vector env B = num_envs): positions (B, N, 2) [m], velocities (B, N, 2) [m/s], radii and speeds
(B, N). There is no Python loop over scenes or obstacles (the Social Force Model's commands and the move,
contact resolution included, are compiled loops in :mod:`crowd_gym.kernels`, each expression as the numpy
code they replaced had it); every element is computed exactly as it would be for one scene alone, so
results do not depend on B (tested bit for bit). ORCA obstacles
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

    pos, dist, exponent = _pair_terms(pos, radii, force_range)
    batch, m = radii.shape
    force = np.empty((batch, m, 2))
    kernels.force_sums(pos, dist, exponent, strength, np.zeros((m, m)), force)
    return force


def _pair_terms(pos: np.ndarray, radii: np.ndarray, force_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pos, dist, exp((r_i + r_j - d_ij) / B))`` of every pair of each scene (:func:`kernels.force_exponents`).

    Args:
        pos: (B, M, 2) agent positions [m].
        radii: (B, M) agent radii [m].
        force_range: B [m].

    Returns:
        ``pos`` as contiguous float64, and the pair distances and exponentials, each (B, M (M - 1) / 2).
    """
    from crowd_gym import kernels

    pos = np.ascontiguousarray(pos, dtype=np.float64)
    batch, m = radii.shape
    dist = np.empty((batch, m * (m - 1) // 2))
    exponent = np.empty_like(dist)
    kernels.force_exponents(pos, np.ascontiguousarray(radii, dtype=np.float64), force_range, dist, exponent)
    np.exp(exponent, out=exponent)
    return pos, dist, exponent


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
    """Commanded velocity (B, N, 2) of the Social Force Model; the robot (B, 2) is an agent if given.

    ``v + dt ((v_pref - v) / relaxation + F)`` with the preferred velocity v_pref (:func:`preferred_velocity`) and
    the social force F (:func:`social_forces`), in the pass over the pairs (:func:`crowd_gym.kernels.sfm_command`).
    """
    from crowd_gym import kernels

    pos, radii = crowd.positions, crowd.radii
    if robot_pos is not None:
        pos = np.concatenate([pos, robot_pos[:, None, :]], axis=1)
        radii = np.concatenate([radii, np.full((len(pos), 1), robot_radius)], axis=1)
    pos, dist, exponent = _pair_terms(pos, radii, force_range)
    m = radii.shape[1]
    out = np.empty(crowd.velocities.shape)
    kernels.sfm_command(pos, dist, exponent, strength, np.zeros((m, m)), _f64(crowd.goals), _f64(crowd.max_speeds),
                        _f64(crowd.velocities), relaxation, dt, out)
    return out


def move(
    crowd: CrowdArrays, commanded: np.ndarray, noise: np.ndarray | VelocityNoise | None, dt: float,
    arena_half: float, resolve_contacts: bool, speed_norm: bool = False, outer_bound: float | None = None,
) -> CrowdArrays:
    """Return the crowd one step later.

    Applies the speed limit (per axis, or on the norm if ``speed_norm``), the velocity noise (a
    :class:`VelocityNoise`), motion plus position ``noise`` (B, N, 2) [m] (None: noiseless), contact resolution
    (if ``resolve_contacts``), walls (``+-outer_bound`` [m] if given, else the arena less a radius) and goal
    switching (none with ``outer_bound``: the caller renews reached goals). One compiled pass over the scenes
    (:func:`crowd_gym.kernels.move`); the input arrays are not modified.
    """
    from crowd_gym import kernels

    radii = _f64(crowd.radii)
    batch, n = radii.shape
    empty = np.zeros((0, 0))
    cos_r = sin_r = quiet2 = empty
    if isinstance(noise, VelocityNoise):
        kind, values = kernels.VELOCITY_NOISE, _f64(noise.offset)
        cos_r, sin_r = _f64(np.cos(noise.rotation)), _f64(np.sin(noise.rotation))
        quiet2 = (QUIET_RADII * radii) ** 2
    elif noise is not None:
        kind, values = kernels.POSITION_NOISE, _f64(noise)
    else:
        kind, values = kernels.NO_NOISE, np.zeros((0, 0, 2))
    positions, velocities = np.empty((batch, n, 2)), np.empty((batch, n, 2))
    turned = np.empty((batch, n), dtype=np.bool_)
    outer = outer_bound is not None
    any_turned = kernels.move(
        _f64(crowd.positions), _f64(commanded), _f64(crowd.max_speeds), radii, _f64(crowd.goals), kind, values,
        cos_r, sin_r, quiet2, float(dt), bool(speed_norm), bool(resolve_contacts), outer,
        float(outer_bound if outer else arena_half), GOAL_REACHED**2, np.zeros((n, n) if resolve_contacts else (0, 0)),
        np.empty((batch, n, 2)),
        positions, velocities, turned)
    goals, starts = crowd.goals, crowd.starts
    if any_turned:
        back = turned[..., None]
        goals, starts = np.where(back, starts, goals), np.where(back, goals, starts)
    return CrowdArrays(positions, velocities, goals, starts, crowd.radii, crowd.max_speeds)


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (itself when it is one)."""
    return np.ascontiguousarray(a, dtype=np.float64)
