"""CrowdNav-CVaR-v0 as a native Gymnasium vector env: B scenes stepped together in numpy arrays.

    import gymnasium as gym
    import crowd_gym  # registers the env and its vector entry point
    envs = gym.make_vec("CrowdNav-CVaR-v0", num_envs=64, vectorization_mode="vector_entry_point",
                        num_obstacles=5)

Each scene keeps its own ``np.random.Generator`` (scene i is seeded with ``seed + i``, as
``SyncVectorEnv`` seeds its sub-envs) and the physics is :mod:`crowd_gym.simulation`, the code the
single env runs with a batch of one; so every scene's observations, rewards, terminations,
truncations and infos equal those of a :class:`crowd_gym.env.CrowdNavEnv` with the same seed under
``SyncVectorEnv`` (tested bit for bit, autoresets included).

Autoreset follows Gymnasium 1.x's ``AutoresetMode.NEXT_STEP``: the step after a scene terminates or
truncates resets it (that step returns its first observation, reward 0, terminated and truncated
False, and the reset info) and ignores its action. Infos use the vector layout: a dict of arrays
(B,) with a boolean mask ``_key`` per key (``reward_terms`` is a nested dict of the same form).

Not supported here (a clear ``ValueError`` at construction): ``obstacle_policy="orca"`` (the RVO2
binding steps agents one by one), custom predictors (the constant-velocity predictor is built in)
and rendering.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from crowd_gym import scenarios, simulation
from crowd_gym.config import CrowdNavConfig
from crowd_gym.crowd import VelocityNoise
from crowd_gym.env import build_spaces
from crowd_gym.prediction import (
    constant_velocity,
    draw_sample_set,
    draw_velocity_set,
    horizon_times,
    mixture_noise,
    velocity_noise,
    velocity_offsets,
)
from crowd_gym.simulation import (
    REWARD_TERMS,
    ObstaclePolicy,
    SimParams,
    SimState,
    StepOutcome,
)


class CrowdNavVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` CrowdNav-CVaR-v0 scenes in arrays of shape (num_envs, ...).

    Args:
        num_envs: number of scenes B (>= 1).
        config: a :class:`crowd_gym.config.CrowdNavConfig`, a dict of its fields, or None.
        render_mode: must be None.
        max_episode_steps: optional step limit below ``time_limit / dt``; ``gym.make_vec(...,
            max_episode_steps=k)`` passes it here (a vector entry point applies its own limit), and
            the env truncates at it with ``info["timeout"]`` True.
        **overrides: config fields, as for the single env.
    """

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        config: CrowdNavConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        **overrides: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r} must be an int >= 1")
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r}: the native vector env does not render; use single envs")
        if "predictor" in overrides:
            raise ValueError("a custom predictor is single-env only (the native vector env builds in the constant-"
                             "velocity predictor); use gym.make_vec(..., vectorization_mode='sync') for it")
        cfg = CrowdNavConfig.coerce(config, **overrides)
        reason = single_env_only(cfg)
        if reason is not None:
            raise ValueError(reason)
        self._config = cfg
        self._params = SimParams.from_config(cfg)
        if max_episode_steps is not None:
            self._params = dataclasses.replace(self._params, max_steps=_step_limit(max_episode_steps, cfg.max_steps))
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.single_action_space, self.single_observation_space = build_spaces(cfg)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        n, L = cfg.num_obstacles, cfg.num_samples
        self._state = SimState.empty(self.num_envs, n)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._offsets = np.zeros((self.num_envs, n, L, 2))
        self._weights = np.full((self.num_envs, n, L), 1.0 / L)
        self._angles = np.zeros((self.num_envs, n, L))  # velocity-noise sample rotations [rad]
        self._horizon_times = horizon_times(cfg.dt, cfg.prediction_horizon)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._needs_reset = True
        self._noise_draws = np.zeros((self.num_envs, n, 2))  # standard normal draws, one row view per scene
        self._noise_rows = list(self._noise_draws)

    @property
    def config(self) -> CrowdNavConfig:
        """The frozen config shared by every scene (read-only)."""
        return self._config

    @property
    def generators(self) -> tuple[np.random.Generator | None, ...]:
        """Each scene's random generator (None before the first reset)."""
        return tuple(self._rngs)

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every scene (or those in ``options["reset_mask"]``, a (B,) bool array).

        ``seed``: an int s seeds scene i with s + i; a sequence gives one seed (or None) per scene.
        ``options["scenario"]``: a scenario name or a prepared :class:`Scenario` for every reset scene.
        """
        super().reset(seed=seed if isinstance(seed, (int, np.integer)) else None)
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(self.num_envs, dtype=bool)))
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},)")
        if self._needs_reset and not mask.all():
            raise ValueError("the first reset() must reset every scene: drop options['reset_mask']")
        unknown = set(options) - {"scenario"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: ['reset_mask', 'scenario']")
        rows = np.flatnonzero(mask)
        for i, s in zip(range(self.num_envs), self._seeds(seed), strict=True):
            if mask[i] and (s is not None or self._rngs[i] is None):
                self._rngs[i] = seeding.np_random(s)[0]
        self._start_episodes(rows, options.get("scenario"))
        self._resample(rows)
        self._autoreset[rows] = False
        self._needs_reset = False
        obs = self._observation(simulation.robot_obstacle_dist2(self._state.robot, self._state.crowd.positions))
        return obs, self._reset_infos(mask)

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every scene; scenes that finished at the previous step are reset instead."""
        if self._needs_reset:
            raise gym.error.ResetNeeded("CrowdNavVectorEnv.step() called before reset()")
        a = self._check_actions(actions)
        resetting = self._autoreset.copy()
        active = ~resetting
        outcome, dist2 = simulation.step(self._params, self._state, a, self._noise(active))
        if self._params.outer_bound is not None:
            self._renew_goals(active)
        rows = np.flatnonzero(resetting)
        if rows.size:
            self._start_episodes(rows, None)
            dist2 = simulation.robot_obstacle_dist2(self._state.robot, self._state.crowd.positions)
        self._resample(np.arange(self.num_envs))
        obs = self._observation(dist2)
        reward = np.where(active, outcome.reward, 0.0)
        terminated = outcome.terminated & active
        truncated = outcome.timeout & active
        self._autoreset = terminated | truncated
        return obs, reward, terminated, truncated, self._step_infos(outcome, resetting)

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release (no subprocesses, no windows)."""

    # ------------------------------------------------------------------ internals
    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (int, np.integer)):
            return [int(seed) + i for i in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset(seed=...) got {len(seeds)} seeds for num_envs={self.num_envs}")
        return seeds

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {a.shape}")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            raise ValueError(f"actions must be finite; not finite for scenes {np.flatnonzero(~finite).tolist()}")
        return a

    def _start_episodes(self, rows: np.ndarray, pinned: str | scenarios.Scenario | None) -> None:
        """New scenarios and prediction offsets for scenes ``rows``, drawn from each scene's generator."""
        cfg = self._config
        drawn = []
        for i in rows:
            rng = self._rngs[i]
            if isinstance(pinned, scenarios.Scenario):
                if len(pinned.radii) != cfg.num_obstacles:
                    raise ValueError(f"pinned scenario has {len(pinned.radii)} obstacles, env has "
                                     f"num_obstacles={cfg.num_obstacles}")
                drawn.append(pinned)
            else:
                drawn.append(scenarios.generate(cfg, rng, pinned))
            self._draw_samples(i)
        simulation.load_scenarios(self._state, rows, drawn, cfg.robot_radius)

    def _resample(self, rows: np.ndarray) -> None:
        """Fresh prediction offsets for ``rows`` when ``resample_predictions`` (one draw per scene)."""
        cfg = self._config
        if cfg.resample_predictions:
            for i in rows:
                self._draw_samples(i)

    def _draw_samples(self, i: int) -> None:
        """Scene ``i``'s prediction offsets and weights (and the velocity noise's angles), from its generator."""
        cfg, rng = self._config, self._rngs[i]
        if cfg.sample_rotations is not None:
            self._offsets[i], self._weights[i], self._angles[i] = draw_velocity_set(
                rng, cfg.num_obstacles, cfg.num_samples, cfg.sample_mixture, cfg.sample_rotations, cfg.dt
            )
            return
        self._offsets[i], self._weights[i] = draw_sample_set(
            rng, cfg.num_obstacles, cfg.num_samples, cfg.sample_std, cfg.prediction_sampling, cfg.sample_mixture
        )

    def _noise(self, active: np.ndarray) -> np.ndarray | VelocityNoise | None:
        """Obstacle position (B, N, 2) [m] or velocity noise: each active scene draws from its own generator."""
        mixture = self._config.noise_mixture
        rotations = self._config.velocity_rotations
        if rotations is not None:
            rotation = np.zeros(self._noise_draws.shape[:2])
            for i, (rng, on) in enumerate(zip(self._rngs, active, strict=True)):
                if on:
                    rotation[i], self._noise_draws[i] = velocity_noise(rng, rotation.shape[1], mixture, rotations)
                else:
                    self._noise_draws[i] = 0.0
            return VelocityNoise(rotation, self._noise_draws.copy())
        if mixture is not None:
            for rng, row, on in zip(self._rngs, self._noise_rows, active, strict=True):
                row[:] = mixture_noise(rng, row.shape[0], mixture) if on else 0.0
            return self._noise_draws.copy()
        std = self._config.noise_std
        if std <= 0:
            return None
        for rng, row, on in zip(self._rngs, self._noise_rows, active, strict=True):
            if on:
                rng.standard_normal(out=row)
            else:
                row.fill(0.0)
        noise = self._noise_draws * std
        noise += 0.0  # exactly Generator.normal(0, std): 0 + std z (turns -0.0 into 0.0)
        return noise

    def _renew_goals(self, active: np.ndarray) -> None:
        """New goals for the outer-circle obstacles at their goal, in each active scene (its own generator)."""
        s, c = self._state, self._state.crowd
        for i in np.flatnonzero(active):
            scenarios.renew_goals(self._config, self._rngs[i], c.positions[i], c.goals[i], c.radii[i],
                                  c.max_speeds[i], s.robot[i, :2], s.robot_goal[i])

    def _observation(self, dist2: np.ndarray) -> dict[str, np.ndarray]:
        c = self._state.crowd
        offsets = self._offsets
        if self._config.sample_rotations is not None:
            offsets = velocity_offsets(c.velocities, self._angles, offsets, self._config.dt)
        mask = simulation.observed(self._params, dist2)
        samples, horizon = constant_velocity(c.positions, c.velocities, offsets, self._config.dt,
                                             self._horizon_times, mask)
        return simulation.masked_observation(self._params, self._state, mask, samples, self._weights, horizon)

    def _stats(self) -> dict[str, np.ndarray]:
        s = self._state
        return {
            "elapsed_time": s.steps * self._config.dt,
            "path_length": s.path_length.copy(),
            "min_separation": s.min_separation.copy(),
            "goal_distance": s.goal_distance.copy(),
        }

    def _step_infos(self, outcome: StepOutcome, resetting: np.ndarray) -> dict[str, Any]:
        """Infos of a step: every scene reports; scenes in ``resetting`` (B,) report their reset info."""
        partial = bool(resetting.any())

        def stepped(value: np.ndarray) -> np.ndarray:
            return np.where(resetting, np.zeros_like(value), value) if partial else value

        flags = {"is_success": outcome.success, "collision": outcome.collision, "timeout": outcome.timeout,
                 "cost": outcome.cost}
        values = {key: stepped(value) for key, value in flags.items()} | self._stats()
        terms = {name: stepped(outcome.terms[name]) for name in REWARD_TERMS}
        return _vector_layout(values, terms, np.ones(self.num_envs, dtype=bool))

    def _reset_infos(self, mask: np.ndarray) -> dict[str, Any]:
        """Infos of ``reset()``: the scenes in ``mask`` (B,) report, the others are zero and masked out."""
        b = self.num_envs
        values = {"is_success": np.zeros(b, dtype=bool), "collision": np.zeros(b, dtype=bool),
                  "timeout": np.zeros(b, dtype=bool), "cost": np.zeros(b)} | self._stats()
        values = {key: np.where(mask, value, np.zeros_like(value)) for key, value in values.items()}
        return _vector_layout(values, {name: np.zeros(b) for name in REWARD_TERMS}, mask.copy())


