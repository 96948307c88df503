"""The compiled engine of the paper formulation: a batch of prepared steps in one fused kernel.

:func:`decide` (called by :mod:`safety_filter.engines`, which serves a single step as a batch of one) runs
:func:`safety_filter.kernels.step.step` on every env of an :class:`~safety_filter.step_model.EngineBatch`: per env it
linearises ``h_{k+1}`` about the clipped nominal control, derives ``beta_bar_u``, searches the risk level with the
exact solver, runs the linearisation restarts when no level is feasible, and certifies the solution. It serves the
barrier kinds of :data:`safety_filter.kernels.step.BARRIER_CODES` (:func:`accepts`; the fields it implements are
declared in :class:`~safety_filter.config.FilterConfig`).

Envs the kernel does not finish are handed back as pending (:class:`~safety_filter.step_model.Decided`), with their
finish: where the restarts already failed in the kernel only the fallback is left, and failed restarts change
nothing but the solve count, so the reference step runs without them and the kernel's restart solves are added;
an inconclusive solve runs the whole reference step.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import barriers, kernels
from .config import FilterConfig
from .info import STATUS_DTYPE, BatchInfo, FilterInfo
from .step_model import Decided, EngineBatch, StepFilter, StepModel, per_env

__all__ = ["STATUS", "accepts", "decide"]

STATUS = ("solved", "infeasible", "max_iterations", "no_obstacles")
"""Statuses the compiled path can report (the reference path may report others)."""


def accepts(config: FilterConfig) -> bool:
    """Whether the kernel knows ``config``'s barrier (the value check beyond the field declarations)."""
    return config.barrier in kernels.module("step").BARRIER_CODES


