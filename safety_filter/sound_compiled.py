"""The compiled path of the sound formulation (``formulation="sound"``), single steps and batches.

:func:`decide` (called by :meth:`safety_filter.SafetyFilter.decide`) and :func:`filter_batch` (called by
:func:`safety_filter.batch.filter_batch`) run :func:`safety_filter.kernels.sound.step` -- the whole of
:meth:`safety_filter.sound.SoundStep.run` and the certification of its control, per env -- and pack its
arrays into a :class:`~safety_filter.filter.FilterInfo` or a :class:`~safety_filter.batch.BatchInfo`
equal to the reference path's (to 1e-9 on every field).

The liveness bias stays in Python: it is computed before the kernel (per env of a batch, from that
env's own monitor) and the kernel gets the biased nominal ``u_target``. Envs the kernel does not finish
(nothing feasible and certified: the fallback; or an inconclusive solve) take the reference step with
the same bias.

The path runs only for configs it reproduces (:func:`supports`): every ``FilterConfig`` field outside
:data:`KNOWN_CONFIG` must keep its default value, so fields added later fall back to the reference path
until the kernel implements them.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import barriers, kernels
from .calibration import CONFIG_FIELDS as CALIBRATION_CONFIG
from .config import BACKUP_CONFIG_FIELDS as BACKUP_CONFIG
from .config import FilterConfig
from .dynamics import step_box
from .info import (
    CERTIFICATE,
    DECISION,
    BatchInfo,
    FilterInfo,
    certificate_arrays,
    empty_batch,
    layer_fields,
    packed_info,
    write_env,
)
from .problem import LinearizedProblem, ParsedBatch
from .risk_policy import risk_policy
from .sound import SoundStep
from .step_model import NOMINAL_BOUND, StepFilter, StepModel, StepOutcome

KNOWN_CONFIG = frozenset({
    "barrier", "kappa", "zone_variant", "v_est", "margin", "gamma", "h_k_obstacle", "risk", "beta", "beta_u",
    "derive_beta_bar", "beta_max", "beta_bar_scope", "delta_tail", "adaptive_search", "num_candidates",
    "bisection_tol", "relinearize_iters", "linearization_restarts", "restart_grid", "max_obstacles", "solver",
    "solver_options", "tol", "formulation", "lookahead", "lookahead_mode", "explicit_guarantee", "contact_floor",
    "refine_iters", "certify_tol", "on_infeasible", "fallback", "fallback_grid",
    "fallback_lookahead_mode", "liveness", "stall_speed",
    "stall_time", "stall_goal_distance", "liveness_bias", "liveness_hold", "recovery_hold", "second_order",
    "second_order_gamma", *CALIBRATION_CONFIG,
    *BACKUP_CONFIG,  # the backup layer runs above the engines
})
"""``FilterConfig`` fields the compiled sound path implements (the fallback and liveness ones run in Python; the
calibration and backup layers run above it)."""

KNOWN_INFO = frozenset(layer_fields(DECISION, CERTIFICATE))
"""``FilterInfo`` fields the compiled sound path fills: those of the decision and certificate layers
(:mod:`safety_filter.info`)."""

_SUPPORT_CACHE: dict[int, tuple[FilterConfig, bool]] = {}


def supports(config: FilterConfig, info_fields: tuple[str, ...] | None = None) -> bool:
    """Whether the compiled sound path reproduces the reference step for ``config``.

    True for ``formulation="sound"`` with the exact solver (no options), a barrier of
    :data:`safety_filter.kernels.sound.BARRIER_CODES`, a look-ahead mode of its ``MODE_CODES`` (the
    "braking" look-ahead takes the reference path), every field outside :data:`KNOWN_CONFIG` at
    its default, and (if given) every ``FilterInfo`` field in :data:`KNOWN_INFO`. Cached per config.
    """
    if info_fields is not None and not KNOWN_INFO.issuperset(info_fields):
        return False
    cached = _SUPPORT_CACHE.get(id(config))
    if cached is not None and cached[0] is config:
        return cached[1]
    from .kernels.sound import BARRIER_CODES, MODE_CODES

    ok = (config.formulation == "sound" and config.solver == "exact" and not config.solver_options
          and config.barrier in BARRIER_CODES and config.lookahead_mode in MODE_CODES
          and config.risk in ("adaptive", "fixed"))
    if ok:
        defaults = FilterConfig()
        ok = all(getattr(config, f.name) == getattr(defaults, f.name)
                 for f in dataclasses.fields(config) if f.name not in KNOWN_CONFIG)
    if len(_SUPPORT_CACHE) > 256:
        _SUPPORT_CACHE.clear()
    _SUPPORT_CACHE[id(config)] = (config, ok)
    return ok


@dataclass(frozen=True)
class KernelInput:
    """The padded arrays of a batch the kernel reads (B envs, R rows, L samples).

    Attributes:
        robot: (B, 7); obstacles: (B, R, 5); in_range: (B, R) bool.
        samples: (B, R, L, 2) [m]; weights: (B, R, L), normalised on in-range rows.
        u_target: (B, 2), the nominal plus the liveness bias; lower, upper: (B, 2) control box.
        r_safe, scale: (B, R) safe radii [m] and zone scales where already known (a prepared single step's
            barrier geometry), else None: computed from ``robot`` and ``obstacles``.
    """

    robot: np.ndarray
    obstacles: np.ndarray
    in_range: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    u_target: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    r_safe: np.ndarray | None = None
    scale: np.ndarray | None = None


@dataclass(frozen=True)
class KernelOutput:
    """What the kernel decided, per env (B,) and per row (B, R), NaN off range and on envs not found.

    Attributes:
        found: (B,) the kernel returned a certified solution.
        inconclusive: (B,) a solve reached its iteration limit: the reference step must run.
        u: (B, 2) u_safe (found envs); beta: (B,) beta_k; u_lin: (B, 2) linearisation point of the last
            problem (on envs not found: of ``SoundStep.run``'s first attempt).
        status: (B,) code of :data:`safety_filter.kernels.sound.STATUS_NAMES`.
        num_solves: (B,); certified: (B,) bool.
        levels, caps, cvar, h_k, delta, rhs, cvar_true, cvar_dist, margin, r_safe: (B, R).
        problem: ``(a, gx, gy, c)`` of the last problem, (B, K R, L) and (B, K R), or None.
        num_families: K.
        obstacle: the kernel's per-row outputs, (NUM_OBSTACLE_OUTPUTS, B, R) (``kernels.sound.O_*``; the fields
            above are its rows).
    """

    found: np.ndarray
    inconclusive: np.ndarray
    u: np.ndarray
    beta: np.ndarray
    u_lin: np.ndarray
    status: np.ndarray
    num_solves: np.ndarray
    certified: np.ndarray
    levels: np.ndarray
    caps: np.ndarray
    cvar: np.ndarray
    h_k: np.ndarray
    delta: np.ndarray
    rhs: np.ndarray
    cvar_true: np.ndarray
    cvar_dist: np.ndarray
    margin: np.ndarray
    r_safe: np.ndarray
    problem: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
    num_families: int
    obstacle: np.ndarray | None = None


def _families(config: FilterConfig) -> np.ndarray:
    """Family codes of ``SoundStep.specs``, in order (K,)."""
    from .kernels import sound as ksound

    fams = [ksound.FAMILY_BARRIER]
    if config.explicit_guarantee:
        fams.append(ksound.FAMILY_GUARANTEE)
    if config.contact_floor:
        fams.append(ksound.FAMILY_CONTACT)
    return np.array(fams, dtype=np.intp)


def _settings(config: FilterConfig, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(families, fparams, iparams)`` of the kernel for ``config`` and time step ``dt`` [s].

    Cached per config (configs are frozen) and time step.
    """
    cached = _SETTINGS_CACHE.get(id(config))
    if cached is not None and cached[0] is config and cached[1] == dt:
        return cached[2]
    fparams, iparams = _params(config, dt)
    value = (_families(config), fparams, iparams)
    if len(_SETTINGS_CACHE) > 256:
        _SETTINGS_CACHE.clear()
    _SETTINGS_CACHE[id(config)] = (config, dt, value)
    return value


