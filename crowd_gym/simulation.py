"""The simulation of CrowdNav-CVaR-v0 as array functions over a batch of B independent scenes.

This module holds the physics, the episode bookkeeping, the reward, the safety cost and the
observation arrays; it knows nothing of Gymnasium. :class:`crowd_gym.env.CrowdNavEnv` calls it with
B = 1 and :class:`crowd_gym.vector_env.CrowdNavVectorEnv` with B = num_envs, so both share one
implementation. Randomness never enters here: the callers draw each scene's noise from that scene's
own generator and pass it in, which keeps every scene of a batch bit-identical to a single env run
with the same seed.

One step (:func:`step`), from the state at k: the obstacles and the robot move simultaneously; then
collision (robot and obstacle discs overlap), success (robot centre within ``goal_tolerance`` of the
goal, never on a collision step) and the time limit are evaluated, with the reward terms and cost.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

from crowd_gym import crowd as crowd_motion
from crowd_gym.config import CrowdNavConfig, RewardConfig
from crowd_gym.crowd import CrowdArrays, VelocityNoise, squared_norm
from crowd_gym.robot import RobotModel, robot_step, unicycle_step
from crowd_gym.scenarios import Scenario, outer_bound

REWARD_TERMS = ("success", "collision", "discomfort", "progress")


class ObstaclePolicy(enum.Enum):
    """How obstacles choose their commanded velocity (``CrowdNavConfig.obstacle_policy``)."""

    SFM = "sfm"
    LINEAR = "linear"
    ORCA = "orca"
    MIXED = "mixed"


class CostMode(enum.Enum):
    """What ``info["cost"]`` counts (``CrowdNavConfig.cost_mode``)."""

    COLLISION = "collision"
    NEAR_CONTACT = "near_contact"


@dataclass(frozen=True)
class SimParams:
    """Every constant of the simulation, read once from a :class:`CrowdNavConfig` (SI units)."""

    robot: RobotModel
    policy: ObstaclePolicy
    cooperative: bool
    sfm_strength: float
    sfm_range: float
    sfm_relaxation: float
    noise_std: float
    arena_half: float
    goal_tolerance: float
    sensor_range: float
    max_steps: int
    reward: RewardConfig
    cost_mode: CostMode
    cost_distance: float
    terminate_on_collision: bool
    speed_norm: bool = False
    outer_bound: float | None = None

    @functools.cached_property
    def outcome_constants(self) -> np.ndarray:
        """The constants (11,) of :func:`crowd_gym.kernels.outcome`, in its order.

        Robot radius, goal tolerance, terminate on collision (1/0), the four reward constants up to the discomfort
        factor, dt, the progress factor, near-contact cost (1/0) and the cost distance.
        """
        rew = self.reward
        return np.array([self.robot.radius, self.goal_tolerance, float(self.terminate_on_collision),
                         rew.success_reward, rew.collision_penalty, rew.discomfort_dist, rew.discomfort_factor,
                         self.robot.dt, rew.progress_factor, float(self.cost_mode is CostMode.NEAR_CONTACT),
                         self.cost_distance])

    @classmethod
    def from_config(cls, config: CrowdNavConfig) -> SimParams:
        """Read every simulation constant from ``config`` (enum fields parsed from their strings)."""
        return cls(
            robot=RobotModel.from_config(config),
            policy=ObstaclePolicy(config.obstacle_policy),
            cooperative=config.cooperative,
            sfm_strength=config.sfm_strength,
            sfm_range=config.sfm_range,
            sfm_relaxation=config.sfm_relaxation,
            noise_std=config.noise_std,
            arena_half=config.arena_size / 2,
            goal_tolerance=config.goal_tolerance,
            sensor_range=config.sensor_range,
            max_steps=config.max_steps,
            reward=config.reward,
            cost_mode=CostMode(config.cost_mode),
            cost_distance=config.cost_distance,
            terminate_on_collision=config.terminate_on_collision,
            speed_norm=config.obstacle_speed_cap == "norm",
            outer_bound=outer_bound(config) if config.obstacle_spawn == "outer_circle" else None,
        )


@dataclass
class SimState:
    """State of B scenes.

    ``robot`` (B, 4) [px, py, vx, vy] (m, m/s); ``robot_goal`` (B, 2) [m]; ``crowd`` arrays (B, N, ...);
    per-episode ``steps`` (B,) int, ``path_length``, ``goal_distance`` and ``min_separation``
    (smallest surface gap so far) (B,) [m]; the unicycle's ``heading`` [rad] and last ``turn_rate``
    [rad/s] (B,) (zeros for the other robots).
    """

    robot: np.ndarray
    robot_goal: np.ndarray
    crowd: CrowdArrays
    steps: np.ndarray
    path_length: np.ndarray
    goal_distance: np.ndarray
    min_separation: np.ndarray
    heading: np.ndarray
    turn_rate: np.ndarray

    @classmethod
    def empty(cls, batch: int, num_obstacles: int) -> SimState:
        """All-zero state of ``batch`` scenes of ``num_obstacles`` obstacles (filled by :func:`load_scenarios`)."""
        b, n = batch, num_obstacles
        crowd = CrowdArrays(*(np.zeros((b, n, 2)) for _ in range(4)), np.zeros((b, n)), np.zeros((b, n)))
        return cls(np.zeros((b, 4)), np.zeros((b, 2)), crowd, np.zeros(b, np.int64), np.zeros(b), np.zeros(b),
                   np.zeros(b), np.zeros(b), np.zeros(b))


@dataclass(frozen=True)
class StepOutcome:
    """What one step did, per scene (B,).

    ``reward`` and its ``terms`` (name -> (B,)), ``cost``, and the bool flags ``collision``,
    ``success``, ``terminated`` and ``timeout``.
    """

    reward: np.ndarray
    terms: dict[str, np.ndarray]
    cost: np.ndarray
    collision: np.ndarray
    success: np.ndarray
    terminated: np.ndarray
    timeout: np.ndarray


def load_scenarios(state: SimState, rows: np.ndarray, scenarios: list[Scenario], robot_radius: float) -> None:
    """Start a new episode in scenes ``rows`` (K,) from ``scenarios`` (K of them), in place.

    The robot starts at rest; its heading (used by the unicycle only) points at its goal.
    """
    c = state.crowd
    for row, sc in zip(rows, scenarios, strict=True):
        state.robot[row] = (sc.robot_start[0], sc.robot_start[1], 0.0, 0.0)
        state.robot_goal[row] = sc.robot_goal
        state.heading[row] = np.arctan2(sc.robot_goal[1] - sc.robot_start[1], sc.robot_goal[0] - sc.robot_start[0])
        state.turn_rate[row] = 0.0
        c.positions[row] = sc.starts
        c.velocities[row] = 0.0
        c.goals[row] = sc.goals
        c.starts[row] = sc.starts
        c.radii[row] = sc.radii
        c.max_speeds[row] = sc.max_speeds
    state.steps[rows] = 0
    state.path_length[rows] = 0.0
    state.goal_distance[rows] = np.sqrt(squared_norm(state.robot_goal[rows] - state.robot[rows, :2]))
    gaps = surface_gaps(robot_obstacle_dist2(state.robot[rows], c.positions[rows]), c.radii[rows], robot_radius)
    state.min_separation[rows] = gaps.min(axis=-1)


def robot_obstacle_dist2(robot: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Squared centre distances (B, N) [m^2] from robots (B, >=2) to obstacles (B, N, 2)."""
    dx = positions[..., 0] - robot[:, None, 0]
    dy = positions[..., 1] - robot[:, None, 1]
    return dx * dx + dy * dy


