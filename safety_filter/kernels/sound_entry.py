"""The compiled sound engine's whole batch in one call: its inputs, the sound step and the batch's record.

:func:`decide` wraps :func:`safety_filter.kernels.sound.step` (called unchanged) with what
:func:`safety_filter.sound_compiled.run_kernel` and its record packing did around it in numpy: the in-range index and
count, the safe radii and zone scales, the control box, and after the step the record's columns (the envs without
obstacles in range, ``beta_bar_u``, ``intervened``, the pending envs). The per-obstacle columns are the rows of the
step kernel's own output (one row more: the safe radii on in-range rows), the others rows of a few arrays, so
:mod:`safety_filter.sound_compiled` packs the :class:`~safety_filter.info.BatchInfo` from views. The arithmetic is
numpy's element-wise arithmetic, operation for operation (the equality tests compare the engines field by field).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import sound as ksound
from .cvar import notice_compilation
from .paper import (
    B_CERTIFIED,
    B_FALLBACK,
    B_FEASIBLE,
    B_INTERVENED,
    B_PENDING,
    B_REFERENCE,
    C_LIVENESS_BIAS,
    C_U_NOMINAL,
    C_U_SAFE,
    I_IN_RANGE,
    I_INCONCLUSIVE,
    I_RESTART_SOLVES,
    I_SOLVES,
    P_DEFAULT_BETA,
    P_MARGIN,
    S_BETA_BAR_U,
    S_BETA_K,
    S_SOLVE_TIME,
    S_VIOLATION,
    _nan_max,
    box_and_scale,
    clip,
    in_range_first,
    safe_radii,
)

notice_compilation()

O_R_SAFE = ksound.NUM_OBSTACLE_OUTPUTS
"""The row of :func:`decide`'s per-obstacle output after the step kernel's rows: the safe radii, NaN off range."""
RECORD_ROWS = ("levels", "beta_bar_u_per_obstacle", "cvar", "h_k", "delta", "rhs", "cvar_true", "cvar_dist", "margin",
               "r_safe")
"""The record fields of the per-obstacle output's rows (``kernels.sound.O_*``, then :data:`O_R_SAFE`)."""
M_SCALE = 0
"""``modes``: the zone scales (``kernels.paper.SCALE_*``)."""
I_STATUS = 4
"""The row of ``ints`` with the status code, clipped to ``kernels.sound.STATUS_NAMES``."""


@numba.njit(cache=True)
def _record_env(b, count, in_range, radii, lower, upper, u_target, u_nominal, bias, beta_u, default_beta, out_f,
                out_i, out_o, scal, flags, ints, ctl):
    """Env ``b``'s record columns from the sound kernel's outputs (see :func:`decide`); 1 without obstacles, else 0."""
    empty = count[b] == 0
    found = out_i[b, ksound.R_FOUND] != 0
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
    scal[S_SOLVE_TIME, b] = 0.0
    scal[S_VIOLATION, b] = 0.0
    flags[B_FEASIBLE, b] = found or empty
    flags[B_INTERVENED, b] = _nan_max(abs(us0 - c0), abs(us1 - c1)) > 1e-9
    flags[B_CERTIFIED, b] = out_i[b, ksound.R_CERTIFIED] != 0 or empty
    flags[B_FALLBACK, b] = False
    flags[B_PENDING, b] = not found and not empty
    flags[B_REFERENCE, b] = False
    ints[I_SOLVES, b] = 0 if empty else out_i[b, ksound.R_SOLVES]
    ints[I_IN_RANGE, b] = count[b]
    ints[I_INCONCLUSIVE, b] = out_i[b, ksound.R_INCONCLUSIVE]
    ints[I_RESTART_SOLVES, b] = 0
    ints[I_STATUS, b] = min(max(out_i[b, ksound.R_STATUS], 0), len(ksound.STATUS_NAMES) - 1)
    bb = math.nan
    for r in range(in_range.shape[1]):
        cap = out_o[ksound.O_CAPS, b, r]
        if not math.isnan(cap) and (math.isnan(bb) or cap > bb):  # np.fmax.reduce
            bb = cap
        out_o[O_R_SAFE, b, r] = radii[b, r] if in_range[b, r] else math.nan
    scal[S_BETA_BAR_U, b] = beta_u if empty else bb
    return 1 if empty else 0