_SETTINGS_CACHE: dict[int, tuple[FilterConfig, float, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}


def _params(config: FilterConfig, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(fparams, iparams)`` of the kernel (:mod:`safety_filter.kernels.sound` ``F_*`` and ``I_*``).

    The second-order families (``second_order``) drift one step of ``dt`` [s]: ``F_SHIFT`` = dt and
    ``F_BASE_WEIGHT`` = 1 - gamma (both 0 for first order).
    """
    from .kernels import search as ksearch
    from .kernels import sound as ksound

    fixed = config.risk == "fixed"
    derive = risk_policy(config).adaptive and barriers.is_zone(config.barrier) and config.derive_beta_bar
    fparams = np.array([config.kappa, config.gamma, config.tol, config.beta_u, config.beta_max, config.bisection_tol,
                        config.certify_tol, config.lookahead, config.beta,
                        dt if config.second_order else 0.0, 1.0 - config.gamma if config.second_order else 0.0,
                        config.second_order_gamma], dtype=float)
    iparams = np.array([
        ksound.BARRIER_CODES[config.barrier], derive, config.delta_tail == "lower", config.beta_bar_scope == "shared",
        ksearch.GRID if config.adaptive_search == "grid" else ksearch.BISECTION, config.num_candidates,
        config.linearization_restarts, config.restart_grid, ksound.MODE_CODES[config.lookahead_mode],
        config.explicit_guarantee, config.contact_floor, config.refine_iters, config.relinearize_iters, fixed,
    ], dtype=np.intp)
    return fparams, iparams


def run_kernel(sf: StepFilter, data: KernelInput, want_problem: bool = False) -> KernelOutput:
    """Run :func:`safety_filter.kernels.sound.step` on ``data`` for ``sf``'s config and dynamics."""
    ksound = kernels.module("sound")
    cfg = sf.config
    robot, obs = data.robot, data.obstacles
    b, rows = data.in_range.shape
    L = data.weights.shape[2]
    r_safe, scale = data.r_safe, data.scale
    if r_safe is None:
        r_safe = barriers.safe_radius(robot[:, 6:7], obs[..., 4], cfg.margin)
    if scale is None:
        if barriers.is_zone(cfg.barrier):
            scale = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
        else:
            scale = np.zeros((b, rows))
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    count = data.in_range.sum(axis=1)
    index = np.argsort(~data.in_range, axis=1, kind="stable")
    fams, fparams, iparams = _settings(cfg, float(sf.dynamics.dt))
    k = fams.shape[0]
    out_f = np.full((b, ksound.NUM_FLOAT_OUTPUTS), np.nan)
    out_i = np.zeros((b, ksound.NUM_INT_OUTPUTS), dtype=np.intp)
    out_o = np.full((ksound.NUM_OBSTACLE_OUTPUTS, b, rows), np.nan)
    shape = (b, k * rows, L) if want_problem else (1, 1, 1)
    prob = (np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape[:2]))
    c64 = kernels.kernel_array
    ksound.step(
        c64(robot), c64(obs), c64(index), c64(count), c64(data.samples), c64(data.weights), c64(r_safe),
        c64(scale, dtype=float), c64(_per_env(maps.p0, b)), c64(_per_env(maps.v0, b)),
        c64(maps.Bp, dtype=float), c64(maps.Bv, dtype=float),
        np.concatenate([data.lower, data.upper], axis=1), c64(data.u_target), fams, fparams, iparams, out_f, out_i,
        out_o, *prob, want_problem,
    )
    found = out_i[:, ksound.R_FOUND] != 0
    return KernelOutput(
        found=found, inconclusive=out_i[:, ksound.R_INCONCLUSIVE] != 0, u=out_f[:, 0:2], beta=out_f[:, 2],
        u_lin=out_f[:, 3:5], status=out_i[:, ksound.R_STATUS],
        num_solves=out_i[:, ksound.R_SOLVES], certified=out_i[:, ksound.R_CERTIFIED] != 0,
        levels=out_o[ksound.O_LEVELS], caps=out_o[ksound.O_CAPS], cvar=out_o[ksound.O_CVAR], h_k=out_o[ksound.O_H_K],
        delta=out_o[ksound.O_DELTA], rhs=out_o[ksound.O_RHS], cvar_true=out_o[ksound.O_CVAR_TRUE],
        cvar_dist=out_o[ksound.O_CVAR_DIST], margin=out_o[ksound.O_MARGIN],
        r_safe=np.where(data.in_range, r_safe, np.nan), problem=prob if want_problem else None, num_families=k,
        obstacle=out_o,
    )


def _per_env(x: np.ndarray, b: int) -> np.ndarray:
    """``x`` as (B, 2): itself where it already is (no read-only broadcast view to copy), else broadcast."""
    return x if x.shape == (b, 2) else np.broadcast_to(x, (b, 2))


# ------------------------------------------------------------------------------------------ single step
def decide(sf: StepFilter, model: StepModel) -> tuple[np.ndarray, FilterInfo] | None:
    """:meth:`SafetyFilter.decide` of a sound step on the kernel, or None where the reference step must run.

    Where nothing is feasible and certified, the fallback is applied to the kernel's outcome
    (:func:`not_found`); None means an inconclusive solve. Without obstacles in range: the clipped target,
    as :meth:`SafetyFilter.decide` returns it.

    Raises:
        InfeasibleError: nothing is feasible and ``on_infeasible="raise"``.
    """
    ksound = kernels.module("sound")
    scene, barrier = model.scene, model.barrier
    if barrier is None:
        return model.u0, sf.info_without_obstacles(model)
    n = scene.num_obstacles
    robot, obstacles = scene.as_batch()
    data = KernelInput(robot, obstacles, np.ones((1, n), dtype=bool), scene.samples[None], scene.weights[None],
                       model.u_target[None], model.lower[None], model.upper[None], barrier.r_safe[None],
                       np.asarray(barrier.scale, dtype=float)[None])
    out = run_kernel(sf, data, want_problem=True)
    if out.inconclusive[0]:
        return None
    if not out.found[0]:
        return not_found(sf, model, out, 0, out.caps[0, :n].copy())
    u = out.u[0].copy()
    problem = _problem(model, out, 0, out.problem[3][0, :out.num_families * n].copy())
    # the per-obstacle fields, packed: the kernel's rows, then r_safe; one scatter to the observation rows
    per = np.empty((ksound.NUM_OBSTACLE_OUTPUTS + 1, n))
    per[:-1] = out.obstacle[:, 0, :n]
    per[-1] = barrier.r_safe
    full = scene.rows_stacked(per)
    return u, packed_info(
        full, _PACKED_FIELDS, beta_k=float(out.beta[0]), beta_bar_u=float(per[ksound.O_CAPS].max()), feasible=True,
        intervened=bool(np.abs(u - model.u_clipped).max() > 1e-9), u_nominal=model.u_nominal, u_safe=u.copy(),
        status=ksound.STATUS_NAMES[int(out.status[0])], num_solves=int(out.num_solves[0]),
        solve_time=time.perf_counter() - model.started, num_in_range=n, in_range=scene.in_range, violation=0.0,
        certified=bool(out.certified[0]), fallback=False, liveness_bias=model.liveness_bias, problem=problem,
    )


_PACKED_FIELDS = ("levels", "beta_bar_u_per_obstacle", "cvar", "h_k", "delta", "rhs", "cvar_true", "cvar_dist",
                  "margin", "r_safe")
"""The rows of :func:`decide`'s packed per-obstacle array: the kernel's (``kernels.sound.O_*``), then r_safe."""


def _problem(model: StepModel, out: KernelOutput, env: int, c: np.ndarray) -> LinearizedProblem:
    """The last linearised problem of env ``env`` (K n rows) with right-hand sides ``c``."""
    rows = c.shape[0]
    a, gx, gy = (p[env, :rows] for p in out.problem[:3])
    g = np.empty((*gx.shape, 2))
    g[..., 0], g[..., 1] = gx, gy
    return LinearizedProblem(
        u_nominal=np.asarray(model.u_target, dtype=float), lower=model.lower, upper=model.upper, a=a.copy(), g=g,
        weights=np.concatenate([model.scene.weights] * out.num_families), c=c, u_lin=out.u_lin[env].copy(),
    )


def not_found(sf: StepFilter, model: StepModel, out: KernelOutput, env: int,
              bb: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
    """The fallback and :class:`FilterInfo` of a step the kernel found nothing for.

    ``SoundStep.run``'s outcome is rebuilt from the kernel's (its first attempt's level ``beta_k``, caps
    ``bb`` (N,), last problem, status and solve count); the reference fallback and info follow
    (:meth:`SafetyFilter.execute`, :meth:`SafetyFilter.step_info`).

    Raises:
        InfeasibleError: ``on_infeasible="raise"``.
    """
    from .kernels import sound as ksound

    scene = model.scene
    sound = SoundStep(sf.config, sf.dynamics, scene, model.barrier, model.u_target, (model.lower, model.upper),
                      sf.solve)
    beta = float(out.beta[env])
    families = sound.families(beta, bb)
    problem = _problem(model, out, env, np.concatenate([spec.rhs for spec in sound.specs]))
    step = StepOutcome(
        u=None, feasible=False, status=ksound.STATUS_NAMES[int(out.status[env])], beta_k=beta,
        levels=families[0].levels.copy(), row_levels=SoundStep.stacked_levels(families), bb=bb, families=families,
        problem=problem, pool=None, num_solves=int(out.num_solves[env]), h_k=sound.h_k, delta_k=sound.delta_k,
        samples=scene.samples, weights=scene.weights, cvar_lin=None,
    )
    done = sf.execute(model, step)
    return done.u, sf.step_info(model, step, done)


# ------------------------------------------------------------------------------------------ batch
class _GivenBias:
    """Stands in for an env's liveness monitor on the reference path: this step's bias is already known.

    (The env's own monitor was advanced once, before the kernel ran.)
    """

    def __init__(self, bias: np.ndarray) -> None:
        self.bias = bias
        self.braking = False  # the known bias already includes any recovery braking

    def update(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The known bias, shape (2,) (``position`` and ``goal`` are ignored)."""
        return self.bias.copy()

    def notify(self, feasible: bool) -> None:
        """Nothing: the env's own monitor hears the step's verdict once the batch is done."""


def filter_batch(sf: StepFilter, observations: dict[str, Any], batch: ParsedBatch, info_fields: tuple[str, ...],
                 phases: dict[str, float], started: float) -> tuple[np.ndarray, BatchInfo]:
    """:func:`safety_filter.batch.filter_batch` of a sound config (:func:`supports`), equal to ``sf.filter`` per env.

    Every env runs in one kernel call; the envs it does not finish take :func:`_reference`.
    """
    t0 = time.perf_counter()
    b = batch.in_range.shape[0]
    robot = batch.robot
    u_nom = np.clip(batch.u_nominal, -NOMINAL_BOUND, NOMINAL_BOUND)
    bias = np.zeros((b, 2))
    if sf.liveness is not None:
        for i in range(b):  # each env keeps its own stall history
            bias[i] = sf.nominal_change(sf.env_liveness(i), robot[i, 0:2], robot[i, 2:4], robot[i, 4:6], u_nom[i])
    u_target = u_nom + bias
    lo, hi = step_box(sf.dynamics.control_box(robot[:, 2:4]), observations)  # a unicycle's: its heading's box
    lo, hi = np.broadcast_to(lo, (b, 2)), np.broadcast_to(hi, (b, 2))
    t1 = time.perf_counter()
    out = run_kernel(sf, KernelInput(robot, batch.obstacles, batch.in_range, batch.samples, batch.weights, u_target,
                                     lo, hi), want_problem=True)
    t2 = time.perf_counter()
    info = _pack(sf, batch, out, u_nom, u_target, bias, lo, hi)
    t3 = time.perf_counter()
    none = info.num_in_range == 0
    todo = np.flatnonzero(~out.found & ~none)
    if todo.size:
        _reference(sf, observations, batch, todo, bias, out, info, info_fields)
    if sf.liveness is not None:
        for i in range(b):
            sf.env_liveness(i).notify(bool(info.feasible[i]))
    t4 = time.perf_counter()
    info.solve_time[~info.reference] = (t3 - started) / b
    phases.update({"linearize": t1 - t0, "decide": t2 - t1, "pack": t3 - t2, "reference": t4 - t3})
    info.phase_time = phases
    return info.u_safe.copy(), info


def _pack(sf: StepFilter, batch: ParsedBatch, out: KernelOutput, u_nom: np.ndarray, u_target: np.ndarray,
          bias: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> BatchInfo:
    """The :class:`BatchInfo` of the envs the kernel finished and of the envs without obstacles in range."""
    from .kernels import sound as ksound

    b, rows = batch.in_range.shape
    info = empty_batch(b, rows)
    extra = certificate_arrays(info)
    count = batch.in_range.sum(axis=1)
    none = count == 0
    u0 = np.minimum(np.maximum(u_target, lo), hi)
    u_clipped = np.minimum(np.maximum(u_nom, lo), hi)
    u = np.where(none[:, None], u0, out.u)
    info.u_nominal[:] = u_nom
    info.u_safe[:] = u
    info.in_range[:] = batch.in_range
    info.num_in_range[:] = count
    info.feasible[:] = out.found | none
    info.intervened[:] = np.max(np.abs(u - u_clipped), axis=1) > 1e-9
    status = np.asarray(ksound.STATUS_NAMES)[np.clip(out.status, 0, len(ksound.STATUS_NAMES) - 1)]
    info.status[:] = np.where(none, "no_obstacles", status)
    info.num_solves[:] = np.where(none, 0, out.num_solves)
    info.beta_k[:] = np.where(none, sf.risk_policy.default_beta, out.beta)
    bb_max = np.max(np.where(batch.in_range, out.caps, -np.inf), axis=1, initial=-np.inf)
    info.beta_bar_u[:] = np.where(none, float(sf.config.beta_u), bb_max)
    info.h_k, info.cvar, info.delta, info.levels = out.h_k, out.cvar, out.delta, out.levels
    info.beta_bar_u_per_obstacle, info.r_safe = out.caps, out.r_safe
    extra["certified"][:] = out.certified | none
    extra["fallback"][:] = False
    extra["rhs"][:], extra["cvar_dist"][:], extra["cvar_true"][:] = out.rhs, out.cvar_dist, out.cvar_true
    extra["margin"][:] = out.margin
    extra["liveness_bias"][:] = bias
    return info


def _reference(sf: StepFilter, observations: dict[str, Any], batch: ParsedBatch, envs: np.ndarray, bias: np.ndarray,
               out: KernelOutput, info: BatchInfo, info_fields: tuple[str, ...]) -> None:
    """The envs the kernel did not finish, with their known liveness bias, written into ``info``.

    Each gets the fallback on the kernel's outcome (:func:`not_found`), or the reference step
    (:meth:`SafetyFilter.decide_reference`) where a solve was inconclusive; extra ``FilterInfo`` fields too.
    """
    shared = sf.liveness
    try:
        for i in envs:
            obs_i = {key: np.asarray(value)[i] for key, value in observations.items()}
            sf.liveness = _GivenBias(bias[i]) if shared is not None else None
            model = sf.prepare(obs_i, batch.u_nominal[i])
            if out.inconclusive[i]:
                _, finfo = sf.decide_reference(model)
            else:
                _, finfo = not_found(sf, model, out, int(i), out.caps[i, model.scene.index].copy())
            write_env(info, int(i), finfo, info_fields)
    finally:
        sf.liveness = shared
