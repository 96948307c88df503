"""The compiled paper engine's whole batch in one call: its inputs, the fused step and the batch's record.

:func:`decide` wraps :func:`safety_filter.kernels.step.step` (which it calls unchanged) with what the engine's
Python glue used to do around it in numpy: the in-range index and count, the safe radii, the
levels' caps, the control box, and after the step the record's columns (the envs without obstacles in range, the
right-hand sides and margins, ``beta_bar_u``, ``intervened``, the pending envs). Every record column is a row of one
of a few output arrays, so :mod:`safety_filter.compiled` packs the :class:`~safety_filter.info.BatchInfo` from views.
The arithmetic is numpy's element-wise arithmetic, operation for operation (records are bit-identical to the numpy
glue's; the equality tests compare the engines field by field). The record columns every entry writes alike are
:func:`record_env`'s, and every entry takes the same first 24 arguments (:func:`decide`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import step as kstep
from .cvar import notice_compilation

notice_compilation()

R_H_K, R_CVAR, R_DELTA, R_R_SAFE, R_LEVELS, R_CAPS, R_RHS, R_CVAR_DIST, R_CVAR_TRUE, R_MARGIN = range(10)
RECORD_ROWS = ("h_k", "cvar", "delta", "r_safe", "levels", "beta_bar_u_per_obstacle", "rhs", "cvar_dist", "cvar_true",
               "margin")
"""The per-obstacle record fields, rows ``R_*`` of :func:`decide`'s ``rec`` (the ``FilterInfo`` order)."""
S_BETA_K, S_BETA_BAR_U, S_SOLVE_TIME, S_VIOLATION = range(4)
B_FEASIBLE, B_INTERVENED, B_CERTIFIED, B_FALLBACK, B_PENDING, B_REFERENCE = range(6)
I_SOLVES, I_IN_RANGE, I_INCONCLUSIVE, I_RESTART_SOLVES = range(4)
C_U_SAFE, C_U_NOMINAL, C_LIVENESS_BIAS = range(3)
SCALAR_ROWS = ("beta_k", "beta_bar_u", "solve_time", "violation")
FLAG_ROWS = ("feasible", "intervened", "certified", "fallback")
INT_ROWS = ("num_solves", "num_in_range")
CONTROL_ROWS = ("u_safe", "u_nominal", "liveness_bias")
"""The record fields of the rows of :func:`decide`'s ``scal`` (``S_*``), ``flags`` (``B_*``, the first four),
``ints`` (``I_*``, the first two) and ``ctl`` (``C_*``)."""
P_MARGIN, P_DEFAULT_BETA, P_DT, P_RADIUS_FACTOR = range(4)
"""``pparams``: the safe radii's margin [m], the policy's ``beta_k`` without obstacles, the time step [s] (the
nominal prediction of :data:`NOW_NOMINAL`), and the factor on the safe radii (``sqrt(distance_inflation)`` for the
distance barrier, else 1)."""
M_SCALE, M_OBSTACLE_NOW = range(2)
SCALE_ZERO, SCALE_ONE, SCALE_GIVEN = range(3)
"""The zone scales: zeros (not a zone barrier), ones (the "relative" variant), given (computed in numpy)."""
NOW_PREDICTED, NOW_CURRENT, NOW_NOMINAL = range(3)
"""The obstacle position in ``h_k`` (``FilterConfig.h_k_obstacle``, ``h_k_center``): the samples' weighted mean, the
observed position, or the noise-free prediction ``p_o + dt v_o``."""


@numba.njit(cache=True)
def _nan_max(a: float, b: float) -> float:
    """``np.maximum(a, b)`` (NaN propagates; of two zeros the first)."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a >= b else b


@numba.njit(cache=True)
def clip(x: float, lo: float, hi: float) -> float:
    """``np.minimum(np.maximum(x, lo), hi)`` of finite floats (of two equal zeros the second, as numpy)."""
    y = x if x > lo else lo
    return y if y < hi else hi


@numba.njit(cache=True)
def _obstacle_now(obs, parsed_samples, parsed_weights, mode, dt):
    """The obstacle positions in ``h_k``, (B, R, 2): the observed ones, ``p_o + dt v_o`` or the samples' mean."""
    nb, rows, L = parsed_weights.shape
    out = np.empty((nb, rows, 2))
    for b in range(nb):
        for r in range(rows):
            if mode == NOW_CURRENT:
                out[b, r, 0], out[b, r, 1] = obs[b, r, 0], obs[b, r, 1]
                continue
            if mode == NOW_NOMINAL:  # scene.obstacle_position + dt * scene.obstacle_velocity
                out[b, r, 0], out[b, r, 1] = obs[b, r, 0] + dt * obs[b, r, 2], obs[b, r, 1] + dt * obs[b, r, 3]
                continue
            for k in range(2):  # np.einsum("bnl,bnlk->bnk", ...): one sum per entry, in sample order
                acc = 0.0
                for j in range(L):
                    acc += parsed_weights[b, r, j] * parsed_samples[b, r, j, k]
                out[b, r, k] = acc
    return out


