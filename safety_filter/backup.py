"""A certified backup horizon: a layer above the step engines that never leaves the robot without an escape.

A step engine certifies one step: the next state satisfies its barrier constraints and predicts no contact.
It does not say that an escape exists from that next state; a robot creeping next to an obstacle that walks
into it is certified step after step until no one-step choice avoids the contact. This layer adds the missing
look-ahead. With ``FilterConfig.backup`` (formulation "sound"), after the engine has decided:

1. **Backup policies** (:data:`POLICIES`), each a target velocity chosen at the state it starts from and
   tracked as fast as the control box allows (acceleration ``(v_target - v) / dt``, or the velocity itself
   for the holonomic robot, clipped to each step's box):

   * ``"brake"``: zero velocity (maximal braking);
   * ``"hold"``: the current velocity (hold the course);
   * ``"away"``: ``max_speed`` away from the most threatening obstacle (the in-range row of smallest
     predicted surface gap at closest approach within the horizon, constant velocities), ``"left"`` /
     ``"right"``: ``max_speed`` perpendicular to that direction;
   * ``"gap"``: ``max_speed`` along the free gap: of :data:`GAP_HEADINGS` headings, the one of largest
     angular clearance to the obstacles within :data:`GAP_RANGE`.

2. **Horizon check** of a control ``u``: from the next state ``x_{k+1}(u)`` every backup is rolled out for
   ``m = round(backup_horizon / dt)`` steps against the observation's prediction: each sample ``s_l`` (a
   position at k+1) carried forward at its obstacle's velocity, ``s_l + j dt v_o`` at step j. The clearance
   is the surface gap ``||p_robot - s|| - R_safe`` [m], ``R_safe`` as the filter uses it (robot radius +
   obstacle radius; the calibration layer has already grown the obstacle radius), the smallest over the
   in-range obstacles and the steps ``j = 0..m``: with ``backup_risk="worst"`` a lower bound of the worst case
   over the samples, ``||p_robot - c|| - rho - R_safe`` with ``c`` the samples' weighted mean and ``rho`` the
   largest distance of a sample from it (exact where the samples coincide, as at sigma 0); with ``"mean"``
   the gap to ``c`` alone. The **horizon margin** of ``u`` is the largest clearance
   over the backups; ``u`` passes when it exceeds ``backup_clearance`` (0: when it is positive; a larger value
   keeps a reserve against the error of the constant-velocity prediction over the horizon).
3. **Decision**: the engine's control is kept when the engine certified it and it passes. Otherwise the
   candidates (the ``fallback_grid`` grid of :func:`safety_filter.fallback.candidates`, maximal braking, the
   engine's control and each backup's first control from the current state), nearest the engine's control
   first, are checked on both: the first step by the engine's own constraint families at the engine's
   declared levels (:func:`safety_filter.certify.family_cvar` and the contact check of
   :func:`safety_filter.certify.certify`), and the horizon. The nearest that passes both is executed;
   when none does, the candidate of largest horizon margin (which is at least that of the best backup's
   first control), never a one-step guess.
   With ``backup_escape`` that last case runs :func:`wide_escape` instead: a denser set of first controls and
   full- and half-speed flee rollouts, the executed control the one of largest worst-case horizon margin among
   those whose next state is clear of every prediction set (with ``backup_escape_rank="near_clear"``: the margin
   over ``backup_escape_horizon`` among those clear over ``backup_horizon``).
4. **Honest report**: where the layer replaces the engine's control, :func:`safety_filter.certify.certify`
   is run again at the executed control; ``certified``, ``cvar_true``, ``cvar_dist``, ``margin`` are its,
   ``cvar`` is the true CVaR of the first family (the linearisation about the executed control itself),
   ``violation`` the relaxation the true constraints need there. With the layer on, ``feasible`` means
   that a control passing both checks was found and is executed (so ``feasible`` implies ``certified``)
   and ``fallback`` is its negation. The levels, ``beta_k`` and the status stay the engine's; the liveness
   monitor hears the engine's verdict.

``FilterInfo.backup_policy`` (index into the config's ``backup_policies``, -1 where no backup passes or
nothing is in range), ``backup_margin`` (the executed control's horizon margin [m], inf where nothing is in
range) and ``backup_replaced`` (the layer replaced the engine's control) report it.

**Engines.** The check of a step (or of a whole batch) is one call of
:func:`safety_filter.kernels.backup.check`; the search of an env whose engine control fails is one call of
:func:`safety_filter.kernels.backup.search` (:func:`escape_compiled`): the candidates nearest first, each
rollout and first-step check stopped once its verdict is known, the loop stopped at the first candidate passing
both. :func:`escape_reference` is the numpy search (the horizon of every candidate, then the first step in
chunks); ``compiled=False`` on :func:`apply` / :func:`apply_batch` runs it with the reference check. Both choose
the same control and fill the same fields, to the bit (``tests/test_backup.py``); first-step verdicts within
:data:`BAND` of the tolerance are decided by the numpy check for that reason. The wide escape likewise:
:func:`wide_escape_compiled` (:func:`safety_filter.kernels.backup.wide`, one call) and the numpy
:func:`wide_escape_reference`, the same first controls (:func:`escape_controls`), control and fields
(``tests/test_backup_escape.py``). In a batch the inputs of all the envs that search are built at once
(:func:`batch_given`: each env's step prepared, the engine's families of all of them in one pass over their rows,
the backups' first controls in one call on the batch's arrays; each env's own to the bit, ``tests/test_backup.py``),
then each env makes its own kernel calls. :func:`warm` compiles the search kernels ahead (``python -m
safety_filter.kernels``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass
from time import perf_counter
from typing import TYPE_CHECKING, Any

import numpy as np

from .calibration import GROWTH_KEY
from .certify import certify, distance_cvar, family_cvar, tolerance
from .config import BACKUP_POLICIES as POLICIES
from .dynamics import DoubleIntegrator, LinearDynamics, SingleIntegrator
from .problem import Scene
from .step_model import identity_cache

if TYPE_CHECKING:  # pragma: no cover
    from .certify import ConstraintFamily
    from .step_model import StepFilter as SafetyFilter  # the filter as the layer sees it (no import circle)

GAP_HEADINGS = 16
"""Headings the ``"gap"`` policy chooses from (evenly spaced)."""
GAP_RANGE = 3.0
"""Obstacles whose surface gap exceeds this [m] do not bound the ``"gap"`` policy's heading."""
_CHUNK = 24
"""Candidates whose first step is certified together (the nearest passing one is usually among the first)."""
BAND = 1e-3
"""Relative band of the compiled first-step check: a verdict that the tolerance ``certify_tol`` grown or shrunk by
this fraction would change is decided by the numpy check (:func:`escape_compiled`)."""
_HEADINGS = 2.0 * np.pi * np.arange(GAP_HEADINGS) / GAP_HEADINGS
INFO_FIELDS = ("backup_policy", "backup_margin", "backup_replaced")
"""The ``FilterInfo`` fields the backup layer fills (above the step engines)."""


