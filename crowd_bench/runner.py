"""The one episode loop, and an episode as a pure function of (method, env config, seed, protocol).

:func:`run_episode` runs one seeded episode of a policy on an env (possibly behind a
``SafetyFilterWrapper``) under a :class:`~crowd_bench.schema.Protocol` and returns an
:class:`~crowd_bench.records.EpisodeRecord`. :func:`run_spec` does the same for an
:class:`EpisodeSpec` (building the env and the policy itself) and never raises: an exception becomes a
``failed`` record with its traceback. :attr:`EpisodeSpec.key` is a content hash of everything that can
change the outcome, so that stored records are reused only for the exact same episode.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from crowd_bench.freeze import FreezeDetector, goal_distance
from crowd_bench.methods import Method, build
from crowd_bench.records import PASSIVE_SPEED, EpisodeRecord
from crowd_bench.schema import ROBOT_VELOCITY, EnvKey, FilterKey, Outcome, Protocol
from crowd_bench.toml_file import load_toml

DEADLOCK_SPEED = 0.05
"""A robot slower than this [m/s] ..."""
DEADLOCK_TIME = 2.0
"""... for longer than this [s], farther than the goal tolerance from the goal, is in a deadlock."""
FALLBACK_CONTACT_STEPS = 10
"""A collision within this many steps after a fallback step counts as a fallback contact."""
RECORD_VERSION = 2
"""Bumped whenever the episode loop or the record's meaning changes (part of every key)."""

KEY_NEUTRAL_FILTER: dict[str, Any] = {
    "h_k_center": "mean", "distance_inflation": 1.0, "velocity_bound": "box", "velocity_gamma": 0.1,
    "nonlinear_solve": False, "nonlinear_grid": 31, "nonlinear_refine": 3,
    "second_order": False, "second_order_gamma": 0.1, "fallback_lookahead_mode": None,
    "recovery_hold": 0.0, "beta_min": 0.0,
    "calibration": False, "calibration_alpha": 0.05, "calibration_score": "egocentric", "calibration_apply": "radius",
    "calibration_rates": (0.002,), "calibration_max": 0.3, "calibration_initial": 0.0,
    "backup": False, "backup_horizon": 1.5, "backup_policies": ("brake", "hold", "away", "left", "right", "gap"),
    "backup_risk": "worst", "backup_clearance": 0.0,
    "backup_escape": False, "backup_escape_grid": 11, "backup_escape_headings": 24,
    "backup_escape_horizon": 0.0, "backup_escape_rank": "margin", "calibration_horizon": False,
}
"""``FilterConfig`` fields added after records were first keyed, with the value that reproduces the
behaviour before them: at that value a field is left out of the key, so every earlier record keeps its key."""
KEY_NEUTRAL_ENV: dict[str, Any] = {"prediction_sampling": "truncated", "prediction_bias": 0.0, "noise_mixture": None,
                                   "max_turn_rate": 3.0, "obstacle_noise": "position", "noise_mixture_rotations": None,
                                   "obstacle_speed_draw": "choice", "obstacle_speed_cap": "axis",
                                   "obstacle_spawn": "scenario", "robot_spawn": "fixed",
                                   "robot_goal_min_distance": 8.0, "unicycle_lookahead": 0.0}
"""The same for ``CrowdNavConfig`` fields."""
KEY_ROBOT_ENV: dict[str, str] = {"unicycle_lookahead": "unicycle", "unicycle_box": "unicycle",
                                 "unicycle_anchor": "unicycle"}
"""``CrowdNavConfig`` fields of one robot model only, left out of the key of every other robot's episode:
``unicycle_box`` and ``unicycle_anchor`` (added with defaults that change the unicycle's behaviour: the heading's
box, the body anchor) are in the key of every unicycle episode, so no unicycle record from before them matches."""

Act = Callable[[dict[str, np.ndarray]], np.ndarray]


def _without_neutral(config: dict[str, Any] | None, neutral: dict[str, Any]) -> dict[str, Any] | None:
    """``config`` without the fields that hold their key-neutral value (see :data:`KEY_NEUTRAL_FILTER`)."""
    if config is None:
        return None
    return {k: v for k, v in config.items() if not (k in neutral and v == neutral[k])}


def _robot_fields(env: dict[str, Any]) -> dict[str, Any]:
    """``env`` without the fields of the other robot models (:data:`KEY_ROBOT_ENV`)."""
    return {k: v for k, v in env.items() if KEY_ROBOT_ENV.get(k, env.get("robot")) == env.get("robot")}