@numba.njit(cache=True)
def in_range_first(in_range):
    """Per env, the rows in range first (a stable argsort of ``~in_range``), (B, rows), and their count, (B,)."""
    nb, rows = in_range.shape
    index = np.empty((nb, rows), dtype=np.intp)
    count = np.empty(nb, dtype=np.intp)
    for b in range(nb):
        n = 0
        for r in range(rows):
            if in_range[b, r]:
                index[b, n] = r
                n += 1
        count[b] = n
        for r in range(rows):
            if not in_range[b, r]:
                index[b, n] = r
                n += 1
    return index, count


@numba.njit(cache=True)
def safe_radii(robot, obs, margin):
    """Per env and row: robot radius + obstacle radius + margin (``barriers.safe_radius``), (B, rows) [m]."""
    nb, rows = obs.shape[0], obs.shape[1]
    r_safe = np.empty((nb, rows))
    for b in range(nb):
        for r in range(rows):
            r_safe[b, r] = robot[b, 6] + obs[b, r, 4] + margin
    return r_safe


@numba.njit(cache=True)
def _rows(robot, obs, in_range, fixed, use_fixed, beta_u, margin, factor):
    """Per env: the in-range rows first, their count (:func:`in_range_first`), safe radii (times ``factor``), caps."""
    index, count = in_range_first(in_range)
    r_safe = safe_radii(robot, obs, margin)
    caps = np.empty(in_range.shape)
    for b in range(in_range.shape[0]):
        for r in range(in_range.shape[1]):
            r_safe[b, r] = r_safe[b, r] * factor  # factor 1: the radius itself, bit for bit
            caps[b, r] = fixed[b, r] if use_fixed else beta_u
    return index, count, r_safe, caps


@numba.njit(cache=True)
def record_env(b, count, in_range, lower, upper, u_target, u_nominal, bias, out_f, found, certified, pending,
               fallback, solves, inconclusive, restart_solves, beta_u, bb, default_beta, scal, flags, ints, ctl,
               in_range_out):
    """Env ``b``'s record columns every entry writes alike; 1 without obstacles in range, else 0.

    ``out_f``: the step kernel's float outputs (B, >= 3), ``u_safe`` then ``beta_k``; ``found`` .. ``restart_solves``
    the step's outcome (the flags and counts of :data:`FLAG_ROWS`, ``B_PENDING``, ``I_*``); ``bb``: the largest
    cap of the env's in-range rows (``beta_bar_u``, NaN: none). Without obstacles in range the step is the clipped
    biased nominal at ``default_beta``. ``intervened`` compares ``u_safe`` with the clipped nominal.
    """
    empty = count[b] == 0
    if empty:
        us0 = clip(u_target[b, 0], lower[b, 0], upper[b, 0])
        us1 = clip(u_target[b, 1], lower[b, 1], upper[b, 1])
    else:
        us0, us1 = out_f[b, 0], out_f[b, 1]
    c0 = clip(u_nominal[b, 0], lower[b, 0], upper[b, 0])
    c1 = clip(u_nominal[b, 1], lower[b, 1], upper[b, 1])
    ctl[C_U_SAFE, b, 0], ctl[C_U_SAFE, b, 1] = us0, us1
    ctl[C_U_NOMINAL, b, 0], ctl[C_U_NOMINAL, b, 1] = u_nominal[b, 0], u_nominal[b, 1]
    ctl[C_LIVENESS_BIAS, b, 0], ctl[C_LIVENESS_BIAS, b, 1] = bias[b, 0], bias[b, 1]
    scal[S_BETA_K, b] = default_beta if empty else out_f[b, 2]
    scal[S_BETA_BAR_U, b] = beta_u if empty else bb
    scal[S_SOLVE_TIME, b] = 0.0
    scal[S_VIOLATION, b] = 0.0
    flags[B_FEASIBLE, b] = found or empty
    flags[B_INTERVENED, b] = _nan_max(abs(us0 - c0), abs(us1 - c1)) > 1e-9
    flags[B_CERTIFIED, b] = certified or empty
    flags[B_FALLBACK, b] = fallback and not empty
    flags[B_PENDING, b] = pending and not empty
    flags[B_REFERENCE, b] = False
    ints[I_SOLVES, b] = 0 if empty else solves
    ints[I_IN_RANGE, b] = count[b]
    ints[I_INCONCLUSIVE, b] = inconclusive
    ints[I_RESTART_SOLVES, b] = restart_solves
    for r in range(in_range.shape[1]):
        in_range_out[b, r] = in_range[b, r]
    return 1 if empty else 0


