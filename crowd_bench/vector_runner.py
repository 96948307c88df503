"""Many episodes of one method and setting in lockstep: the native vector env and one filter call per step.

:func:`run_specs_vectorised` returns the same records as ``[run_spec(s) for s in specs]`` (every field
but the wall-clock ones, ``step_ms_*`` and ``wall_s``; tested) and runs the episodes ``num_envs`` at a
time: the scenes step together in ``gym.make_vec("CrowdNav-CVaR-v0", vectorization_mode=
"vector_entry_point")`` (bit-identical per scene to single envs), the filter serves the whole batch through
:meth:`SafetyFilter.filter_batch <safety_filter.SafetyFilter.filter_batch>` (equal to the single step), and
a scene whose episode ends is reset at once with the next spec's seed (``reset_mask``), so that no slot
idles while specs are left. The episode loop's rules are those of :func:`crowd_bench.runner.run_episode`:
the same tallies, the same end conditions in the same order, the same record. Episodes overlap, so each
record's ``wall_s`` is the group's wall time shared by steps (their sum is the group's wall time).

Methods whose env is not a plain ``CrowdNav-CVaR-v0`` behind ``SafetyFilterWrapper`` (the learned-risk
methods wrap it in ``RiskActionWrapper``), and envs the native vector env does not serve (ORCA and mixed
crowds, a biased prediction: :func:`crowd_gym.vector_env.single_env_only`), run episode by episode
(:func:`crowd_bench.runner.run_spec`).
A policy's answer never depends on the batch it sits in: a :class:`~agents.base.BatchPolicy` (the trained RL
policies) acts for every running scene in one call, each row bit for bit its ``act`` on that scene alone
(:mod:`agents.batch_forward`); any other policy acts per scene (each slot has its own copy, reset at the start
of each of its episodes).

Example:
    >>> from crowd_bench.runner import EpisodeSpec
    >>> from crowd_bench.methods import get_method
    >>> specs = [EpisodeSpec.make(get_method("Proposed"), {"num_obstacles": 5}, 10000 + i) for i in range(8)]
    >>> records = run_specs_vectorised(specs, num_envs=8)  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import dataclasses
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from agents.base import BatchPolicy
from crowd_bench.methods import ENV_ID, Method, build
from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import (
    DEADLOCK_TIME,
    EpisodeSpec,
    EpisodeTally,
    coverage_counts,
    episode_record,
    one_torch_thread,
    run_spec,
)
from crowd_bench.schema import ROBOT_VELOCITY, EnvKey, FilterKey, Outcome, Protocol
from crowd_gym.config import CrowdNavConfig
from crowd_gym.vector_env import single_env_only

DEFAULT_NUM_ENVS = 32
"""Scenes stepped together by default."""

_STEP_FIELDS = (FilterKey.FEASIBLE, FilterKey.INTERVENED, FilterKey.BETA_K, FilterKey.BETA_BAR_U)
"""Per-step filter fields the tallies read from the batch (``certified`` and ``fallback`` too)."""


def supports(method: Method, settings: dict[str, Any] | None = None) -> bool:
    """Whether ``method`` runs in lockstep on the env ``settings`` (None: the default env).

    Every method but the learned-risk ones, on every env the native vector env serves
    (:func:`crowd_gym.vector_env.single_env_only`: not ORCA or mixed crowds, not a biased prediction).
    """
    if method.learned_risk:
        return False
    config = CrowdNavConfig.coerce(None, **method.env_overrides(dict(settings or {})))
    return single_env_only(config) is None


@dataclass
class _Slot:
    """One scene of the vector env and the episode it is running.

    Attributes:
        spec: index of the running spec in the group (None: idle, nothing left to run).
        policy: this slot's copy of the method's policy (the shared one for a batch policy).
        tally: the running episode's per-step accumulators.
        started: ``time.perf_counter()`` at the episode's reset [s].
        policy_s: the slot's policy time of the current step [s].
    """

    spec: int | None
    policy: Any
    tally: EpisodeTally = field(default_factory=EpisodeTally)
    started: float = 0.0
    policy_s: float = 0.0


def run_specs_vectorised(specs: list[EpisodeSpec], num_envs: int = DEFAULT_NUM_ENVS) -> list[EpisodeRecord]:
    """Run ``specs`` (any mix of methods, settings and protocols), ``num_envs`` scenes at a time per group.

    Specs are grouped by (method, env settings, protocol); each group runs in lockstep (see the module
    docstring). Records come back in the order of ``specs``; an exception fails the records of its group
    (with the traceback), never the call.

    Args:
        specs: the episodes.
        num_envs: scenes stepped together (at most the group's size).

    Raises:
        ValueError: ``num_envs`` is not an int >= 1.
    """
    if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
        raise ValueError(f"num_envs = {num_envs!r} is not allowed; choose an int >= 1")
    groups: dict[tuple[str, tuple, str], list[int]] = {}
    for i, spec in enumerate(specs):
        groups.setdefault((repr(spec.method), spec.env, spec.protocol.value), []).append(i)
    records: list[EpisodeRecord | None] = [None] * len(specs)
    for members in groups.values():
        group = [specs[i] for i in members]
        if supports(group[0].method, dict(group[0].env)):
            out = _run_group(group, int(num_envs))
        else:
            out = [run_spec(s) for s in group]
        for i, record in zip(members, out, strict=True):
            records[i] = record
    return [r for r in records if r is not None]


def _run_group(specs: list[EpisodeSpec], num_envs: int) -> list[EpisodeRecord]:
    """One group (same method, settings and protocol); a failure fails every record of the group."""
    try:
        return _lockstep(specs, num_envs)
    except Exception:  # noqa: BLE001 - a failed group is recorded, never fatal to a sweep
        tb = traceback.format_exc()
        return [EpisodeRecord.failure(s.method.name, s.seed, s.protocol.value, s.label, s.key, tb) for s in specs]


def _lockstep(specs: list[EpisodeSpec], num_envs: int) -> list[EpisodeRecord]:
    """The lockstep loop of one group (see the module docstring)."""
    group_start = time.perf_counter()
    first = specs[0]
    method, settings, protocol = first.method, dict(first.env), first.protocol
    built = build(method, settings)  # the single env: the filter, its unit map and the policy, as run_spec has them
    one_torch_thread()
    sf = getattr(built.env, "safety_filter", None)
    action_map = getattr(built.env, "action_map", None)
    cfg = built.env.unwrapped.config
    built.env.close()
    b = min(num_envs, len(specs))
    envs = gym.make_vec(ENV_ID, num_envs=b, vectorization_mode="vector_entry_point",
                        **method.env_overrides(settings))
    stall_steps = int(round(DEADLOCK_TIME / cfg.dt))
    queue = deque(range(len(specs)))
    shared = isinstance(built.policy, BatchPolicy)
    slots = [_Slot(queue.popleft(), built.policy if shared else _policy_copy(built.policy, method, settings))
             for _ in range(b)]
    records: list[EpisodeRecord | None] = [None] * len(specs)
    try:
        obs, _ = envs.reset(seed=[specs[s.spec].seed for s in slots])
        for i, slot in enumerate(slots):
            _start(slot, sf, i)
        while any(s.spec is not None for s in slots):
            actions = _batch_actions(built.policy, slots, obs) if shared else _slot_actions(slots, obs)
            step_actions, batch = actions, None
            if sf is not None:  # the unit maps are elementwise: the whole batch at once
                u_safe, batch = sf.filter_batch(obs, action_map.to_physical(actions))
                step_actions = action_map.to_agent(u_safe)
            obs, _, terminated, truncated, info = envs.step(step_actions)
            view = _StepView.read(obs, info, terminated | truncated, batch)
            ended = np.zeros(b, dtype=bool)
            for i, slot in enumerate(slots):
                if slot.spec is None:
                    continue
                record = _advance(slot, i, specs[slot.spec], view, info, batch, protocol, stall_steps,
                                  cfg.goal_tolerance, cfg.dt)
                if record is not None:
                    records[slot.spec] = record
                    slot.spec = queue.popleft() if queue else None
                    ended[i] = slot.spec is not None
            if ended.any():
                seeds = [specs[s.spec].seed if ended[i] else None for i, s in enumerate(slots)]
                fresh, _ = envs.reset(seed=seeds, options={"reset_mask": ended})
                obs = {k: np.where(_rows(ended, v), fresh[k], v) for k, v in obs.items()}
                for i in np.flatnonzero(ended):
                    _start(slots[i], sf, int(i))
    finally:
        envs.close()
    return _share_wall_time([r for r in records if r is not None], time.perf_counter() - group_start)


def _slot_actions(slots: list[_Slot], obs: dict[str, np.ndarray]) -> np.ndarray:
    """Each running slot's policy on its scene's observation -> actions (B, 2) (zeros for idle slots)."""
    actions = np.zeros((len(slots), 2))
    for i, slot in enumerate(slots):
        if slot.spec is not None:
            t0 = time.perf_counter()
            actions[i] = slot.policy.act({k: v[i] for k, v in obs.items()})
            slot.policy_s = time.perf_counter() - t0
    return actions


def _batch_actions(policy: BatchPolicy, slots: list[_Slot], obs: dict[str, np.ndarray]) -> np.ndarray:
    """A batch policy's one call on the running slots' observations -> actions (B, 2) (zeros for idle slots).

    The call's time is shared equally among the running slots (their ``policy_s``).
    """
    running = np.array([s.spec is not None for s in slots])
    t0 = time.perf_counter()
    actions = np.zeros((len(slots), 2))
    actions[running] = policy.act_batch(obs if running.all() else {k: v[running] for k, v in obs.items()})
    share = (time.perf_counter() - t0) / running.sum()
    for slot in (s for s in slots if s.spec is not None):
        slot.policy_s = share
    return actions


def _share_wall_time(records: list[EpisodeRecord], wall: float) -> list[EpisodeRecord]:
    """The group's wall time [s] shared among its records by their steps (episodes overlap in lockstep)."""
    steps = sum(r.steps for r in records)
    return [dataclasses.replace(r, wall_s=wall * r.steps / steps if steps else 0.0) for r in records]


def _policy_copy(policy: Any, method: Method, settings: dict[str, Any]) -> Any:
    """A slot's own copy of ``policy``.

    A deep copy, or a freshly built one where the policy holds something that cannot be copied (ORCA keeps
    the RVO2 module).
    """
    try:
        return copy.deepcopy(policy)
    except TypeError:
        fresh = build(method, settings)
        fresh.env.close()
        return fresh.policy


def _rows(mask: np.ndarray, value: np.ndarray) -> np.ndarray:
    """``mask`` (B,) shaped to broadcast against ``value`` (B, ...)."""
    return mask.reshape((-1,) + (1,) * (np.ndim(value) - 1))


def _start(slot: _Slot, sf: Any, index: int) -> None:
    """A new episode in ``slot`` (scene ``index``): fresh tallies, the policy's and the filter's reset.

    A batch policy shared by the slots keeps no per-episode state (its ``reset`` clears nothing).
    """
    slot.tally = EpisodeTally()
    slot.started = time.perf_counter()
    if hasattr(slot.policy, "reset"):
        slot.policy.reset()
    if sf is not None:
        sf.reset(index)


@dataclass(frozen=True)
class _StepView:
    """One lockstep step's per-scene values, read from the batch arrays once for every slot (lists of B scalars).

    Each entry is the value :func:`crowd_bench.runner.run_episode` reads from its scene's own step: the robot's
    speed (``np.hypot`` of the observed velocity) and goal distance (the freeze detector's
    :func:`~crowd_bench.freeze.goal_distance`) [m/s, m], the env's ``goal_distance``, collision, success and
    episode-end flags, and with a filter its verdicts (:meth:`EpisodeTally.filter_flags`, flags as ``_flag``) and
    calibration counts (:func:`~crowd_bench.runner.coverage_counts`).
    """

    speed: list[float]
    robot_goal: list[float]
    goal_distance: list[float]
    collision: list[bool]
    success: list[bool]
    done: list[bool]
    flags: list[tuple] | None
    coverage: list[tuple] | None

    @classmethod
    def read(cls, obs: dict[str, np.ndarray], info: dict[str, Any], done: np.ndarray, batch: Any) -> _StepView:
        """The view of a vector step's ``obs``, ``info``, end flags (B,) and filter batch (None: no filter)."""
        robot = np.asarray(obs[EnvKey.OBS_ROBOT], float)
        velocity = robot[:, ROBOT_VELOCITY]
        speed = np.hypot(velocity[:, 0], velocity[:, 1]).tolist()
        robot_goal = np.hypot(robot[:, 0] - robot[:, 4], robot[:, 1] - robot[:, 5]).tolist()
        flags = coverage = None
        if batch is not None:
            columns = (batch.intervened.astype(bool), batch.beta_k.astype(float), batch.beta_bar_u.astype(float),
                       batch.feasible.astype(bool), batch.extra[FilterKey.CERTIFIED].astype(bool).astype(float),
                       batch.extra[FilterKey.FALLBACK].astype(bool).astype(float))
            flags = list(zip(*(c.tolist() for c in columns), strict=True))
            miss = batch.extra.get(FilterKey.CALIBRATION_MISS)
            if miss is not None:
                mask = batch.extra.get(FilterKey.CALIBRATION_SCORED)
                radius = batch.extra.get(FilterKey.CALIBRATION_RADIUS)
                coverage = list(zip(*coverage_counts(np.asarray(miss, float), mask,
                                                     None if radius is None else np.asarray(radius, float)),
                                    strict=True))
        return cls(speed, robot_goal, np.asarray(info[EnvKey.GOAL_DISTANCE], float).tolist(),
                   np.asarray(info[EnvKey.COLLISION], bool).tolist(), np.asarray(info[EnvKey.SUCCESS], bool).tolist(),
                   np.asarray(done, bool).tolist(), flags, coverage)


def _report(batch: Any, i: int) -> dict[str, Any]:
    """Scene ``i``'s filter report from the batch: the fields the tallies read (calibration arrays when present)."""
    report = {key: getattr(batch, key)[i] for key in _STEP_FIELDS}
    for key in (FilterKey.CERTIFIED, FilterKey.FALLBACK):
        report[key] = batch.extra[key][i]
    report[FilterKey.IN_RANGE] = batch.in_range[i]
    for key in (FilterKey.CALIBRATION_RADIUS, FilterKey.CALIBRATION_MISS, FilterKey.CALIBRATION_SCORED):
        if key in batch.extra:
            report[key] = batch.extra[key][i]
    return report


def _advance(
    slot: _Slot, i: int, spec: EpisodeSpec, view: _StepView, info: dict[str, Any], batch: Any,
    protocol: Protocol, stall_steps: int, goal_tolerance: float, dt: float,
) -> EpisodeRecord | None:
    """Tally scene ``i``'s step (as :func:`crowd_bench.runner.run_episode` does); its record if the episode ended."""
    tally = slot.tally
    step = len(tally.step_ms)
    filter_s = 0.0
    feasible = True
    if view.flags is not None:
        flags = view.flags[i]
        tally.filter_flags(step, *flags)
        if view.coverage is not None:
            tally.add_coverage(*view.coverage[i])
        filter_s = float(batch.solve_time[i])
        feasible = flags[3]
    tally.step_ms.append(1e3 * (slot.policy_s + filter_s))
    speed = view.speed[i]
    tally.motion(speed, view.goal_distance[i], goal_tolerance, stall_steps)
    tally.observe_distance(view.robot_goal[i], dt)
    collided_at = None
    if protocol is Protocol.PAPER and not feasible:
        outcome = Outcome.INFEASIBLE
    elif view.collision[i]:
        outcome, collided_at = Outcome.COLLISION, step
        tally.collide(speed, _report(batch, i) if batch is not None else None)
    elif view.success[i]:
        outcome = Outcome.SUCCESS
    elif view.done[i]:
        outcome = Outcome.TIMEOUT
    else:
        return None
    last = {key: info[key][i] for key in (EnvKey.ELAPSED_TIME, EnvKey.PATH_LENGTH, EnvKey.MIN_SEPARATION)}
    uses_filter = batch is not None
    return episode_record(tally, last, outcome, collided_at, uses_filter, uses_filter, stall_steps, protocol,
                          spec.method.name, spec.seed, spec.label, spec.key, time.perf_counter() - slot.started,
                          uses_filter)
