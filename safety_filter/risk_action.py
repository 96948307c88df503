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

Vector envs: :class:`RiskActionVectorWrapper` serves a Gymnasium vector env of ``CrowdNav-CVaR-v0``
(the native one, ``gym.make_vec("CrowdNav-CVaR-v0", num_envs=N, vectorization_mode="vector_entry_point")``,
or ``SyncVectorEnv``) with the batched filter: the envs are grouped by the quantised (beta, margin) level
they asked for, each group is filtered in one :meth:`SafetyFilter.filter_batch` call, and the envs
whose level was infeasible go through one more ``filter_batch`` call of the preset's filter. Per env
it equals this wrapper on the same seeds; its info uses Gymnasium's vector layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from .action_units import ActionMap, env_action_map, vector_action_map
from .calibration import CalibrationSettings, CalibrationStep, Calibrator, calibrate_observation
from .config import DEFAULT_PRESET, FilterConfig, make_config
from .dynamics import LinearDynamics, dynamics_for_env, env_config_of
from .filter import FilterInfo, SafetyFilter, horizon_calibrator
from .vector import fill_rows, physical_box, vector_dynamics, vector_layout
from .wrappers import check_observation_space

BETA_SOURCES = ("policy", "adaptive", "fallback")
"""Values of ``info["safety_filter"]["beta_source"]``."""

REWARD_TERMS = ("intervention", "infeasible")
"""Keys this wrapper adds to ``info["reward_terms"]``."""