@numba.njit(cache=True)
def fmax(bb, cap):
    """One step of ``np.fmax.reduce``: the larger of ``bb`` and ``cap``, a NaN ignored."""
    if not math.isnan(cap) and (math.isnan(bb) or cap > bb):
        return cap
    return bb


@numba.njit(cache=True)
def _record_env(b, count, in_range, r_safe, lower, upper, u_target, u_nominal, bias, use_fixed, beta_u, gamma,
                default_beta, out_f, out_i, out_o, rec, scal, flags, ints, ctl, in_range_out):
    """Env ``b``'s record columns from the step kernel's outputs (see :func:`decide`); 1 without obstacles, else 0."""
    found = out_i[b, 1] != 0
    bb = math.nan
    for r in range(in_range.shape[1]):
        inside = in_range[b, r]
        cap = beta_u if use_fixed and inside else out_o[kstep.O_CAPS, b, r]  # non-adaptive: beta_bar_u = beta_u
        bb = fmax(bb, cap)
        h_k = out_o[kstep.O_H_K, b, r]
        rhs = (1.0 - gamma) * h_k
        cvar_true = out_o[kstep.O_CVAR_TRUE, b, r]
        rec[R_H_K, b, r] = h_k
        rec[R_CVAR, b, r] = out_o[kstep.O_CVAR, b, r]
        rec[R_DELTA, b, r] = out_o[kstep.O_DELTA, b, r]
        rec[R_R_SAFE, b, r] = r_safe[b, r] if inside else math.nan
        rec[R_LEVELS, b, r] = out_o[kstep.O_LEVELS, b, r]
        rec[R_CAPS, b, r] = cap
        rec[R_RHS, b, r] = rhs
        rec[R_CVAR_DIST, b, r] = out_o[kstep.O_CVAR_DIST, b, r]
        rec[R_CVAR_TRUE, b, r] = cvar_true
        rec[R_MARGIN, b, r] = cvar_true - rhs
    return record_env(b, count, in_range, lower, upper, u_target, u_nominal, bias, out_f, found, out_i[b, 5] != 0,
                      not (found and out_i[b, 3] == 0), not found, out_i[b, 2], out_i[b, 3], out_i[b, 4], beta_u, bb,
                      default_beta, scal, flags, ints, ctl, in_range_out)


@numba.njit(cache=True)
def box_and_scale(lower, upper, scale, scale_mode, rows):
    """The step kernels' box and zone scales, shared by both engine entries.

    Returns:
        ``(box, scale)``: the box (B, 4) ``lo0, lo1, hi0, hi1`` of ``lower``, ``upper`` (B, 2), and the zone scales
        (B, rows): ``scale`` itself where ``scale_mode`` is :data:`SCALE_GIVEN`, else zeros (:data:`SCALE_ZERO`) or
        ones (:data:`SCALE_ONE`).
    """
    nb = lower.shape[0]
    if scale_mode != SCALE_GIVEN:
        scale = np.full((nb, rows), 0.0 if scale_mode == SCALE_ZERO else 1.0)
    box = np.empty((nb, 4))
    for b in range(nb):
        box[b, 0], box[b, 1], box[b, 2], box[b, 3] = lower[b, 0], lower[b, 1], upper[b, 0], upper[b, 1]
    return box, scale


@numba.njit(cache=True)
def step_arguments(robot, obs, in_range, parsed_samples, parsed_weights, samples, weights, scale, p0, v0, bp, bv, lower,
                   upper, u_target, fixed, use_fixed, fparams, iparams, pparams, modes):
    """The arguments :func:`decide` hands :func:`safety_filter.kernels.step.step`, in its order (21 of them).

    The arguments are :func:`decide`'s of the same names. Built here: the obstacle positions in ``h_k`` (B, R, 2),
    the zone scales (B, R), the in-range index (B, R) and count (B,), the safe radii and the levels' caps (B, R),
    the box (B, 4) and the fresh outputs ``out_f`` (B, 3), ``out_i`` (B, 6) and ``out_obstacle`` (7, B, R) (NaN).
    """
    nb, rows = in_range.shape
    obst_k = _obstacle_now(obs, parsed_samples, parsed_weights, modes[M_OBSTACLE_NOW], pparams[P_DT])
    box, scale = box_and_scale(lower, upper, scale, modes[M_SCALE], rows)
    index, count, r_safe, caps = _rows(robot, obs, in_range, fixed, use_fixed, fparams[kstep.F_BETA_U],
                                       pparams[P_MARGIN], pparams[P_RADIUS_FACTOR])
    out_f = np.empty((nb, 3))
    out_i = np.zeros((nb, 6), dtype=np.intp)
    out_o = np.full((7, nb, rows), np.nan)
    return (robot, obs, index, count, samples, weights, obst_k, r_safe, scale, p0, v0, bp, bv, box, u_target, caps,
            fparams, iparams, out_f, out_i, out_o)