@numba.njit(cache=True)
def step_arguments(robot, obs, in_range, samples, weights, scale, p0, v0, bp, bv, lower, upper, u_target, families,
                   fparams, iparams, pparams, modes, out_f, out_i, out_o, prob_a, prob_gx, prob_gy, prob_c,
                   want_problem):
    """The arguments :func:`decide` hands :func:`safety_filter.kernels.sound.step`, in its order (25 of them).

    The arguments are :func:`decide`'s of the same names. Built here: the in-range index (B, R) and count (B,)
    (:func:`.paper.in_range_first`), the safe radii (B, R), the zone scales (B, R) and the box (B, 4).
    """
    index, count = in_range_first(in_range)
    radii = safe_radii(robot, obs, pparams[P_MARGIN])
    box, scale = box_and_scale(lower, upper, scale, modes[M_SCALE], in_range.shape[1])
    return (robot, obs, index, count, samples, weights, radii, scale, p0, v0, bp, bv, box, u_target, families, fparams,
            iparams, out_f, out_i, out_o, prob_a, prob_gx, prob_gy, prob_c, want_problem)


@numba.njit(cache=True)
def decide(robot, obs, in_range, samples, weights, scale, p0, v0, bp, bv, lower, upper, u_target, u_nominal, bias,
           families, fparams, iparams, pparams, modes, out_f, out_i, out_o, prob_a, prob_gx, prob_gy, prob_c,
           want_problem, scal, flags, ints, ctl, in_range_out):
    """The sound step on every env and the batch's record columns; returns the number of envs without obstacles.

    Arguments (B envs, R rows, L samples; float64 unless said):

    * the parsed batch: ``robot`` (B, 7), ``obs`` (B, R, 5), ``in_range`` (B, R) bool, ``samples`` (B, R, L, 2),
      ``weights`` (B, R, L) normalised;
    * ``scale``: the zone scales (B, R) where ``modes[M_SCALE]`` is ``SCALE_GIVEN`` (else not read);
    * the next-state maps ``p0``, ``v0`` (B, 2), ``bp``, ``bv`` (2, 2); the box ``lower``, ``upper`` (B, 2); the
      biased nominal ``u_target``, the clipped nominal ``u_nominal`` and the liveness ``bias`` (B, 2);
    * ``families``, ``fparams``, ``iparams``, ``out_f``, ``out_i``, ``prob_*``, ``want_problem``: as
      :func:`safety_filter.kernels.sound.step`; ``out_o``: its per-obstacle output with one row more
      (:data:`O_R_SAFE`); ``pparams``: ``kernels.paper.P_*``;
    * outputs ``scal`` (4, B), ``flags`` (6, B) bool, ``ints`` (5, B) int, ``ctl`` (3, B, 2): as
      :func:`safety_filter.kernels.paper.decide`'s (``ints`` also the status code, :data:`I_STATUS`);
      ``in_range_out`` (B, R) bool, a copy of ``in_range``.
    """
    nb, rows = in_range.shape
    for b in range(nb):
        for r in range(rows):
            in_range_out[b, r] = in_range[b, r]
    args = step_arguments(robot, obs, in_range, samples, weights, scale, p0, v0, bp, bv, lower, upper, u_target,
                          families, fparams, iparams, pparams, modes, out_f, out_i, out_o, prob_a, prob_gx, prob_gy,
                          prob_c, want_problem)
    ksound.step(*args)
    count, radii = args[3], args[6]
    none = 0
    for b in range(nb):
        none += _record_env(b, count, in_range, radii, lower, upper, u_target, u_nominal, bias,
                            fparams[ksound.F_BETA_U], pparams[P_DEFAULT_BETA], out_f, out_i, out_o, scal, flags, ints,
                            ctl)
    return none


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    B, R, L, K = 1, 1, 2, 1
    f2 = np.ones((B, R))
    fparams = np.array([10.0, 0.1, 1e-9, 0.5, 0.99, 1e-3, 1e-6, 1.0, 0.5, 0.0, 0.0, 0.15, 0.0])
    iparams = np.array([3, 1, 1, 0, 0, 10, 2, 3, 0, 0, 0, 2, 2, 0], dtype=np.intp)
    decide(np.ones((B, 7)), np.ones((B, R, 5)), np.ones((B, R), dtype=np.bool_), np.zeros((B, R, L, 2)),
           np.full((B, R, L), 0.5), f2, np.zeros((B, 2)), np.zeros((B, 2)), np.eye(2), np.eye(2),
           -np.ones((B, 2)), np.ones((B, 2)), np.zeros((B, 2)), np.zeros((B, 2)), np.zeros((B, 2)),
           np.zeros(K, dtype=np.intp), fparams, iparams, np.array([0.0, 0.5]), np.array([1], dtype=np.intp),
           np.full((B, ksound.NUM_FLOAT_OUTPUTS), np.nan), np.zeros((B, ksound.NUM_INT_OUTPUTS), dtype=np.intp),
           np.full((ksound.NUM_OBSTACLE_OUTPUTS + 1, B, R), np.nan), np.empty((B, K * R, L)), np.empty((B, K * R, L)),
           np.empty((B, K * R, L)), np.empty((B, K * R)), True, np.empty((4, B)), np.empty((6, B), dtype=np.bool_),
           np.empty((5, B), dtype=np.intp), np.empty((3, B, 2)), np.empty((B, R), dtype=np.bool_))
