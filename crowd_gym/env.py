"""CrowdNav-CVaR-v0: a robot crosses a 12 m x 12 m arena through a crowd of uncertain obstacles."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from crowd_gym import scenarios, simulation
from crowd_gym.config import CrowdNavConfig
from crowd_gym.crowd import VelocityNoise
from crowd_gym.prediction import ConstantVelocityPredictor, Predictor, mixture_noise, velocity_noise
from crowd_gym.rendering import Canvas, HumanWindow, draw_scene
from crowd_gym.robot import RobotModel
from crowd_gym.simulation import (
    REWARD_TERMS,
    ObstaclePolicy,
    SimParams,
    SimState,
    StepOutcome,
)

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
    * ``robot="holonomic"``: velocity [m/s], limit ``max_speed`` (2) per axis;
    * ``robot="unicycle"``: (v, omega), forward speed [m/s] and turn rate [rad/s] (counter-clockwise),
      ``|v| <= max_speed``, ``|omega| <= max_turn_rate`` (3); the step integrates the arc exactly
      (:func:`crowd_gym.robot.unicycle_step`) and the heading starts pointing at the goal.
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
    | ``robot_heading`` | (2,) | unicycle only: heading theta [rad] in [-pi, pi) and the last turn rate omega [rad/s] |

    For the unicycle, ``robot``'s vx, vy are v [cos, sin](theta); the other robots' observations have no
    ``robot_heading`` key (their layout does not depend on the unicycle).

    Obstacle velocities are the obstacles' commanded (noise-free) velocities (with
    ``obstacle_noise="velocity"``: the noisy velocities they moved with); positions are exact at step k,
    the uncertainty is in the motion to k+1. Ground truth for evaluation code is available from
    :meth:`ground_truth`, never from the observation.

    ## Reward
    CrowdNav-style (see :class:`crowd_gym.config.RewardConfig`): +10 at the goal, -20 on collision, a
    discomfort penalty when closer than 0.25 m to an obstacle, and potential-based progress shaping
    2 * (decrease of the goal distance). The terms are reported in ``info["reward_terms"]``.

    ## Episode end
    * terminated: success (robot centre within ``goal_tolerance`` of the goal) or collision (robot and
      obstacle discs overlap; collision takes precedence over success in the same step). With
      ``terminate_on_collision=False`` a collision does not end the episode (it is still flagged,
      penalised and costed every step it lasts);
    * truncated: ``time_limit`` (50 s = 500 steps) reached; ``info["timeout"]`` is True on that step.
      The env owns its time limit: set the episode length with ``time_limit`` [s]. The registration
      has no ``max_episode_steps``; a Gymnasium ``TimeLimit`` added outside
      (``gym.make(..., max_episode_steps=k)``) truncates without the env seeing it, so there
      ``info["timeout"]`` stays False: prefer ``time_limit=k * dt``. (The native vector env applies
      ``gym.make_vec(..., max_episode_steps=k)`` itself, with ``info["timeout"]``.)
    * stepping a finished episode raises ``gymnasium.error.ResetNeeded``, as does stepping before
      the first ``reset()`` or after :meth:`configure`.

    ## Info
    ``is_success``, ``collision``, ``timeout``, ``cost``, ``elapsed_time`` [s], ``path_length`` [m],
    ``min_separation`` (smallest surface gap to any obstacle so far in the episode [m]),
    ``goal_distance`` [m], ``reward_terms``.

    ``cost`` follows Safety-Gymnasium (a per-step cost apart from the reward, for constrained RL):
    ``cost_mode="collision"`` (default) gives 1.0 on a collision step, else 0.0;
    ``cost_mode="near_contact"`` gives the number of obstacles whose surface gap to the robot is below
    ``cost_distance`` [m] (intrusions into that zone around the robot, collisions included).

    ## Arguments
    ``gym.make("CrowdNav-CVaR-v0", render_mode=None, predictor=None, config=None, **overrides)``:
    ``config`` is a :class:`crowd_gym.config.CrowdNavConfig` or a dict of its fields, the overrides
    are fields of it (an unknown key or a bad value raises a ``ValueError`` naming the field).
    ``preset="diffcvar"`` (a :data:`crowd_gym.presets.PRESETS` name) applies a named protocol first; the
    other overrides win over its values.
    ``reset(seed=..., options={"scenario": "square_crossing" | Scenario})`` fixes the whole episode;
    ``options["scenario"]`` may pin the scenario type or a prepared scenario.

    ## Configuration
    ``env.unwrapped.config`` is read-only. :meth:`configure` (highway-env's convention) applies
    overrides and rebuilds everything that depends on them (spaces, robot, crowd, predictor); the
    next ``reset()`` starts an episode under the new config, and until then ``step()`` raises. Every
    ``reset()`` draws a new scenario from the env's generator (re-seeded if ``seed`` is given).

    ## Batched twin
    ``gym.make_vec("CrowdNav-CVaR-v0", num_envs=B, vectorization_mode="vector_entry_point")`` is
    :class:`crowd_gym.vector_env.CrowdNavVectorEnv`, which steps B scenes in arrays and gives each
    scene the same observations, rewards and infos as B single envs with the same seeds.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        predictor: Predictor | None = None,
        config: CrowdNavConfig | dict[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r} is not allowed; choose one of {self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        self.render_hooks: list[Callable[[Canvas], None]] = []
        self._window: HumanWindow | None = None
        self._custom_predictor = predictor
        self._build(CrowdNavConfig.coerce(config, **overrides))

    # ------------------------------------------------------------------ configuration
    @property
    def config(self) -> CrowdNavConfig:
        """The frozen config of this env (read-only: use :meth:`configure` to change it)."""
        return self._config

    @config.setter
    def config(self, value: Any) -> None:
        raise AttributeError(
            "CrowdNavEnv.config is read-only (assigning it would leave the spaces, robot, crowd and predictor "
            "on the old config): call env.unwrapped.configure(**overrides), then reset()"
        )

    def configure(self, **overrides: Any) -> CrowdNavConfig:
        """Apply config overrides and rebuild spaces, robot, crowd and predictor.

        The next ``reset()`` starts an episode under them (``step()`` raises until then). A custom
        ``predictor`` passed at construction is kept (and reset at the next ``reset()``).

        Args:
            **overrides: fields of :class:`crowd_gym.config.CrowdNavConfig` to change (``preset=NAME``
                applies a preset's values first; the other overrides win).

        Returns:
            The new config.
        """
        self._build(CrowdNavConfig.coerce(self._config, **overrides))
        return self._config

    def _build(self, config: CrowdNavConfig) -> None:
        """Everything derived from ``config``; the env then needs a ``reset()``."""
        self._config = config
        self._params = SimParams.from_config(config)
        self.predictor = self._custom_predictor or ConstantVelocityPredictor(
            config.dt, config.sample_std, config.num_samples, config.prediction_horizon, config.resample_predictions,
            config.prediction_sampling, config.prediction_bias, config.sample_mixture, config.sample_rotations,
        )
        self.action_space, self.observation_space = build_spaces(config)
        self._state = SimState.empty(1, config.num_obstacles)
        self.robot = RobotView(self)
        self.crowd = CrowdView(self)
        self._orca = None
        self.last_observation: dict[str, np.ndarray] | None = None
        self.scenario: scenarios.Scenario | None = None
        self.trajectory: list[np.ndarray] = []  # robot positions since reset, for rendering
        self._needs_reset = True

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode: draw (or pin) a scenario and reset the predictor.

        Args:
            seed: re-seeds the env's generator when given.
            options: ``{"scenario": name | Scenario}`` pins the scenario type or a prepared scenario.

        Returns:
            The first observation (see the class docstring) and the info dict (no step taken yet).
        """
        super().reset(seed=seed)
        self.scenario = self._scenario(options or {})
        simulation.load_scenarios(self._state, np.array([0]), [self.scenario], self._config.robot_radius)
        if self._params.policy in (ObstaclePolicy.ORCA, ObstaclePolicy.MIXED):
            from crowd_gym.orca import OrcaCrowd  # optional dependency

            self._orca = OrcaCrowd(self._config, self.crowd.radii.copy(), self.crowd.max_speeds.copy())
        self.predictor.reset(self._config.num_obstacles, self.np_random)
        self.trajectory = [self.robot.position.copy()]
        self._needs_reset = False
        obs = self._observation()
        return obs, self._reset_info()

    def _motion_noise(self) -> np.ndarray | VelocityNoise | None:
        """This step's obstacle noise: the velocity noise, or position noise (1, N, 2) [m].

        The position noise is ``noise_mixture``'s or N(0, noise_std^2 I); None if 0.
        """
        cfg = self._config
        if cfg.velocity_rotations is not None:
            rotation, offset = velocity_noise(self.np_random, cfg.num_obstacles, cfg.noise_mixture,
                                              cfg.velocity_rotations)
            return VelocityNoise(rotation[None], offset[None])
        if cfg.noise_mixture is not None:
            return mixture_noise(self.np_random, cfg.num_obstacles, cfg.noise_mixture)[None]
        if cfg.noise_std > 0:
            return self.np_random.normal(0.0, cfg.noise_std, (1, cfg.num_obstacles, 2))
        return None

    def _scenario(self, options: dict[str, Any]) -> scenarios.Scenario:
        """The episode's scenario: drawn from the env's generator, or pinned by ``options["scenario"]``."""
        unknown = set(options) - {"scenario"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: ['scenario']")
        pinned = options.get("scenario")
        if isinstance(pinned, scenarios.Scenario):
            if len(pinned.radii) != self._config.num_obstacles:
                raise ValueError(
                    f"pinned scenario has {len(pinned.radii)} obstacles, "
                    f"env has num_obstacles={self._config.num_obstacles}"
                )
            return pinned
        return scenarios.generate(self._config, self.np_random, pinned)

    def step(self, action):
        """Advance the scene by one step of ``dt`` [s].

        Args:
            action: (2,) acceleration [m/s^2], velocity [m/s] or the unicycle's (v [m/s], omega [rad/s]) (see the
                class docstring); clipped to the limit.

        Returns:
            ``(observation, reward, terminated, truncated, info)``.

        Raises:
            gymnasium.error.ResetNeeded: the episode is finished or was never started.
            ValueError: the action does not have shape (2,) or is not finite.
        """
        if self._needs_reset:
            raise gym.error.ResetNeeded(
                "CrowdNavEnv.step() called on a finished episode (or before reset() / after configure()): call reset()"
            )
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        commanded = self._commanded()
        noise = self._motion_noise()
        outcome, dist2 = simulation.step(self._params, self._state, a[None], noise, commanded)
        if self._params.outer_bound is not None:
            s, c = self._state, self._state.crowd
            scenarios.renew_goals(self._config, self.np_random, c.positions[0], c.goals[0], c.radii[0],
                                  c.max_speeds[0], s.robot[0, :2], s.robot_goal[0])
        self.trajectory.append(self.robot.position.copy())
        terminated, truncated = outcome.terminated.item(), outcome.timeout.item()
        self._needs_reset = terminated or truncated
        obs = self._observation(dist2)
        info = self._info(outcome)
        if self.render_mode == "human":
            self.render()
        return obs, outcome.reward.item(), terminated, truncated, info

    def render(self):
        """Draw the scene.

        Returns:
            An (H, W, 3) uint8 frame under ``render_mode="rgb_array"``; None otherwise (``"human"`` shows it).
        """
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        canvas = Canvas(extent=self._config.arena_size / 2 + 0.5)
        draw_scene(canvas, self, self.render_hooks)
        frame = canvas.to_array()
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            self._window = HumanWindow(self.metadata["render_fps"])
        self._window.show(frame)
        return None

    def close(self) -> None:
        """Close the human-render window, if one is open."""
        if self._window is not None:
            self._window.close()
            self._window = None

    # ------------------------------------------------------------------ accessors
    @property
    def steps(self) -> int:
        """Steps taken in the current episode."""
        return self._state.steps.item()

    @property
    def elapsed_time(self) -> float:
        """Time [s] since the episode started."""
        return (self._state.steps * self._config.dt).item()

    @property
    def path_length(self) -> float:
        """Distance [m] the robot has travelled in the episode."""
        return self._state.path_length.item()

    @property
    def goal_distance(self) -> float:
        """Distance [m] from the robot centre to its goal."""
        return self._state.goal_distance.item()

    @property
    def min_separation(self) -> float:
        """Smallest robot-obstacle surface gap [m] so far in the episode."""
        return self._state.min_separation.item()

    def ground_truth(self) -> dict[str, np.ndarray]:
        """True state of every obstacle (not only those in range) and of the robot, for evaluation code."""
        return {
            "robot_state": self.robot.state.copy(),
            "robot_goal": self.scenario.robot_goal.copy(),
            "obstacle_positions": self.crowd.positions.copy(),
            "obstacle_velocities": self.crowd.velocities.copy(),
            "obstacle_radii": self.crowd.radii.copy(),
            "obstacle_goals": self.crowd.goals.copy(),
            **({"robot_heading": self._state.heading[:1].copy()} if self._params.robot.unicycle else {}),
        }

    # ------------------------------------------------------------------ internals
    def _gaps(self) -> np.ndarray:
        """Surface gaps (N,) [m] between the robot and each obstacle (negative = overlap)."""
        s = self._state
        return simulation.surface_gaps(simulation.robot_obstacle_dist2(s.robot, s.crowd.positions), s.crowd.radii,
                                       self._config.robot_radius)[0]

    def _commanded(self) -> np.ndarray | None:
        """Obstacle velocities (1, N, 2) commanded outside the simulation (ORCA, mixed), or None (SFM, linear)."""
        if self._orca is None:
            return None
        orca = self._orca_velocity()
        if self._params.policy is not ObstaclePolicy.MIXED:
            return orca
        commanded = simulation.commanded_velocity(self._params, self._state)  # the SFM half
        commanded[:, 0::2] = orca[:, 0::2]
        return commanded

    def _orca_velocity(self) -> np.ndarray:
        """ORCA's commanded obstacle velocities (1, N, 2)."""
        from crowd_gym.crowd import preferred_velocity

        c = self.crowd
        v_pref = preferred_velocity(c.positions, c.goals, c.max_speeds)
        v = self._orca.velocities(
            c.positions, c.velocities, v_pref, self.robot.position.copy(), self.robot.velocity.copy()
        )
        return v[None]

    def _observation(self, dist2: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Build the observation; ``dist2`` (1, N) are squared robot-obstacle centre distances if known."""
        s = self._state
        if dist2 is None:
            dist2 = simulation.robot_obstacle_dist2(s.robot, s.crowd.positions)
        samples, weights, horizon = self.predictor.predict(self.crowd.positions, self.crowd.velocities, self.np_random)
        batch = simulation.observation(self._params, s, dist2, samples[None], np.asarray(weights)[None], horizon[None])
        obs = {key: value[0] for key, value in batch.items()}
        self.last_observation = obs
        return obs

    def _reset_info(self) -> dict[str, Any]:
        return self._info_dict(False, False, False, 0.0, dict.fromkeys(REWARD_TERMS, 0.0))

    def _info(self, outcome: StepOutcome) -> dict[str, Any]:
        terms = {name: value.item() for name, value in outcome.terms.items()}
        return self._info_dict(outcome.success.item(), outcome.collision.item(), outcome.timeout.item(),
                               outcome.cost.item(), terms)

    def _info_dict(self, success: bool, collision: bool, timeout: bool, cost: float,
                   terms: dict[str, float]) -> dict[str, Any]:
        return {
            "is_success": success,
            "collision": collision,
            "timeout": timeout,
            "cost": cost,
            "elapsed_time": self.elapsed_time,
            "path_length": self.path_length,
            "min_separation": self.min_separation,
            "goal_distance": self.goal_distance,
            "reward_terms": terms,
        }


class RobotView:
    """The single env's robot: views (writable) into its batch-of-one state, plus the model constants."""

    def __init__(self, env: CrowdNavEnv) -> None:
        self._env = env
        model = env._params.robot
        self.model = env.config.robot
        self.dt, self.radius, self.max_speed, self.action_limit = (
            model.dt, model.radius, model.max_speed, model.action_limit
        )

    @property
    def state(self) -> np.ndarray:
        """[px, py, vx, vy] (4,) (a view: writing to it moves the robot)."""
        return self._env._state.robot[0]

    @property
    def position(self) -> np.ndarray:
        """Robot position [m] (2,) (a view)."""
        return self._env._state.robot[0, :2]

    @property
    def velocity(self) -> np.ndarray:
        """Robot velocity [m/s] (2,) (a view)."""
        return self._env._state.robot[0, 2:]

    @property
    def heading(self) -> float:
        """Heading [rad] (the unicycle's; the other robots keep the initial one)."""
        return self._env._state.heading.item()


class CrowdView:
    """The single env's obstacles: views (writable) into its batch-of-one state, (N, 2) or (N,)."""

    def __init__(self, env: CrowdNavEnv) -> None:
        self._env = env

    @property
    def positions(self) -> np.ndarray:
        """Obstacle positions [m] (N, 2)."""
        return self._env._state.crowd.positions[0]

    @property
    def velocities(self) -> np.ndarray:
        """Obstacle velocities [m/s] (N, 2), as last commanded (noise-free; with velocity noise the noisy ones)."""
        return self._env._state.crowd.velocities[0]

    @property
    def goals(self) -> np.ndarray:
        """Obstacle goal positions [m] (N, 2)."""
        return self._env._state.crowd.goals[0]

    @property
    def starts(self) -> np.ndarray:
        """Obstacle start positions [m] (N, 2) of the episode."""
        return self._env._state.crowd.starts[0]

    @property
    def radii(self) -> np.ndarray:
        """Obstacle radii [m] (N,)."""
        return self._env._state.crowd.radii[0]

    @property
    def max_speeds(self) -> np.ndarray:
        """Obstacle preferred speeds [m/s] (N,)."""
        return self._env._state.crowd.max_speeds[0]


def build_spaces(config: CrowdNavConfig) -> tuple[spaces.Box, spaces.Dict]:
    """Action and observation spaces of one env under ``config`` (see :class:`CrowdNavEnv`)."""
    cfg = config
    n, L, H = cfg.num_obstacles, cfg.num_samples, cfg.prediction_horizon
    P = POSITION_BOUND
    vo = max(cfg.obstacle_speeds)
    low, high = RobotModel.from_config(cfg).action_bounds
    action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    robot_high = np.array([P, P, cfg.max_speed, cfg.max_speed, P, P, cfg.robot_radius], np.float32)
    robot_low = -robot_high
    robot_low[-1] = 0.0
    obst_high = np.broadcast_to(np.array([P, P, vo, vo, max(cfg.obstacle_radii)], np.float32), (n, 5))
    obst_low = np.broadcast_to(np.array([-P, -P, -vo, -vo, 0.0], np.float32), (n, 5))
    observation_space = spaces.Dict(
        {
            "robot": spaces.Box(robot_low, robot_high, dtype=np.float32),
            "obstacles": spaces.Box(obst_low.copy(), obst_high.copy(), dtype=np.float32),
            "obstacle_mask": spaces.MultiBinary(n),
            "prediction_samples": spaces.Box(-P, P, (n, L, 2), np.float32),
            "prediction_weights": spaces.Box(0.0, 1.0, (n, L), np.float32),
            "predicted_positions": spaces.Box(-P, P, (n, H, 2), np.float32),
        }
    )
    if cfg.robot == "unicycle":
        high = np.array([np.pi, cfg.max_turn_rate], np.float32)
        observation_space.spaces["robot_heading"] = spaces.Box(-high, high, dtype=np.float32)
    return action_space, observation_space
