"""Batched filtering: many observations (a vector env's batch) in one call.

:func:`filter_batch` (used by :meth:`safety_filter.SafetyFilter.filter_batch`) returns the same
controls and diagnostics as ``[sf.filter(obs_i, u_i) for i]``, as arrays with a leading batch axis
(:class:`BatchInfo`). The common step runs without per-env Python objects:

1. parsing, validation and the control box are vectorised over the padded (B, R, L) arrays of the
   batch;
2. for the built-in barriers ("distance", "cone", "zone") one compiled loop
   (:func:`safety_filter.kernels.step.step`) linearises ``h_{k+1}`` about the clipped nominal
   control, derives ``beta_bar_u``, searches the risk level with the exact solver and, when no level
   is feasible, runs the linearisation restarts; for any other barrier kind the linearisation is
   vectorised in numpy with the single step's code (:func:`safety_filter.barriers.evaluate_xy`) and
   the decision runs in :func:`safety_filter.kernels.batch.decide` (set :data:`FUSED` to False to
   force this generic path).

A config with ``formulation="sound"`` runs every env through the compiled sound kernel in one call
(:func:`safety_filter.sound_compiled.filter_batch`), the fallback on the kernel's outcome where nothing is
certified; its liveness bias is computed per env before the kernel.

Envs that need more take the reference path ``sf.filter(obs_i, u_i)``, so both give identical
answers: steps that stay infeasible (the fallback; when the restarts already failed on the compiled
path, the reference step runs without them), an inconclusive solve, ``relinearize_iters > 0``, a
non-exact solver, or settings this module does not know (:func:`fast_path_supports`). With the
compiled path disabled (:func:`safety_filter.kernels.use_compiled`) every env takes the reference path.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import barriers, kernels, risk, sound_compiled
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
    engine_info_fields,
    layer_fields,
    packed_info,
    write_env,
)
from .problem import ParsedBatch, parse_batch
from .step_model import StepFilter, StepModel

__all__ = ["FUSED", "STATUS", "BatchInfo", "compiled_step", "compiled_supports", "engine_info_fields",
           "fast_path_supports", "filter_batch"]

STATUS = ("solved", "infeasible", "max_iterations", "no_obstacles")
"""Statuses the compiled path can report (the reference path may report others)."""

KNOWN_INFO = frozenset(layer_fields(DECISION, CERTIFICATE))
"""``FilterInfo`` fields the compiled batch path fills: those of the decision and certificate layers
(:mod:`safety_filter.info`); the other layer's are filled above the engines."""

_KNOWN_CONFIG = frozenset({
    "barrier", "kappa", "zone_variant", "v_est", "margin", "gamma", "h_k_obstacle", "risk", "beta", "beta_u",
    "derive_beta_bar", "beta_max", "beta_bar_scope", "delta_tail", "adaptive_search", "num_candidates",
    "bisection_tol", "relinearize_iters", "linearization_restarts", "restart_grid", "max_obstacles", "solver",
    "solver_options", "tol", "on_infeasible", "fallback", *CALIBRATION_CONFIG,
    *BACKUP_CONFIG,  # the calibration and backup layers run above the engines
})


def fast_path_supports(config: FilterConfig, info_fields: tuple[str, ...]) -> bool:
    """Whether the compiled batch path reproduces ``SafetyFilter.filter`` for ``config``.

    It does for the exact solver without re-linearisation, when every ``FilterInfo`` field is one it
    fills (:data:`KNOWN_INFO`) and every ``FilterConfig`` field it does not know keeps its default value. The
    config's answer is cached per config object (configs are frozen).
    """
    if not KNOWN_INFO.issuperset(info_fields):
        return False
    key = id(config)
    cached = _SUPPORT_CACHE.get(key)
    if cached is not None and cached[0] is config:
        return cached[1]
    ok = config.solver == "exact" and config.relinearize_iters == 0
    ok = ok and config.formulation == "paper" and not config.liveness
    if ok:
        defaults = FilterConfig()
        ok = all(
            getattr(config, f.name) == getattr(defaults, f.name)
            for f in dataclasses.fields(config)
            if f.name not in _KNOWN_CONFIG
        )
    if len(_SUPPORT_CACHE) > 256:
        _SUPPORT_CACHE.clear()
    _SUPPORT_CACHE[key] = (config, ok)
    return ok