@dataclass(frozen=True)
class BackupSettings:
    """The backup fields of a ``FilterConfig`` (validated there).

    Attributes:
        steps: rollout steps m after the next state.
        policies: the backup policies, names of :data:`POLICIES`.
        risk: "worst" or "mean" (:data:`RISKS`).
        grid: candidate grid points per axis (``fallback_grid``).
        clearance: the horizon margin a control must exceed to pass [m].
        escape: run :func:`wide_escape` where no candidate passes both checks (``backup_escape``).
        escape_grid: its grid points per axis (``backup_escape_grid``).
        escape_headings: its flee headings (``backup_escape_headings``).
        escape_steps: its rollout steps (``backup_escape_horizon``; 0: ``steps``).
        escape_rank: how it ranks its first controls (``backup_escape_rank``, :func:`wide_escape`).
    """

    steps: int
    policies: tuple[str, ...]
    risk: str
    grid: int
    clearance: float = 0.0
    escape: bool = False
    escape_grid: int = 11
    escape_headings: int = 24
    escape_steps: int = 0
    escape_rank: str = "margin"

    @property
    def near_steps(self) -> int:
        """The escape's near horizon in rollout steps: the layer's ``steps`` with ``"near_clear"``, else 0 (none).

        With it a first control of the escape must stay clear over the near horizon before its longer margin ranks it.
        """
        return self.steps if self.escape_rank == "near_clear" else 0

    @property
    def codes(self) -> np.ndarray:
        """The policies' codes (indices into :data:`POLICIES`), (K,) int64."""
        return np.array([POLICIES.index(name) for name in self.policies], dtype=np.int64)

    @classmethod
    def from_config(cls, config: Any, dt: float) -> BackupSettings:
        """The settings of a ``FilterConfig`` for a robot of time step ``dt`` [s]."""
        steps = max(int(round(float(config.backup_horizon) / dt)), 1)
        return cls(steps, tuple(config.backup_policies), config.backup_risk, int(config.fallback_grid),
                   float(config.backup_clearance), bool(config.backup_escape), int(config.backup_escape_grid),
                   int(config.backup_escape_headings), int(round(float(config.backup_escape_horizon) / dt)),
                   str(config.backup_escape_rank))


@dataclass(frozen=True)
class Crowd:
    """The obstacles the horizon check sees, padded over B envs (R rows, L samples).

    Attributes:
        position, velocity: robot position [m] and velocity [m/s], (B, 2).
        obstacle_velocity: (B, R, 2) [m/s].
        center: the samples' weighted mean (predicted positions at k+1), (B, R, 2) [m].
        r_safe: safe radius (robot + obstacle radius, calibrated), (B, R) [m].
        reach: ``r_safe`` plus the samples' largest distance from ``center`` (``risk="worst"``; plus 0 with
            ``"mean"``), (B, R) [m]: the clearance is ``||p - center|| - reach``.
        active: the rows in range, (B, R) bool.
        growth: per rollout step j, the calibrated radius added to ``reach`` (``calibration_horizon``:
            ``q_j - q_0``; steps beyond the last take the last), (B, R, J) [m]; None: the radius of every step
            is the one-step radius already in ``r_safe``.
    """

    position: np.ndarray
    velocity: np.ndarray
    obstacle_velocity: np.ndarray
    center: np.ndarray
    r_safe: np.ndarray
    reach: np.ndarray
    active: np.ndarray
    growth: np.ndarray | None = None

    @classmethod
    def from_arrays(cls, robot: np.ndarray, obstacles: np.ndarray, samples: np.ndarray, weights: np.ndarray,
                    r_safe: np.ndarray, active: np.ndarray, risk: str, compiled: bool | None = None,
                    growth: np.ndarray | None = None) -> Crowd:
        """From observation arrays (B, 7), (B, R, 5), (B, R, L, 2), (B, R, L) and the filter's (B, R) radii.

        ``compiled``: the compiled summary of the samples (:func:`safety_filter.kernels.backup.summarize`), the
        numpy reference (False) or the default of :func:`safety_filter.kernels.use_compiled` (None).
        ``growth``: the per-step radius growth (B, R, J) of the ``growth`` attribute (None: none).
        """
        from . import kernels

        active = np.asarray(active, dtype=bool)
        if growth is not None:
            growth = np.where(active[..., None], np.asarray(growth, dtype=float), 0.0)
        samples = np.asarray(samples, dtype=float)
        robot = np.asarray(robot, dtype=float)
        if kernels.use_compiled(compiled):
            from .kernels.backup import summarize

            b, r = active.shape
            center, r_out, reach = np.empty((b, r, 2)), np.empty((b, r)), np.empty((b, r))
            c64 = np.ascontiguousarray
            summarize(c64(samples), c64(weights, dtype=float), c64(active), c64(r_safe, dtype=float), risk != "mean",
                      center, r_out, reach)
            return cls(robot[:, 0:2], robot[:, 2:4], np.asarray(obstacles, dtype=float)[..., 2:4], center, r_out,
                       reach, active, growth)
        w = np.where(active[..., None], np.asarray(weights, dtype=float), 1.0)
        w = w / w.sum(axis=-1, keepdims=True)
        cx = (w * samples[..., 0]).sum(axis=-1)
        cy = (w * samples[..., 1]).sum(axis=-1)
        r_safe = np.where(active, r_safe, 0.0)
        reach = r_safe
        if risk != "mean":
            dx, dy = samples[..., 0] - cx[..., None], samples[..., 1] - cy[..., None]
            reach = r_safe + np.sqrt((dx * dx + dy * dy).max(axis=-1))
        return cls(robot[:, 0:2], robot[:, 2:4], np.asarray(obstacles, dtype=float)[..., 2:4],
                   np.stack([cx, cy], axis=-1), r_safe, reach, active, growth)

    @classmethod
    def from_scene(cls, scene: Scene, r_safe: np.ndarray, risk: str, growth_rows: np.ndarray | None = None) -> Crowd:
        """One env (the in-range obstacles of ``scene``, N rows) as a batch of one.

        ``growth_rows``: the per-step growth of every observation row, (R, J) [m] (None: none).
        """
        robot, obstacles = scene.as_batch()
        n = scene.num_obstacles
        growth = None if growth_rows is None else np.asarray(growth_rows, dtype=float)[scene.index][None]
        return cls.from_arrays(robot, obstacles, scene.samples[None], scene.weights[None], r_safe[None],
                               np.ones((1, n), dtype=bool), risk, growth=growth)


def _unit(x: np.ndarray) -> np.ndarray:
    """``x / ||x||`` along the last axis (zero where ``x`` vanishes)."""
    norm = np.sqrt(np.sum(x * x, axis=-1, keepdims=True))
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 1e-12)


def _rotate(x: np.ndarray, sign: float) -> np.ndarray:
    """``x`` turned by +-90 degrees (``sign`` +1: counter-clockwise)."""
    return np.stack([-sign * x[..., 1], sign * x[..., 0]], axis=-1)


def _threat_direction(crowd: Crowd, p: np.ndarray, v: np.ndarray, horizon: float) -> np.ndarray:
    """Unit direction away from the most threatening in-range row, (B, G, 2), for robot states (B, G, 2)."""
    rel = p[:, :, None, :] - crowd.center[:, None]  # (B, G, R, 2)
    w = v[:, :, None, :] - crowd.obstacle_velocity[:, None]
    ww = np.sum(w * w, axis=-1)
    t = np.clip(-np.sum(rel * w, axis=-1) / np.maximum(ww, 1e-12), 0.0, horizon)
    closest = np.sqrt(np.sum((rel + t[..., None] * w) ** 2, axis=-1)) - crowd.r_safe[:, None]
    closest = np.where(crowd.active[:, None], closest, np.inf)
    row = np.argmin(closest, axis=-1)  # (B, G)
    away = np.take_along_axis(rel, row[..., None, None], axis=2)[:, :, 0]
    return _unit(away)


