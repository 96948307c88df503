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
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from time import perf_counter
from typing import TYPE_CHECKING, Any

import numpy as np

from .certify import Certificate, certify, distance_cvar, family_cvar, tolerance
from .config import BACKUP_POLICIES as POLICIES
from .dynamics import DoubleIntegrator, LinearDynamics, SingleIntegrator
from .problem import Scene

if TYPE_CHECKING:  # pragma: no cover
    from .certify import ConstraintFamily
    from .step_model import StepFilter as SafetyFilter  # the filter as the layer sees it (no import circle)

GAP_HEADINGS = 16
"""Headings the ``"gap"`` policy chooses from (evenly spaced)."""
GAP_RANGE = 3.0
"""Obstacles whose surface gap exceeds this [m] do not bound the ``"gap"`` policy's heading."""
_CHUNK = 24
"""Candidates whose first step is certified together (the nearest passing one is usually among the first)."""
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
    """

    steps: int
    policies: tuple[str, ...]
    risk: str
    grid: int
    clearance: float = 0.0

    @property
    def codes(self) -> np.ndarray:
        """The policies' codes (indices into :data:`POLICIES`), (K,) int64."""
        return np.array([POLICIES.index(name) for name in self.policies], dtype=np.int64)

    @classmethod
    def from_config(cls, config: Any, dt: float) -> BackupSettings:
        """The settings of a ``FilterConfig`` for a robot of time step ``dt`` [s]."""
        steps = max(int(round(float(config.backup_horizon) / dt)), 1)
        return cls(steps, tuple(config.backup_policies), config.backup_risk, int(config.fallback_grid),
                   float(config.backup_clearance))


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
    """

    position: np.ndarray
    velocity: np.ndarray
    obstacle_velocity: np.ndarray
    center: np.ndarray
    r_safe: np.ndarray
    reach: np.ndarray
    active: np.ndarray

    @classmethod
    def from_arrays(cls, robot: np.ndarray, obstacles: np.ndarray, samples: np.ndarray, weights: np.ndarray,
                    r_safe: np.ndarray, active: np.ndarray, risk: str, compiled: bool | None = None) -> Crowd:
        """From observation arrays (B, 7), (B, R, 5), (B, R, L, 2), (B, R, L) and the filter's (B, R) radii.

        ``compiled``: the compiled summary of the samples (:func:`safety_filter.kernels.backup.summarize`), the
        numpy reference (False) or the default of :func:`safety_filter.kernels.use_compiled` (None).
        """
        from . import kernels

        active = np.asarray(active, dtype=bool)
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
                       reach, active)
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
                   np.stack([cx, cy], axis=-1), r_safe, reach, active)

    @classmethod
    def from_scene(cls, scene: Scene, r_safe: np.ndarray, risk: str) -> Crowd:
        """One env (the in-range obstacles of ``scene``, N rows) as a batch of one."""
        robot, obstacles = scene.as_batch()
        n = scene.num_obstacles
        return cls.from_arrays(robot, obstacles, scene.samples[None], scene.weights[None], r_safe[None],
                               np.ones((1, n), dtype=bool), risk)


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
    gap = np.sqrt(dx * dx + dy * dy) - crowd.reach[:, None, None]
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
    if kernels.use_compiled(compiled) and type(dynamics) in (DoubleIntegrator, SingleIntegrator):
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
                      settings: BackupSettings) -> np.ndarray:
    """The numpy reference of :func:`horizon`: each backup's smallest clearance, (B, G, K) [m]."""
    dt = float(dynamics.dt)
    g = controls.shape[1]
    p0 = np.broadcast_to(crowd.position[:, None], (crowd.position.shape[0], g, 2))
    v0 = np.broadcast_to(crowd.velocity[:, None], p0.shape)
    p1, v1 = _advance(dynamics, p0, v0, controls)
    target = targets(dynamics, crowd, p1, v1, settings.policies, settings.steps * dt)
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
class Escape:
    """The layer's control for one env whose engine control failed (N in-range rows).

    Attributes:
        u: the executed control, shape (2,).
        passed: it passes both checks (certified first step, horizon margin above ``clearance``).
        policy: its backup (index into the policies), -1 where it does not pass the horizon check.
        margin: its horizon margin [m].
        certificate: :func:`safety_filter.certify.certify` at ``u`` with the engine's families.
        violation: the relaxation the true constraints need at ``u`` (0 where they hold).
        index: the observation rows of the N in-range obstacles, (N,).
        intervened: ``u`` differs from the clipped nominal.
    """

    u: np.ndarray
    passed: bool
    policy: int
    margin: float
    certificate: Certificate
    violation: float
    index: np.ndarray
    intervened: bool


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


def escape(sf: SafetyFilter, settings: BackupSettings, observation: Mapping[str, Any], u_nominal: np.ndarray,
           u_engine: np.ndarray, beta_k: float, caps_rows: np.ndarray) -> Escape:
    """Steps 3-4 of the module docstring for one env whose engine control failed.

    Args:
        sf: the filter (``formulation="sound"``).
        settings: the layer's settings.
        observation: the observation the engine filtered (calibrated), one env.
        u_nominal: the nominal control, shape (2,).
        u_engine: the engine's control, shape (2,).
        beta_k: the engine's reported risk level.
        caps_rows: its ``beta_bar_u`` per observation row, (R,).
    """
    from .fallback import candidates

    model = _prepared(sf, observation, u_nominal)
    scene, barrier = model.scene, model.barrier
    families = engine_families(sf, model, beta_k, caps_rows[scene.index])
    levels = families[0].levels
    crowd = Crowd.from_scene(scene, barrier.r_safe, settings.risk)
    box = (model.lower, model.upper)
    cand = np.concatenate([candidates(sf.dynamics, scene.velocity, box, u_engine, settings.grid),
                           np.clip(first_controls(sf.dynamics, crowd, settings)[0], *box)])
    cand = cand[np.argsort(np.sum((cand - u_engine) ** 2, axis=1), kind="stable")]
    hz = horizon(sf.dynamics, crowd, cand[None], settings)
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
    u = cand[i].copy()
    cert = certify(barrier, families, scene, sf.dynamics, u, scene.samples, scene.weights, levels,
                   sf.config.certify_tol)
    violation = max(0.0, max(float(np.max(-m)) for m in cert.margins))
    return Escape(u, found >= 0 and cert.certified, int(policy[i]), float(margin[i]), cert, violation,
                  scene.index.copy(), bool(np.max(np.abs(u - model.u_clipped)) > 1e-9))