def decide(sf: StepFilter, data: EngineBatch) -> Decided:
    """The fused kernel on every env of ``data``; see the module docstring.

    Returns:
        The envs the kernel finished (and those without obstacles in range) in ``info``, the others pending.
    """
    t0 = time.perf_counter()
    cfg = sf.config
    parsed = data.parsed
    b, rows = parsed.in_range.shape
    lo, hi = data.lower, data.upper
    u0 = np.minimum(np.maximum(data.u_target, lo), hi)
    policy = sf.risk_policy
    samples, weights = policy.samples(parsed.samples, parsed.weights)
    fixed = policy.fixed_levels(weights)  # (B, R), None: searched per step
    if fixed is None:
        caps = np.empty((b, rows))
        caps.fill(cfg.beta_u)
    else:
        caps = fixed
    count = parsed.in_range.sum(axis=1)
    index = np.argsort(~parsed.in_range, axis=1, kind="stable")
    dec = _decide_fused(sf, data, fixed is not None, caps, index, count, samples, weights)
    t1 = time.perf_counter()
    in_range = parsed.in_range
    none = count == 0
    some_none = bool(none.any())
    u, found, solves, beta_k = dec.u, dec.found, dec.solves, dec.beta
    if some_none:  # envs without obstacles in range: the clipped nominal, certified
        u, found = np.where(none[:, None], u0, u), found | none
        solves, beta_k = np.where(none, 0, solves), np.where(none, policy.default_beta, beta_k)
    caps = dec.caps
    if fixed is not None:  # non-adaptive policies report their beta, and beta_bar_u = beta_u
        beta_k = np.where(none, policy.default_beta, policy.reported_beta(np.where(in_range, fixed, np.nan)))
        caps = np.where(in_range, float(cfg.beta_u), caps)
    bb_max = np.fmax.reduce(caps, axis=1)  # NaN off range (and on envs without obstacles, replaced below)
    status = _statuses(b)
    verdict, cvar_true, cvar_dist = dec.certificate
    if some_none:
        bb_max = np.where(none, float(cfg.beta_u), bb_max)
        status[none] = "no_obstacles"
        verdict = verdict | none
    rhs = (1.0 - cfg.gamma) * dec.h_k  # NaN off range, as the kernel's per-row outputs
    certificate = {"certified": verdict, "fallback": ~found, "rhs": rhs, "cvar_dist": cvar_dist,
                   "cvar_true": cvar_true, "margin": cvar_true - rhs, "liveness_bias": np.zeros((b, 2))}
    info = BatchInfo(
        beta_k=beta_k, beta_bar_u=bb_max, feasible=found, intervened=np.abs(u - u0).max(axis=1) > 1e-9,
        u_nominal=parsed.u_nominal.copy(), u_safe=u, status=status, num_solves=solves, solve_time=np.zeros(b),
        num_in_range=count, in_range=in_range.copy(), h_k=dec.h_k, cvar=dec.cvar, delta=dec.delta,
        r_safe=np.where(in_range, dec.r_safe, np.nan), levels=dec.levels, beta_bar_u_per_obstacle=caps,
        violation=np.zeros(b), reference=np.zeros(b, bool), extra=certificate,
    )
    pending = ~(dec.found & ~dec.inconclusive)
    if some_none:
        pending &= ~none
    info.phase_time.update({"decide": t1 - t0, "pack": time.perf_counter() - t1})
    inconclusive, restart_solves = dec.inconclusive, dec.restart_solves

    def finish(i: int, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
        if inconclusive[i]:
            return sf.decide_reference(model)
        u_i, finfo = _without_restarts(sf).decide_reference(model)
        finfo.num_solves += int(restart_solves[i])
        return u_i, finfo

    return Decided(info, pending, finish, _no_problem)


@functools.cache
def _status_template(b: int) -> np.ndarray:
    """``b`` statuses "solved" (read-only; :func:`_statuses` copies it)."""
    out = np.full(b, "solved", dtype=STATUS_DTYPE)
    out.flags.writeable = False
    return out


def _statuses(b: int) -> np.ndarray:
    """A status column of ``b`` envs, every entry "solved"."""
    return _status_template(b).copy()


def _no_problem(i: int) -> None:
    """The kernel builds no linearised problem (``FilterInfo.problem`` is None)."""
    return None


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


@dataclass
class _Decision:
    """Per-env outputs of the kernel, per-obstacle arrays (B, R) NaN off range."""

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
    restart_solves: np.ndarray  # (B,): solves of the failed restarts
    certificate: tuple[np.ndarray, np.ndarray, np.ndarray]
    """(certified (B,), cvar_true (B, R), cvar_dist (B, R)) of the envs with a solution."""


def _decide_fused(sf: StepFilter, data: EngineBatch, fixed: bool, caps: np.ndarray, index: np.ndarray,
                  count: np.ndarray, samples: np.ndarray, weights: np.ndarray) -> _Decision:
    """Linearisation, decision and certification in one compiled loop (:func:`safety_filter.kernels.step.step`)."""
    kstep = kernels.module("step")
    cfg, parsed = sf.config, data.parsed
    robot, obs = parsed.robot, parsed.obstacles
    b, rows = parsed.in_range.shape
    r_safe = barriers.safe_radius(robot[:, 6:7], obs[..., 4], cfg.margin)
    if barriers.is_zone(cfg.barrier):
        scale = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
    else:
        scale = np.zeros((b, rows))
    if cfg.h_k_obstacle == "current":
        obst_k = obs[..., 0:2]
    else:
        obst_k = np.einsum("bnl,bnlk->bnk", parsed.weights, parsed.samples)
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    fparams, iparams = _settings(cfg, sf.risk_policy, fixed)
    out_f = np.empty((b, 3))
    out_i = np.zeros((b, 6), dtype=np.intp)
    out_obstacle = np.empty((7, b, rows))
    out_obstacle.fill(np.nan)
    c64 = kernels.kernel_array
    kstep.step(
        c64(robot), c64(obs), c64(index), c64(count), c64(samples), c64(weights), c64(obst_k), c64(r_safe),
        c64(scale, dtype=float), c64(per_env(maps.p0, b)), c64(per_env(maps.v0, b)),
        c64(maps.Bp, dtype=float), c64(maps.Bv, dtype=float), np.concatenate([data.lower, data.upper], axis=1),
        c64(data.u_target), c64(caps), fparams, iparams, out_f, out_i, out_obstacle,
    )
    return _Decision(
        u=out_f[:, 0:2], beta=out_f[:, 2], found=out_i[:, 1] != 0, solves=out_i[:, 2], inconclusive=out_i[:, 3] != 0,
        restart_solves=out_i[:, 4],
        levels=out_obstacle[kstep.O_LEVELS], caps=out_obstacle[kstep.O_CAPS], cvar=out_obstacle[kstep.O_CVAR],
        h_k=out_obstacle[kstep.O_H_K], delta=out_obstacle[kstep.O_DELTA], r_safe=r_safe,
        certificate=(out_i[:, 5] != 0, out_obstacle[kstep.O_CVAR_TRUE], out_obstacle[kstep.O_CVAR_DIST]),
    )


def _settings(cfg: FilterConfig, policy: Any, fixed: bool) -> tuple[np.ndarray, np.ndarray]:
    """The fused kernel's ``(fparams, iparams)`` for ``cfg`` (``fixed``: the policy fixes the levels).

    Cached per config object (configs are frozen; the kernel only reads them).
    """
    key = (id(cfg), fixed)
    cached = _SETTINGS_CACHE.get(key)
    if cached is not None and cached[0] is cfg:
        return cached[1]
    kind = _search_kind(cfg, fixed)
    derive = policy.adaptive and barriers.is_zone(cfg.barrier) and cfg.derive_beta_bar
    value = (_float_params(cfg), _int_params(cfg, kind, derive))
    if len(_SETTINGS_CACHE) > 256:
        _SETTINGS_CACHE.clear()
    _SETTINGS_CACHE[key] = (cfg, value)
    return value


_SETTINGS_CACHE: dict[tuple[int, bool], tuple[FilterConfig, tuple[np.ndarray, np.ndarray]]] = {}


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