def surface_gaps(dist2: np.ndarray, radii: np.ndarray, robot_radius: float) -> np.ndarray:
    """Surface gaps (B, N) [m] between robot and obstacle discs (negative = overlap)."""
    return np.sqrt(dist2) - radii - robot_radius


def commanded_velocity(params: SimParams, state: SimState) -> np.ndarray:
    """Obstacle velocities (B, N, 2) the SFM or the linear policy commands (ORCA lives in the single env)."""
    c = state.crowd
    if params.policy is ObstaclePolicy.LINEAR:
        return crowd_motion.preferred_velocity(c.positions, c.goals, c.max_speeds)
    if params.policy is ObstaclePolicy.ORCA:
        raise ValueError("obstacle_policy='orca' steps agents through the RVO2 binding: single env only")
    # SFM (and the SFM half of a "mixed" crowd, whose ORCA half the single env commands)
    robot_pos = state.robot[:, :2] if params.cooperative else None
    return crowd_motion.sfm_velocity(c, robot_pos, params.robot.radius, params.sfm_strength, params.sfm_range,
                                     params.sfm_relaxation, params.robot.dt)


def step(
    params: SimParams, state: SimState, actions: np.ndarray, noise: np.ndarray | VelocityNoise | None,
    commanded: np.ndarray | None = None,
) -> tuple[StepOutcome, np.ndarray]:
    """Advance every scene one step in place.

    Args:
        params: constants.
        state: the B scenes (modified in place).
        actions: validated robot actions (B, 2) (acceleration, velocity or the unicycle's (v, omega); clipped here).
        noise: obstacle position noise (B, N, 2) [m] or velocity noise drawn by the caller, or None (noiseless).
        commanded: obstacle velocities (B, N, 2) from an external policy (ORCA), or None.

    Returns:
        The outcome, and the squared robot-obstacle distances (B, N) after the step.
    """
    if commanded is None:
        commanded = commanded_velocity(params, state)
    old_pos = state.robot[:, :2]  # robot_step returns a new array: this view keeps the old position
    state.crowd = crowd_motion.move(state.crowd, commanded, noise, params.robot.dt, params.arena_half,
                                    params.policy is not ObstaclePolicy.LINEAR, params.speed_norm, params.outer_bound)
    if params.robot.unicycle:
        state.robot, state.heading, state.turn_rate = unicycle_step(params.robot, state.robot, state.heading, actions)
    else:
        state.robot = robot_step(params.robot, state.robot, actions)
    state.steps = state.steps + 1
    return _outcome(params, state, old_pos)


