"""CrowdNav-CVaR-v0: a robot crosses a 12 m x 12 m arena through a crowd of uncertain obstacles."""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from crowd_gym import scenarios
from crowd_gym.config import CrowdNavConfig
from crowd_gym.crowd import Crowd
from crowd_gym.prediction import ConstantVelocityPredictor, Predictor
from crowd_gym.rendering import Canvas, HumanWindow, draw_scene
from crowd_gym.robot import Robot

REWARD_TERMS = ("success", "collision", "discomfort", "progress")
POSITION_BOUND = 1000.0  # m: finite observation bound for positions (the arena is far smaller)


class CrowdNavEnv(gym.Env):
    """Crowd navigation with noisy obstacle motion and sampled predictions (Wang et al., CVaR-BF).

    The robot starts at (0, -6) and must reach (0, 6) while N obstacles cross the arena (circle or
    square crossing). Obstacles follow the Social Force Model and, by default, ignore the robot. Their
    true motion gets Gaussian position noise each step; the observation carries L samples of every
    obstacle's next position so that a risk-aware filter can reason about that uncertainty.

    ## Action space
    ``Box(-limit, limit, (2,), float32)`` in physical units, world frame:
    * ``robot="double_integrator"`` (default): acceleration [m/s^2], limit ``max_accel`` (3) per axis;
    * ``robot="holonomic"``: velocity [m/s], limit ``max_speed`` (2) per axis.
    Out-of-bound actions are clipped; a NaN/inf action raises ``ValueError``. Learning agents that
    want [-1, 1] wrap the env in ``gymnasium.wrappers.RescaleAction``.

    ## Observation space
    ``Dict`` (world frame, metres and m/s, float32 except the mask; N = ``num_obstacles``,
    L = ``num_samples``, H = ``prediction_horizon``):

    | key | shape | content |
    |---|---|---|
    | ``robot`` | (7,) | px, py, vx, vy, goal_x, goal_y, robot_radius |
    | ``obstacles`` | (N, 5) | px, py, vx, vy, radius of each obstacle (zeros where masked) |
    | ``obstacle_mask`` | (N,) int8 | 1 if the obstacle centre is within ``sensor_range`` of the robot |
    | ``prediction_samples`` | (N, L, 2) | samples of each obstacle's position at k+1 |
    | ``prediction_weights`` | (N, L) | probability of each sample (rows sum to 1) |
    | ``predicted_positions`` | (N, H, 2) | mean predicted positions at k+1 ... k+H |

    Obstacle velocities are the obstacles' commanded (noise-free) velocities; positions are exact at
    step k, the uncertainty is in the motion to k+1. Ground truth for evaluation code is available from
    :meth:`ground_truth`, never from the observation.

    ## Reward
    CrowdNav-style (see :class:`crowd_gym.config.RewardConfig`): +10 at the goal, -20 on collision, a
    discomfort penalty when closer than 0.25 m to an obstacle, and potential-based progress shaping
    2 * (decrease of the goal distance). The terms are reported in ``info["reward_terms"]``.

    ## Episode end
    * terminated: success (robot centre within ``goal_tolerance`` of the goal) or collision (robot and
      obstacle discs overlap; collision takes precedence over success in the same step);
    * truncated: ``time_limit`` (50 s = 500 steps) reached.

    ## Info
    ``is_success``, ``collision``, ``timeout``, ``cost`` (1.0 on a collision step, Safety-Gymnasium
    convention), ``elapsed_time`` [s], ``path_length`` [m], ``min_separation`` (smallest surface gap to
    any obstacle so far in the episode [m]), ``goal_distance`` [m], ``reward_terms``.

    ## Arguments
    ``gym.make("CrowdNav-CVaR-v0", render_mode=None, predictor=None, config=None, **overrides)``: the
    overrides are fields of :class:`crowd_gym.config.CrowdNavConfig` (an unknown key raises
    ``ValueError``). ``reset(seed=..., options={"scenario": "square_crossing" | Scenario})`` fixes the
    whole episode; ``options["scenario"]`` may pin the scenario type or a prepared scenario.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        predictor: Predictor | None = None,
        config: CrowdNavConfig | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not allowed; choose one of {self.metadata['render_modes']}")
        base = config if config is not None else CrowdNavConfig()
        self.config = base.replace(**overrides) if overrides else base
        cfg = self.config
        self.render_mode = render_mode
        self.robot = Robot(cfg)
        self.crowd = Crowd(cfg)
        self.predictor = predictor or ConstantVelocityPredictor(
            cfg.dt, cfg.sample_std, cfg.num_samples, cfg.prediction_horizon, cfg.resample_predictions
        )
        self.render_hooks: list[Callable[[Canvas], None]] = []
        self._window: HumanWindow | None = None
        self.last_observation: dict[str, np.ndarray] | None = None
        self.scenario: scenarios.Scenario | None = None
        self.trajectory: list[np.ndarray] = []  # robot positions since reset, for rendering

        n, L, H = cfg.num_obstacles, cfg.num_samples, cfg.prediction_horizon
        P = POSITION_BOUND
        vo = max(cfg.obstacle_speeds)
        limit = self.robot.action_limit
        self.action_space = spaces.Box(-limit, limit, (2,), np.float32)
        robot_high = np.array([P, P, cfg.max_speed, cfg.max_speed, P, P, cfg.robot_radius], np.float32)
        robot_low = -robot_high
        robot_low[-1] = 0.0
        obst_high = np.broadcast_to(np.array([P, P, vo, vo, max(cfg.obstacle_radii)], np.float32), (n, 5))
        obst_low = np.broadcast_to(np.array([-P, -P, -vo, -vo, 0.0], np.float32), (n, 5))
        self.observation_space = spaces.Dict(
            {
                "robot": spaces.Box(robot_low, robot_high, dtype=np.float32),
                "obstacles": spaces.Box(obst_low.copy(), obst_high.copy(), dtype=np.float32),
                "obstacle_mask": spaces.MultiBinary(n),
                "prediction_samples": spaces.Box(-P, P, (n, L, 2), np.float32),
                "prediction_weights": spaces.Box(0.0, 1.0, (n, L), np.float32),
                "predicted_positions": spaces.Box(-P, P, (n, H, 2), np.float32),
            }
        )

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"scenario"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: ['scenario']")
        pinned = options.get("scenario")
        if isinstance(pinned, scenarios.Scenario):
            if len(pinned.radii) != self.config.num_obstacles:
                raise ValueError(
                    f"pinned scenario has {len(pinned.radii)} obstacles, env has num_obstacles={self.config.num_obstacles}"
                )
            self.scenario = pinned
        else:
            self.scenario = scenarios.generate(self.config, self.np_random, pinned)
        self.robot.reset(self.scenario.robot_start)
        self.crowd.reset(self.scenario)
        self.predictor.reset(self.config.num_obstacles, self.np_random)
        self.trajectory = [self.robot.position.copy()]
        self.steps = 0
        self.path_length = 0.0
        self.goal_distance = float(np.linalg.norm(self.scenario.robot_goal - self.robot.position))
        self.min_separation = float(np.min(self._gaps()))
        obs = self._observation()
        return obs, self._info(False, False, False, dict.fromkeys(REWARD_TERMS, 0.0))

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        cfg, rew = self.config, self.config.reward
        old_pos = self.robot.position.copy()
        self.crowd.step(old_pos, self.robot.velocity.copy(), self.np_random)
        self.robot.step(a)
        self.trajectory.append(self.robot.position.copy())
        self.steps += 1
        self.path_length += float(np.sqrt(np.sum((self.robot.position - old_pos) ** 2)))

        rel = self.crowd.positions - self.robot.position
        dist2 = (rel * rel).sum(axis=1)
        gap = float(np.min(np.sqrt(dist2) - self.crowd.radii)) - cfg.robot_radius
        self.min_separation = min(self.min_separation, gap)
        prev_goal_distance = self.goal_distance
        self.goal_distance = float(np.sqrt(np.sum((self.scenario.robot_goal - self.robot.position) ** 2)))
        collision = gap < 0.0
        success = (not collision) and self.goal_distance < cfg.goal_tolerance
        terminated = collision or success
        timeout = (not terminated) and self.steps >= cfg.max_steps

        terms = {
            "success": rew.success_reward if success else 0.0,
            "collision": rew.collision_penalty if collision else 0.0,
            "discomfort": (gap - rew.discomfort_dist) * rew.discomfort_factor * cfg.dt
            if 0.0 <= gap < rew.discomfort_dist else 0.0,
            "progress": rew.progress_factor * (prev_goal_distance - self.goal_distance),
        }
        obs = self._observation(dist2)
        info = self._info(success, collision, timeout, terms)
        if self.render_mode == "human":
            self.render()
        return obs, float(sum(terms.values())), terminated, timeout, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        canvas = Canvas(extent=self.config.arena_size / 2 + 0.5)
        draw_scene(canvas, self, self.render_hooks)
        frame = canvas.to_array()
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = HumanWindow(self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None

    # ------------------------------------------------------------------ accessors
    @property
    def elapsed_time(self) -> float:
        return self.steps * self.config.dt

    def ground_truth(self) -> dict[str, np.ndarray]:
        """True state of every obstacle (not only those in range) and of the robot, for evaluation code."""
        return {
            "robot_state": self.robot.state.copy(),
            "robot_goal": self.scenario.robot_goal.copy(),
            "obstacle_positions": self.crowd.positions.copy(),
            "obstacle_velocities": self.crowd.velocities.copy(),
            "obstacle_radii": self.crowd.radii.copy(),
            "obstacle_goals": self.crowd.goals.copy(),
        }

    # ------------------------------------------------------------------ internals
    def _gaps(self) -> np.ndarray:
        """Surface gaps (N,) [m] between the robot and each obstacle (negative = overlap)."""
        d = self.crowd.positions - self.robot.position
        return np.sqrt((d * d).sum(axis=1)) - self.crowd.radii - self.config.robot_radius

    def _observation(self, dist2: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Build the observation; ``dist2`` (N,) are squared robot-obstacle centre distances if known."""
        cfg, crowd = self.config, self.crowd
        if dist2 is None:
            rel = crowd.positions - self.robot.position
            dist2 = (rel * rel).sum(axis=1)
        mask = dist2 <= cfg.sensor_range**2
        samples, weights, horizon = self.predictor.predict(crowd.positions, crowd.velocities, self.np_random)
        m = mask[:, None]
        obstacles = np.empty((len(mask), 5), np.float32)
        obstacles[:, :2] = crowd.positions
        obstacles[:, 2:4] = crowd.velocities
        obstacles[:, 4] = crowd.radii
        obstacles *= m
        robot = np.empty(7, np.float32)
        robot[:4] = self.robot.state
        robot[4:6] = self.scenario.robot_goal
        robot[6] = cfg.robot_radius
        obs = {
            "robot": robot,
            "obstacles": obstacles,
            "obstacle_mask": mask.astype(np.int8),
            "prediction_samples": np.multiply(samples, m[:, :, None], dtype=np.float32),
            "prediction_weights": weights.astype(np.float32),
            "predicted_positions": np.multiply(horizon, m[:, :, None], dtype=np.float32),
        }
        self.last_observation = obs
        return obs

    def _info(self, success: bool, collision: bool, timeout: bool, terms: dict[str, float]) -> dict[str, Any]:
        return {
            "is_success": success,
            "collision": collision,
            "timeout": timeout,
            "cost": 1.0 if collision else 0.0,
            "elapsed_time": self.elapsed_time,
            "path_length": self.path_length,
            "min_separation": self.min_separation,
            "goal_distance": self.goal_distance,
            "reward_terms": dict(terms),
        }
