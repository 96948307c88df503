"""The crowd's motion, the step's outcome and the observation's predictions as they were written in numpy,
before the kernels.

A reference for tests only: :mod:`crowd_gym.crowd`, :func:`crowd_gym.prediction.constant_velocity` and the
outcome and observation of :mod:`crowd_gym.simulation` must give the same floating-point results bit for bit
(the committed result records depend on the obstacles' exact motion). Shapes as there: positions
(B, N, 2) [m], radii (B, N) [m].
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from crowd_gym.crowd import GOAL_REACHED, QUIET_RADII, CrowdArrays, VelocityNoise, preferred_velocity, squared_norm
from crowd_gym.robot import RobotModel
from crowd_gym.simulation import REWARD_TERMS, CostMode, SimParams, SimState, StepOutcome


def pair_offsets(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise offsets (B, 2, N, N) and distances (B, N, N) [m] of positions ``pos`` (B, N, 2).

    Offset element [b, k, j, i] = p_i[k] - p_j[k] (the summed axis j before i).
    """
    p = np.ascontiguousarray(pos.transpose(0, 2, 1))  # (B, 2, N)
    d = p[:, :, None, :] - p[:, :, :, None]
    return d, np.sqrt((d * d).sum(axis=1))


def sum_over_pairs(weight: np.ndarray, d: np.ndarray) -> np.ndarray:
    """sum_j weight[b, j, i] * (p_i - p_j), shape (B, N, 2), accumulated in the order j = 0, 1, ..."""
    return (weight[:, None] * d).sum(axis=2).transpose(0, 2, 1)


def zero_diagonal(a: np.ndarray) -> None:
    """Set a[b, i, i] = 0 in place for a C-contiguous (B, N, N) array (one strided slice per call)."""
    a.reshape(a.shape[0], -1)[:, :: a.shape[1] + 1] = 0.0


def social_forces(pos: np.ndarray, radii: np.ndarray, strength: float, force_range: float) -> np.ndarray:
    """Sum over j != i of A exp((r_i + r_j - d_ij) / B) n_ij for agents ``pos`` (B, M, 2); (B, M, 2) [m/s^2]."""
    d, dist = pair_offsets(pos)
    magnitude = strength * np.exp((radii[:, :, None] + radii[:, None, :] - dist) / force_range)
    zero_diagonal(magnitude)
    return sum_over_pairs(magnitude / np.maximum(dist, 1e-9), d)


