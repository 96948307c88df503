"""The safety filter in front of a Gymnasium vector env: the whole batch in one call.

:class:`SafetyFilterVectorWrapper` keeps the last batch of observations, filters the batch of
actions with :meth:`SafetyFilter.filter_batch <safety_filter.SafetyFilter.filter_batch>`, steps the
vector env with the safe actions and writes ``info["safety_filter"]`` in Gymnasium's vector-info
layout: a dict of arrays with a leading axis ``num_envs`` (the fields of
:class:`~safety_filter.info.BatchInfo`), each with its ``"_<key>"`` mask, and ``info["_safety_filter"]``.
The masks are False for sub-envs whose action the vector env ignores because it resets them
(autoreset mode ``NEXT_STEP``, Gymnasium's default). It relies on the vector env API only
(``single_action_space``, ``reset``, ``step``, ``metadata``), so it serves any vector env of
``CrowdNav-CVaR-v0`` observations.

Units rule (as :class:`~safety_filter.wrappers.SafetyFilterWrapper`): the filter certifies the
physical control the sub-envs execute. Gymnasium's vector ``RescaleAction`` / ``ClipAction`` below
the wrapper (and a ``SyncVectorEnv``'s sub-env ``RescaleAction`` / ``ClipAction``) are mapped
through exactly (:func:`~safety_filter.action_units.vector_action_map`); any other action wrapper
below it is refused. ``u_nominal`` and ``u_safe`` in the info are physical. The robot model is read
from the sub-envs' config, and a ready :class:`SafetyFilter` for another robot model is refused.

Example::

    envs = SafetyFilterVectorWrapper(gym.make_vec("CrowdNav-CVaR-v0", num_envs=64))   # DEFAULT_PRESET
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from .action_units import ActionMap, vector_action_map
from .config import DEFAULT_PRESET, FilterConfig
from .dynamics import RobotDynamics, action_bounds, make_dynamics
from .filter import PER_OBSTACLE_INFO, SafetyFilter
from .wrappers import filter_for, follow_robot


def vector_config(env: VectorEnv) -> object | None:
    """The sub-envs' ``config`` (a ``CrowdNavConfig``): the native env's own, or the first sub-env's, or None."""
    cfg = getattr(env.unwrapped, "config", None)
    if cfg is None and hasattr(env, "get_attr"):
        try:
            cfg = env.get_attr("config")[0]
        except (AttributeError, IndexError, TypeError):
            cfg = None
    return cfg


def vector_dynamics(env: VectorEnv) -> RobotDynamics:
    """The robot model from the sub-envs' ``config`` (see :func:`vector_config`), or the default one."""
    cfg = vector_config(env)
    return make_dynamics(cfg if cfg is not None else {})


def physical_box(dynamics: RobotDynamics) -> gym.spaces.Box:
    """The robot model's physical action box (:func:`~safety_filter.dynamics.action_bounds`; float32, as the env's)."""
    low, high = action_bounds(dynamics)
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def fill_rows(fields: dict[str, np.ndarray], fill_value: float) -> None:
    """Replace the NaN entries of the float per-obstacle fields by ``fill_value`` (new arrays; ``in_range`` kept)."""
    if np.isnan(fill_value):
        return
    for key in PER_OBSTACLE_INFO:
        value = fields.get(key)
        if key != "in_range" and isinstance(value, np.ndarray) and value.dtype.kind == "f":
            fields[key] = np.where(np.isnan(value), fill_value, value)


def vector_layout(fields: dict[str, np.ndarray], mask: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Gymnasium's vector-info layout of ``fields``: each key, then its ``"_<key>"`` mask; and the entry's own mask.

    Every mask is its own copy of ``mask`` (B,) bool (the rows of one array, copied at once).
    """
    masks = np.repeat(mask[None], len(fields) + 1, axis=0)
    layout: dict[str, np.ndarray] = {}
    for (key, value), row in zip(fields.items(), masks, strict=False):
        layout[key] = value
        layout[f"_{key}"] = row
    return layout, masks[-1]


class SafetyFilterVectorWrapper(VectorWrapper):
    """Filter every batch of actions of ``env`` through one :meth:`SafetyFilter.filter_batch` call.

    Args:
        env: a Gymnasium vector env of ``CrowdNav-CVaR-v0`` (any vectorisation mode).
        preset_or_config: a preset name (:data:`safety_filter.PRESETS`; default
            :data:`safety_filter.DEFAULT_PRESET`), a :class:`FilterConfig` or a ready :class:`SafetyFilter`
            (whose robot model must be the sub-envs').
        record_time: report the filter's wall time per env in ``solve_time`` [s]; off by default (0.0).
        fill_value: entry of the per-obstacle fields for rows not in range (0.0 by default; ``in_range``
            tells the valid rows; NaN marks them but never compares equal).
        **overrides: :class:`FilterConfig` fields to change.

    Raises:
        TypeError: the single action space is not a Box of shape (2,), or a vector observation
            wrapper sits below.
        ValueError: an action wrapper below that cannot be mapped exactly, or a ready filter for
            another robot model.
    """

    def __init__(
        self,
        env: VectorEnv,
        preset_or_config: str | FilterConfig | SafetyFilter = DEFAULT_PRESET,
        record_time: bool = False,
        fill_value: float = 0.0,
        **overrides: Any,
    ) -> None:
        super().__init__(env)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
            raise TypeError(f"SafetyFilterVectorWrapper needs a Box single action space of shape (2,), got {space}")
        dynamics = vector_dynamics(env)
        self.action_map: ActionMap = vector_action_map(env, physical_box(dynamics), "SafetyFilterVectorWrapper")
        self.safety_filter = filter_for(preset_or_config, dynamics,
                                        "the SafetyFilter given to SafetyFilterVectorWrapper", **overrides)
        self._owns_filter = not isinstance(preset_or_config, SafetyFilter)
        self.record_time = bool(record_time)
        self.fill_value = float(fill_value)
        self._next_step_reset = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) == AutoresetMode.NEXT_STEP
        self._last_obs: dict[str, np.ndarray] | None = None
        self._resetting = np.zeros(self.num_envs, dtype=bool)
        self.last_info = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset the vector env and remember the observations."""
        dynamics = vector_dynamics(self.env)  # the sub-envs may have been reconfigured
        if dynamics != self.safety_filter.robot_model:
            self.safety_filter = follow_robot(self.safety_filter, dynamics, self._owns_filter,
                                              "SafetyFilterVectorWrapper")
            self.action_map = vector_action_map(self.env, physical_box(dynamics), "SafetyFilterVectorWrapper")
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        self._resetting[:] = False
        self.last_info = None
        return obs, info

    def step(self, actions: np.ndarray):
        """Filter ``actions`` (num_envs, 2), this wrapper's units, at the last observations; step with the safe ones."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on SafetyFilterVectorWrapper")
        actions = np.asarray(actions, dtype=float)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions have shape {actions.shape}; expected ({self.num_envs}, 2)")
        u_safe, binfo = self.safety_filter.filter_batch(self._last_obs, self.action_map.to_physical(actions))
        obs, reward, terminated, truncated, info = self.env.step(self.action_map.to_agent(u_safe))
        if not self.record_time:
            binfo.solve_time[:] = 0.0
        info = dict(info)
        fields = binfo.as_dict()
        fill_rows(fields, self.fill_value)
        info["safety_filter"], info["_safety_filter"] = vector_layout(fields, ~self._resetting)
        self._last_obs = obs
        self.last_info = binfo
        if self._next_step_reset:
            self._resetting = np.logical_or(terminated, truncated)
        return obs, reward, terminated, truncated, info