def freeze(value: Any) -> Any:
    """Lists (e.g. from TOML or JSON) as tuples, recursively, so that specs stay hashable."""
    if isinstance(value, (list, tuple)):
        return tuple(freeze(v) for v in value)
    return value


def settings_label(settings: dict[str, Any]) -> str:
    """Canonical text of env overrides, e.g. ``"noise_std=0.05;num_obstacles=5"``."""
    return ";".join(f"{k}={settings[k]}" for k in sorted(settings))


@functools.cache
def package_version() -> str:
    """The installed crowd-cvar version, else the one in the source tree's pyproject.toml."""
    from importlib import metadata
    from pathlib import Path

    try:
        return metadata.version("crowd-cvar")
    except metadata.PackageNotFoundError:
        pass
    pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
    if pyproject.is_file():
        return str(load_toml(pyproject)["project"]["version"])
    return "unknown"


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run.

    Attributes:
        method: the method (policy, filter preset and its overrides, robot model).
        env: ``CrowdNavConfig`` overrides as sorted (name, value) pairs (the robot model comes from
            ``method`` unless overridden here).
        seed: ``reset`` seed of the configuration.
        protocol: paper or deploy.
    """

    method: Method
    env: tuple[tuple[str, Any], ...]
    seed: int
    protocol: Protocol = Protocol.PAPER

    def __post_init__(self) -> None:
        """Normalise the env overrides and the protocol."""
        object.__setattr__(self, "env", tuple(sorted((k, freeze(v)) for k, v in dict(self.env).items())))
        object.__setattr__(self, "protocol", Protocol.parse(self.protocol))
        object.__setattr__(self, "seed", int(self.seed))

    @classmethod
    def make(cls, method: Method, env: dict[str, Any], seed: int, protocol: Protocol | str = Protocol.PAPER):
        """Spec from a dict of env overrides."""
        return cls(method, tuple(env.items()), seed, Protocol.parse(protocol))

    @property
    def label(self) -> str:
        """Canonical text of the env overrides (the record's ``settings``)."""
        return settings_label(dict(self.env))

    def env_config(self) -> dict[str, Any]:
        """The full ``CrowdNavConfig`` of the episode as a dict (every field, defaults included)."""
        from crowd_gym import CrowdNavConfig

        config = CrowdNavConfig.from_kwargs(**self.method.env_overrides(dict(self.env)))
        return dataclasses.asdict(config)

    @functools.cached_property
    def key(self) -> str:
        """Content hash of everything that can change the outcome: SHA-256, first 24 hex digits.

        Hashed: the method's fingerprint (full filter config, weights hash), the full env config, the seed,
        the protocol, the package version and :data:`RECORD_VERSION`; fields added later are left out
        while they hold their neutral value (:data:`KEY_NEUTRAL_FILTER`, :data:`KEY_NEUTRAL_ENV`).
        """
        method = self.method.fingerprint()
        method["filter_config"] = _without_neutral(method["filter_config"], KEY_NEUTRAL_FILTER)
        content = {
            "method": method,
            "env": _without_neutral(_robot_fields(self.env_config()), KEY_NEUTRAL_ENV),
            "seed": self.seed,
            "protocol": self.protocol.value,
            "version": package_version(),
            "record_version": RECORD_VERSION,
        }
        text = json.dumps(content, sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:24]


# ---------------------------------------------------------------------------------------------- the loop
@dataclass
class EpisodeTally:
    """Per-step accumulators of one episode."""

    step_ms: list[float] = dataclasses.field(default_factory=list)
    interventions: list[bool] = dataclasses.field(default_factory=list)
    betas: list[float] = dataclasses.field(default_factory=list)
    beta_bars: list[float] = dataclasses.field(default_factory=list)
    infeasible: int = 0
    certified: float = 0.0
    fallback: float = 0.0
    last_fallback: int | None = None
    stall: int = 0
    deadlocks: int = 0
    freeze: FreezeDetector | None = None
    collision_speed: float = math.nan
    contact: dict[str, float] = dataclasses.field(default_factory=dict)
    coverage_scored: int = 0
    coverage_misses: int = 0
    radius_sum: float = 0.0
    radius_count: int = 0

    def filter_step(self, step: int, sf: dict[str, Any]) -> None:
        """Count step ``step``'s filter report ``sf`` (the keys of :class:`~crowd_bench.schema.FilterKey`)."""
        self.filter_flags(step, bool(sf[FilterKey.INTERVENED]), float(sf[FilterKey.BETA_K]),
                          float(sf[FilterKey.BETA_BAR_U]), bool(sf[FilterKey.FEASIBLE]),
                          _flag(sf.get(FilterKey.CERTIFIED)), _flag(sf.get(FilterKey.FALLBACK)))
        self.coverage(sf)

    def filter_flags(self, step: int, intervened: bool, beta_k: float, beta_bar_u: float, feasible: bool,
                     certified: float, used_fallback: float) -> None:
        """Count step ``step``'s filter verdicts (the scalars :meth:`filter_step` reads; flags as :func:`_flag`)."""
        self.interventions.append(intervened)
        self.betas.append(beta_k)
        self.beta_bars.append(beta_bar_u)
        self.infeasible += not feasible
        self.certified += certified
        self.fallback += used_fallback
        # without a `fallback` key, today's filter applies its fallback exactly on infeasible steps
        if used_fallback == 1.0 or (math.isnan(used_fallback) and not feasible):
            self.last_fallback = step

    def coverage(self, sf: dict[str, Any]) -> None:
        """Count the optional calibration arrays of a filter report (shape (N,)); see :func:`coverage_counts`."""
        miss = sf.get(FilterKey.CALIBRATION_MISS)
        if miss is None:
            return
        mask, radius = sf.get(FilterKey.CALIBRATION_SCORED), sf.get(FilterKey.CALIBRATION_RADIUS)
        counts = coverage_counts(np.asarray(miss, float)[None], None if mask is None else np.asarray(mask)[None],
                                 None if radius is None else np.asarray(radius, float)[None])
        self.add_coverage(*(column[0] for column in counts))

    def add_coverage(self, scored: int, misses: int, radius_sum: float, radius_count: int) -> None:
        """Add one step's calibration counts (one row of :func:`coverage_counts`)."""
        self.coverage_scored += scored
        self.coverage_misses += misses
        self.radius_sum += radius_sum
        self.radius_count += radius_count

    def observe(self, robot: np.ndarray, dt: float) -> None:
        """Feed the freeze detector the robot row (px, py, vx, vy, gx, gy, r) observed after a step of ``dt`` [s]."""
        self.observe_distance(goal_distance(robot), dt)

    def observe_distance(self, distance: float, dt: float) -> None:
        """Feed the freeze detector the robot's goal distance [m] after a step of ``dt`` [s]."""
        if self.freeze is None:
            self.freeze = FreezeDetector(dt)
        self.freeze.update(distance)

    def collide(self, speed: float, sf: dict[str, Any] | None) -> None:
        """Note the contact: robot speed [m/s] and the filter report ``sf`` of the step that ended in it (or None)."""
        self.collision_speed = speed
        keys = (FilterKey.FEASIBLE, FilterKey.CERTIFIED, FilterKey.FALLBACK)
        self.contact = {k: _flag(sf.get(k)) if sf is not None else math.nan for k in keys}

    def motion(self, speed: float, goal_distance: float, tolerance: float, stall_steps: int) -> None:
        """Update the stall counter from the robot's ``speed`` [m/s] and ``goal_distance`` [m] after a step.

        A deadlock is counted once the robot has stalled for more than ``stall_steps`` steps farther than
        ``tolerance`` [m] from the goal.
        """
        if speed < DEADLOCK_SPEED and goal_distance > tolerance:
            self.stall += 1
            if self.stall == stall_steps + 1:
                self.deadlocks += 1
        else:
            self.stall = 0


def coverage_counts(miss: np.ndarray, mask: np.ndarray | None,
                    radius: np.ndarray | None) -> tuple[list[int], list[int], list[float], list[int]]:
    """Per-env calibration counts of a batch of filter reports (arrays (B, N)) as lists of B Python scalars.

    The scored rows are ``mask`` (``calibration_scored``) where reported (a wrapper's ``fill_value`` may have
    replaced the NaN entries of ``calibration_miss``) and finite in ``miss``, else the finite entries of ``miss``;
    the mean radius is taken over the scored rows (an uncalibrated filter scores none).

    Returns:
        ``(scored, misses, radius_sum, radius_count)``: scored rows, scored rows with a miss, the sum of the finite
        radii [m] of the scored rows (each env's own sum, in row order) and their count (0 without ``radius``).
    """
    scored = np.isfinite(miss) if mask is None else np.asarray(mask, bool) & np.isfinite(miss)
    counts = scored.sum(axis=1).tolist()
    misses = np.count_nonzero(scored & (miss != 0), axis=1).tolist()
    b = miss.shape[0]
    if radius is None:
        return counts, misses, [0.0] * b, [0] * b
    used = scored & np.isfinite(radius)
    sums = [0.0] * b
    for i in np.flatnonzero(used.any(axis=1)).tolist():
        sums[i] = float(radius[i][used[i]].sum())
    return counts, misses, sums, used.sum(axis=1).tolist()


def _flag(value: Any) -> float:
    """1.0 / 0.0 for a reported flag (bool, or a fallback name where "" / "none" mean no), NaN if missing."""
    if value is None:
        return math.nan
    if isinstance(value, str):
        return float(value.lower() not in ("", "none", "false"))
    return float(bool(value))


def _nanmean(values: list[float]) -> float:
    arr = np.asarray(values, float)
    return float(np.nanmean(arr)) if arr.size and np.isfinite(arr).any() else math.nan


def _nanmax(values: list[float]) -> float:
    arr = np.asarray(values, float)
    return float(np.nanmax(arr)) if arr.size and np.isfinite(arr).any() else math.nan


def run_episode(
    env,
    policy: Any,
    seed: int,
    protocol: Protocol | str = Protocol.PAPER,
    method: str = "",
    settings: str = "",
    key: str = "",
    options: dict[str, Any] | None = None,
    on_step: Callable[[dict[str, np.ndarray], np.ndarray, dict[str, Any]], None] | None = None,
) -> EpisodeRecord:
    """Run one seeded episode and return its record.

    Args:
        env: a ``CrowdNav-CVaR-v0`` env, possibly behind a ``SafetyFilterWrapper``.
        policy: an :class:`agents.base.Policy` (reset at the start) or a bare ``act(obs) -> action``.
        seed: ``env.reset`` seed.
        protocol: ``paper`` ends the episode at the first infeasible filter step (outcome
            ``infeasible``); ``deploy`` continues with the filter's fallback action.
        method: method name, copied into the record.
        settings: settings label, copied into the record.
        key: the episode's content hash, copied into the record.
        options: ``env.reset`` options.
        on_step: called as ``on_step(obs, action, info)`` after every step (rendering, logging).

    Returns:
        The episode's :class:`EpisodeRecord`; the episode ends on success, collision, time limit or
        (paper protocol) the first infeasible step.
    """
    protocol = Protocol.parse(protocol)
    act: Act = policy.act if hasattr(policy, "act") else policy
    start = time.perf_counter()
    obs, info = env.reset(seed=seed, options=options)
    if hasattr(policy, "reset"):
        policy.reset()
    cfg = env.unwrapped.config
    stall_steps = int(round(DEADLOCK_TIME / cfg.dt))
    tally = EpisodeTally()
    certified_known = fallback_known = True
    uses_filter = False
    outcome = Outcome.TIMEOUT
    collided_at: int | None = None
    while True:
        t0 = time.perf_counter()
        action = act(obs)
        policy_s = time.perf_counter() - t0
        obs, _, terminated, truncated, info = env.step(action)
        step = len(tally.step_ms)
        sf = info.get(EnvKey.FILTER_INFO)
        filter_s = 0.0
        if sf is not None:
            uses_filter = True
            filter_s = float(sf[FilterKey.SOLVE_TIME])
            tally.filter_step(step, sf)
            certified_known &= FilterKey.CERTIFIED in sf
            fallback_known &= FilterKey.FALLBACK in sf
        tally.step_ms.append(1e3 * (policy_s + filter_s))
        speed = float(np.hypot(*np.asarray(obs[EnvKey.OBS_ROBOT], float)[ROBOT_VELOCITY]))
        tally.motion(speed, float(info[EnvKey.GOAL_DISTANCE]), cfg.goal_tolerance, stall_steps)
        tally.observe(obs[EnvKey.OBS_ROBOT], cfg.dt)
        if on_step is not None:
            on_step(obs, action, info)
        if protocol is Protocol.PAPER and sf is not None and not sf[FilterKey.FEASIBLE]:
            outcome = Outcome.INFEASIBLE
            break
        if info[EnvKey.COLLISION]:
            outcome, collided_at = Outcome.COLLISION, step
            tally.collide(speed, sf)
            break
        if info[EnvKey.SUCCESS]:
            outcome = Outcome.SUCCESS
            break
        if terminated or truncated:
            break
    return episode_record(tally, info, outcome, collided_at, uses_filter and certified_known,
                          uses_filter and fallback_known, stall_steps, protocol, method, seed, settings, key,
                          time.perf_counter() - start, uses_filter)


def episode_record(
    tally: EpisodeTally, info: dict[str, Any], outcome: Outcome, collided_at: int | None, certified_known: bool,
    fallback_known: bool, stall_steps: int, protocol: Protocol, method: str, seed: int, settings: str, key: str,
    wall: float, uses_filter: bool,
) -> EpisodeRecord:
    """The record of a finished episode from its tallies and its last step's env ``info`` (scalars)."""
    ms = np.asarray(tally.step_ms)
    fallback_contact = (
        collided_at is not None and tally.last_fallback is not None
        and collided_at - tally.last_fallback <= FALLBACK_CONTACT_STEPS
    )
    return EpisodeRecord(
        method=method,
        seed=int(seed),
        outcome=outcome.value,
        steps=len(ms),
        time=float(info[EnvKey.ELAPSED_TIME]),
        path_length=float(info[EnvKey.PATH_LENGTH]),
        min_separation=float(info[EnvKey.MIN_SEPARATION]),
        step_ms_mean=float(ms.mean()),
        step_ms_p95=float(np.percentile(ms, 95)),
        uses_filter=uses_filter,
        intervention_rate=float(np.mean(tally.interventions)) if tally.interventions else math.nan,
        infeasible_steps=tally.infeasible,
        certified_steps=tally.certified if certified_known else math.nan,
        fallback_steps=tally.fallback if fallback_known else math.nan,
        fallback_contact=int(fallback_contact),
        deadlocks=tally.deadlocks,
        ended_frozen=tally.stall > stall_steps,
        beta_k_mean=_nanmean(tally.betas),
        beta_k_max=_nanmax(tally.betas),
        beta_bar_u_mean=_nanmean(tally.beta_bars),
        **_contact_fields(tally, collided_at is not None),
        freezes=float(tally.freeze.events) if tally.freeze is not None else 0.0,
        frozen_time=tally.freeze.frozen_time if tally.freeze is not None else 0.0,
        coverage_scored=tally.coverage_scored,
        coverage_misses=tally.coverage_misses,
        calibration_radius_mean=tally.radius_sum / tally.radius_count if tally.radius_count else math.nan,
        protocol=protocol.value,
        settings=settings,
        key=key,
        wall_s=wall,
    )


def _contact_fields(tally: EpisodeTally, collided: bool) -> dict[str, float]:
    """The record's collision accounting (see :class:`~crowd_bench.records.EpisodeRecord`)."""
    if not collided:
        return {"passive_collision": 0.0}
    return {
        "collision_speed": tally.collision_speed,
        "passive_collision": float(tally.collision_speed < PASSIVE_SPEED),
        "collision_feasible": tally.contact.get(FilterKey.FEASIBLE, math.nan),
        "collision_certified": tally.contact.get(FilterKey.CERTIFIED, math.nan),
        "collision_fallback": tally.contact.get(FilterKey.FALLBACK, math.nan),
    }


# ---------------------------------------------------------------------------------------------- pure episodes
_LOCAL = threading.local()


def _built(spec: EpisodeSpec):
    """The (env, policy) of the spec's method and env, built once per worker thread and reused.

    ``reset(seed)`` fully determines an episode, so reusing the env between episodes changes nothing.
    """
    cache_key = (repr(spec.method), spec.env)
    cached = getattr(_LOCAL, "built", None)
    if cached is None or cached[0] != cache_key:
        if cached is not None:
            cached[1].env.close()
        _LOCAL.built = None
        _LOCAL.built = (cache_key, build(spec.method, dict(spec.env)))
    return _LOCAL.built[1]


def run_spec(spec: EpisodeSpec) -> EpisodeRecord:
    """Run the episode ``spec`` describes; an exception becomes a ``failed`` record with its traceback."""
    try:
        built = _built(spec)
        one_torch_thread()
        return run_episode(built.env, built.policy, spec.seed, spec.protocol, spec.method.name, spec.label, spec.key)
    except Exception:  # noqa: BLE001 - a failed episode is recorded, never fatal to a sweep
        _LOCAL.built = None
        return EpisodeRecord.failure(spec.method.name, spec.seed, spec.protocol.value, spec.label, spec.key,
                                     traceback.format_exc())


def run_specs(specs: list[EpisodeSpec]) -> list[EpisodeRecord]:
    """Run a batch of specs in order (one engine task)."""
    return [run_spec(s) for s in specs]


def one_torch_thread() -> None:
    """Keep each worker on one core when a policy loaded torch (never imports torch itself)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