def _gap_direction(crowd: Crowd, p: np.ndarray) -> np.ndarray:
    """The ``"gap"`` policy's heading, (B, G, 2), for robot positions (B, G, 2)."""
    rel = crowd.center[:, None] - p[:, :, None, :]  # (B, G, R, 2)
    dist = np.sqrt(np.sum(rel * rel, axis=-1))
    bearing = np.arctan2(rel[..., 1], rel[..., 0])
    r = crowd.r_safe[:, None]
    half = np.arcsin(np.clip(r / np.maximum(dist, 1e-12), 0.0, 1.0))
    near = crowd.active[:, None] & (dist - r < GAP_RANGE)
    heading = _HEADINGS
    turn = np.mod(heading[:, None] - bearing[:, :, None, :], 2.0 * np.pi)  # (B, G, H, R)
    diff = np.minimum(turn, 2.0 * np.pi - turn)
    score = np.min(np.where(near[:, :, None, :], diff - half[:, :, None, :], np.pi), axis=-1)
    best = heading[np.argmax(score, axis=-1)]  # (B, G)
    return np.stack([np.cos(best), np.sin(best)], axis=-1)


def targets(dynamics: LinearDynamics, crowd: Crowd, p: np.ndarray, v: np.ndarray, policies: tuple[str, ...],
            horizon: float) -> np.ndarray:
    """Each backup's target velocity from robot states ``p``, ``v`` (B, G, 2): shape (B, G, K, 2) [m/s]."""
    speed = float(dynamics.max_speed)
    out = np.zeros((*p.shape[:2], len(policies), 2))
    away = _threat_direction(crowd, p, v, horizon) if {"away", "left", "right"} & set(policies) else None
    for k, name in enumerate(policies):
        if name == "hold":
            out[:, :, k] = v
        elif name == "away":
            out[:, :, k] = speed * away
        elif name in ("left", "right"):
            out[:, :, k] = speed * _rotate(away, 1.0 if name == "left" else -1.0)
        elif name == "gap":
            out[:, :, k] = speed * _gap_direction(crowd, p)
    return out