RISK_INFO = ("beta_source", "beta_policy", "margin_policy", "policy_feasible")
"""Keys the risk-action wrappers add to the filter's own fields in ``info["safety_filter"]``."""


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

    @staticmethod
    def _index_batch(a: np.ndarray, levels: int) -> np.ndarray:
        """:meth:`_index` of every entry of the float64 array ``a`` (B,): same arithmetic, same ties (to even)."""
        if not np.all(np.isfinite(a)):
            raise ValueError(f"risk action components {a[~np.isfinite(a)].tolist()} are not finite")
        t = (np.minimum(np.maximum(a, -1.0), 1.0) + 1.0) / 2.0
        return np.round(t * (levels - 1)).astype(np.intp)

    def beta_value(self, index: int) -> float:
        """The risk level of quantisation index ``index`` (log-spaced, ends exact)."""
        if index >= self.beta_levels - 1:
            return float(self.beta_hi)
        return float(self.beta_min * (self.beta_hi / self.beta_min) ** (index / (self.beta_levels - 1)))

    def margin_value(self, index: int) -> float:
        """The margin [m] of quantisation index ``index``."""
        return float(self.margin_max * index / (self.margin_levels - 1)) if self.learn_margin else 0.0

    def beta_table(self) -> np.ndarray:
        """Every quantised risk level, :meth:`beta_value` of 0..beta_levels-1, shape (beta_levels,)."""
        return np.array([self.beta_value(i) for i in range(self.beta_levels)])

    def margin_table(self) -> np.ndarray:
        """Every quantised margin [m], :meth:`margin_value` of 0..margin_levels-1, shape (margin_levels,)."""
        return np.array([self.margin_value(i) for i in range(self.margin_levels)])

    def indices(self, action: np.ndarray) -> tuple[int, int]:
        """(beta index, margin index) of a normalised action of shape (size,)."""
        beta_i = self._index(float(action[2]), self.beta_levels)
        margin_i = self._index(float(action[3]), self.margin_levels) if self.learn_margin else 0
        return beta_i, margin_i

    def indices_batch(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(beta indices (B,), margin indices (B,)) of normalised actions of shape (B, size), as :meth:`indices`."""
        a = np.asarray(actions, dtype=float)
        beta_i = self._index_batch(a[:, 2], self.beta_levels)
        margin_i = self._index_batch(a[:, 3], self.margin_levels) if self.learn_margin else np.zeros_like(beta_i)
        return beta_i, margin_i

    def beta(self, a: float) -> float:
        """Risk level of the normalised component ``a`` (in (0, beta_hi])."""
        return self.beta_value(self._index(float(a), self.beta_levels))

    def margin(self, a: float) -> float:
        """Margin [m] of the normalised component ``a`` (in [0, margin_max])."""
        return self.margin_value(self._index(float(a), self.margin_levels)) if self.learn_margin else 0.0


@dataclass(frozen=True)
class RiskCosts:
    """The training costs of the risk action (subtracted from the reward, see the module docstring).

    Attributes:
        intervention: per step on which the filter changed the nominal control, in [0, 1000].
        infeasible: per step on which the policy's level was infeasible, in [0, 1000].
    """

    intervention: float = 0.01
    infeasible: float = 0.1

    def __post_init__(self) -> None:
        for name in ("intervention", "infeasible"):
            value = getattr(self, name)
            _check(f"{name}_cost", isinstance(value, (int, float)) and not isinstance(value, bool)
                   and 0.0 <= value <= 1e3, "a number in [0, 1000]", value)

    def terms(self, intervened: np.ndarray | bool, policy_used: np.ndarray | bool) -> dict[str, Any]:
        """The reward terms (:data:`REWARD_TERMS`) of a step, scalars or arrays (B,) like the inputs."""
        return {"intervention": -self.intervention * np.asarray(intervened, dtype=float),
                "infeasible": -self.infeasible * (1.0 - np.asarray(policy_used, dtype=float))}


class RiskFilters:
    """The filters a risk action selects from: the preset's own filter and one fixed-risk filter per level.

    Shared by :class:`RiskActionWrapper` and :class:`RiskActionVectorWrapper`, so both map an action
    to exactly the same filters.

    Args:
        preset: the filter preset (or a :class:`FilterConfig`); the policy's filters are
            ``preset.replace(risk="fixed", beta=..., margin=preset.margin + ...)``.
        dynamics: the robot model of the env.
        margin_max, beta_min, beta_levels, margin_levels: the :class:`RiskActionSpace` settings (its
            ``beta_hi`` is the preset's ``beta_u``).

    Raises:
        ValueError: a setting out of range (the message names it).
    """

    def __init__(self, preset: str | FilterConfig, dynamics: LinearDynamics, margin_max: float,
                 beta_min: float, beta_levels: int, margin_levels: int) -> None:
        self.base_config = make_config(preset)
        self.mapping = RiskActionSpace(beta_min, self.base_config.beta_u, float(margin_max), beta_levels,
                                       margin_levels)
        self.dynamics = dynamics
        self.limit = float(dynamics.action_limit)
        # a calibrated preset is calibrated here, once per step, for whichever level filter then acts
        # (each filter keeping its own calibration state would see only the steps it served)
        self._settings = CalibrationSettings.from_config(self.base_config) if self.base_config.calibration else None
        self._engine_config = self.base_config.replace(calibration=False, calibration_horizon=False)
        self._calibrators: dict[bool, Calibrator] = {}
        self.adaptive_filter = SafetyFilter(self._engine_config, dynamics)
        self._filters: dict[tuple[int, int], SafetyFilter] = {}

    def calibrate(self, observation: dict[str, Any], batched: bool) -> tuple[dict[str, Any], CalibrationStep | None]:
        """The observation the level filters see (calibrated with a calibrated preset) and the calibration step.

        One state for single steps and one for batches (``batched``); see :mod:`safety_filter.calibration`.
        """
        if self._settings is None:
            return observation, None
        cal = self._calibrators.get(batched)
        if cal is None:  # with calibration_horizon, the per-step growth reaches the level filters' backup layer
            horizon = horizon_calibrator(self.adaptive_filter, self._settings, self.base_config)
            cal = self._calibrators[batched] = Calibrator(self._settings, horizon)
        return calibrate_observation(cal, observation, batched)

    def reset_calibration(self, index: int | None = None) -> None:
        """Start a new episode for the calibration (of every env, or of batch env ``index``)."""
        for batched, cal in self._calibrators.items():
            if index is None or batched:
                cal.reset(index)

    def policy_filter(self, beta_index: int, margin_index: int) -> SafetyFilter:
        """The cached fixed-risk filter of quantisation indices (beta, margin), built on first use."""
        key = (int(beta_index), int(margin_index))
        sf = self._filters.get(key)
        if sf is None:
            config = self._engine_config.replace(
                risk="fixed", beta=self.mapping.beta_value(key[0]),
                margin=self.base_config.margin + self.mapping.margin_value(key[1]),
            )
            sf = self._filters[key] = SafetyFilter(config, self.dynamics)
        return sf

    def nominal_control(self, action: np.ndarray) -> np.ndarray:
        """Physical nominal control(s) (..., 2): ``action[..., :2]`` clipped to [-1, 1] times the limit."""
        return np.clip(np.asarray(action, dtype=float)[..., :2], -1.0, 1.0) * self.limit


def _settings(margin_max: float, beta_min: float, beta_levels: int, margin_levels: int,
              intervention_cost: float, infeasible_cost: float, record_time: bool,
              fill_value: float) -> dict[str, Any]:
    """The constructor arguments both wrappers record (``gym.utils.RecordConstructorArgs``)."""
    return {"margin_max": margin_max, "beta_min": beta_min, "beta_levels": beta_levels,
            "margin_levels": margin_levels, "intervention_cost": intervention_cost,
            "infeasible_cost": infeasible_cost, "record_time": record_time, "fill_value": fill_value}


class _RiskActionBase:
    """What both wrappers expose: the filters, the action map and the costs."""

    filters: RiskFilters
    costs: RiskCosts

    @property
    def base_config(self) -> FilterConfig:
        """The preset's config (its filter is the fallback)."""
        return self.filters.base_config

    @property
    def mapping(self) -> RiskActionSpace:
        """The action map and its quantisation."""
        return self.filters.mapping

    @property
    def dynamics(self) -> LinearDynamics:
        """The robot model the filters use."""
        return self.filters.dynamics

    @property
    def limit(self) -> float:
        """Physical bound of the nominal control (action 1)."""
        return self.filters.limit

    @property
    def adaptive_filter(self) -> SafetyFilter:
        """The preset's own filter, used when the policy's level is infeasible."""
        return self.filters.adaptive_filter

    @property
    def intervention_cost(self) -> float:
        """Reward subtracted per step on which the filter changed the control."""
        return self.costs.intervention

    @property
    def infeasible_cost(self) -> float:
        """Reward subtracted per step on which the policy's level was infeasible."""
        return self.costs.infeasible

    def policy_filter(self, beta_index: int, margin_index: int) -> SafetyFilter:
        """The cached fixed-risk filter of quantisation indices (beta, margin) (:meth:`RiskFilters.policy_filter`)."""
        return self.filters.policy_filter(beta_index, margin_index)

    def nominal_control(self, action: np.ndarray) -> np.ndarray:
        """Physical nominal control(s) (..., 2) of normalised action(s) (:meth:`RiskFilters.nominal_control`)."""
        return self.filters.nominal_control(action)


class RiskActionWrapper(_RiskActionBase, gym.Wrapper, gym.utils.RecordConstructorArgs):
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
        record_time: report the filter's wall time in ``solve_time`` [s]; off by default (0.0), so that
            seeded infos are equal (gymnasium's ``check_env``).
        fill_value: entry of the per-obstacle info fields for rows not in range (0.0 by default;
            ``in_range`` tells the valid rows).

    ``env.unwrapped.configure(...)`` under the wrapper is followed at the next ``reset()``: the filters
    are rebuilt for the new robot model (with the same settings) and the action map is read again.

    Raises:
        TypeError: the observation is not the Dict observation or the action space is not a Box (2,).
        ValueError: a setting out of range (the message names it).
    """

    def __init__(
        self,
        env: gym.Env,
        preset: str | FilterConfig = DEFAULT_PRESET,
        margin_max: float = 0.3,
        beta_min: float = 1e-3,
        beta_levels: int = 16,
        margin_levels: int = 7,
        intervention_cost: float = 0.01,
        infeasible_cost: float = 0.1,
        record_time: bool = False,
        fill_value: float = 0.0,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, preset=preset, **_settings(margin_max, beta_min, beta_levels, margin_levels, intervention_cost,
                                             infeasible_cost, record_time, fill_value))
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, gym.spaces.Box) or env.action_space.shape != (2,):
            raise TypeError(f"RiskActionWrapper needs a Box action space of shape (2,), got {env.action_space}")
        check_observation_space(env.observation_space)
        self.costs = RiskCosts(intervention_cost, infeasible_cost)
        self.filters = RiskFilters(preset, dynamics_for_env(env), margin_max, beta_min, beta_levels, margin_levels)
        self._filter_args = (preset, margin_max, beta_min, beta_levels, margin_levels)
        self._env_config = env_config_of(env)
        self.action_space = self.mapping.box()
        self.env_map: ActionMap = env_action_map(env, "RiskActionWrapper")
        self.record_time = bool(record_time)
        self.fill_value = float(fill_value)
        self._last_obs: dict[str, np.ndarray] | None = None
        self.last_info: FilterInfo | None = None

    # ------------------------------------------------------------------ gym API
    def follow_env(self) -> None:
        """Rebuild the filters and the action map if ``env.unwrapped.configure(...)`` changed the config."""
        config = env_config_of(self.env)
        if config is self._env_config:
            return
        check_observation_space(self.env.observation_space)
        dynamics = dynamics_for_env(config)
        if dynamics != self.dynamics:
            preset, margin_max, beta_min, beta_levels, margin_levels = self._filter_args
            self.filters = RiskFilters(preset, dynamics, margin_max, beta_min, beta_levels, margin_levels)
        self.env_map = env_action_map(self.env, "RiskActionWrapper")
        self._env_config = config

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env (following a ``configure()`` of it) and remember the first observation."""
        self.follow_env()
        obs, info = self.env.reset(seed=seed, options=options)
        self.filters.reset_calibration()
        self._last_obs = obs
        self.last_info = None
        return obs, info

    def choose(self, obs: dict[str, np.ndarray], action: np.ndarray) -> tuple[np.ndarray, FilterInfo, dict[str, Any]]:
        """Filter one normalised action at ``obs`` (calibrated first with a calibrated preset).

        Returns:
            (u_safe (2,) physical, the executed filter's info, the extra report: beta_source,
            beta_policy, margin_policy, policy_feasible).
        """
        action = np.asarray(action, dtype=float)
        if action.shape != (self.mapping.size,):
            raise ValueError(f"action has shape {action.shape}; expected ({self.mapping.size},) in {self.action_space}")
        beta_i, margin_i = self.mapping.indices(action)
        u_nominal = self.nominal_control(action)
        seen, calibration = self.filters.calibrate(obs, batched=False)
        u_safe, finfo = self.policy_filter(beta_i, margin_i).filter(seen, u_nominal)
        policy_feasible = bool(finfo.feasible)
        source = "policy"
        if not policy_feasible:
            u_safe, finfo = self.adaptive_filter.filter(seen, u_nominal)
            source = "adaptive" if finfo.feasible else "fallback"
        if calibration is not None and calibration.radius.shape[1:] == finfo.in_range.shape:
            finfo.calibration_radius, finfo.calibration_miss = calibration.radius[0], calibration.miss[0]
            finfo.calibration_scored = np.isfinite(finfo.calibration_miss)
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
        if env_config_of(self.env) is not self._env_config:
            raise gym.error.ResetNeeded("the env was reconfigured (env.unwrapped.configure): call reset(), which "
                                        "rebuilds the filters for the new robot model")
        u_safe, finfo, extra = self.choose(self._last_obs, action)
        obs, reward, terminated, truncated, info = self.env.step(self.env_map.to_agent(u_safe))
        info = dict(info)
        report = finfo.as_dict()
        if not self.record_time:
            report["solve_time"] = 0.0
        fill_rows(report, self.fill_value)
        report.update(extra)
        info["safety_filter"] = report
        terms = {k: float(v) for k, v in self.costs.terms(finfo.intervened, extra["beta_source"] == "policy").items()}
        info["reward_terms"] = {**dict(info.get("reward_terms", {})), **terms}
        self._last_obs = obs
        self.last_info = finfo
        return obs, float(reward) + sum(terms.values()), terminated, truncated, info


# ---------------------------------------------------------------------------------------------- vector envs
def _blank(value: np.ndarray, b: int) -> np.ndarray:
    """An array (b, ...) of ``value``'s dtype and trailing shape, filled with NaN / False / 0 / ""."""
    fill: Any = {"f": np.nan, "b": False, "U": ""}.get(value.dtype.kind, 0)
    return np.full((b, *value.shape[1:]), fill, dtype=value.dtype)


def _scatter(out: dict[str, np.ndarray], rows: np.ndarray, fields: dict[str, np.ndarray], b: int) -> None:
    """Write ``fields`` (arrays with a leading axis len(rows)) into the rows ``rows`` of ``out`` (arrays (b, ...))."""
    for key, value in fields.items():
        value = np.asarray(value)
        target = out.get(key)
        if target is None:
            target = out[key] = _blank(value, b)
        elif value.dtype.kind == "U" and value.dtype.itemsize > target.dtype.itemsize:
            target = out[key] = target.astype(value.dtype)
        target[rows] = value


def _take(observations: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
    """The rows ``rows`` of a batched observation dict."""
    return {key: value[rows] for key, value in observations.items()}


def vector_default_preset() -> FilterConfig:
    """The vector wrapper's default: :data:`safety_filter.DEFAULT_PRESET`, with ``liveness`` off if it has it.

    The liveness rule keeps a per-env stall history inside one filter, which cannot follow a sub-env
    from one level's filter to another's, so :class:`RiskActionVectorWrapper` refuses liveness presets.
    """
    config = make_config(DEFAULT_PRESET)
    return config.replace(liveness=False) if config.liveness else config


class RiskActionVectorWrapper(_RiskActionBase, VectorWrapper):
    """:class:`RiskActionWrapper` for a vector env: every sub-env's risk action filtered in few batched calls.

    Per step, the active sub-envs (those the vector env does not reset on this step) are grouped by
    the quantised (beta, margin) level their action asks for; each group is one
    :meth:`SafetyFilter.filter_batch` call of that level's fixed-risk filter, and the sub-envs whose
    level was infeasible go through one ``filter_batch`` call of the preset's own filter (the
    adaptive search). Per sub-env this is :meth:`RiskActionWrapper.choose` (``filter_batch`` equals
    ``filter`` per env), so the trajectories equal those of :class:`RiskActionWrapper` on single envs
    with the same seeds. The number of calls per step is the number of distinct levels asked for
    (at most ``beta_levels * margin_levels``) plus one.

    ``info["safety_filter"]`` uses Gymnasium's vector layout: each field of
    :class:`~safety_filter.info.BatchInfo` (``u_safe`` (num_envs, 2) physical, ``beta_k``, ``feasible``,
    per-obstacle fields (num_envs, N), ...) and the keys of :data:`RISK_INFO` (``beta_source`` a str
    array), each with its ``"_<key>"`` mask, False for the sub-envs the vector env resets on this step
    (their action is ignored and nothing is filtered); ``info["reward_terms"]`` gains
    :data:`REWARD_TERMS` with the same masks, and their sum is added to the reward of the active
    sub-envs. ``info["cost"]`` is the vector env's.

    Args:
        env: a Gymnasium vector env of ``CrowdNav-CVaR-v0`` with a Box single action space of shape (2,)
            (vector ``RescaleAction`` / ``ClipAction`` inside are mapped through exactly), e.g.
            ``gym.make_vec("CrowdNav-CVaR-v0", num_envs=N, vectorization_mode="vector_entry_point")``;
            autoreset mode ``NEXT_STEP`` (or a wrapper such as the SB3 adapter that resets finished sub-envs through
            ``reset(options={"reset_mask": ...})``).
        preset: as for :class:`RiskActionWrapper` (presets with ``liveness`` are refused: their
            per-env stall history cannot follow a sub-env from one level's filter to another's). None
            (the default) is :func:`vector_default_preset`: :data:`safety_filter.DEFAULT_PRESET` with
            ``liveness=False``.
        margin_max, beta_min, beta_levels, margin_levels, intervention_cost, infeasible_cost,
        record_time, fill_value: as for :class:`RiskActionWrapper`.

    Raises:
        TypeError: the single action space is not a Box of shape (2,) or the observation is not the Dict one.
        ValueError: a setting out of range (the message names it), or a preset with ``liveness``.
    """

    def __init__(
        self,
        env: VectorEnv,
        preset: str | FilterConfig | None = None,
        margin_max: float = 0.3,
        beta_min: float = 1e-3,
        beta_levels: int = 16,
        margin_levels: int = 7,
        intervention_cost: float = 0.01,
        infeasible_cost: float = 0.1,
        record_time: bool = False,
        fill_value: float = 0.0,
    ) -> None:
        super().__init__(env)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (2,):
            raise TypeError(f"RiskActionVectorWrapper needs a Box single action space of shape (2,), got {space}")
        check_observation_space(env.single_observation_space)
        self.costs = RiskCosts(intervention_cost, infeasible_cost)
        chosen = vector_default_preset() if preset is None else preset
        self.filters = RiskFilters(chosen, vector_dynamics(env), margin_max, beta_min, beta_levels, margin_levels)
        self.env_map: ActionMap = vector_action_map(env, physical_box(self.dynamics), "RiskActionVectorWrapper")
        self.fill_value = float(fill_value)
        if self.base_config.liveness:
            raise ValueError("RiskActionVectorWrapper preset has liveness=True, which is not allowed: the per-env "
                             "stall history cannot follow a sub-env across the level filters; use single envs "
                             "(RiskActionWrapper), a preset with liveness=False, e.g. "
                             "make_config(preset, liveness=False), or preset=None (the default preset so)")
        self.single_action_space = self.mapping.box()
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.record_time = bool(record_time)
        self._next_step_reset = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) == AutoresetMode.NEXT_STEP
        self._last_obs: dict[str, np.ndarray] | None = None
        self._resetting = np.zeros(self.num_envs, dtype=bool)
        self.last_info: dict[str, np.ndarray] | None = None
        self.filter_calls = 0  # filter_batch calls so far (one per level asked for per step, plus the fallbacks)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset the vector env (or the sub-envs of ``options["reset_mask"]``) and remember the observations."""
        obs, info = self.env.reset(seed=seed, options=options)
        mask = (options or {}).get("reset_mask")
        reset = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self._resetting[reset] = False
        for i in np.flatnonzero(reset):
            self.filters.reset_calibration(int(i))
        self._last_obs = obs
        self.last_info = None
        return obs, info

    def choose(self, observations: dict[str, np.ndarray], actions: np.ndarray) -> dict[str, np.ndarray]:
        """Filter a batch of normalised actions (B, size) at ``observations`` (a batch of B), as given.

        :meth:`step` calibrates the observations first (a calibrated preset, :meth:`RiskFilters.calibrate`).

        Returns:
            The per-env report, arrays (B, ...): the executed filter's :class:`BatchInfo` fields
            (``u_safe`` physical) and :data:`RISK_INFO`.
        """
        actions = np.asarray(actions, dtype=float)
        b = actions.shape[0] if actions.ndim == 2 else -1
        if actions.shape != (b, self.mapping.size):
            raise ValueError(f"actions have shape {actions.shape}; expected (B, {self.mapping.size})")
        beta_i, margin_i = self.mapping.indices_batch(actions)
        u_nominal = self.nominal_control(actions)
        report: dict[str, np.ndarray] = {}
        level = beta_i * self.mapping.margin_levels + margin_i
        policy_feasible = np.zeros(b, dtype=bool)
        for key in np.unique(level):
            rows = np.flatnonzero(level == key)
            sf = self.policy_filter(*divmod(int(key), self.mapping.margin_levels))
            _, binfo = sf.filter_batch(_take(observations, rows), u_nominal[rows])
            self.filter_calls += 1
            ok = binfo.feasible
            policy_feasible[rows] = ok
            _scatter(report, rows[ok], {k: v[ok] for k, v in binfo.as_dict().items()}, b)
        rows = np.flatnonzero(~policy_feasible)
        source = np.full(b, "policy", dtype="<U8")
        if rows.size:
            _, binfo = self.adaptive_filter.filter_batch(_take(observations, rows), u_nominal[rows])
            self.filter_calls += 1
            _scatter(report, rows, binfo.as_dict(), b)
            source[rows] = np.where(binfo.feasible, "adaptive", "fallback")
        report["beta_source"] = source
        report["beta_policy"] = self.mapping.beta_table()[beta_i]
        report["margin_policy"] = self.mapping.margin_table()[margin_i]
        report["policy_feasible"] = policy_feasible
        return report

    def step(self, actions: np.ndarray):
        """Filter ``actions`` (num_envs, size) at the last observations and step the vector env with the safe controls.

        Returns:
            The vector env's tuple with ``info["safety_filter"]`` and the reward terms (see the class docstring).
        """
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step() on RiskActionVectorWrapper")
        actions = np.asarray(actions, dtype=float)
        if actions.shape != (self.num_envs, self.mapping.size):
            raise ValueError(f"actions have shape {actions.shape}; expected ({self.num_envs}, {self.mapping.size})")
        active = ~self._resetting
        rows = np.flatnonzero(active)
        report: dict[str, np.ndarray] = {}
        seen, calibration = self.filters.calibrate(self._last_obs, batched=True)  # every env: one state per env
        _scatter(report, rows, self.choose(_take(seen, rows), actions[rows]), self.num_envs)
        if calibration is not None and "in_range" in report and calibration.radius.shape == report["in_range"].shape:
            report["calibration_radius"], report["calibration_miss"] = calibration.radius, calibration.miss
            report["calibration_scored"] = np.isfinite(calibration.miss) & active[:, None]
        u_safe = report.get("u_safe", np.zeros((self.num_envs, 2)))
        safe = self.env_map.to_agent(np.where(active[:, None], u_safe, 0.0))
        obs, reward, terminated, truncated, info = self.env.step(safe)
        if not self.record_time and "solve_time" in report:
            report["solve_time"][:] = 0.0
        fill_rows(report, self.fill_value)
        info = self._vector_info(dict(info), report, active)
        terms = self.costs.terms(report.get("intervened", np.zeros(self.num_envs, dtype=bool)),
                                 report.get("beta_source", np.full(self.num_envs, "")) == "policy")
        terms = {name: np.where(active, value, 0.0) for name, value in terms.items()}
        nested = dict(info.get("reward_terms", {}))
        for name, value in terms.items():
            nested[name], nested[f"_{name}"] = value, active.copy()
        info["reward_terms"] = nested
        info["_reward_terms"] = np.logical_or(info.get("_reward_terms", active), active)
        self._last_obs = obs
        self.last_info = report
        if self._next_step_reset:
            self._resetting = np.logical_or(terminated, truncated)
        return obs, np.asarray(reward, dtype=float) + sum(terms.values()), terminated, truncated, info

    @staticmethod
    def _vector_info(info: dict[str, Any], report: dict[str, np.ndarray], active: np.ndarray) -> dict[str, Any]:
        """``info`` with ``report`` as ``info["safety_filter"]`` in the vector layout (masks ``active``)."""
        info["safety_filter"], info["_safety_filter"] = vector_layout(report, active)
        return info