_SUPPORT_CACHE: dict[int, tuple[FilterConfig, bool]] = {}


def filter_batch(sf: StepFilter, observations: dict[str, Any], u_nominal: np.ndarray,
                 compiled: bool | None = None) -> tuple[np.ndarray, BatchInfo]:
    """Filter a batch; see the module docstring and :meth:`SafetyFilter.filter_batch`.

    Args:
        sf: the filter.
        observations: dict of arrays with a leading axis B (as a Gymnasium vector env returns them).
        u_nominal: nominal controls, shape (B, 2), physical units.
        compiled: compiled path (True), reference path for every env (False) or the default (None).

    Returns:
        ``(u_safe (B, 2), BatchInfo)``.
    """
    t0 = time.perf_counter()
    info_fields = engine_info_fields()
    batch = parse_batch(observations, u_nominal, sf.config.max_obstacles)
    b, rows = batch.in_range.shape
    phases = {"parse": time.perf_counter() - t0, "linearize": 0.0, "decide": 0.0, "reference": 0.0}
    if b == 0:
        return np.zeros((0, 2)), empty_batch(0, rows)
    if sf.config.formulation == "sound" and kernels.use_compiled(compiled):
        if sound_compiled.supports(sf.config, info_fields):
            return sound_compiled.filter_batch(sf, observations, batch, info_fields, phases, t0)
    if not (kernels.use_compiled(compiled) and fast_path_supports(sf.config, info_fields)):
        t1 = time.perf_counter()
        u, info = _reference(sf, observations, batch, range(b), empty_batch(b, rows), info_fields, all_envs=True)
        phases["reference"] = time.perf_counter() - t1
        info.phase_time = phases
        return u, info
    fast = _fast(sf, batch, phases, observations)
    info, fallback_only, restart_solves = fast.info, fast.fallback_only, fast.restart_solves
    todo = info.reference & ~fallback_only
    info.reference[:] = False
    t1 = time.perf_counter()
    fallback = np.flatnonzero(fallback_only)
    if fallback.size:
        # the restarts already failed on the compiled path, and failed restarts change nothing but
        # the solve count: the reference step without restarts gives the same fallback
        no_restarts = _without_restarts(sf)
        _reference(no_restarts, observations, batch, fallback, info, info_fields, all_envs=False)
        info.num_solves[fallback] += restart_solves[fallback]
    todo = np.flatnonzero(todo)
    if todo.size:
        _reference(sf, observations, batch, todo, info, info_fields, all_envs=False)
    phases["reference"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    _certify_fast(sf, batch, info, np.flatnonzero(~info.reference & ~fast.certified))
    phases["certify"] = time.perf_counter() - t2
    spent = (t1 - t0) / b
    info.solve_time[~info.reference] = spent
    info.phase_time = phases
    return info.u_safe.copy(), info


def _without_restarts(sf: StepFilter) -> StepFilter:
    """``sf`` with ``linearization_restarts = 0`` (same dynamics), cached per filter."""
    cached = _NO_RESTARTS.get(id(sf))
    if cached is not None and cached[0] is sf:
        return cached[1]
    if len(_NO_RESTARTS) > 64:
        _NO_RESTARTS.clear()
    other = type(sf)(sf.config.replace(linearization_restarts=0), sf.dynamics)
    _NO_RESTARTS[id(sf)] = (sf, other)
    return other


_NO_RESTARTS: dict[int, tuple[Any, Any]] = {}


def _store_certificate(sf: StepFilter, info: BatchInfo, envs: np.ndarray, cvar_true: np.ndarray,
                       cvar_dist: np.ndarray, certified: np.ndarray) -> None:
    """Write the certification fields of ``envs`` (E,) from their true and distance CVaR (E, R) and verdict (E,)."""
    extra = certificate_arrays(info)
    in_range = info.in_range[envs]
    rhs = (1.0 - sf.config.gamma) * info.h_k[envs]
    extra["certified"][envs] = certified
    extra["fallback"][envs] = ~info.feasible[envs]
    extra["rhs"][envs] = np.where(in_range, rhs, np.nan)
    extra["cvar_dist"][envs] = np.where(in_range, cvar_dist, np.nan)
    extra["cvar_true"][envs] = np.where(in_range, cvar_true, np.nan)
    extra["margin"][envs] = np.where(in_range, cvar_true - rhs, np.nan)
    extra["liveness_bias"][envs] = 0.0


def _certify_fast(sf: StepFilter, batch: ParsedBatch, info: BatchInfo, envs: np.ndarray) -> None:
    """The certification fields (``info.CERTIFICATE_INFO``) of ``envs``, in one vectorised evaluation.

    The envs are those the compiled path decided; the fields are those ``filter`` reports
    (:func:`safety_filter.certify.certify` on the paper formulation's one family).

    The paper's formulation imposes one constraint family, its barrier at ``x_{k+1}``; the check is that of
    :func:`safety_filter.certify.certify` on the padded (E, R, L) arrays of the batch: the true barrier and
    the distance barrier on the samples at the returned control, their CVaR at the declared levels, and the
    tolerances ``certify_tol (1 + |rhs|)`` (barrier) and ``certify_tol`` (contact). The fused kernel does the
    same check per env (:func:`safety_filter.kernels.step.step`); tests compare the two.
    """
    certificate_arrays(info)
    if envs.size == 0:
        return
    cfg = sf.config
    robot, obs, in_range = batch.robot[envs], batch.obstacles[envs], batch.in_range[envs]
    samples, weights = sf.risk_policy.samples(batch.samples[envs], batch.weights[envs])
    u = info.u_safe[envs]
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    p_next = maps.p0 + u @ np.asarray(maps.Bp, dtype=float).T  # (E, 2)
    v_next = maps.v0 + u @ np.asarray(maps.Bv, dtype=float).T
    px = p_next[:, None, None, 0] - samples[..., 0]  # (E, R, L)
    py = p_next[:, None, None, 1] - samples[..., 1]
    vx = (v_next[:, None, 0] - obs[..., 2])[..., None]  # (E, R, 1)
    vy = (v_next[:, None, 1] - obs[..., 3])[..., None]
    r_safe = barriers.safe_radius(robot[:, 6:7], obs[..., 4], cfg.margin)  # (E, R)
    if barriers.is_zone(cfg.barrier):
        scale = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
    else:
        scale = np.zeros(r_safe.shape)
    h, *_, h_dist, _ = barriers.evaluate_xy(cfg.barrier, px, py, vx, vy, r_safe[..., None], cfg.kappa,
                                             scale[..., None])
    levels = np.where(in_range, info.levels[envs], 1.0)
    cvar_true = risk.cvar(h, weights, levels)
    cvar_dist = risk.cvar(h_dist, weights, levels)
    rhs = (1.0 - cfg.gamma) * info.h_k[envs]
    tol = cfg.certify_tol
    holds = (cvar_true - rhs >= -tol * (1.0 + np.abs(rhs))) & (cvar_dist >= -tol)
    _store_certificate(sf, info, envs, cvar_true, cvar_dist, np.all(holds | ~in_range, axis=1))


def _reference(sf, observations, batch, envs, info, info_fields, all_envs) -> tuple[np.ndarray, BatchInfo]:
    """``sf.filter`` for ``envs``, written into ``info``.

    Every field of ``info_fields`` (:func:`~safety_filter.info.write_env`: the decision layer's as ``info``'s
    attributes, the others stacked in ``info.extra``); ``all_envs`` is kept for the callers.
    """
    shared = sf.liveness
    try:
        for i in envs:
            obs_i = {k: np.asarray(v)[i] for k, v in observations.items()}
            sf.liveness = sf.env_liveness(int(i))  # each env keeps its own stall history
            _, finfo = sf.step(obs_i, batch.u_nominal[i])  # calibrated already (SafetyFilter.filter_batch)
            write_env(info, int(i), finfo, info_fields)
    finally:
        sf.liveness = shared
    return info.u_safe.copy(), info


def _linearize(sf: StepFilter, batch: ParsedBatch, u_lin: np.ndarray, samples: np.ndarray) -> dict[str, np.ndarray]:
    """``problem.build_step`` vectorised over the batch (all rows; padded rows are ignored later)."""
    cfg, dyn = sf.config, sf.dynamics
    robot, obs = batch.robot, batch.obstacles
    position, velocity = robot[:, 0:2], robot[:, 2:4]
    ov = obs[..., 2:4]
    r_safe = barriers.safe_radius(robot[:, 6:7], obs[..., 4], cfg.margin)
    if barriers.is_zone(cfg.barrier):
        scale = barriers.zone_scale(ov, cfg.zone_variant, cfg.v_est)
    else:
        scale = np.zeros(r_safe.shape)
    if cfg.h_k_obstacle == "current":
        obst_k = obs[..., 0:2]
    else:
        obst_k = np.einsum("bnl,bnlk->bnk", batch.weights, batch.samples)
    maps = dyn.next_maps(position, velocity)
    bp, bv = maps[1], maps[3]
    p_next = maps[0] + u_lin @ bp.T
    v_next = maps[2] + u_lin @ bv.T
    L = samples.shape[2]
    shape = samples.shape[:2] + (L + 1,)
    px, py = np.empty(shape), np.empty(shape)
    px[..., :L] = p_next[:, None, None, 0] - samples[..., 0]
    py[..., :L] = p_next[:, None, None, 1] - samples[..., 1]
    px[..., L] = position[:, None, 0] - obst_k[..., 0]
    py[..., L] = position[:, None, 1] - obst_k[..., 1]
    col = np.zeros(L + 1, dtype=np.intp)
    col[L] = 1
    vx = np.stack([v_next[:, None, 0] - ov[..., 0], velocity[:, None, 0] - ov[..., 0]], axis=-1)[..., col]
    vy = np.stack([v_next[:, None, 1] - ov[..., 1], velocity[:, None, 1] - ov[..., 1]], axis=-1)[..., col]
    h, hpx, hpy, hvx, hvy, hd, delta = barriers.evaluate_xy(
        cfg.barrier, px, py, vx, vy, r_safe[..., None], cfg.kappa, scale[..., None]
    )
    hpx, hpy, hvx, hvy = hpx[..., :L], hpy[..., :L], hvx[..., :L], hvy[..., :L]
    gx = hpx * bp[0, 0] + hpy * bp[1, 0] + hvx * bv[0, 0] + hvy * bv[1, 0]
    gy = hpx * bp[0, 1] + hpy * bp[1, 1] + hvx * bv[0, 1] + hvy * bv[1, 1]
    if delta is None:
        delta = np.zeros_like(h)
    h_next = h[..., :L]
    a = h_next - gx * u_lin[:, None, None, 0] - gy * u_lin[:, None, None, 1]
    return {
        "a": a, "gx": gx, "gy": gy, "c": (1.0 - cfg.gamma) * h[..., L], "h_k": h[..., L], "delta_k": delta[..., L],
        "h_dist_next": hd[..., :L], "delta_next": delta[..., :L], "r_safe": r_safe,
    }


FUSED = True
"""Use the fused compiled step (:mod:`safety_filter.kernels.step`) for the barrier kinds it knows;
False forces the generic path (numpy linearisation + compiled decision) for every kind."""


@dataclass
class _Decision:
    """Per-env outputs of either compiled path, per-obstacle arrays (B, R) NaN off range."""

    u: np.ndarray
    beta: np.ndarray
    found: np.ndarray
    solves: np.ndarray
    inconclusive: np.ndarray
    levels: np.ndarray
    caps: np.ndarray
    cvar: np.ndarray
    h_k: np.ndarray
    delta: np.ndarray
    r_safe: np.ndarray
    restart_solves: np.ndarray | None  # (B,): solves of the failed restarts; None: restarts not run
    certificate: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """(certified (B,), cvar_true (B, R), cvar_dist (B, R)) of the envs with a solution, from the kernel; or None."""


@dataclass
class _FastResult:
    """What the compiled path hands back to :func:`filter_batch`.

    Attributes:
        info: the batch's info; envs it could not finish are flagged in ``info.reference``.
        fallback_only: (B,) envs whose restarts already failed on the compiled path (only the
            fallback is left to do).
        restart_solves: (B,) solves those restarts took.
        certified: (B,) envs whose certification fields the kernel already wrote.
    """

    info: BatchInfo
    fallback_only: np.ndarray
    restart_solves: np.ndarray
    certified: np.ndarray


def _fast(sf: StepFilter, batch: ParsedBatch, phases: dict[str, float], observations: dict[str, Any]) -> _FastResult:
    """The compiled path for every env; envs it cannot finish are flagged in ``info.reference``.

    See :class:`_FastResult`.
    """
    from .kernels import step as kstep

    cfg = sf.config
    b, rows = batch.in_range.shape
    lo, hi = step_box(sf.dynamics.control_box(batch.robot[:, 2:4]), observations)  # a unicycle's: its heading's box
    lo, hi = np.broadcast_to(lo, (b, 2)), np.broadcast_to(hi, (b, 2))
    u0 = np.minimum(np.maximum(batch.u_nominal, lo), hi)
    policy = sf.risk_policy
    samples, weights = policy.samples(batch.samples, batch.weights)
    fixed = policy.fixed_levels(weights)  # (B, R), None: searched per step
    caps = fixed if fixed is not None else np.full((b, rows), float(cfg.beta_u))
    kind = _search_kind(cfg, fixed is not None)
    derive = policy.adaptive and barriers.is_zone(cfg.barrier) and cfg.derive_beta_bar
    count = batch.in_range.sum(axis=1)
    index = np.argsort(~batch.in_range, axis=1, kind="stable")
    settings = (cfg, kind, derive, caps, index, count, lo, hi, u0, samples, weights)
    if FUSED and cfg.barrier in kstep.BARRIER_CODES:
        dec = _decide_fused(sf, batch, settings, phases)
    else:
        dec = _decide_generic(sf, batch, settings, phases)
    t1 = time.perf_counter()
    info = empty_batch(b, rows)
    info.u_nominal[:] = batch.u_nominal
    info.in_range[:] = batch.in_range
    info.num_in_range[:] = count
    info.levels, info.beta_bar_u_per_obstacle, info.cvar = dec.levels, dec.caps, dec.cvar
    info.h_k, info.delta = dec.h_k, dec.delta
    info.r_safe[batch.in_range] = dec.r_safe[batch.in_range]
    none = count == 0
    u = np.where(none[:, None], u0, dec.u)
    info.u_safe[:] = u
    info.feasible[:] = dec.found | none
    info.intervened[:] = np.max(np.abs(u - u0), axis=1) > 1e-9
    info.status[:] = np.where(none, "no_obstacles", "solved")
    info.num_solves[:] = np.where(none, 0, dec.solves)
    if fixed is not None:
        beta_fixed = policy.reported_beta(np.where(batch.in_range, fixed, np.nan))
        info.beta_k[:] = np.where(none, policy.default_beta, beta_fixed)
        # non-adaptive policies report beta_bar_u = beta_u (their levels are fixed)
        info.beta_bar_u_per_obstacle[batch.in_range] = float(cfg.beta_u)
    else:
        info.beta_k[:] = np.where(none, policy.default_beta, dec.beta)
    bb_max = np.max(np.where(batch.in_range, info.beta_bar_u_per_obstacle, -np.inf), axis=1, initial=-np.inf)
    info.beta_bar_u[:] = np.where(none, float(cfg.beta_u), bb_max)
    info.reference[:] = ~none & (~dec.found | dec.inconclusive)
    certified = np.zeros(b, dtype=bool)
    if dec.certificate is not None:
        certified = ~info.reference & ~none
        envs = np.flatnonzero(certified)
        verdict, cvar_true, cvar_dist = dec.certificate
        _store_certificate(sf, info, envs, cvar_true[envs], cvar_dist[envs], verdict[envs])
    phases["pack"] = time.perf_counter() - t1
    if dec.restart_solves is None:
        return _FastResult(info, np.zeros(b, dtype=bool), np.zeros(b, dtype=np.intp), certified)
    return _FastResult(info, info.reference & ~dec.inconclusive, dec.restart_solves, certified)


def _decide_fused(sf: StepFilter, batch: ParsedBatch, settings: tuple, phases: dict[str, float]) -> _Decision:
    """Linearisation and decision in one compiled loop (:func:`safety_filter.kernels.step.step`)."""
    from .kernels import step as kstep

    t0 = time.perf_counter()
    cfg, kind, derive, caps, index, count, lo, hi, _, samples, weights = settings
    robot, obs = batch.robot, batch.obstacles
    b, rows = batch.in_range.shape
    r_safe = barriers.safe_radius(robot[:, 6:7], obs[..., 4], cfg.margin)
    if barriers.is_zone(cfg.barrier):
        scale = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
    else:
        scale = np.zeros((b, rows))
    if cfg.h_k_obstacle == "current":
        obst_k = obs[..., 0:2]
    else:
        obst_k = np.einsum("bnl,bnlk->bnk", batch.weights, batch.samples)
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    fparams, iparams = _float_params(cfg), _int_params(cfg, kind, derive)
    out_f = np.empty((b, 3))
    out_i = np.zeros((b, 6), dtype=np.intp)
    out_obstacle = np.full((7, b, rows), np.nan)
    c64 = kernels.kernel_array
    t1 = time.perf_counter()
    phases["linearize"] = t1 - t0
    kstep.step(
        c64(robot), c64(obs), c64(index), c64(count), c64(samples), c64(weights), c64(obst_k), c64(r_safe),
        c64(scale, dtype=float), c64(np.broadcast_to(maps.p0, (b, 2))), c64(np.broadcast_to(maps.v0, (b, 2))),
        c64(maps.Bp, dtype=float), c64(maps.Bv, dtype=float), np.concatenate([lo, hi], axis=1), c64(batch.u_nominal),
        c64(caps), fparams, iparams, out_f, out_i, out_obstacle,
    )
    phases["decide"] = time.perf_counter() - t1
    return _Decision(
        u=out_f[:, 0:2], beta=out_f[:, 2], found=out_i[:, 1] != 0, solves=out_i[:, 2], inconclusive=out_i[:, 3] != 0,
        restart_solves=out_i[:, 4],
        levels=out_obstacle[kstep.O_LEVELS], caps=out_obstacle[kstep.O_CAPS], cvar=out_obstacle[kstep.O_CVAR],
        h_k=out_obstacle[kstep.O_H_K], delta=out_obstacle[kstep.O_DELTA], r_safe=r_safe,
        certificate=(out_i[:, 5] != 0, out_obstacle[kstep.O_CVAR_TRUE], out_obstacle[kstep.O_CVAR_DIST]),
    )


def _decide_generic(sf: StepFilter, batch: ParsedBatch, settings: tuple, phases: dict[str, float]) -> _Decision:
    """Numpy linearisation (any barrier kind of ``barriers.evaluate_xy``), then the compiled decision."""
    from .kernels import batch as kbatch

    t0 = time.perf_counter()
    cfg, kind, derive, caps, index, count, lo, hi, u0, samples, weights = settings
    b, rows = batch.in_range.shape
    lin = _linearize(sf, batch, u0, samples)
    out_u = np.empty((b, 2))
    status = np.zeros(b, dtype=np.intp)
    beta = np.zeros(b)
    found = np.zeros(b, dtype=np.bool_)
    solves = np.zeros(b, dtype=np.intp)
    inconclusive = np.zeros(b, dtype=np.bool_)
    levels_c, caps_c, cvar_c = np.empty((b, rows)), np.empty((b, rows)), np.empty((b, rows))
    c64 = kernels.kernel_array
    t1 = time.perf_counter()
    phases["linearize"] = t1 - t0
    kbatch.decide(
        c64(lin["a"]), c64(lin["gx"]), c64(lin["gy"]), c64(weights), c64(lin["c"]), c64(index), c64(count),
        c64(lo), c64(hi), c64(batch.u_nominal), float(cfg.tol), c64(caps), derive, c64(lin["h_dist_next"]),
        c64(lin["delta_next"]), c64(lin["delta_k"]), c64(lin["r_safe"]), float(cfg.beta_u), float(cfg.gamma),
        float(cfg.beta_max), cfg.delta_tail == "lower", cfg.beta_bar_scope == "shared", kind,
        float(cfg.bisection_tol), int(cfg.num_candidates), out_u, status, beta, found, solves, inconclusive,
        levels_c, caps_c, cvar_c,
    )
    phases["decide"] = time.perf_counter() - t1
    # scatter the compacted per-obstacle outputs back to their rows (NaN elsewhere)
    slot = np.arange(rows)[None, :] < count[:, None]
    env_idx = np.repeat(np.arange(b), rows).reshape(b, rows)[slot]
    row_idx = index[slot]
    full = {}
    for name, compact in (("levels", levels_c), ("caps", caps_c), ("cvar", cvar_c)):
        full[name] = np.full((b, rows), np.nan)
        full[name][env_idx, row_idx] = compact[slot]
    for name, key in (("h_k", "h_k"), ("delta", "delta_k")):
        full[name] = np.where(batch.in_range, lin[key], np.nan)
    restart_solves = np.zeros(b, dtype=np.intp) if cfg.linearization_restarts == 0 else None
    return _Decision(u=out_u, beta=beta, found=found, solves=solves, inconclusive=inconclusive,
                     restart_solves=restart_solves, r_safe=lin["r_safe"], **full)


def compiled_supports(sf: StepFilter) -> bool:
    """Whether :func:`compiled_step` serves ``sf``'s single steps (the batch's fused kernel applies)."""
    from .kernels import step as kstep

    cfg = sf.config
    return (kernels.use_compiled() and FUSED and cfg.barrier in kstep.BARRIER_CODES
            and fast_path_supports(cfg, engine_info_fields()))


def compiled_step(sf: StepFilter, model: StepModel) -> tuple[np.ndarray, FilterInfo] | None:
    """One prepared paper-formulation step on the fused compiled kernel (:func:`safety_filter.kernels.step.step`).

    The same kernel as the batch's (here with B = 1 and the in-range rows only), so the answer equals the
    numpy path's to 1e-9 (tested). ``FilterInfo.problem`` is None: the kernel builds no
    :class:`~safety_filter.problem.LinearizedProblem`.

    Args:
        sf: the filter (:func:`compiled_supports` must hold).
        model: the prepared step (at least one obstacle in range).

    Returns:
        ``(u_safe, info)``, or None when the kernel found no feasible control or a solve was inconclusive:
        the caller then runs the reference step (restarts, fallback).
    """
    kstep = kernels.module("step")
    cfg, scene, policy = sf.config, model.scene, sf.risk_policy
    n = scene.num_obstacles
    robot, obstacles = scene.as_batch()
    samples, weights = policy.samples(scene.samples[None], scene.weights[None])
    fixed = policy.fixed_levels(weights)
    fparams, iparams = _single_settings(cfg, policy, fixed is not None)
    if fixed is None:
        caps = np.empty((1, n))
        caps.fill(cfg.beta_u)
    else:
        caps = fixed
    obst_k = (scene.obstacle_position if cfg.h_k_obstacle == "current" else scene.predicted_next)[None]
    maps = sf.dynamics.next_maps(scene.position[None], scene.velocity[None])
    box = np.concatenate([model.lower, model.upper])[None]
    out_f, out_i, out_obstacle = np.empty((1, 3)), np.zeros((1, 6), dtype=np.intp), np.empty((7, 1, n))
    out_obstacle.fill(np.nan)
    c64 = kernels.kernel_array
    kstep.step(
        robot, obstacles, np.arange(n, dtype=np.intp)[None], np.array([n], dtype=np.intp), c64(samples),
        c64(weights), c64(obst_k), c64(model.barrier.r_safe[None], dtype=float),
        c64(np.asarray(model.barrier.scale, dtype=float).reshape(1, n)), c64(np.asarray(maps.p0, dtype=float)),
        c64(np.asarray(maps.v0, dtype=float)), c64(maps.Bp, dtype=float), c64(maps.Bv, dtype=float), box,
        c64(model.u_target[None]), c64(caps), fparams, iparams, out_f, out_i, out_obstacle,
    )
    if not out_i[0, 1] or out_i[0, 3]:
        return None
    u = out_f[0, 0:2].copy()
    # the per-obstacle fields, packed: the kernel's 7 rows, then r_safe, rhs and margin; one scatter to the rows
    per = np.empty((_NUM_PACKED, n))
    per[:7] = out_obstacle[:, 0]
    if fixed is not None:
        per[kstep.O_CAPS] = float(cfg.beta_u)
    per[_P_R_SAFE] = model.barrier.r_safe
    rhs = per[_P_RHS]
    np.multiply(1.0 - cfg.gamma, per[kstep.O_H_K], out=rhs)
    np.subtract(per[kstep.O_CVAR_TRUE], rhs, out=per[_P_MARGIN])
    full = scene.rows_stacked(per)
    levels = per[kstep.O_LEVELS]
    beta_k = float(out_f[0, 2]) if fixed is None else float(policy.reported_beta(levels))
    return u, packed_info(
        full, _PACKED_FIELDS, beta_k=beta_k, beta_bar_u=float(per[kstep.O_CAPS].max()), feasible=True,
        intervened=bool(np.abs(u - model.u_clipped).max() > 1e-9), u_nominal=model.u_nominal, u_safe=u.copy(),
        status="solved", num_solves=int(out_i[0, 2]), solve_time=time.perf_counter() - model.started,
        num_in_range=n, in_range=scene.in_range, certified=bool(out_i[0, 5]), fallback=False,
        liveness_bias=model.liveness_bias,
    )


_PACKED_FIELDS = ("levels", "beta_bar_u_per_obstacle", "cvar", "h_k", "delta", "cvar_true", "cvar_dist", "r_safe",
                  "rhs", "margin")
"""The rows of :func:`compiled_step`'s packed per-obstacle array: the kernel's 7 (``kernels.step.O_*``), then three."""
_P_R_SAFE, _P_RHS, _P_MARGIN = 7, 8, 9
_NUM_PACKED = len(_PACKED_FIELDS)


def _single_settings(cfg: FilterConfig, policy: Any, fixed: bool) -> tuple[np.ndarray, np.ndarray]:
    """The fused kernel's ``(fparams, iparams)`` for ``cfg`` (``fixed``: the policy fixes the levels).

    Cached per config object (configs are frozen; the kernel only reads them).
    """
    key = (id(cfg), fixed)
    cached = _SINGLE_CACHE.get(key)
    if cached is not None and cached[0] is cfg:
        return cached[1]
    kind = _search_kind(cfg, fixed)
    derive = policy.adaptive and barriers.is_zone(cfg.barrier) and cfg.derive_beta_bar
    value = (_float_params(cfg), _int_params(cfg, kind, derive))
    if len(_SINGLE_CACHE) > 256:
        _SINGLE_CACHE.clear()
    _SINGLE_CACHE[key] = (cfg, value)
    return value


_SINGLE_CACHE: dict[tuple[int, bool], tuple[FilterConfig, tuple[np.ndarray, np.ndarray]]] = {}


def _search_kind(cfg: FilterConfig, fixed: bool) -> int:
    """The search kernel's code for ``cfg`` (fixed levels, grid or bisection)."""
    from .kernels import search as ksearch

    if fixed:
        return ksearch.FIXED
    return ksearch.GRID if cfg.adaptive_search == "grid" else ksearch.BISECTION


def _float_params(cfg: FilterConfig) -> np.ndarray:
    """The fused kernel's float parameters (``kernels.step.F_*``)."""
    return np.array([cfg.kappa, cfg.gamma, cfg.tol, cfg.beta_u, cfg.beta_max, cfg.bisection_tol, cfg.certify_tol],
                    dtype=float)


def _int_params(cfg: FilterConfig, kind: int, derive: bool) -> np.ndarray:
    """The fused kernel's integer parameters (``kernels.step.I_*``)."""
    from .kernels import step as kstep

    return np.array([kstep.BARRIER_CODES[cfg.barrier], derive, cfg.delta_tail == "lower",
                     cfg.beta_bar_scope == "shared", kind, cfg.num_candidates, cfg.linearization_restarts,
                     cfg.restart_grid], dtype=np.intp)