def _outcome(params: SimParams, state: SimState, old_pos: np.ndarray) -> tuple[StepOutcome, np.ndarray]:
    """Collision, success, time limit, reward terms and cost after a step, and the squared distances (B, N) [m^2].

    Updates the episode stats (one compiled pass, :func:`crowd_gym.kernels.outcome`); ``old_pos`` (B, 2) [m] is
    the robot's position before the step.

    The smallest surface gap d (:func:`surface_gaps`) decides: collision d < 0; success within ``goal_tolerance``
    of the goal and no collision; the reward is the sum of the terms (:class:`crowd_gym.config.RewardConfig`).
    """
    from crowd_gym import kernels

    c = state.crowd
    batch, n = c.radii.shape
    dist2 = np.empty((batch, n))
    values = np.empty((9, batch))
    flags = np.empty((4, batch), dtype=np.bool_)
    kernels.outcome(state.robot, old_pos, state.robot_goal, c.positions, c.radii, state.steps, state.path_length,
                    state.goal_distance, state.min_separation, params.outcome_constants, params.max_steps, dist2,
                    values, flags)
    state.path_length, state.goal_distance, state.min_separation = values[0], values[1], values[2]
    terms = dict(zip(REWARD_TERMS, values[4:8], strict=True))
    return StepOutcome(values[3], terms, values[8], flags[0], flags[1], flags[2], flags[3]), dist2


def observed(params: SimParams, dist2: np.ndarray) -> np.ndarray:
    """The observation mask (B, N) bool: obstacles within ``sensor_range`` of squared distances ``dist2`` (B, N)."""
    return dist2 <= params.sensor_range**2


def observation(
    params: SimParams, state: SimState, dist2: np.ndarray, samples: np.ndarray, weights: np.ndarray,
    horizon: np.ndarray,
) -> dict[str, np.ndarray]:
    """The observation arrays (B, ...) (see the table in :class:`crowd_gym.env.CrowdNavEnv`).

    Args:
        params: constants (``sensor_range`` [m] sets the mask, ``robot.radius`` [m] the robot row).
        state: the B scenes (read only).
        dist2: squared robot-obstacle distances (B, N) [m^2].
        samples: predicted position samples (B, N, L, 2) [m]; zeroed beyond ``sensor_range``.
        weights: sample weights (B, N, L).
        horizon: predicted positions (B, N, H, 2) [m]; zeroed beyond ``sensor_range``.
    """
    mask = observed(params, dist2)
    return masked_observation(params, state, mask, masked_float32(samples, mask), weights,
                              masked_float32(horizon, mask))


def masked_observation(
    params: SimParams, state: SimState, mask: np.ndarray, samples: np.ndarray, weights: np.ndarray,
    horizon: np.ndarray,
) -> dict[str, np.ndarray]:
    """The observation arrays (B, ...) from the mask (B, N) and the predictions as the observation holds them.

    ``samples`` (B, N, L, 2) and ``horizon`` (B, N, H, 2) are float32 and zero where ``mask`` is False
    (:func:`masked_float32`, or :func:`crowd_gym.prediction.constant_velocity` with ``observed``); they are
    returned as they are. ``weights`` (B, N, L) is copied as float32.
    """
    from crowd_gym import kernels

    c = state.crowd
    batch, n = mask.shape
    obstacles = np.empty((batch, n, 5), np.float32)
    robot = np.empty((batch, 7), np.float32)
    sample_weights = np.empty((batch, n, weights.shape[-1]), np.float32)
    kernels.observation_rows(c.positions, c.velocities, c.radii, mask.astype(np.float32), state.robot,
                             state.robot_goal, params.robot.radius, weights, obstacles, robot, sample_weights)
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


def masked_float32(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Return float32(values) * mask for values (B, N, K, 2) and mask (B, N) bool, i.e. zeros where masked.

    The same products as ``np.multiply(values.astype(np.float32), mask[..., None, None])``, in one compiled pass
    (:func:`crowd_gym.kernels.scaled_rows`).
    """
    from crowd_gym import kernels

    out = np.empty(values.shape, np.float32)
    kernels.scaled_rows(np.ascontiguousarray(values, dtype=np.float64).reshape(mask.size, -1),
                        mask.astype(np.float32).reshape(-1), out.reshape(mask.size, -1))
    return out