def track(dynamics: LinearDynamics, v: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The control that brings velocity ``v`` toward ``target`` fastest within the box, shape of ``v``."""
    lo, hi = dynamics.control_box(v)
    want = (target - v) / float(dynamics.dt) if dynamics.control == "acceleration" else target
    return np.minimum(np.maximum(want, lo), hi)


def _advance(dynamics: LinearDynamics, p: np.ndarray, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of the robot model for states and controls of any leading shape (..., 2)."""
    maps = dynamics.next_maps(p, v)
    return maps.p0 + u @ np.asarray(maps.Bp).T, maps.v0 + u @ np.asarray(maps.Bv).T


def _clearance(crowd: Crowd, p: np.ndarray, step: int, dt: float) -> np.ndarray:
    """Smallest clearance at rollout step ``step`` over the rows, (B, G, K) [m], inf without rows in range."""
    obstacle = crowd.center + (step * dt) * crowd.obstacle_velocity  # (B, R, 2)
    dx = p[:, :, :, None, 0] - obstacle[:, None, None, :, 0]  # (B, G, K, R)
    dy = p[:, :, :, None, 1] - obstacle[:, None, None, :, 1]
    growth = crowd.growth
    reach = crowd.reach if growth is None else crowd.reach + growth[..., min(step, growth.shape[-1] - 1)]
    gap = np.sqrt(dx * dx + dy * dy) - reach[:, None, None]
    return np.min(np.where(crowd.active[:, None, None], gap, np.inf), axis=-1)


@dataclass(frozen=True)
class Horizon:
    """Outcome of :func:`horizon` for G controls per env.

    Attributes:
        clearance: each backup's smallest clearance over the horizon, (B, G, K) [m].
        margin: the largest over the backups, (B, G) [m].
        policy: the backup that attains it, (B, G), -1 where it does not pass (``margin <= clearance``).
    """

    clearance: np.ndarray
    margin: np.ndarray
    policy: np.ndarray


def horizon(dynamics: LinearDynamics, crowd: Crowd, controls: np.ndarray, settings: BackupSettings,
            compiled: bool | None = None) -> Horizon:
    """The horizon check (module docstring, step 2) of controls (B, G, 2) applied at the current state.

    Args:
        dynamics: the robot model.
        crowd: the obstacles (B envs).
        controls: (B, G, 2) controls applied at the current state.
        settings: the layer's settings.
        compiled: the compiled kernel (True; robot models of :mod:`safety_filter.dynamics` only), the numpy
            reference (False) or the default of :func:`safety_filter.kernels.use_compiled` (None).
    """
    from . import kernels

    controls = np.asarray(controls, dtype=float)
    compiled_ok = crowd.growth is None and type(dynamics) in (DoubleIntegrator, SingleIntegrator)
    if compiled_ok and kernels.use_compiled(compiled):
        low = _horizon_compiled(dynamics, crowd, controls, settings)
    else:
        low = horizon_reference(dynamics, crowd, controls, settings)
    margin = low.max(axis=-1)
    return Horizon(low, margin, np.where(margin > settings.clearance, low.argmax(axis=-1), -1))


def _horizon_compiled(dynamics: LinearDynamics, crowd: Crowd, controls: np.ndarray,
                      settings: BackupSettings) -> np.ndarray:
    """:func:`safety_filter.kernels.backup.horizon` on the crowd's arrays: each backup's clearance (B, G, K)."""
    from .kernels import backup as kbackup

    c64 = np.ascontiguousarray
    out = np.empty((*controls.shape[:2], len(settings.policies)))
    accel = dynamics.control == "acceleration"
    kbackup.horizon(c64(crowd.position), c64(crowd.velocity), c64(controls), c64(crowd.obstacle_velocity),
                    c64(crowd.center), c64(crowd.r_safe), c64(crowd.reach), c64(crowd.active),
                    settings.codes, _HEADINGS,
                    settings.steps, float(dynamics.dt), accel, float(getattr(dynamics, "max_accel", 0.0)),
                    float(dynamics.max_speed), GAP_RANGE, out)
    return out


def horizon_reference(dynamics: LinearDynamics, crowd: Crowd, controls: np.ndarray,
                      settings: BackupSettings, extra: np.ndarray | None = None) -> np.ndarray:
    """The numpy reference of :func:`horizon`: each backup's smallest clearance, (B, G, K) [m].

    ``extra``: fixed target velocities (E, 2) [m/s] rolled out after the policies' (then K = policies + E).
    """
    dt = float(dynamics.dt)
    g = controls.shape[1]
    p0 = np.broadcast_to(crowd.position[:, None], (crowd.position.shape[0], g, 2))
    v0 = np.broadcast_to(crowd.velocity[:, None], p0.shape)
    p1, v1 = _advance(dynamics, p0, v0, controls)
    target = targets(dynamics, crowd, p1, v1, settings.policies, settings.steps * dt)
    if extra is not None:
        fixed = np.broadcast_to(np.asarray(extra, dtype=float), (*target.shape[:2], *np.shape(extra)))
        target = np.concatenate([target, fixed], axis=2)
    k = target.shape[2]
    p = np.repeat(p1[:, :, None], k, axis=2)
    v = np.repeat(v1[:, :, None], k, axis=2)
    low = _clearance(crowd, p, 0, dt)
    for j in range(1, settings.steps + 1):
        p, v = _advance(dynamics, p, v, track(dynamics, v, target))
        low = np.minimum(low, _clearance(crowd, p, j, dt))
    return low


def first_controls(dynamics: LinearDynamics, crowd: Crowd, settings: BackupSettings) -> np.ndarray:
    """Each backup's first control from the current state, (B, K, 2)."""
    p, v = crowd.position[:, None], crowd.velocity[:, None]
    target = targets(dynamics, crowd, p, v, settings.policies, settings.steps * float(dynamics.dt))[:, 0]
    return track(dynamics, np.broadcast_to(v, target.shape), target)


@dataclass(frozen=True)
class Given:
    """What a batch builds for the search of each of its searching envs at once (:func:`batch_given`).

    Attributes:
        model: the env's prepared step (``SafetyFilter.prepare``).
        families: the engine's constraint families of that step (:func:`engine_families`).
        first: each backup's first control from the current state, unclipped (K, 2) (:func:`first_controls`).
    """

    model: Any
    families: tuple[ConstraintFamily, ...]
    first: np.ndarray


def batch_families(sf: SafetyFilter, models: list[Any], beta_k: np.ndarray,
                   caps: list[np.ndarray]) -> list[tuple[ConstraintFamily, ...]]:
    """:func:`engine_families` of several prepared steps (E envs, N_e rows each) in one pass over all their rows.

    The rows of the E steps are stacked into one scene (the robot state repeated per row; the samples, which the
    families do not read, the first env's) and one barrier model: the families' arithmetic is per row, so each
    env's slice is its own step's families, to the bit (``tests/test_backup.py``). The barrier models' scalars
    (kappa, gamma) are the filter's config, shared by every env.
    """
    from .sound import SoundStep

    first = models[0]
    scenes = [m.scene for m in models]
    sizes = [sc.num_obstacles for sc in scenes]

    def rows(values: list[Any], tail: tuple[int, ...] = ()) -> np.ndarray:
        """Each env's per-row values (or its one value, repeated over its rows) stacked, (sum N_e, *tail)."""
        return np.concatenate([np.broadcast_to(v, (n, *tail)) for v, n in zip(values, sizes, strict=True)])

    scene = dataclasses.replace(
        scenes[0], position=rows([sc.position for sc in scenes], (2,)),
        velocity=rows([sc.velocity for sc in scenes], (2,)), index=np.arange(sum(sizes)),
        obstacle_position=rows([sc.obstacle_position for sc in scenes], (2,)),
        obstacle_velocity=rows([sc.obstacle_velocity for sc in scenes], (2,)),
        obstacle_radius=rows([sc.obstacle_radius for sc in scenes]))
    barrier = dataclasses.replace(first.barrier, r_safe=rows([m.barrier.r_safe for m in models]),
                                  scale=rows([m.barrier.scale for m in models]))
    step = SoundStep(sf.config, sf.dynamics, scene, barrier, first.u_target, (first.lower, first.upper), _no_solve)
    level = np.repeat(np.asarray(beta_k, dtype=float), sizes)
    stacked = step.families(level, np.concatenate([np.asarray(c, dtype=float) for c in caps]))
    out, start = [], 0
    for n in sizes:
        out.append(tuple(dataclasses.replace(f, levels=f.levels[start:start + n], rhs=f.rhs[start:start + n])
                         for f in stacked))
        start += n
    return out


def batch_given(sf: SafetyFilter, settings: BackupSettings, observations: Mapping[str, Any], info: Any,
                envs: np.ndarray, each: list[dict[str, Any]]) -> list[Given]:
    """The prepared steps, families and first controls of the envs ``envs`` (E,) of a batch that search.

    ``each``: those envs' observations (one dict each, sliced from ``observations``).

    Each env's step is prepared on its own (``SafetyFilter.prepare``); the families come from one pass over all
    the envs' rows (:func:`batch_families`), the first controls from one call of :func:`first_controls` on the
    batch's padded arrays with each step's rows and safe radii (the rows out of range take no part). Each env's
    :class:`Given` is what :func:`search_inputs` builds on its own step, to the bit.
    """
    models = [_prepared(sf, obs, info.u_nominal[i]) for i, obs in zip(envs, each, strict=True)]
    caps = [np.asarray(info.beta_bar_u_per_obstacle[i])[m.scene.index] for i, m in zip(envs, models, strict=True)]
    families = batch_families(sf, models, np.asarray(info.beta_k, dtype=float)[envs], caps)
    robot, obstacles, samples, weights = (a[envs] for a in _batched(observations, True))
    in_range, r_safe = np.zeros(weights.shape[:2], dtype=bool), np.zeros(weights.shape[:2])
    for e, m in enumerate(models):  # each step's rows and radii, as its own search reads them
        in_range[e, m.scene.index], r_safe[e, m.scene.index] = True, m.barrier.r_safe
    total = np.where(in_range, weights.sum(axis=-1), 1.0)
    weights = weights / total[..., None]  # normalised per row as the step's Scene holds them
    crowd = Crowd.from_arrays(robot, obstacles, samples, weights, r_safe, in_range, settings.risk)
    first = first_controls(sf.dynamics, crowd, settings)
    return [Given(m, f, first[e]) for e, (m, f) in enumerate(zip(models, families, strict=True))]


@dataclass(frozen=True)
class Escape:
    """The layer's control for one env whose engine control failed (N in-range rows).

    Attributes:
        u: the executed control, shape (2,).
        passed: it passes both checks (certified first step, horizon margin above ``clearance``).
        policy: its backup (index into the policies), -1 where it does not pass the horizon check.
        margin: its horizon margin [m].
        certified: the verdict of :func:`safety_filter.certify.certify` at ``u`` with the engine's families.
        cvar_true, cvar_dist: that certificate's ``cvar_true`` and ``cvar_dist``, (N,).
        cert_margin: its margins, the smallest over the families, (N,).
        violation: the relaxation the true constraints need at ``u`` (0 where they hold).
        index: the observation rows of the N in-range obstacles, (N,).
        intervened: ``u`` differs from the clipped nominal.
    """

    u: np.ndarray
    passed: bool
    policy: int
    margin: float
    certified: bool
    cvar_true: np.ndarray
    cvar_dist: np.ndarray
    cert_margin: np.ndarray
    violation: float
    index: np.ndarray
    intervened: bool


@dataclass(frozen=True)
class Search:
    """What the search of one env starts from (both engines): the prepared step, its families, the candidates.

    Attributes:
        model: the engine's prepared step (``SafetyFilter.prepare``) of the env.
        families: the engine's constraint families at its level and caps (:func:`engine_families`).
        crowd: the in-range rows as the horizon check sees them (a batch of one).
        candidates: (G, 2), nearest the engine's control first (stable order).
    """

    model: Any
    families: tuple[ConstraintFamily, ...]
    crowd: Crowd
    candidates: np.ndarray


def _first_step_ok(sf: SafetyFilter, scene: Scene, barrier: Any, families: tuple[ConstraintFamily, ...],
                   levels: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """:func:`safety_filter.certify.certify`'s verdict at each of the controls (G, 2), shape (G,)."""
    tol = sf.config.certify_tol
    ok = np.ones(controls.shape[0], dtype=bool)
    for fam in families:
        cv = family_cvar(barrier, fam, scene, sf.dynamics, controls, scene.samples, scene.weights)
        ok &= np.all(cv - fam.rhs >= -tolerance(fam.rhs, tol), axis=1)
    dist = distance_cvar(barrier, scene, sf.dynamics, controls, scene.samples, scene.weights, levels)
    return ok & np.all(dist >= -tol, axis=1)


def _prepared(sf: SafetyFilter, observation: Mapping[str, Any], u_nominal: np.ndarray) -> Any:
    """``sf.prepare`` of the (calibrated) observation without advancing the liveness monitor."""
    shared = sf.liveness
    sf.liveness = None
    try:
        return sf.prepare(dict(observation), u_nominal)
    finally:
        sf.liveness = shared


def _no_solve(*args: Any) -> Any:
    """The solver of a :class:`~safety_filter.sound.SoundStep` built only for its families (never called)."""
    raise RuntimeError("the backup layer rebuilds the engine's constraint families; it solves nothing")


def engine_families(sf: SafetyFilter, model: Any, beta_k: float, caps: np.ndarray) -> tuple[ConstraintFamily, ...]:
    """The sound engine's constraint families of a prepared step at its ``beta_k`` and caps (N,)."""
    from .sound import SoundStep

    step = SoundStep(sf.config, sf.dynamics, model.scene, model.barrier, model.u_target, (model.lower, model.upper),
                     _no_solve)
    return step.families(float(beta_k), np.asarray(caps, dtype=float))


def search_inputs(sf: SafetyFilter, settings: BackupSettings, observation: Mapping[str, Any], u_nominal: np.ndarray,
                  u_engine: np.ndarray, beta_k: float, caps_rows: np.ndarray, compiled: bool = False,
                  given: Given | None = None) -> Search:
    """The prepared step, families and candidates of :func:`escape` (arguments as there).

    ``compiled``: the candidates from :func:`safety_filter.kernels.backup.candidates` (robot models of
    :mod:`safety_filter.dynamics` only), else from :func:`safety_filter.fallback.candidates`; the same arrays.
    ``given``: the prepared step, its families and the backups' first controls where a batch has built them for
    all its searching envs at once (:func:`batch_given`; the same arrays); else built here.
    """
    from .fallback import candidates

    if given is None:
        model = _prepared(sf, observation, u_nominal)
        families = engine_families(sf, model, beta_k, caps_rows[model.scene.index])
    else:
        model, families = given.model, given.families
    scene, barrier = model.scene, model.barrier
    crowd = Crowd.from_scene(scene, barrier.r_safe, settings.risk, observation.get(GROWTH_KEY))
    box = (model.lower, model.upper)
    first = np.clip(first_controls(sf.dynamics, crowd, settings)[0] if given is None else given.first, *box)
    if compiled:
        from .kernels import backup as kbackup

        _, hz_i, hz_f = _kernel_settings(sf.dynamics, settings)
        cand = np.empty((settings.grid ** 2 + 2 + first.shape[0], 2))
        f64 = functools.partial(np.ascontiguousarray, dtype=float)
        kbackup.candidates(f64(scene.velocity), f64(box[0]), f64(box[1]), f64(u_engine), first, settings.grid, hz_i,
                           hz_f, cand)
        return Search(model, families, crowd, cand)
    cand = np.concatenate([candidates(sf.dynamics, scene.velocity, box, u_engine, settings.grid), first])
    cand = cand[np.argsort(np.sum((cand - u_engine) ** 2, axis=1), kind="stable")]
    return Search(model, families, crowd, cand)


def escape(sf: SafetyFilter, settings: BackupSettings, observation: Mapping[str, Any], u_nominal: np.ndarray,
           u_engine: np.ndarray, beta_k: float, caps_rows: np.ndarray, compiled: bool | None = None,
           given: Given | None = None) -> Escape:
    """Steps 3-4 of the module docstring for one env whose engine control failed.

    Args:
        sf: the filter (``formulation="sound"``).
        settings: the layer's settings.
        observation: the observation the engine filtered (calibrated), one env.
        u_nominal: the nominal control, shape (2,).
        u_engine: the engine's control, shape (2,).
        beta_k: the engine's reported risk level.
        caps_rows: its ``beta_bar_u`` per observation row, (R,).
        compiled: the compiled search (:func:`escape_compiled`, where it supports the robot model and the
            families), the numpy reference (:func:`escape_reference`, False) or the default of
            :func:`safety_filter.kernels.use_compiled` (None). Both choose the same control and report the same.
        given: what a batch has built for the env's search (:func:`batch_given`, as in :func:`search_inputs`).
    """
    from . import kernels

    use = (kernels.use_compiled(compiled) and type(sf.dynamics) in (DoubleIntegrator, SingleIntegrator)
           and GROWTH_KEY not in observation)  # the kernels take one radius for every rollout step
    inputs = search_inputs(sf, settings, observation, u_nominal, u_engine, beta_k, caps_rows, use, given)
    done = escape_compiled(sf, settings, inputs) if use else None
    if done is None:
        done = escape_reference(sf, settings, inputs)
    if settings.escape and not done.passed:
        return wide_escape(sf, settings, inputs, use)
    return done


FLEE_SPEEDS = (1.0, 0.5)
"""Speeds of :func:`wide_escape`'s flee targets, as fractions of the robot's ``max_speed``."""


@functools.lru_cache(maxsize=64)
def flee_velocities(dynamics: LinearDynamics, headings: int) -> np.ndarray:
    """The flee targets of :func:`wide_escape`: each speed of :data:`FLEE_SPEEDS` along each heading, (S H, 2) [m/s].

    Cached (the robot model is frozen); the array is read only.
    """
    angle = 2.0 * np.pi * np.arange(headings) / headings
    unit = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    flee = np.concatenate([f * float(dynamics.max_speed) * unit for f in FLEE_SPEEDS])
    flee.flags.writeable = False
    return flee


def escape_controls(dynamics: LinearDynamics, settings: BackupSettings,
                    inputs: Search) -> tuple[np.ndarray, np.ndarray]:
    """The first controls of :func:`wide_escape`, (G, 2), in the order its ties go by, and its flee targets (E, 2).

    The regular candidates (nearest the engine's control first), an ``escape_grid`` x ``escape_grid`` grid over
    the box and the controls that track each flee target (:func:`flee_velocities`) fastest, clipped to the box.
    """
    model, crowd = inputs.model, inputs.crowd
    lower, upper = np.asarray(model.lower, dtype=float), np.asarray(model.upper, dtype=float)
    n = settings.escape_grid
    axes = [np.linspace(lower[i], upper[i], n) for i in range(2)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    flee = flee_velocities(dynamics, settings.escape_headings)
    first = np.clip(track(dynamics, np.broadcast_to(crowd.velocity[0], flee.shape), flee), lower, upper)
    return np.concatenate([inputs.candidates, grid, first]), flee


def wide_escape(sf: SafetyFilter, settings: BackupSettings, inputs: Search, compiled: bool | None = None) -> Escape:
    """The escape of a step where no candidate passes both checks (``backup_escape``; one env).

    The first controls (:func:`escape_controls`): the regular candidates, an ``escape_grid`` x ``escape_grid`` grid
    over the box and the controls that track each flee target (:func:`flee_velocities`) fastest. From each next
    state the configured backups and every flee target are rolled out against the calibrated prediction sets (the
    layer's worst-case clearance) over ``escape_steps`` (else the layer's horizon). Executed: among the first
    controls whose next state is clear of every prediction set (clearance at rollout step 0 positive), the one of
    largest horizon margin (the largest over its rollouts of the smallest clearance); where none is, the one of
    largest clearance at the next state (the contact is put off). Ties go to the first in that order (the regular
    candidates nearest the engine's control first). With ``escape_rank="near_clear"`` the first controls ranked by
    that margin are only those whose margin over the layer's horizon is positive (the rollouts of the escape with
    ``escape_steps = steps``, whose away / left / right targets look ``steps`` ahead); where none is, the ranking
    above runs over the layer's horizon instead (the executed control and margin of that escape). The report is as
    :func:`escape_reference`'s where nothing passes: ``passed`` False, ``policy`` -1, ``margin`` the executed
    control's margin over the wider set of rollouts (over the horizon it was ranked by), the certificate at the
    executed control.

    ``compiled``: :func:`wide_escape_compiled` (where it supports the robot model and the families), the numpy
    reference :func:`wide_escape_reference` (False) or the default of :func:`safety_filter.kernels.use_compiled`
    (None). Both choose the same control and report the same fields, to the bit (``tests/test_backup_escape.py``).
    """
    from . import kernels

    done = wide_escape_compiled(sf, settings, inputs) if kernels.use_compiled(compiled) else None
    return wide_escape_reference(sf, settings, inputs) if done is None else done


def _rollout_settings(settings: BackupSettings) -> BackupSettings:
    """``settings`` with the escape's rollout steps (``escape_steps``, else the layer's ``steps``)."""
    return dataclasses.replace(settings, steps=settings.escape_steps or settings.steps)


def wide_escape_reference(sf: SafetyFilter, settings: BackupSettings, inputs: Search) -> Escape:
    """The numpy reference of :func:`wide_escape`: every rollout of every first control (:func:`horizon_reference`)."""
    crowd, dyn = inputs.crowd, sf.dynamics
    cand, flee = escape_controls(dyn, settings, inputs)
    low = horizon_reference(dyn, crowd, cand[None], _rollout_settings(settings), extra=flee)[0]  # (G, K)
    margin = low.max(axis=-1)
    p0 = np.broadcast_to(crowd.position[:, None], (1, cand.shape[0], 2))
    p1, _ = _advance(dyn, p0, np.broadcast_to(crowd.velocity[:, None], p0.shape), cand[None])
    next_clear = _clearance(crowd, p1[:, :, None], 0, float(dyn.dt))[0, :, 0]  # (G,)
    score = np.where(next_clear > 0.0, margin, -np.inf)
    if settings.near_steps:  # "near_clear": the longer margin among the first controls clear over the near horizon
        near = horizon_reference(dyn, crowd, cand[None], settings, extra=flee)[0].max(axis=-1)
        if np.any(near > 0.0):
            score = np.where(near > 0.0, margin, -np.inf)
        else:  # none is: the escape over the near horizon
            margin = near
            score = np.where(next_clear > 0.0, near, -np.inf)
    i = int(np.argmax(score)) if np.isfinite(score).any() else int(np.argmax(next_clear))
    return _certified_escape(sf, inputs, cand[i].copy(), False, -1, margin[i])


def wide_escape_compiled(sf: SafetyFilter, settings: BackupSettings, inputs: Search) -> Escape | None:
    """The compiled :func:`wide_escape` (:func:`safety_filter.kernels.backup.wide`), one kernel call.

    The same first controls (:func:`escape_controls`) and rollouts; each rollout stops once it cannot beat the
    best margin so far, and a first control whose next-state clearance cannot beat it is not rolled out, so the
    chosen control and its margin are the reference's. The certificate at it comes from the kernel's first-step
    check, its verdict from the numpy check where the kernel's is within the band :data:`BAND` of the tolerance.
    None where the kernel does not support the robot model or the families.
    """
    from .kernels import backup as kbackup

    arrays = _kernel_inputs(sf, _rollout_settings(settings), inputs)
    if arrays is None:
        return None
    (position, velocity, *crowd), first = arrays
    cand, flee = escape_controls(sf.dynamics, settings, inputs)
    n = inputs.model.scene.num_obstacles
    out_i, out_f = np.zeros(2, dtype=np.intp), np.zeros(1)
    cvar_true, cvar_dist, cert_margin = np.empty(n), np.empty(n), np.empty(n)
    kbackup.wide(position, velocity, cand, flee, settings.near_steps, *crowd, *first, out_i, out_f, cvar_true,
                 cvar_dist, cert_margin)
    u = cand[int(out_i[0])].copy()
    return _escape(inputs, u, False, -1, out_f[0], _verdict(sf, inputs, u, int(out_i[1])), cvar_true, cvar_dist,
                   cert_margin)


def _escape(inputs: Search, u: np.ndarray, found: bool, policy: int, margin: float, certified: bool,
            cvar_true: np.ndarray, cvar_dist: np.ndarray, cert_margin: np.ndarray,
            violation: float | None = None) -> Escape:
    """The :class:`Escape` of control ``u`` (2,): ``passed`` where ``found`` and ``certified``.

    ``violation`` None: from ``cert_margin`` (N,); the rows and ``intervened`` from the env's prepared step.
    """
    model = inputs.model
    violation = max(0.0, float(np.max(-cert_margin))) if violation is None else violation
    return Escape(u, found and certified, policy, float(margin), certified, cvar_true, cvar_dist, cert_margin,
                  violation, model.scene.index.copy(), bool(np.max(np.abs(u - model.u_clipped)) > 1e-9))


def _certified_escape(sf: SafetyFilter, inputs: Search, u: np.ndarray, found: bool, policy: int,
                      margin: float) -> Escape:
    """:func:`_escape` with the numpy certificate (:func:`safety_filter.certify.certify`) at ``u``."""
    model, families = inputs.model, inputs.families
    scene = model.scene
    cert = certify(model.barrier, families, scene, sf.dynamics, u, scene.samples, scene.weights, families[0].levels,
                   sf.config.certify_tol)
    violation = max(0.0, max(float(np.max(-m)) for m in cert.margins))
    return _escape(inputs, u, found, policy, margin, bool(cert.certified), cert.cvar_true, cert.cvar_dist,
                   np.min(np.stack(cert.margins), axis=0), violation)


def escape_reference(sf: SafetyFilter, settings: BackupSettings, inputs: Search) -> Escape:
    """The numpy search of :func:`escape`: the horizon of every candidate, then the first step of those that pass.

    The horizon check on :func:`horizon` (its own default engine), the first step nearest first in chunks of
    :data:`_CHUNK`, the certificate at the executed control.
    """
    model, families, cand = inputs.model, inputs.families, inputs.candidates
    scene, barrier = model.scene, model.barrier
    levels = families[0].levels
    hz = horizon(sf.dynamics, inputs.crowd, cand[None], settings)
    margin, policy = hz.margin[0], hz.policy[0]
    found = -1
    ahead = np.flatnonzero(policy >= 0)  # the horizon passes: certify the first step, nearest first, in chunks
    for start in range(0, ahead.size, _CHUNK):
        chunk = ahead[start:start + _CHUNK]
        ok = np.flatnonzero(_first_step_ok(sf, scene, barrier, families, levels, cand[chunk]))
        if ok.size:
            found = int(chunk[ok[0]])
            break
    i = found if found >= 0 else int(np.argmax(margin))
    return _certified_escape(sf, inputs, cand[i].copy(), found >= 0, int(policy[i]), margin[i])


def _kernel_families(families: tuple[ConstraintFamily, ...], kappa: float,
                     tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The families as :func:`safety_filter.kernels.backup.search` reads them: ``(fam_i, fam_f, cert_f)``.

    None where the kernel does not evaluate them as :func:`safety_filter.certify.family_cvar` does (a barrier
    kind or look-ahead mode without a compiled case, a drift without its base weight or the reverse): the
    reference search runs.
    """
    from .kernels import backup as kbackup
    from .kernels import sound as ksound

    fam_i = np.zeros((len(families), 2), dtype=np.intp)
    fam_f = np.zeros((len(families), 3))
    for f, fam in enumerate(families):
        mode = ksound.MODE_CODES.get(fam.mode, -1) if fam.horizon > 0 else 0
        if fam.kind not in ksound.BARRIER_CODES or mode < 0 or (fam.shift != 0.0) != (fam.base_weight != 0.0):
            return None
        fam_i[f, kbackup.FI_KIND], fam_i[f, kbackup.FI_MODE] = ksound.BARRIER_CODES[fam.kind], mode
        fam_f[f, kbackup.FF_HORIZON], fam_f[f, kbackup.FF_SHIFT] = fam.horizon, fam.shift
        fam_f[f, kbackup.FF_BASE_WEIGHT] = fam.base_weight
    cert_f = np.zeros(3)
    cert_f[kbackup.CF_KAPPA], cert_f[kbackup.CF_TOL], cert_f[kbackup.CF_BAND] = kappa, tol, BAND
    return fam_i, fam_f, cert_f


@functools.lru_cache(maxsize=64)
def _kernel_settings(dynamics: LinearDynamics, settings: BackupSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(codes, hz_i, hz_f)`` of :mod:`safety_filter.kernels.backup` for the robot model and the layer's settings.

    Cached (both are frozen); the arrays are read only.
    """
    from .kernels import backup as kbackup

    hz_i = np.zeros(2, dtype=np.intp)
    hz_i[kbackup.HZ_STEPS], hz_i[kbackup.HZ_ACCEL] = settings.steps, dynamics.control == "acceleration"
    hz_f = np.zeros(5)
    hz_f[[kbackup.HZ_DT, kbackup.HZ_MAX_ACCEL, kbackup.HZ_MAX_SPEED, kbackup.HZ_GAP_RANGE, kbackup.HZ_CLEARANCE]] = (
        float(dynamics.dt), float(getattr(dynamics, "max_accel", 0.0)), float(dynamics.max_speed), GAP_RANGE,
        settings.clearance)
    return settings.codes, hz_i, hz_f


def _kernel_inputs(sf: SafetyFilter, settings: BackupSettings, inputs: Search) -> tuple[tuple, tuple] | None:
    """The arrays :func:`safety_filter.kernels.backup.search` and ``wide`` read, but the candidates.

    Returns ``(crowd, check)``: the robot state, the crowd and the horizon settings of ``settings``
    (``position, velocity, ov, center, r_safe, reach, codes, headings, hz_i, hz_f``), and the first-step check's
    inputs (``fam_i, fam_f, cert_f, smp, w, r2, scale, p0, v0, bp, bv, c, row_levels, declared``); None where the
    kernels do not support the robot model or the families.
    """
    model, families, crowd = inputs.model, inputs.families, inputs.crowd
    scene, barrier = model.scene, model.barrier
    encoded = _kernel_families(families, float(barrier.kappa), float(sf.config.certify_tol))
    if encoded is None or type(sf.dynamics) not in (DoubleIntegrator, SingleIntegrator):
        return None
    n = scene.num_obstacles
    scale = np.broadcast_to(np.asarray(barrier.scale, dtype=float), (n,)).copy()
    maps = sf.dynamics.next_maps(scene.position, scene.velocity)
    codes, hz_i, hz_f = _kernel_settings(sf.dynamics, settings)
    f64 = functools.partial(np.ascontiguousarray, dtype=float)
    r_safe = np.asarray(barrier.r_safe, dtype=float)
    state = (f64(scene.position), f64(scene.velocity), f64(crowd.obstacle_velocity[0]), f64(crowd.center[0]),
             f64(crowd.r_safe[0]), f64(crowd.reach[0]), codes, _HEADINGS, hz_i, hz_f)  # contiguous: one signature
    first = (*encoded, f64(scene.samples), f64(scene.weights), r_safe ** 2, scale, f64(maps.p0), f64(maps.v0),
             f64(maps.Bp), f64(maps.Bv), np.concatenate([f.rhs for f in families]).astype(float),
             np.concatenate([f.levels for f in families]), f64(families[0].levels))
    return state, first


def _verdict(sf: SafetyFilter, inputs: Search, u: np.ndarray, verdict: int) -> bool:
    """The certificate's verdict at ``u`` from a kernel's: the numpy check's where the kernel left it undecided."""
    from .kernels import backup as kbackup

    if verdict != kbackup.UNDECIDED:
        return verdict == kbackup.PASS
    model, families = inputs.model, inputs.families
    scene = model.scene
    return bool(certify(model.barrier, families, scene, sf.dynamics, u, scene.samples, scene.weights,
                        families[0].levels, sf.config.certify_tol).certified)


def escape_compiled(sf: SafetyFilter, settings: BackupSettings, inputs: Search) -> Escape | None:
    """The compiled search of :func:`escape` (:func:`safety_filter.kernels.backup.search`), one kernel call.

    The candidates nearest first, each checked on the horizon, then, where it passes, on the first step; the loop
    stops at the first passing both (the control :func:`escape_reference` chooses). A first-step verdict within
    the band :data:`BAND` of the tolerance is left to the numpy check (:func:`_first_step_ok`), and so is the
    certificate's verdict at a control that passes neither: the verdicts are the reference's whatever the last bits
    of the kernel's arithmetic. None where the kernel does not support the robot model or the families.
    """
    from .kernels import backup as kbackup

    arrays = _kernel_inputs(sf, settings, inputs)
    if arrays is None:
        return None
    (position, velocity, *crowd), first = arrays
    model, families, cand = inputs.model, inputs.families, inputs.candidates
    scene, barrier = model.scene, model.barrier
    n, g = scene.num_obstacles, cand.shape[0]
    decided = np.full(g, -1, dtype=np.int8)
    cand_margin, cand_policy = np.empty(g), np.empty(g, dtype=np.intp)
    out_i, out_f = np.zeros(5, dtype=np.intp), np.zeros(1)
    cvar_true, cvar_dist, cert_margin = np.empty(n), np.empty(n), np.empty(n)
    args = (position, velocity, np.ascontiguousarray(cand), *crowd, *first, decided)
    start = 0
    while True:
        kbackup.search(*args, start, cand_margin, cand_policy, out_i, out_f, cvar_true, cvar_dist, cert_margin)
        start = int(out_i[kbackup.SO_UNDECIDED])
        if start < 0:
            break
        decided[start] = _first_step_ok(sf, scene, barrier, families, families[0].levels, cand[start:start + 1])[0]
    u = cand[int(out_i[kbackup.SO_CHOSEN])].copy()
    return _escape(inputs, u, bool(out_i[kbackup.SO_FOUND]), int(out_i[kbackup.SO_POLICY]), out_f[0],
                   bool(_verdict(sf, inputs, u, int(out_i[kbackup.SO_CERTIFIED]))), cvar_true, cvar_dist, cert_margin)


def check(sf: SafetyFilter, settings: BackupSettings, robot: np.ndarray, obstacles: np.ndarray,
          samples: np.ndarray, weights: np.ndarray, in_range: np.ndarray, r_safe: np.ndarray, u: np.ndarray,
          compiled: bool | None = None, growth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The horizon check of the engine's controls ``u`` (B, 2) on padded observation arrays (B envs).

    Returns:
        ``(margin, policy)``, (B,) each: the horizon margin [m] and the backup that attains it, -1 where the
        margin does not exceed ``settings.clearance`` (the margin is then exact only on the reference path).

    ``compiled``: one call of :func:`safety_filter.kernels.backup.check` (each rollout stopped once it cannot
    decide the margin), the reference :func:`horizon` (False; its own default engine) or the default of
    :func:`safety_filter.kernels.use_compiled` (None); the same backups, and the same margins where one passes.
    ``growth``: the per-step radius growth (B, R, J) of :class:`Crowd` (``calibration_horizon``; the reference
    only).
    """
    from . import kernels

    u = np.asarray(u, dtype=float)
    compiled_ok = growth is None and type(sf.dynamics) in (DoubleIntegrator, SingleIntegrator)
    if compiled_ok and kernels.use_compiled(compiled):
        from .kernels import backup as kbackup

        b = u.shape[0]
        margin, policy = np.empty(b), np.empty(b, dtype=np.intp)
        codes, hz_i, hz_f = _kernel_settings(sf.dynamics, settings)
        c64 = kernels.kernel_array
        kbackup.check(c64(robot, float), c64(obstacles, float), c64(samples, float), c64(weights, float),
                      c64(in_range, bool), c64(r_safe, float), settings.risk != "mean", c64(u), codes, _HEADINGS, hz_i,
                      hz_f, settings.clearance, margin, policy)
        return margin, policy
    crowd = Crowd.from_arrays(robot, obstacles, samples, weights, r_safe, in_range, settings.risk, growth=growth)
    hz = horizon(sf.dynamics, crowd, u[:, None], settings)
    return hz.margin[:, 0], hz.policy[:, 0]


def warm(sf: SafetyFilter) -> None:
    """Compile (or load from the cache) the layer's search kernels, regular and wide, on a one-obstacle step.

    The search and the wide escape run only on the hard steps, which a few warm-up steps may not reach; their
    kernels' argument types do not depend on the scene nor on the robot model. Nothing without ``backup``.
    """
    settings = settings_of(sf)
    if settings is None:
        return
    samples = np.array([[[1.0, 0.0], [1.0, 0.05]]])
    observation = {"robot": np.array([0.0, 0.0, 0.5, 0.0, 5.0, 0.0, 0.3]), "obstacles": np.array([[1.05, 0.0, -0.5,
                   0.0, 0.3]]), "obstacle_mask": np.ones(1), "prediction_samples": samples,
                   "prediction_weights": np.full((1, 2), 0.5)}
    u = np.zeros(2)
    inputs = search_inputs(sf, settings, observation, u, u, 0.5, np.full(1, 0.5), compiled=True)
    escape_compiled(sf, settings, inputs)
    if settings.escape:
        wide_escape_compiled(sf, settings, inputs)


_settings = identity_cache(BackupSettings.from_config)


def settings_of(sf: SafetyFilter) -> BackupSettings | None:
    """The layer's settings of ``sf`` (None when ``backup`` is off); cached per config (frozen) and time step."""
    return _settings(sf.config, float(sf.dynamics.dt)) if sf.config.backup else None


def _rows(index: np.ndarray, values: np.ndarray, num_rows: int) -> np.ndarray:
    """Per-obstacle values (N,) as one entry per observation row (num_rows,), NaN elsewhere."""
    out = np.full(num_rows, np.nan)
    out[index] = values
    return out


def _batched(observation: Mapping[str, Any], batched: bool) -> tuple[np.ndarray, ...]:
    """The observation's robot, obstacle, sample and weight arrays with a leading batch axis."""
    keys = ("robot", "obstacles", "prediction_samples", "prediction_weights")
    arrays = tuple(np.asarray(observation[key], dtype=float) for key in keys)
    return arrays if batched else tuple(a[None] for a in arrays)


def _escape_fields(esc: Escape, num_rows: int) -> dict[str, Any]:
    """The ``FilterInfo`` fields of an env whose control the layer replaced (per-row arrays (num_rows,))."""
    return {
        "u_safe": esc.u, "feasible": esc.passed, "fallback": not esc.passed, "certified": esc.certified,
        "intervened": esc.intervened, "violation": esc.violation,
        "cvar": _rows(esc.index, esc.cvar_true, num_rows), "cvar_true": _rows(esc.index, esc.cvar_true, num_rows),
        "cvar_dist": _rows(esc.index, esc.cvar_dist, num_rows), "margin": _rows(esc.index, esc.cert_margin, num_rows),
        "backup_policy": esc.policy, "backup_margin": esc.margin, "backup_replaced": True,
    }


def apply(sf: SafetyFilter, observation: Mapping[str, Any], info: Any, compiled: bool | None = None) -> np.ndarray:
    """The layer on one filter step: updates ``info`` (a ``FilterInfo``) in place; the control to execute.

    Args:
        sf: the filter (``backup`` on).
        observation: the observation the engine filtered (calibrated), one env.
        info: the engine's ``FilterInfo``.
        compiled: the engine of the check and the search (:func:`check`, :func:`escape`).
    """
    t0 = perf_counter()
    settings = settings_of(sf)
    assert settings is not None
    in_range = np.asarray(info.in_range)
    if not np.count_nonzero(in_range):
        info.backup_policy, info.backup_margin, info.backup_replaced = -1, float("inf"), False
    else:
        growth = observation.get(GROWTH_KEY)
        margin, policy = check(sf, settings, *_batched(observation, False), in_range[None],
                               np.asarray(info.r_safe)[None], info.u_safe[None], compiled,
                               None if growth is None else np.asarray(growth)[None])
        if info.certified and policy[0] >= 0:
            info.feasible, info.fallback = True, False
            info.backup_policy, info.backup_margin, info.backup_replaced = int(policy[0]), float(margin[0]), False
        else:
            esc = escape(sf, settings, observation, info.u_nominal, info.u_safe, float(info.beta_k),
                         np.asarray(info.beta_bar_u_per_obstacle), compiled)
            for name, value in _escape_fields(esc, in_range.shape[0]).items():
                setattr(info, name, value)
    info.solve_time += perf_counter() - t0
    return np.asarray(info.u_safe, dtype=float).copy()


def apply_batch(sf: SafetyFilter, observations: Mapping[str, Any], info: Any,
                compiled: bool | None = None) -> np.ndarray:
    """The layer on a batch (``info`` a ``BatchInfo``, updated in place); the controls to execute, (B, 2).

    One call of the check for the batch (:func:`check`); the envs whose engine control fails it search
    (:func:`escape`) on inputs built for all of them at once (:func:`batch_given`), each in one kernel call.
    ``compiled`` as in :func:`apply`.
    """
    t0 = perf_counter()
    settings = settings_of(sf)
    assert settings is not None
    b = info.u_safe.shape[0]
    extra = info.extra
    policy_out, margin_out = np.full(b, -1, dtype=np.int64), np.full(b, np.inf)
    extra["backup_replaced"] = np.zeros(b, dtype=bool)
    extra["backup_policy"], extra["backup_margin"] = policy_out, margin_out
    active = np.any(info.in_range, axis=1)
    if active.any():
        margin, policy = check(sf, settings, *_batched(observations, True), info.in_range, info.r_safe, info.u_safe,
                               compiled, observations.get(GROWTH_KEY))
        keep = active & np.asarray(extra["certified"], dtype=bool) & (policy >= 0)
        info.feasible[keep] = True
        extra["fallback"][keep] = False
        policy_out[keep], margin_out[keep] = policy[keep], margin[keep]
        envs = np.flatnonzero(active & ~keep)
        each = [{key: np.asarray(value)[i] for key, value in observations.items()} for i in envs]
        given = batch_given(sf, settings, observations, info, envs, each) if envs.size else []
        for e, i in enumerate(envs):
            esc = escape(sf, settings, each[e], info.u_nominal[i], info.u_safe[i], float(info.beta_k[i]),
                         np.asarray(info.beta_bar_u_per_obstacle[i]), compiled, given[e])
            for name, value in _escape_fields(esc, info.in_range.shape[1]).items():
                (extra[name] if name in extra else getattr(info, name))[i] = value
    info.solve_time += (perf_counter() - t0) / max(b, 1)
    return info.u_safe.copy()