def separate_overlaps(pos: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """One symmetric contact-resolution pass over positions ``pos`` (B, N, 2) [m] with ``radii`` (B, N).

    Each overlapping pair is pushed apart along the line of centres by half the overlap each
    (vectorised over pairs and scenes). Pedestrians do not walk through each other; the SFM alone
    cannot stop two fast obstacles meeting head-on within one step.
    """
    d, dist = pair_offsets(pos)
    overlap = radii[:, :, None] + radii[:, None, :] - dist
    zero_diagonal(overlap)
    touching = overlap > 0
    rows = np.flatnonzero(touching.any(axis=(1, 2)))
    if rows.size == 0:  # the common case: nothing to resolve in any scene
        return pos
    push = np.where(touching[rows], 0.5 * overlap[rows] / np.maximum(dist[rows], 1e-9), 0.0)
    out = pos.copy()
    out[rows] = pos[rows] + sum_over_pairs(push, d[rows])
    return out


_XY = np.tile(np.arange(2), (1000, 1))  # rows of (x, y) indices: tiles a (..., 2) array along its last axis


def constant_velocity(
    positions: np.ndarray, velocities: np.ndarray, offsets: np.ndarray, dt: float, steps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (..., N, L, 2) = p + dt v + offsets and horizon means (..., N, H, 2) = p + t_h v.

    The sums run on (..., N, 2 L) and (..., N, 2 H) views (tiled x, y pairs), which numpy loops over
    far faster than broadcasting over a trailing axis of length 2; each element is the same sum.

    Args:
        positions: (..., N, 2) [m] (any leading batch axes).
        velocities: (..., N, 2) [m/s].
        offsets: (..., N, L, 2) [m].
        dt: step [s].
        steps: (H, 1) look-ahead times t_h = h dt [s].
    """
    lead = positions.shape[:-1]
    num_samples, num_steps = offsets.shape[-2], steps.shape[0]
    centre = positions + dt * velocities
    samples = offsets.reshape(lead + (2 * num_samples,)) + centre.take(_XY[:num_samples].ravel(), axis=-1)
    xy = _XY[:num_steps].ravel()
    times = steps[:, 0].repeat(2)
    horizon = positions.take(xy, axis=-1) + times * velocities.take(xy, axis=-1)
    return samples.reshape(lead + (num_samples, 2)), horizon.reshape(lead + (num_steps, 2))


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
    separate: Callable[[np.ndarray, np.ndarray], np.ndarray] = separate_overlaps,
) -> CrowdArrays:
    """The crowd one step later (speed limit, velocity or position noise, contacts by ``separate``, walls, turns)."""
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
        moved = separate(moved, crowd.radii)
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


def outcome(params: SimParams, state: SimState, old_pos: np.ndarray) -> tuple[StepOutcome, np.ndarray]:
    """The end of a step after the motion: path length, distances, gaps, flags, reward terms and cost."""
    state.path_length = state.path_length + np.sqrt(squared_norm(state.robot[:, :2] - old_pos))
    dx = state.crowd.positions[..., 0] - state.robot[:, None, 0]
    dy = state.crowd.positions[..., 1] - state.robot[:, None, 1]
    dist2 = dx * dx + dy * dy
    gaps = np.sqrt(dist2) - state.crowd.radii - params.robot.radius
    rew = params.reward
    gap = gaps.min(axis=-1)
    state.min_separation = np.minimum(state.min_separation, gap)
    prev_goal_distance = state.goal_distance
    state.goal_distance = np.sqrt(squared_norm(state.robot_goal - state.robot[:, :2]))
    collision = gap < 0.0
    success = (state.goal_distance < params.goal_tolerance) & ~collision
    terminated = (collision | success) if params.terminate_on_collision else success
    timeout = (state.steps >= params.max_steps) & ~terminated
    discomfort = (gap >= 0.0) & (gap < rew.discomfort_dist)
    terms = {
        "success": np.where(success, rew.success_reward, 0.0),
        "collision": np.where(collision, rew.collision_penalty, 0.0),
        "discomfort": np.where(discomfort, (gap - rew.discomfort_dist) * rew.discomfort_factor * params.robot.dt, 0.0),
        "progress": rew.progress_factor * (prev_goal_distance - state.goal_distance),
    }
    assert tuple(terms) == REWARD_TERMS
    reward = terms["success"] + terms["collision"] + terms["discomfort"] + terms["progress"]
    if params.cost_mode is CostMode.NEAR_CONTACT:
        cost = (gaps < params.cost_distance).sum(axis=-1).astype(np.float64)
    else:
        cost = collision.astype(np.float64)
    return StepOutcome(reward, terms, cost, collision, success, terminated, timeout), dist2


def masked_float32(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float32(values) * mask for values (B, N, K, 2) and the observation mask (B, N) bool."""
    out = values.astype(np.float32)
    flat = out.reshape(out.shape[0], out.shape[1], -1)
    flat *= mask[..., None]
    return out


def observed_predictions(
    positions: np.ndarray, velocities: np.ndarray, offsets: np.ndarray, dt: float, steps: np.ndarray,
    observed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`constant_velocity`, masked to float32 as the observation holds them when ``observed`` (B, N) is given."""
    samples, horizon = constant_velocity(positions, velocities, offsets, dt, steps)
    if observed is None:
        return samples, horizon
    return masked_float32(samples, observed), masked_float32(horizon, observed)


def masked_observation(
    params: SimParams, state: SimState, mask: np.ndarray, samples: np.ndarray, weights: np.ndarray,
    horizon: np.ndarray,
) -> dict[str, np.ndarray]:
    """The observation arrays from the mask (B, N) and the masked float32 predictions."""
    c = state.crowd
    batch, n = mask.shape
    m = mask[..., None]
    obstacles = np.empty((batch, n, 5), np.float32)
    obstacles[..., :2] = c.positions
    obstacles[..., 2:4] = c.velocities
    obstacles[..., 4] = c.radii
    obstacles *= m
    robot = np.empty((batch, 7), np.float32)
    robot[:, :4] = state.robot
    robot[:, 4:6] = state.robot_goal
    robot[:, 6] = params.robot.radius
    sample_weights = np.empty((batch, n, weights.shape[-1]), np.float32)
    sample_weights[...] = weights
    out = {
        "robot": robot,
        "obstacles": obstacles,
        "obstacle_mask": mask.astype(np.int8),
        "prediction_samples": samples,
        "prediction_weights": sample_weights,
        "predicted_positions": horizon,
    }
    if params.robot.unicycle:
        out["robot_heading"] = np.stack([state.heading, state.turn_rate], axis=-1).astype(np.float32)
    return out


def robot_step(model: RobotModel, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Next robot states (B, 4) from states (B, 4) and actions (B, 2) (double integrator or holonomic)."""
    lim, vmax, dt = model.action_limit, model.max_speed, model.dt
    u = np.minimum(np.maximum(action, -lim), lim)
    out = state.copy()
    if model.double_integrator:
        v = state[:, 2:]
        v_next = np.minimum(np.maximum(v + dt * u, -vmax), vmax)
        out[:, :2] += 0.5 * dt * (v + v_next)
        out[:, 2:] = v_next
    else:
        out[:, :2] += dt * u
        out[:, 2:] = u
    return out