@numba.njit(cache=True)
def decide(robot, obs, in_range, parsed_samples, parsed_weights, scale, p0, v0, bp, bv, lower, upper, u_target,
           u_nominal, bias, fparams, iparams, pparams, modes, scal, flags, ints, ctl, in_range_out, samples, weights,
           fixed, use_fixed, rec):
    """The fused step on every env and the batch's record columns; returns the number of envs without obstacles.

    Arguments (B envs, R rows, L samples; float64 unless said), the first 24 in every entry's order
    (:func:`safety_filter.kernels.sound_entry.decide`'s too):

    * the parsed batch: ``robot`` (B, 7), ``obs`` (B, R, 5), ``in_range`` (B, R) bool, ``parsed_samples``
      (B, R, L, 2), ``parsed_weights`` (B, R, L) normalised;
    * ``scale``: the zone scales (B, R) where ``modes[M_SCALE]`` is :data:`SCALE_GIVEN` (else not read);
    * the next-state maps ``p0``, ``v0`` (B, 2), ``bp``, ``bv`` (2, 2); the box ``lower``, ``upper`` (B, 2); the
      biased nominal ``u_target``, the clipped nominal ``u_nominal`` and the liveness ``bias`` (B, 2);
    * ``fparams``, ``iparams``: :func:`safety_filter.kernels.step.step`'s parameters; ``pparams`` (``P_*``): the
      safe radii's margin [m], the policy's ``beta_k`` without obstacles, the time step [s] and the safe radii's
      factor; ``modes`` (``M_*``): the zone scales (:data:`SCALE_ZERO`, :data:`SCALE_ONE`, :data:`SCALE_GIVEN`) and
      the obstacle position in ``h_k`` (:data:`NOW_PREDICTED`: the weighted mean of the parsed samples, summed as
      ``np.einsum`` sums them; :data:`NOW_CURRENT`: the observed one; :data:`NOW_NOMINAL`: ``p_o + dt v_o``);
    * outputs ``scal`` (4, B) (``S_*``); ``flags`` (6, B) bool (``B_*``); ``ints`` (4, B) int (``I_*``); ``ctl``
      (3, B, 2) (``C_*``); ``in_range_out`` (B, R) bool, a copy of ``in_range``;
    * this entry's own: the risk policy's ``samples`` (B, R, L', 2) and ``weights`` (B, R, L'), and its ``fixed``
      levels (B, R) where ``use_fixed`` (else not read); the output ``rec`` (10, B, R), the rows
      :data:`RECORD_ROWS` (NaN off range).
    """
    nb = in_range.shape[0]
    beta_u, gamma = fparams[kstep.F_BETA_U], fparams[kstep.F_GAMMA]
    args = step_arguments(robot, obs, in_range, parsed_samples, parsed_weights, samples, weights, scale, p0, v0, bp, bv,
                          lower, upper, u_target, fixed, use_fixed, fparams, iparams, pparams, modes)
    kstep.step(*args)
    count, r_safe, out_f, out_i, out_o = args[3], args[7], args[18], args[19], args[20]
    none = 0
    for b in range(nb):
        none += _record_env(b, count, in_range, r_safe, lower, upper, u_target, u_nominal, bias, use_fixed, beta_u,
                            gamma, pparams[P_DEFAULT_BETA], out_f, out_i, out_o, rec, scal, flags, ints, ctl,
                            in_range_out)
    return none


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    B, R, L = 1, 1, 2
    f2 = np.ones((B, R))
    samples, weights = np.zeros((B, R, L, 2)), np.full((B, R, L), 0.5)
    decide(np.ones((B, 7)), np.ones((B, R, 5)), np.ones((B, R), dtype=np.bool_), samples, weights, f2,
           np.zeros((B, 2)), np.zeros((B, 2)), np.eye(2), np.eye(2), -np.ones((B, 2)), np.ones((B, 2)),
           np.zeros((B, 2)), np.zeros((B, 2)), np.zeros((B, 2)),
           np.array([10.0, 0.1, 1e-9, 0.5, 0.99, 1e-3, 1e-6, 0.0]),
           np.array([2, 1, 1, 0, 0, 10, 2, 3], dtype=np.intp), np.array([0.0, 0.5, 0.1, 1.0]),
           np.array([SCALE_ONE, NOW_PREDICTED], dtype=np.intp), np.empty((4, B)), np.empty((6, B), dtype=np.bool_),
           np.empty((4, B), dtype=np.intp), np.empty((3, B, 2)), np.empty((B, R), dtype=np.bool_), samples, weights,
           f2 * 0.5, False, np.empty((10, B, R)))
