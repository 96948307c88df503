"""The safety filter in front of a Gymnasium vector env: the whole batch in one call.

:class:`SafetyFilterVectorWrapper` keeps the last batch of observations, filters the batch of
actions with :meth:`SafetyFilter.filter_batch <safety_filter.SafetyFilter.filter_batch>`, steps the
vector env with the safe actions and writes ``info["safety_filter"]`` in Gymnasium's vector-info
layout: a dict of arrays with a leading axis ``num_envs`` (the fields of
:class:`~safety_filter.batch.BatchInfo`), each with its ``"_<key>"`` mask, and ``info["_safety_filter"]``.
The masks are False for sub-envs whose action the vector env ignores because it resets them
(autoreset mode ``NEXT_STEP``, Gymnasium's default). It relies on the vector env API only
(``single_action_space``, ``reset``, ``step``, ``metadata``), so it serves any vector env of
``CrowdNav-CVaR-v0`` observations.

Example::

    envs = SafetyFilterVectorWrapper(gym.make_vec("CrowdNav-CVaR-v0", num_envs=64), "Proposed")
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from .config import FilterConfig
from .dynamics import LinearDynamics, make_dynamics
from .filter import SafetyFilter


def _dynamics_of(env: VectorEnv) -> LinearDynamics:
    """The robot model from the sub-envs' ``config`` (a ``CrowdNavConfig``), or the default one."""
    cfg = getattr(env.unwrapped, "config", None)
    if cfg is None and hasattr(env, "get_attr"):
        try:
            cfg = env.get_attr("config")[0]
        except (AttributeError, IndexError, TypeError):
            cfg = None
    return make_dynamics(cfg if cfg is not None else {})


class SafetyFilterVectorWrapper(VectorWrapper):
    """Filter every batch of actions of ``env`` through one :meth:`SafetyFilter.filter_batch` call.

    Args:
        env: a Gymnasium vector env of ``CrowdNav-CVaR-v0`` (any vectorisation mode).
        preset_or_config: a preset name (:data:`safety_filter.PRESETS`), a :class:`FilterConfig` or a
            ready :class:`SafetyFilter`.
        record_time: report the filter's wall time per env in ``solve_time`` [s]; with False it is 0.0.
        **overrides: :class:`FilterConfig` fields to change.

    Raises:
        TypeError: the single action space is not a Box of shape (2,).
    """

    def __init__(
        self,
        env: VectorEnv,
        preset_or_config: str | FilterConfig | SafetyFilter = "Proposed",
        record_time: bool = True,
        **overrides: Any,
    ) -> None:
        super().__init__(env)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
            raise TypeError(f"SafetyFilterVectorWrapper needs a Box single action space of shape (2,), got {space}")
        if isinstance(preset_or_config, SafetyFilter):
            if overrides:
                raise ValueError("overrides cannot be combined with a ready SafetyFilter")
            self.safety_filter = preset_or_config
        else:
            self.safety_filter = SafetyFilter(preset_or_config, _dynamics_of(env), **overrides)
        self.record_time = bool(record_time)
        self._next_step_reset = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) == AutoresetMode.NEXT_STEP
        self._last_obs: dict[str, np.ndarray] | None = None
        self._resetting = np.zeros(self.num_envs, dtype=bool)
        self.last_info = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset the vector env and remember the observations."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        self._resetting[:] = False
        self.last_info = None
        return obs, info

    def step(self, actions: np.ndarray):
        """Filter ``actions`` (num_envs, 2) at the last observations, step with the safe actions."""
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on SafetyFilterVectorWrapper")
        u_safe, binfo = self.safety_filter.filter_batch(self._last_obs, np.asarray(actions, dtype=float))
        space = self.env.single_action_space
        safe = np.clip(u_safe.astype(space.dtype), space.low, space.high)
        obs, reward, terminated, truncated, info = self.env.step(safe)
        if not self.record_time:
            binfo.solve_time[:] = 0.0
        info = dict(info)
        mask = ~self._resetting
        fields = binfo.as_dict()
        layout: dict[str, np.ndarray] = {}
        for key, value in fields.items():
            layout[key] = value
            layout[f"_{key}"] = mask.copy()
        info["safety_filter"] = layout
        info["_safety_filter"] = mask.copy()
        self._last_obs = obs
        self.last_info = binfo
        if self._next_step_reset:
            self._resetting = np.logical_or(terminated, truncated)
        return obs, reward, terminated, truncated, info
