"""Let the policy choose the filter's risk level (and safety margin): :class:`RiskActionWrapper`.

The paper adapts ``beta_k`` by searching for the smallest feasible level. Here the policy picks the
level itself, together with its nominal control and optionally an extra safety margin, and the
certified filter applies it as a fixed risk level. When the chosen level is infeasible, the wrapper
falls back to the preset's own (adaptive) filter, so the robot never executes less than what the
adaptive filter guarantees.

Action (all components in [-1, 1], see :class:`RiskActionSpace`):

======  ==================  ===============================================================
index   name                physical value
======  ==================  ===============================================================
0, 1    nominal control     ``a * limit`` (acceleration [m/s^2] or velocity [m/s], the env's box)
2       risk level beta     log-spaced: ``beta_min * (beta_hi / beta_min) ** ((a + 1) / 2)``,
                            ``beta_hi`` = the preset's ``beta_u`` (default ``beta_min = 1e-3``)
3       margin (optional)   ``margin_max * (a + 1) / 2`` [m], added to ``R_safe``
======  ==================  ===============================================================

Quantisation (the filter cache): beta is rounded to one of ``beta_levels`` log-spaced values and the
margin to one of ``margin_levels`` evenly spaced values (ends included), so at most
``beta_levels * margin_levels`` filters are ever built, each once, lazily; the mapping is a
non-decreasing step function of the action with the ends mapped exactly.

Keeping the guarantee: every level the policy can pick is at most ``beta_u``, the level at which the
adaptive filter keeps the distance barrier's guarantee (a smaller beta is more risk-averse), and the
margin only enlarges the safe radius. Per step, ``info["safety_filter"]["beta_source"]`` is

* ``"policy"``: the policy's level (and margin) were feasible and used;
* ``"adaptive"``: they were infeasible and the preset's own filter (its adaptive search, its margin)
  found a feasible control, which was executed;
* ``"fallback"``: that was infeasible too; the preset's fallback action was executed.

``info["safety_filter"]`` is the executed filter's :meth:`FilterInfo.as_dict` (``feasible``,
``certified`` when the filter reports it, ``u_nominal``, ``u_safe`` physical, ...) plus
``beta_source``, ``beta_policy`` and ``margin_policy`` (the quantised levels the policy asked for)
and ``policy_feasible``. The env executes only ``u_safe``.

Reward for training (per step, added to the env's reward and reported in ``info["reward_terms"]``):

* ``intervention``: ``-intervention_cost`` when the filter changed the nominal control;
* ``infeasible``: ``-infeasible_cost`` when the policy's level was infeasible (``beta_source`` is not
  ``"policy"``).

There is no reward for collisions the filter prevented: the env's own terms (collision penalty,
discomfort, progress, success) are computed on the executed control only. ``info["cost"]`` (the
env's Safety-Gymnasium-style cost) is passed through unchanged.

Vector envs: wrap each sub-env (``gym.vector.SyncVectorEnv([lambda: RiskActionWrapper(make(), preset)
...])`` or SB3's ``DummyVecEnv``); the info dict has fixed shapes, so it batches. The native
``CrowdNav-CVaR-v0`` vector env would need a batched version of this wrapper (not provided).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from .action_units import ActionMap, env_action_map
from .config import FilterConfig, make_config
from .dynamics import dynamics_for_env
from .filter import FilterInfo, SafetyFilter
from .wrappers import check_observation_space

BETA_SOURCES = ("policy", "adaptive", "fallback")
"""Values of ``info["safety_filter"]["beta_source"]``."""

REWARD_TERMS = ("intervention", "infeasible")
"""Keys this wrapper adds to ``info["reward_terms"]``."""


def _check(name: str, ok: bool, allowed: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"RiskActionWrapper {name} = {value!r} is not allowed; it must be {allowed}")


@dataclass(frozen=True)
class RiskActionSpace:
    """The map from the normalised action to (nominal control, beta, margin), with its quantisation.

    Attributes:
        beta_min: smallest risk level (action -1), in (0, beta_hi).
        beta_hi: largest risk level (action +1), in (0, 1]: the preset's ``beta_u``.
        margin_max: largest margin [m] (action +1), in [0, 10]; 0 means no margin component.
        beta_levels: number of log-spaced beta values, >= 2.
        margin_levels: number of margin values, >= 2 (unused without a margin component).
    """

    beta_min: float
    beta_hi: float
    margin_max: float
    beta_levels: int = 16
    margin_levels: int = 7

    def __post_init__(self) -> None:
        _check("beta_hi", isinstance(self.beta_hi, (int, float)) and 0.0 < self.beta_hi <= 1.0, "in (0, 1]",
               self.beta_hi)
        _check("beta_min", isinstance(self.beta_min, (int, float)) and 0.0 < self.beta_min < self.beta_hi,
               f"in (0, beta_hi={self.beta_hi})", self.beta_min)
        _check("margin_max", isinstance(self.margin_max, (int, float)) and 0.0 <= self.margin_max <= 10.0,
               "a number in [0, 10] m", self.margin_max)
        for name in ("beta_levels", "margin_levels"):
            value = getattr(self, name)
            _check(name, isinstance(value, int) and not isinstance(value, bool) and 2 <= value <= 1000,
                   "an int in [2, 1000]", value)

    @property
    def learn_margin(self) -> bool:
        """The action has a margin component (``margin_max > 0``)."""
        return self.margin_max > 0.0

    @property
    def size(self) -> int:
        """Action dimension: 3 (control, beta) or 4 (control, beta, margin)."""
        return 4 if self.learn_margin else 3

    def box(self) -> gym.spaces.Box:
        """The action space, Box(-1, 1, (size,)) float32."""
        return gym.spaces.Box(-1.0, 1.0, (self.size,), np.float32)

    @staticmethod
    def _index(a: float, levels: int) -> int:
        """Index in 0..levels-1 of the normalised component ``a`` (clipped to [-1, 1]; NaN raises)."""
        if not math.isfinite(a):
            raise ValueError(f"risk action component {a!r} is not finite")
        t = (min(max(a, -1.0), 1.0) + 1.0) / 2.0
        return int(round(t * (levels - 1)))

    def beta_value(self, index: int) -> float:
        """The risk level of quantisation index ``index`` (log-spaced, ends exact)."""
        if index >= self.beta_levels - 1:
            return float(self.beta_hi)
        return float(self.beta_min * (self.beta_hi / self.beta_min) ** (index / (self.beta_levels - 1)))

    def margin_value(self, index: int) -> float:
        """The margin [m] of quantisation index ``index``."""
        return float(self.margin_max * index / (self.margin_levels - 1)) if self.learn_margin else 0.0

    def indices(self, action: np.ndarray) -> tuple[int, int]:
        """(beta index, margin index) of a normalised action of shape (size,)."""
        beta_i = self._index(float(action[2]), self.beta_levels)
        margin_i = self._index(float(action[3]), self.margin_levels) if self.learn_margin else 0
        return beta_i, margin_i

    def beta(self, a: float) -> float:
        """Risk level of the normalised component ``a`` (in (0, beta_hi])."""
        return self.beta_value(self._index(float(a), self.beta_levels))

    def margin(self, a: float) -> float:
        """Margin [m] of the normalised component ``a`` (in [0, margin_max])."""
        return self.margin_value(self._index(float(a), self.margin_levels)) if self.learn_margin else 0.0


class RiskActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The policy acts with (nominal control, risk level beta[, margin]); the env executes the filtered control.

    Args:
        env: a ``CrowdNav-CVaR-v0`` env with its Dict observation and a Box action space of shape (2,)
            (``RescaleAction`` / ``ClipAction`` inside are mapped through exactly).
        preset: the filter preset (or a :class:`FilterConfig`): the policy's filters are
            ``preset.replace(risk="fixed", beta=..., margin=...)``; the preset itself is the fallback.
        margin_max: largest margin [m] the policy may add; 0 gives the 3-d action without margin.
        beta_min: smallest risk level (action -1); the largest is the preset's ``beta_u``.
        beta_levels: quantisation of beta (log-spaced values).
        margin_levels: quantisation of the margin (evenly spaced values).
        intervention_cost: reward subtracted on each step where the filter changed the control.
        infeasible_cost: reward subtracted on each step where the policy's level was infeasible.
        record_time: report the filter's wall time in ``solve_time`` [s] (0.0 otherwise).

    Raises:
        TypeError: the observation is not the Dict observation or the action space is not a Box (2,).
        ValueError: a setting out of range (the message names it).
    """

    def __init__(
        self,
        env: gym.Env,
        preset: str | FilterConfig = "Proposed",
        margin_max: float = 0.3,
        beta_min: float = 1e-3,
        beta_levels: int = 16,
        margin_levels: int = 7,
        intervention_cost: float = 0.01,
        infeasible_cost: float = 0.1,
        record_time: bool = True,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, preset=preset, margin_max=margin_max, beta_min=beta_min, beta_levels=beta_levels,
            margin_levels=margin_levels, intervention_cost=intervention_cost, infeasible_cost=infeasible_cost,
            record_time=record_time,
        )
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, gym.spaces.Box) or env.action_space.shape != (2,):
            raise TypeError(f"RiskActionWrapper needs a Box action space of shape (2,), got {env.action_space}")
        check_observation_space(env.observation_space)
        for name, value in (("intervention_cost", intervention_cost), ("infeasible_cost", infeasible_cost)):
            _check(name, isinstance(value, (int, float)) and 0.0 <= value <= 1e3, "a number in [0, 1000]", value)
        self.base_config = make_config(preset)
        self.mapping = RiskActionSpace(beta_min, self.base_config.beta_u, float(margin_max), beta_levels,
                                       margin_levels)
        self.action_space = self.mapping.box()
        self.env_map: ActionMap = env_action_map(env, "RiskActionWrapper")
        self.dynamics = dynamics_for_env(env)
        self.limit = float(self.dynamics.action_limit)
        self.adaptive_filter = SafetyFilter(self.base_config, self.dynamics)
        self.intervention_cost = float(intervention_cost)
        self.infeasible_cost = float(infeasible_cost)
        self.record_time = bool(record_time)
        self._filters: dict[tuple[int, int], SafetyFilter] = {}
        self._last_obs: dict[str, np.ndarray] | None = None
        self.last_info: FilterInfo | None = None

    # ------------------------------------------------------------------ mapping
    def policy_filter(self, beta_index: int, margin_index: int) -> SafetyFilter:
        """The cached fixed-risk filter of quantisation indices (beta, margin), built on first use."""
        key = (beta_index, margin_index)
        sf = self._filters.get(key)
        if sf is None:
            config = self.base_config.replace(
                risk="fixed", beta=self.mapping.beta_value(beta_index),
                margin=self.base_config.margin + self.mapping.margin_value(margin_index),
            )
            sf = self._filters[key] = SafetyFilter(config, self.dynamics)
        return sf

    def nominal_control(self, action: np.ndarray) -> np.ndarray:
        """Physical nominal control (2,) of a normalised action: ``action[:2]`` clipped to [-1, 1] times the limit."""
        return np.clip(np.asarray(action[:2], dtype=float), -1.0, 1.0) * self.limit

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env and remember the first observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        self.last_info = None
        return obs, info

    def choose(self, obs: dict[str, np.ndarray], action: np.ndarray) -> tuple[np.ndarray, FilterInfo, dict[str, Any]]:
        """Filter one normalised action at ``obs``.

        Returns:
            (u_safe (2,) physical, the executed filter's info, the extra report: beta_source,
            beta_policy, margin_policy, policy_feasible).
        """
        action = np.asarray(action, dtype=float)
        if action.shape != (self.mapping.size,):
            raise ValueError(f"action has shape {action.shape}; expected ({self.mapping.size},) in {self.action_space}")
        beta_i, margin_i = self.mapping.indices(action)
        u_nominal = self.nominal_control(action)
        u_safe, finfo = self.policy_filter(beta_i, margin_i).filter(obs, u_nominal)
        policy_feasible = bool(finfo.feasible)
        source = "policy"
        if not policy_feasible:
            u_safe, finfo = self.adaptive_filter.filter(obs, u_nominal)
            source = "adaptive" if finfo.feasible else "fallback"
        extra = {"beta_source": source, "beta_policy": self.mapping.beta_value(beta_i),
                 "margin_policy": self.mapping.margin_value(margin_i), "policy_feasible": policy_feasible}
        return u_safe, finfo, extra

    def step(self, action: np.ndarray):
        """Filter ``action`` at the last observation and step the env with the safe control.

        Returns:
            ``env.step``'s tuple with ``info["safety_filter"]`` (see the module docstring) and the
            training terms added to the reward and to ``info["reward_terms"]``.
        """
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on RiskActionWrapper")
        u_safe, finfo, extra = self.choose(self._last_obs, action)
        obs, reward, terminated, truncated, info = self.env.step(self.env_map.to_agent(u_safe))
        info = dict(info)
        report = finfo.as_dict()
        if not self.record_time:
            report["solve_time"] = 0.0
        report.update(extra)
        info["safety_filter"] = report
        terms = {"intervention": -self.intervention_cost * float(finfo.intervened),
                 "infeasible": -self.infeasible_cost * float(extra["beta_source"] != "policy")}
        info["reward_terms"] = {**dict(info.get("reward_terms", {})), **terms}
        self._last_obs = obs
        self.last_info = finfo
        return obs, float(reward) + sum(terms.values()), terminated, truncated, info