def _step_limit(max_episode_steps: Any, max_steps: int) -> int:
    """The smaller of ``max_episode_steps`` (validated: an int >= 1) and the config's ``max_steps``."""
    ok = isinstance(max_episode_steps, (int, np.integer)) and not isinstance(max_episode_steps, bool)
    if not ok or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps = {max_episode_steps!r} must be an int >= 1 or None")
    return min(int(max_episode_steps), max_steps)


def _vector_layout(values: dict[str, np.ndarray], terms: dict[str, np.ndarray], present: np.ndarray) -> dict[str, Any]:
    """Gymnasium's vector info dict: each array with its ``_key`` mask ``present`` (B,); terms nested."""
    infos: dict[str, Any] = {}
    for key, value in values.items():
        infos[key], infos[f"_{key}"] = value, present.copy()
    nested: dict[str, Any] = {}
    for key, value in terms.items():
        nested[key], nested[f"_{key}"] = value, present.copy()
    infos["reward_terms"], infos["_reward_terms"] = nested, present.copy()
    return infos


def single_env_only(config: CrowdNavConfig) -> str | None:
    """Why the native vector env cannot serve ``config`` (None: it can).

    ORCA and mixed crowds step their agents through the RVO2 binding one by one, and a biased prediction is
    built by the single env's predictor only; such configs run on single envs (``gym.make_vec(...,
    vectorization_mode="sync")``). The native vector env raises a ``ValueError`` with this reason.

    Args:
        config: the env config.

    Returns:
        The reason as a sentence naming the field, or None.
    """
    if config.prediction_bias != 0.0:
        return ("CrowdNavConfig.prediction_bias is single-env only (the native vector env predicts without bias); "
                "use gym.make_vec(..., vectorization_mode='sync') for it")
    if config.obstacle_policy in (ObstaclePolicy.ORCA.value, ObstaclePolicy.MIXED.value):
        return (f"obstacle_policy={config.obstacle_policy!r} steps agents through the RVO2 binding one by one: it "
                "is single-env only; use gym.make_vec(..., vectorization_mode='sync') for ORCA obstacles")
    return None
