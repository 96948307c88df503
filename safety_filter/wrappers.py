"""Put the safety filter in front of any policy: a Gymnasium wrapper and an SB3 policy wrapper.

* :class:`SafetyFilterWrapper`: a full ``gymnasium.Wrapper`` (an ``ActionWrapper`` cannot see the
  observation nor write ``info``). It keeps the last observation, filters every action, steps the
  env with the safe action and writes ``info["safety_filter"]`` (:meth:`FilterInfo.as_dict`: fixed
  shapes, so it also works inside ``gym.make_vec``). It draws each in-range obstacle's dynamic zone
  (radius ``R_safe sqrt(1 + Delta_k)``) and ``beta_k`` through the env's ``render_hooks``.
* :class:`FilteredPolicy`: wraps a stable-baselines3 model (anything with ``predict``) so that
  ``predict`` returns filtered actions, for use outside an env wrapper (batched VecEnv
  observations included).

Example::

    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0"), "Proposed")
    policy = FilteredPolicy(PPO.load("ppo.zip"), "Proposed", env.unwrapped.config)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from . import barriers
from .config import FilterConfig
from .dynamics import LinearDynamics, make_dynamics
from .filter import FilterInfo, SafetyFilter
from .problem import Scene

ZONE_COLOR = (220, 60, 160)
TEXT_COLOR = (120, 20, 90)


def _dynamics_of(env: gym.Env) -> LinearDynamics:
    cfg = getattr(env.unwrapped, "config", None)
    return make_dynamics(cfg if cfg is not None else {})


class SafetyFilterWrapper(gym.Wrapper):
    """Filter every action of ``env`` through a :class:`SafetyFilter`.

    Args:
        env: a ``CrowdNav-CVaR-v0`` env (or any env with the same observation dict); the robot
            model is built from ``env.unwrapped.config``.
        preset_or_config: a preset name (:data:`safety_filter.PRESETS`), a :class:`FilterConfig`
            or a ready :class:`SafetyFilter`.
        record_time: report the wall time of each filter step in ``info["safety_filter"]["solve_time"]``
            [s]; with False it is 0.0, so that infos are bit-reproducible (e.g. for gymnasium's check_env).
        **overrides: :class:`FilterConfig` fields to change.

    ``info["safety_filter"]`` holds ``beta_k``, ``beta_bar_u``, ``feasible``, ``intervened``,
    ``u_nominal``, ``u_safe``, ``solve_time`` [s], ``status``, ``num_solves``, ``num_in_range`` and
    per-obstacle arrays (NaN where out of range): ``h_k``, ``cvar``, ``delta``, ``r_safe``,
    ``levels``, ``beta_bar_u_per_obstacle``, ``in_range``. The action space is unchanged.
    """

    def __init__(
        self,
        env: gym.Env,
        preset_or_config: str | FilterConfig | SafetyFilter = "Proposed (sound)",
        record_time: bool = True,
        **overrides: Any,
    ) -> None:
        super().__init__(env)
        self.record_time = bool(record_time)
        if not isinstance(env.action_space, gym.spaces.Box) or env.action_space.shape != (2,):
            raise TypeError(f"SafetyFilterWrapper needs a Box action space of shape (2,), got {env.action_space}")
        if isinstance(preset_or_config, SafetyFilter):
            if overrides:
                raise ValueError("overrides cannot be combined with a ready SafetyFilter")
            self.safety_filter = preset_or_config
        else:
            self.safety_filter = SafetyFilter(preset_or_config, _dynamics_of(env), **overrides)
        self._last_obs: dict[str, np.ndarray] | None = None
        self.last_info: FilterInfo | None = None
        hooks = getattr(env.unwrapped, "render_hooks", None)
        if isinstance(hooks, list):
            hooks.append(self.draw)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env and the filter's episode state, and remember the first observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset()  # a new episode: clear the liveness monitor
        self._last_obs = obs
        self.last_info = None
        return obs, info

    def step(self, action):
        """Filter ``action`` at the last observation, step with the safe action, report in info."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on SafetyFilterWrapper")
        u_safe, finfo = self.safety_filter.filter(self._last_obs, action)
        space = self.env.action_space
        safe = np.clip(u_safe.astype(space.dtype), space.low, space.high)
        obs, reward, terminated, truncated, info = self.env.step(safe)
        info = dict(info)
        info["safety_filter"] = finfo.as_dict()
        if not self.record_time:
            info["safety_filter"]["solve_time"] = 0.0
        self._last_obs = obs
        self.last_info = finfo
        return obs, reward, terminated, truncated, info

    def draw(self, canvas: Any) -> None:
        """Render hook: each in-range obstacle's dynamic zone at the current state and ``beta_k``."""
        obs = self._last_obs
        if obs is None:
            return
        cfg = self.safety_filter.config
        try:
            scene = Scene.from_observation(obs, cfg.max_obstacles)
        except ValueError:
            return
        if scene.num_obstacles:
            r_safe = barriers.safe_radius(scene.robot_radius, scene.obstacle_radius, cfg.margin)
            if cfg.barrier == "zone":
                scale = barriers.zone_scale(scene.obstacle_velocity, cfg.zone_variant, cfg.v_est)
                delta = barriers.zone_delta(
                    scene.position - scene.obstacle_position, scene.velocity - scene.obstacle_velocity, cfg.kappa, scale
                ).h
            else:
                delta = np.zeros(scene.num_obstacles)
            for p, r in zip(scene.obstacle_position, r_safe * np.sqrt(1.0 + delta)):
                canvas.circle(tuple(p), float(r), outline=ZONE_COLOR, width=1)
        info = self.last_info
        if info is not None:
            flag = "" if info.feasible else "  INFEASIBLE"
            canvas.text_px((8, 24), f"beta_k = {info.beta_k:.3f}  beta_bar_u = {info.beta_bar_u:.3f}{flag}", TEXT_COLOR)


