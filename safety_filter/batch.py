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
from collections.abc import Callable
from typing import Any

import numpy as np

from . import barriers, kernels
from .config import FilterConfig
from .info import STATUS_DTYPE, BatchInfo, FilterInfo, group_record, packed_batch
from .risk_policy import derives_beta_bar, risk_policy
from .step_model import Decided, EngineBatch, StepFilter, StepModel, identity_cache, per_env

__all__ = ["accepts", "decide", "kernel_record", "scale_mode"]


def accepts(config: FilterConfig) -> bool:
    """Whether the kernel knows ``config``'s barrier (the value check beyond the field declarations)."""
    return config.barrier in kernels.module("step").BARRIER_CODES


def decide(sf: StepFilter, data: EngineBatch) -> Decided:
    """The fused kernel on every env of ``data``; see the module docstring.

    The kernel's entry :func:`safety_filter.kernels.paper.decide` also writes the batch's record columns; the
    :class:`BatchInfo` holds views of its few output arrays.

    Returns:
        The envs the kernel finished (and those without obstacles in range) in ``info``, the others pending.
    """
    t0 = time.perf_counter()
    kpaper = kernels.module("paper")
    cfg = sf.config
    parsed = data.parsed
    b, rows = parsed.in_range.shape
    policy = sf.risk_policy
    samples, weights = policy.samples(parsed.samples, parsed.weights)
    fixed = policy.fixed_levels(weights)  # (B, R), None: searched per step
    robot, obs = parsed.robot, parsed.obstacles
    fparams, iparams, pparams, modes = _settings(cfg, fixed is not None, float(sf.dynamics.dt))
    scale = _NO_LEVELS
    if modes[kpaper.M_SCALE] == kpaper.SCALE_GIVEN:
        scale = kernels.kernel_array(barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est), dtype=float)
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    rec = np.empty((len(kpaper.RECORD_ROWS), b, rows))
    scal = np.empty((4, b))
    flags = np.empty((6, b), dtype=bool)
    ints = np.empty((4, b), dtype=np.int64)
    ctl = np.empty((3, b, 2))
    in_range = np.empty((b, rows), dtype=bool)
    c64 = kernels.kernel_array
    p_samples, p_weights = c64(parsed.samples, dtype=float), c64(parsed.weights, dtype=float)
    none = kpaper.decide(
        c64(robot, dtype=float), c64(obs, dtype=float), c64(parsed.in_range, dtype=bool), p_samples, p_weights,
        p_samples if samples is parsed.samples else c64(samples, dtype=float),
        p_weights if weights is parsed.weights else c64(weights, dtype=float), scale,
        c64(per_env(maps.p0, b), dtype=float), c64(per_env(maps.v0, b), dtype=float), c64(maps.Bp, dtype=float),
        c64(maps.Bv, dtype=float), c64(data.lower, dtype=float), c64(data.upper, dtype=float),
        c64(data.u_target, dtype=float), c64(parsed.u_nominal, dtype=float),
        _NO_LEVELS if fixed is None else c64(fixed, dtype=float), fixed is not None, fparams, iparams, pparams, modes,
        rec, scal, flags, ints, ctl, in_range,
    )
    t1 = time.perf_counter()
    status = _statuses(b)
    if none:
        status[ints[kpaper.I_IN_RANGE] == 0] = "no_obstacles"
    if fixed is not None:  # non-adaptive policies report their beta
        scal[kpaper.S_BETA_K] = np.where(ints[kpaper.I_IN_RANGE] == 0, policy.default_beta,
                                         policy.reported_beta(np.where(in_range, fixed, np.nan)))
    build, env = kernel_record(kpaper.RECORD_ROWS, rec, (scal, flags, ints, ctl, in_range), status, t1 - t0)
    pending = flags[kpaper.B_PENDING]
    inconclusive, restart_solves = ints[kpaper.I_INCONCLUSIVE], ints[kpaper.I_RESTART_SOLVES]

    def finish(i: int, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
        if inconclusive[i]:
            return sf.decide_reference(model)
        u_i, finfo = _without_restarts(sf).decide_reference(model)
        finfo.num_solves += int(restart_solves[i])
        return u_i, finfo

    return Decided(pending, finish, _no_problem, build, env)


_NO_LEVELS = np.zeros((1, 1))
"""The kernel's ``fixed`` (``scale``) argument where the policy searches its level (the kernel knows the scales)."""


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


@identity_cache
def _without_restarts(sf: StepFilter) -> StepFilter:
    """``sf`` with ``linearization_restarts = 0`` (same dynamics), cached per filter."""
    return type(sf)(sf.config.replace(linearization_restarts=0), sf.dynamics)


@identity_cache
def _settings(cfg: FilterConfig, fixed: bool, dt: float) -> tuple[np.ndarray, ...]:
    """The kernel's ``(fparams, iparams, pparams, modes)`` for ``cfg`` (``fixed``: the policy fixes the levels).

    ``dt``: the robot model's time step [s]. Cached per config object and ``dt`` (configs are frozen; the kernel
    only reads them).
    """
    kind = _search_kind(cfg, fixed)
    derive = derives_beta_bar(cfg)
    kpaper = kernels.module("paper")
    if cfg.h_k_obstacle == "current":
        now = kpaper.NOW_CURRENT
    else:  # SafetyFilter._h_k_obstacle
        now = kpaper.NOW_NOMINAL if cfg.h_k_center == "nominal" else kpaper.NOW_PREDICTED
    factor = barriers.radius_factor(cfg.barrier, cfg.distance_inflation)  # as SafetyFilter._barrier_model
    return (_float_params(cfg), _int_params(cfg, kind, derive),
            np.array([cfg.margin, risk_policy(cfg).default_beta, dt, factor], dtype=float),
            np.array([scale_mode(cfg), now], dtype=np.intp))


def scale_mode(cfg: FilterConfig) -> int:
    """The compiled entries' zone-scale mode of ``cfg`` (``kernels.paper.SCALE_*``, as ``barriers.zone_scale``)."""
    kpaper = kernels.module("paper")
    if not barriers.is_zone(cfg.barrier):
        return kpaper.SCALE_ZERO
    return kpaper.SCALE_ONE if cfg.zone_variant == "relative" else kpaper.SCALE_GIVEN


def _search_kind(cfg: FilterConfig, fixed: bool) -> int:
    """The search kernel's code for ``cfg`` (fixed levels, grid or bisection)."""
    from .kernels import search as ksearch

    if fixed:
        return ksearch.FIXED
    return ksearch.GRID if cfg.adaptive_search == "grid" else ksearch.BISECTION


def _float_params(cfg: FilterConfig) -> np.ndarray:
    """The fused kernel's float parameters (``kernels.step.F_*``)."""
    return np.array([cfg.kappa, cfg.gamma, cfg.tol, cfg.beta_u, cfg.beta_max, cfg.bisection_tol, cfg.certify_tol,
                     cfg.beta_min], dtype=float)


def _int_params(cfg: FilterConfig, kind: int, derive: bool) -> np.ndarray:
    """The fused kernel's integer parameters (``kernels.step.I_*``)."""
    from .kernels import step as kstep

    return np.array([kstep.BARRIER_CODES[cfg.barrier], derive, cfg.delta_tail == "lower",
                     cfg.beta_bar_scope == "shared", kind, cfg.num_candidates, cfg.linearization_restarts,
                     cfg.restart_grid], dtype=np.intp)


def kernel_record(record_rows: tuple[str, ...], obstacle: np.ndarray, record: tuple[np.ndarray, ...],
                  status: np.ndarray, decide_time: float) -> tuple[Callable[[], BatchInfo], Callable[[int], Any]]:
    """The records of a compiled engine entry's outputs: ``(build, env)`` of :class:`~safety_filter.step_model.Decided`.

    ``build()``: the batch's :class:`BatchInfo`, its columns views of the outputs, packed once (its ``phase_time``
    "decide" is ``decide_time`` [s], "pack" its own time); ``env(i)``: env i's ``FilterInfo`` read from the outputs
    directly (:func:`~safety_filter.info.group_record`, the same record; a :class:`FilterInfo`).

    Args:
        record_rows: the names of ``obstacle``'s rows (the entry's ``RECORD_ROWS``).
        obstacle: (R, B, rows) per-obstacle record columns.
        record: the entry's ``scal`` (4, B), ``flags`` (6, B), ``ints`` (>= 2, B), ``ctl`` (3, B, 2) and
            ``in_range`` (B, rows), indexed by :mod:`safety_filter.kernels.paper`'s row constants.
        status: (B,) status names.
        decide_time: the entry's time [s].
    """
    kpaper = kernels.module("paper")
    scal, flags, ints, ctl, in_range = record
    groups = ((obstacle, record_rows), (scal, kpaper.SCALAR_ROWS), (flags[:4], kpaper.FLAG_ROWS),
              (ints[:2], kpaper.INT_ROWS), (ctl, kpaper.CONTROL_ROWS), (in_range[None], _IN_RANGE),
              (status[None], _STATUS))
    reference = flags[kpaper.B_REFERENCE]

    def build() -> BatchInfo:
        t0 = time.perf_counter()
        info = packed_batch(groups, reference)
        info.phase_time.update({"decide": decide_time, "pack": time.perf_counter() - t0})
        return info

    return build, functools.partial(group_record, groups)


_IN_RANGE, _STATUS = ("in_range",), ("status",)
"""The names of the one-row groups of :func:`kernel_record` (the column as a block of one row)."""
