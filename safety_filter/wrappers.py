"""Put the safety filter in front of any policy: a Gymnasium wrapper and an SB3 policy wrapper.

* :class:`SafetyFilterWrapper`: a full ``gymnasium.Wrapper`` (an ``ActionWrapper`` cannot see the
  observation nor write ``info``). It keeps the last observation, filters every action, steps the
  env with the safe action and writes ``info["safety_filter"]`` (:meth:`FilterInfo.as_dict`: fixed
  shapes, so it also works inside ``gym.make_vec``). It draws each in-range obstacle's dynamic zone
  (radius ``R_safe sqrt(1 + Delta_k)``) and ``beta_k`` through the env's ``render_hooks``.
* :class:`FilteredPolicy`: wraps a stable-baselines3 model (anything with ``predict``) so that
  ``predict`` returns filtered actions, for use outside an env wrapper (batched VecEnv
  observations included).

Units rule: the filter certifies the physical control the robot executes (acceleration [m/s^2] or
velocity [m/s], the unwrapped env's action units), and both wrappers take and return actions in the
units of the policy in front of them (:mod:`safety_filter.action_units`). The recommended order puts
action transforms outside the filter, ``RescaleAction(SafetyFilterWrapper(env, preset), -1, 1)``;
``RescaleAction`` and ``ClipAction`` below the filter are mapped through exactly, any other action
wrapper or an observation wrapper below it is refused.

Example::

    env = RescaleAction(SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0")), -1, 1)   # DEFAULT_PRESET
    policy = FilteredPolicy(load_policy("crowdnav"), env_config=env)  # predict() in the model's units
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from . import barriers, kernels
from .action_units import ActionMap, env_action_map
from .config import DEFAULT_PRESET, FilterConfig
from .dynamics import RobotDynamics, action_bounds, check_same_robot, dynamics_for_env, env_config_of
from .filter import FilterInfo, SafetyFilter
from .info import BatchInfo
from .problem import OBS_KEYS, Scene

ZONE_COLOR = (220, 60, 160)
TEXT_COLOR = (120, 20, 90)
"""Keys of ``info["safety_filter"]`` with one entry per observation row."""


def check_observation_space(space: gym.spaces.Space) -> None:
    """The env must hand the filter its raw ``CrowdNav-CVaR-v0`` Dict observation.

    Raises:
        TypeError: ``space`` is not a ``Dict`` or lacks one of :data:`safety_filter.problem.OBS_KEYS`;
            the message names the expected keys.
    """
    if not isinstance(space, gym.spaces.Dict):
        raise TypeError(
            f"the safety filter needs the CrowdNav-CVaR-v0 Dict observation with keys {list(OBS_KEYS)}, but the "
            f"env's observation space is a {type(space).__name__} of shape {space.shape}; put observation "
            "wrappers (e.g. FlattenObservation) outside the filter: "
            "FlattenObservation(SafetyFilterWrapper(env, preset))"
        )
    missing = [k for k in OBS_KEYS if k not in space.spaces]
    if missing:
        raise TypeError(
            f"the env's Dict observation lacks the key(s) {missing}; the safety filter needs {list(OBS_KEYS)}"
        )


def filter_for(preset_or_config: str | FilterConfig | SafetyFilter, dynamics: RobotDynamics, what: str,
               **overrides: Any) -> SafetyFilter:
    """A filter with the env's robot model ``dynamics``; a ready filter must already have it.

    The filter's config is announced to :func:`safety_filter.kernels.expect`: on an empty compilation cache
    the wrapper's first steps run on the reference engine while its kernels compile in the background.

    Raises:
        ValueError: a ready filter with another robot model (kind, ``dt`` or limits), or overrides
            given together with a ready filter.
    """
    if isinstance(preset_or_config, SafetyFilter):
        if overrides:
            raise ValueError("overrides cannot be combined with a ready SafetyFilter")
        check_same_robot(preset_or_config.robot_model, dynamics, what)
        sf = preset_or_config
    else:
        sf = SafetyFilter(preset_or_config, dynamics, **overrides)
    kernels.expect(sf.config)
    return sf


def follow_robot(current: SafetyFilter, dynamics: RobotDynamics, owned: bool, what: str) -> SafetyFilter:
    """The filter to use after the env's robot model may have changed (``env.unwrapped.configure(...)``).

    Args:
        current: the filter in use.
        dynamics: the env's robot model now.
        owned: the wrapper built ``current`` itself (from a preset or config); then it is rebuilt with
            the same config for the new model. A ready filter given by the user is never replaced.
        what: the wrapper, for the message.

    Returns:
        ``current`` when the model is unchanged, else a new filter with ``current.config``.

    Raises:
        ValueError: the model changed and the filter is a ready one given by the user.
    """
    if current.robot_model == dynamics:
        return current
    if not owned:
        raise ValueError(
            f"the env's robot model changed to {dynamics!r} (env.unwrapped.configure(...)), but {what} was given a "
            f"ready SafetyFilter for {current.robot_model!r}; build the wrapper with a preset name or a FilterConfig "
            "(it then follows configure()), or wrap the configured env again"
        )
    return SafetyFilter(current.config, dynamics)


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action of ``env`` through a :class:`SafetyFilter`.

    Args:
        env: a ``CrowdNav-CVaR-v0`` env (or any env with the same observation dict and a
            ``unwrapped.config``); the robot model is built from ``env.unwrapped.config``.
        preset_or_config: a preset name (:data:`safety_filter.PRESETS`; default
            :data:`safety_filter.DEFAULT_PRESET`), a :class:`FilterConfig` or a ready :class:`SafetyFilter`
            (whose robot model must be the env's, see :meth:`SafetyFilter.for_env`).
        record_time: report the wall time of each filter step in ``info["safety_filter"]["solve_time"]``
            [s]. Off by default (0.0), so that two runs with the same seeds give equal infos, as
            gymnasium's ``check_env`` requires.
        fill_value: entry of the per-obstacle info arrays (:data:`PER_OBSTACLE_INFO`, except ``in_range``)
            for rows that are not in range; 0.0 by default (``in_range`` tells which rows are valid).
            ``float("nan")`` marks them visibly, but NaN never compares equal, so ``check_env`` fails.
        **overrides: :class:`FilterConfig` fields to change.

    Units: ``step`` takes actions in this wrapper's action space, which is ``env``'s. The filter
    certifies the physical control the unwrapped env executes: ``RescaleAction`` and ``ClipAction``
    layers inside ``env`` are mapped through exactly (the nominal action is mapped to physical
    units, the safe control back to ``env``'s units), any other action wrapper inside ``env`` raises
    ``ValueError``. The recommended order keeps transforms outside:
    ``RescaleAction(SafetyFilterWrapper(env, preset), -1, 1)``. ``info["safety_filter"]["u_nominal"]``
    and ``["u_safe"]`` are always physical.

    ``info["safety_filter"]`` holds ``beta_k``, ``beta_bar_u``, ``feasible``, ``intervened``,
    ``u_nominal``, ``u_safe``, ``solve_time`` [s], ``status``, ``num_solves``, ``num_in_range`` and
    per-obstacle arrays (``fill_value`` where out of range): ``h_k``, ``cvar``, ``delta``, ``r_safe``,
    ``levels``, ``beta_bar_u_per_obstacle``, ``rhs``, ``cvar_dist``, ``cvar_true``, ``margin``, and the bool
    ``in_range``; ``certified`` and ``fallback`` (see :class:`~safety_filter.filter.FilterInfo`). The action
    space is unchanged.
    The constructor arguments are recorded in ``env.spec`` (``gym.utils.RecordConstructorArgs``), so
    ``env.spec.make()`` rebuilds the filtered env.

    ``env.unwrapped.configure(...)`` under the wrapper is followed: at the next ``reset()`` (or
    ``step()``) the wrapper reads the robot model and the action map again and rebuilds its filter
    with the same config; a ready :class:`SafetyFilter` given by the user is refused instead
    (``ValueError``), never kept on the old model.

    Raises:
        TypeError: the observation space is not the Dict observation (e.g. flattened), an observation
            wrapper sits inside ``env``, or the action space is not a Box of shape (2,).
        ValueError: an unsupported action wrapper inside ``env``, or a ready filter whose robot model
            differs from the env's.
    """

    def __init__(
        self,
        env: gym.Env,
        preset_or_config: str | FilterConfig | SafetyFilter = DEFAULT_PRESET,
        record_time: bool = False,
        fill_value: float = 0.0,
        **overrides: Any,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, preset_or_config=preset_or_config, record_time=record_time, fill_value=fill_value, **overrides
        )
        gym.Wrapper.__init__(self, env)
        self.record_time = bool(record_time)
        self.fill_value = float(fill_value)
        if not isinstance(env.action_space, gym.spaces.Box) or env.action_space.shape != (2,):
            raise TypeError(f"SafetyFilterWrapper needs a Box action space of shape (2,), got {env.action_space}")
        check_observation_space(env.observation_space)
        self.action_map: ActionMap = env_action_map(env, "SafetyFilterWrapper")
        self.safety_filter = filter_for(
            preset_or_config, dynamics_for_env(env), "the SafetyFilter given to SafetyFilterWrapper", **overrides
        )
        self._owns_filter = not isinstance(preset_or_config, SafetyFilter)
        self._env_config = env_config_of(env)
        self._last_obs: dict[str, np.ndarray] | None = None
        self.last_info: FilterInfo | None = None
        hooks = getattr(env.unwrapped, "render_hooks", None)
        if isinstance(hooks, list):
            hooks.append(self.draw)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env and the filter's episode state, and remember the first observation."""
        self.follow_env()
        obs, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset()  # a new episode: clear the liveness monitor
        self._last_obs = obs
        self.last_info = None
        return obs, info

    def step(self, action: np.ndarray):
        """Filter ``action`` (this wrapper's units) at the last observation, step with the safe action.

        Returns:
            ``env.step``'s tuple, with ``info["safety_filter"]`` added (see the class docstring).
        """
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on SafetyFilterWrapper")
        if np.shape(action) != (2,):
            raise ValueError(f"action has shape {np.shape(action)}; expected (2,) in {self.action_space}")
        if env_config_of(self.env) is not self._env_config:
            raise gym.error.ResetNeeded("the env was reconfigured (env.unwrapped.configure): call reset(), which "
                                        "rebuilds the filter for the new robot model")
        u_nominal = self.action_map.to_physical(action)
        u_safe, finfo = self.safety_filter.filter(self._last_obs, u_nominal)
        obs, reward, terminated, truncated, info = self.env.step(self.action_map.to_agent(u_safe))
        info = dict(info)
        info["safety_filter"] = self._info_dict(finfo)
        self._last_obs = obs
        self.last_info = finfo
        return obs, reward, terminated, truncated, info

    def follow_env(self) -> None:
        """Read the robot model and action map again if ``env.unwrapped.configure(...)`` changed the config.

        Raises:
            ValueError: the robot model changed under a ready filter given by the user
                (:func:`follow_robot`), or the new action wrappers cannot be mapped.
        """
        config = env_config_of(self.env)
        if config is self._env_config:
            return
        check_observation_space(self.env.observation_space)
        self.safety_filter = follow_robot(self.safety_filter, dynamics_for_env(config), self._owns_filter,
                                          "SafetyFilterWrapper")
        self.action_map = env_action_map(self.env, "SafetyFilterWrapper")
        self._env_config = config

    def _info_dict(self, finfo: FilterInfo) -> dict[str, Any]:
        """``finfo.as_dict()`` with the time and the fill value of out-of-range rows as configured."""
        out = finfo.as_dict(fill_value=None if math.isnan(self.fill_value) else self.fill_value)
        if not self.record_time:
            out["solve_time"] = 0.0
        return out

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
            if barriers.is_zone(cfg.barrier):
                scale = barriers.zone_scale(scene.obstacle_velocity, cfg.zone_variant, cfg.v_est)
                delta = barriers.evaluate(
                    cfg.barrier, scene.position - scene.obstacle_position, scene.velocity - scene.obstacle_velocity,
                    r_safe, cfg.kappa, scale,
                ).delta  # the config's own inflation ("zone" or "closing_zone")
            else:
                delta = np.zeros(scene.num_obstacles)
            for p, r in zip(scene.obstacle_position, r_safe * np.sqrt(1.0 + delta), strict=True):
                canvas.circle(tuple(p), float(r), outline=ZONE_COLOR, width=1)
        info = self.last_info
        if info is not None:
            flag = "" if info.feasible else "  INFEASIBLE"
            canvas.text_px((8, 24), f"beta_k = {info.beta_k:.3f}  beta_bar_u = {info.beta_bar_u:.3f}{flag}", TEXT_COLOR)