class FilteredPolicy:
    """A stable-baselines3 model (or anything with ``predict``) whose actions pass the safety filter.

    Args:
        model: object with ``predict(obs, state=None, episode_start=None, deterministic=False)``.
        filter_or_preset: a :class:`SafetyFilter`, a :class:`FilterConfig` or a preset name.
        env_config: the env's ``CrowdNavConfig`` (or a dict with ``robot``, ``dt``, ``max_accel``,
            ``max_speed``), for the robot model and the physical action limits.
        action_scale: physical units per model unit. None: read ``model.action_space``; a model
            acting in [-1, 1] is scaled by the physical limit (``max_accel`` for the double
            integrator, ``max_speed`` for the holonomic robot), any other Box by 1.
        return_model_units: return the filtered action in the model's units instead of physical ones.

    Observations must be raw (not normalised). ``last_infos`` holds the FilterInfo of each env of
    the last call. Torch and SB3 are never imported here.
    """

    def __init__(
        self,
        model: Any,
        filter_or_preset: SafetyFilter | FilterConfig | str = "Proposed (sound)",
        env_config: Any = None,
        action_scale: float | np.ndarray | None = None,
        return_model_units: bool = False,
    ) -> None:
        self.model = model
        dynamics = make_dynamics(env_config if env_config is not None else {})
        if isinstance(filter_or_preset, SafetyFilter):
            self.safety_filter = filter_or_preset
        else:
            self.safety_filter = SafetyFilter(filter_or_preset, dynamics)
        dyn = self.safety_filter.dynamics
        limit = float(dyn.max_accel) if dyn.control == "acceleration" else float(dyn.max_speed)
        if action_scale is None:
            space = getattr(model, "action_space", None)
            unit = (
                isinstance(space, gym.spaces.Box)
                and np.allclose(space.low, -1.0)
                and np.allclose(space.high, 1.0)
            )
            action_scale = limit if unit else 1.0
        self.action_scale = np.asarray(action_scale, dtype=float)
        if not np.all(np.isfinite(self.action_scale)) or np.any(self.action_scale <= 0):
            raise ValueError(f"action_scale = {action_scale!r} is not allowed; it must be > 0")
        self.return_model_units = bool(return_model_units)
        self.last_infos: list[FilterInfo] = []

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Filtered ``model.predict``; handles one observation dict or a VecEnv batch (leading axis)."""
        actions, state = self.model.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )
        batched = np.ndim(observation["robot"]) == 2
        acts = np.asarray(actions, dtype=float).reshape(-1, 2)
        out = np.empty_like(acts)
        self.last_infos = []
        for i in range(acts.shape[0]):
            obs_i = {k: np.asarray(v)[i] for k, v in observation.items()} if batched else observation
            u, info = self.safety_filter.filter(obs_i, acts[i] * self.action_scale)
            out[i] = u / self.action_scale if self.return_model_units else u
            self.last_infos.append(info)
        dtype = np.asarray(actions).dtype if np.issubdtype(np.asarray(actions).dtype, np.floating) else np.float32
        return out.reshape(np.shape(actions)).astype(dtype), state