def check(sf: SafetyFilter, settings: BackupSettings, robot: np.ndarray, obstacles: np.ndarray,
          samples: np.ndarray, weights: np.ndarray, in_range: np.ndarray, r_safe: np.ndarray,
          u: np.ndarray) -> Horizon:
    """The horizon check of the engine's controls ``u`` (B, 2) on padded observation arrays (B envs)."""
    crowd = Crowd.from_arrays(robot, obstacles, samples, weights, r_safe, in_range, settings.risk)
    return horizon(sf.dynamics, crowd, np.asarray(u, dtype=float)[:, None], settings)


def settings_of(sf: SafetyFilter) -> BackupSettings | None:
    """The layer's settings of ``sf`` (None when ``backup`` is off)."""
    if not sf.config.backup:
        return None
    return BackupSettings.from_config(sf.config, float(sf.dynamics.dt))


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
    cert = esc.certificate
    return {
        "u_safe": esc.u, "feasible": esc.passed, "fallback": not esc.passed, "certified": bool(cert.certified),
        "intervened": esc.intervened, "violation": esc.violation,
        "cvar": _rows(esc.index, cert.cvar_true, num_rows), "cvar_true": _rows(esc.index, cert.cvar_true, num_rows),
        "cvar_dist": _rows(esc.index, cert.cvar_dist, num_rows),
        "margin": _rows(esc.index, np.min(np.stack(cert.margins), axis=0), num_rows),
        "backup_policy": esc.policy, "backup_margin": esc.margin, "backup_replaced": True,
    }


def apply(sf: SafetyFilter, observation: Mapping[str, Any], info: Any) -> np.ndarray:
    """The layer on one filter step: updates ``info`` (a ``FilterInfo``) in place; the control to execute.

    Args:
        sf: the filter (``backup`` on).
        observation: the observation the engine filtered (calibrated), one env.
        info: the engine's ``FilterInfo``.
    """
    t0 = perf_counter()
    fields = _decide(sf, observation, False, info.u_safe[None], np.array([info.certified]),
                     np.asarray(info.in_range)[None], np.asarray(info.r_safe)[None], info.u_nominal[None],
                     np.array([info.beta_k]), np.asarray(info.beta_bar_u_per_obstacle)[None])[0]
    for name, value in fields.items():
        setattr(info, name, value)
    info.solve_time += perf_counter() - t0
    return np.asarray(info.u_safe, dtype=float).copy()


def apply_batch(sf: SafetyFilter, observations: Mapping[str, Any], info: Any) -> np.ndarray:
    """The layer on a batch (``info`` a ``BatchInfo``, updated in place); the controls to execute, (B, 2)."""
    t0 = perf_counter()
    b = info.u_safe.shape[0]
    extra = info.extra
    fields = _decide(sf, observations, True, info.u_safe, np.asarray(extra["certified"], dtype=bool), info.in_range,
                     info.r_safe, info.u_nominal, info.beta_k, info.beta_bar_u_per_obstacle)
    extra["backup_policy"] = np.full(b, -1, dtype=np.int64)
    extra["backup_margin"] = np.zeros(b)
    extra["backup_replaced"] = np.zeros(b, dtype=bool)
    for i, env in enumerate(fields):
        for name, value in env.items():
            target = extra if name in extra else None
            if target is not None:
                target[name][i] = value
            else:
                getattr(info, name)[i] = value
    info.solve_time += (perf_counter() - t0) / max(b, 1)
    return info.u_safe.copy()


def _decide(sf: SafetyFilter, observation: Mapping[str, Any], batched: bool, u: np.ndarray, certified: np.ndarray,
            in_range: np.ndarray, r_safe: np.ndarray, u_nominal: np.ndarray, beta_k: np.ndarray,
            caps: np.ndarray) -> list[dict[str, Any]]:
    """Steps 2-4 of the module docstring for B envs: the fields each env's info changes to."""
    settings = settings_of(sf)
    assert settings is not None
    robot, obstacles, samples, weights = _batched(observation, batched)
    hz = check(sf, settings, robot, obstacles, samples, weights, in_range, r_safe, u)
    out: list[dict[str, Any]] = []
    for i in range(u.shape[0]):
        if not np.any(in_range[i]):
            out.append({"backup_policy": -1, "backup_margin": float("inf"), "backup_replaced": False})
            continue
        margin = float(hz.margin[i, 0])
        if certified[i] and hz.policy[i, 0] >= 0:
            out.append({"feasible": True, "fallback": False, "backup_policy": int(hz.policy[i, 0]),
                        "backup_margin": margin, "backup_replaced": False})
            continue
        obs_i = {key: np.asarray(value)[i] for key, value in observation.items()} if batched else observation
        esc = escape(sf, settings, obs_i, u_nominal[i], u[i], float(beta_k[i]), np.asarray(caps[i]))
        out.append(_escape_fields(esc, in_range.shape[1]))
    return out