class FilteredPolicy:
    """A stable-baselines3 model (or anything with ``predict``) whose actions pass the safety filter.

    Args:
        model: object with ``predict(obs, state=None, episode_start=None, deterministic=False)`` and,
            usually, an ``action_space`` (a Box of shape (2,)).
        filter_or_preset: a :class:`SafetyFilter` (its robot model must be the env's), a
            :class:`FilterConfig` or a preset name (default :data:`safety_filter.DEFAULT_PRESET`).
        env_config: the env (any wrapping: its ``unwrapped.config`` is read), its ``CrowdNavConfig``
            or a dict with ``robot``, ``dt``, ``max_accel``, ``max_speed``: the robot model and the
            physical action box. May be None only with a ready :class:`SafetyFilter`. Given an env,
            ``predict`` follows ``env.unwrapped.configure(...)`` as :class:`SafetyFilterWrapper` does.

    Units (as SB3's ``predict``): ``predict`` takes and returns actions in the model's own action
    space. A model acting in a finite Box (e.g. [-1, 1]^2, trained on ``RescaleAction(env, -1, 1)``)
    is mapped affinely onto the physical box ``[-limit, limit]^2`` (``max_accel`` for the double
    integrator, ``max_speed`` for the holonomic robot), exactly as ``RescaleAction`` maps it; a model
    without an action space, or with unbounded or physical bounds, acts in physical units. So
    ``evaluate_policy(FilteredPolicy(model, preset, env), env)`` steps ``env`` (in the model's units)
    with the certified control. ``last_infos`` holds the :class:`FilterInfo` of each env of the last
    call (``u_nominal`` and ``u_safe`` in physical units); :attr:`action_map` is the unit map.

    Self-describing weights: a model with training metadata (``model.metadata["env"]``, as
    ``agents.rl.load_policy`` gives) is checked against the env: its ``robot`` must be the env's and
    its ``action_limit`` (and ``max_speed``) the env's physical limits, so that the model's [-1, 1]
    actions mean what they meant in training. A bare ``PPO.load(...)`` model carries no metadata and
    cannot be checked: load it with ``agents.rl.load_policy(path, env=env)``, which reads the json
    next to the zip.

    Raises:
        ValueError: ``env_config`` is missing, a ready filter's robot model differs from the env's, or
            the model's metadata names another robot or other limits.

    Observations must be raw (not normalised). Torch and SB3 are never imported here.
    """

    def __init__(
        self,
        model: Any,
        filter_or_preset: SafetyFilter | FilterConfig | str = DEFAULT_PRESET,
        env_config: Any = None,
    ) -> None:
        self.model = model
        self._env = env_config if hasattr(env_config, "unwrapped") else None
        self._env_config = env_config_of(self._env) if self._env is not None else None
        self._owns_filter = not isinstance(filter_or_preset, SafetyFilter)
        if env_config is None:
            if not isinstance(filter_or_preset, SafetyFilter):
                raise ValueError(
                    "FilteredPolicy needs the env or its config for the robot model: "
                    "FilteredPolicy(model, preset, env) (or pass SafetyFilter.for_env(env, preset))"
                )
            dynamics = filter_or_preset.robot_model
        else:
            dynamics = dynamics_for_env(env_config)
        self.safety_filter = filter_for(filter_or_preset, dynamics, "the SafetyFilter given to FilteredPolicy")
        _check_model_robot(model, dynamics)
        self.action_map: ActionMap = model_action_map(getattr(model, "action_space", None), dynamics)
        self.last_infos: list[FilterInfo] = []

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Filtered ``model.predict``; one observation dict or a VecEnv batch (leading axis).

        Returns:
            ``(actions, state)``: actions in the model's action units, shape (2,) or (n_envs, 2).
        """
        if not isinstance(observation, Mapping):
            Scene.from_observation(observation)  # raises the clear error for a non-dict observation
        self._follow_env()
        actions, state = self.model.predict(
            observation, state=state, episode_start=episode_start, deterministic=deterministic
        )
        batched = np.ndim(observation["robot"]) == 2
        acts = np.asarray(actions, dtype=float).reshape(-1, 2)
        physical = np.stack([self.action_map.to_physical(a) for a in acts])
        sf = self.safety_filter
        if batched:  # a VecEnv batch: one filter_batch call; each env keeps its own stall history
            u_safe, batch = sf.filter_batch(observation, physical)
            self.last_infos = [batch_filter_info(batch, i) for i in range(len(batch))]
        else:
            u, info = sf.filter(observation, physical[0])
            u_safe, self.last_infos = u[None, :], [info]
        out = np.stack([self.action_map.to_agent(u) for u in u_safe]).astype(self.action_map.dtype)
        return out.reshape(np.shape(actions)), state


    def _follow_env(self) -> None:
        """Rebuild the filter and the unit map if the env given at construction was reconfigured."""
        if self._env is None:
            return
        config = env_config_of(self._env)
        if config is self._env_config:
            return
        dynamics = dynamics_for_env(config)
        self.safety_filter = follow_robot(self.safety_filter, dynamics, self._owns_filter, "FilteredPolicy")
        _check_model_robot(self.model, dynamics)
        self.action_map = model_action_map(getattr(self.model, "action_space", None), dynamics)
        self._env_config = config


def batch_filter_info(batch: BatchInfo, index: int) -> FilterInfo:
    """Env ``index`` of a :class:`BatchInfo` as the :class:`FilterInfo` ``SafetyFilter.filter`` returns.

    The result has no ``problem``: the batch keeps none.
    """
    values = batch.env(index)
    return FilterInfo(**{name: values[name] for name in FilterInfo.__dataclass_fields__ if name in values})


def model_action_map(space: gym.spaces.Space | None, dynamics: RobotDynamics) -> ActionMap:
    """The map between a model's action units and the physical box of ``dynamics``.

    A finite Box other than the physical one is mapped onto it affinely (as ``RescaleAction``); no
    space, an unbounded Box or the physical box itself mean physical units.

    Raises:
        TypeError: ``space`` is not a Box of shape (2,).
    """
    low, high = action_bounds(dynamics)
    physical = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
    if space is None:
        return ActionMap.identity(physical)
    if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
        raise TypeError(f"the model's action space must be a Box of shape (2,), got {space}")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        return ActionMap(physical.low, physical.high, np.ones(2), np.zeros(2), space.dtype)
    return ActionMap.rescale(space, physical)


def _check_model_robot(model: Any, dynamics: RobotDynamics) -> None:
    """Refuse a model whose metadata names another robot model or other limits than the env's."""
    metadata = getattr(model, "metadata", None)
    env_meta = metadata.get("env") if isinstance(metadata, dict) else None
    env_meta = env_meta if isinstance(env_meta, dict) else {}
    robot = env_meta.get("robot")
    space = getattr(model, "action_space", None)
    if robot is None and isinstance(space, gym.spaces.Box) and not np.allclose(space.high, dynamics.action_limit):
        warnings.warn(
            f"the model acts in {space} and carries no training metadata, so FilteredPolicy cannot check that it "
            f"was trained for robot={dynamics.robot!r} with limit {dynamics.action_limit}; load trained weights "
            "with agents.rl.load_policy(path, env=env), which reads the json next to the zip",
            UserWarning, stacklevel=3,
        )
    if robot is not None and robot != dynamics.robot:
        raise ValueError(
            f"the model was trained for robot={robot!r} but the env's robot is {dynamics.robot!r}; "
            "load weights trained for this robot model"
        )
    limit = env_meta.get("action_limit")  # what the model's [-1, 1] action meant in training
    if isinstance(limit, (int, float)) and not np.isclose(float(limit), dynamics.action_limit):
        raise ValueError(
            f"the model acts with action_limit={limit} (its metadata json) but the env's limit is "
            f"{dynamics.action_limit} ({'max_accel' if dynamics.robot == 'double_integrator' else 'max_speed'}); "
            "make the env with the training limits (the json's 'env' entry)"
        )
    speed = env_meta.get("max_speed")
    if isinstance(speed, (int, float)) and not np.isclose(float(speed), dynamics.max_speed):
        raise ValueError(
            f"the model was trained with max_speed={speed} (its metadata json) but the env's max_speed is "
            f"{dynamics.max_speed}; make the env with max_speed={speed}"
        )
