"""The compiled sound engine's whole batch in one call: its inputs, the sound step and the batch's record.

:func:`decide` wraps :func:`safety_filter.kernels.sound.step` (called unchanged) with what
the engine's Python glue and its record packing did around it in numpy: the in-range index and
count, the safe radii and zone scales, the control box, and after the step the record's columns (the envs without
obstacles in range, ``beta_bar_u``, ``intervened``, the pending envs). The per-obstacle columns are the rows of the
step kernel's own output (one row more: the safe radii on in-range rows), the others rows of a few arrays, so
:mod:`safety_filter.compiled` packs the :class:`~safety_filter.info.BatchInfo` from views. The arithmetic is
numpy's element-wise arithmetic, operation for operation (the equality tests compare the engines field by field).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import sound as ksound
from .cvar import notice_compilation
from .paper import P_DEFAULT_BETA, P_MARGIN, box_and_scale, fmax, in_range_first, record_env, safe_radii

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
                out_i, out_o, scal, flags, ints, ctl, in_range_out):
    """Env ``b``'s record columns from the sound kernel's outputs (see :func:`decide`); 1 without obstacles, else 0."""
    bb = math.nan
    for r in range(in_range.shape[1]):
        bb = fmax(bb, out_o[ksound.O_CAPS, b, r])
        out_o[O_R_SAFE, b, r] = radii[b, r] if in_range[b, r] else math.nan
    ints[I_STATUS, b] = min(max(out_i[b, ksound.R_STATUS], 0), len(ksound.STATUS_NAMES) - 1)
    found = out_i[b, ksound.R_FOUND] != 0
    return record_env(b, count, in_range, lower, upper, u_target, u_nominal, bias, out_f, found,
                      out_i[b, ksound.R_CERTIFIED] != 0, not found, False, out_i[b, ksound.R_SOLVES],
                      out_i[b, ksound.R_INCONCLUSIVE], 0, beta_u, bb, default_beta, scal, flags, ints, ctl,
                      in_range_out)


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
           fparams, iparams, pparams, modes, scal, flags, ints, ctl, in_range_out, families, out_f, out_i, out_o,
           prob_a, prob_gx, prob_gy, prob_c, want_problem):
    """The sound step on every env and the batch's record columns; returns the number of envs without obstacles.

    The first 24 arguments are :func:`safety_filter.kernels.paper.decide`'s (``modes``: :data:`M_SCALE` only; ``ints``
    (5, B): also the status code, :data:`I_STATUS`); then this entry's own: ``families``, ``out_f``, ``out_i``,
    ``prob_*``, ``want_problem`` as :func:`safety_filter.kernels.sound.step`, and ``out_o``: its per-obstacle
    output with one row more (:data:`O_R_SAFE`).
    """
    nb = in_range.shape[0]
    args = step_arguments(robot, obs, in_range, samples, weights, scale, p0, v0, bp, bv, lower, upper, u_target,
                          families, fparams, iparams, pparams, modes, out_f, out_i, out_o, prob_a, prob_gx, prob_gy,
                          prob_c, want_problem)
    ksound.step(*args)
    count, radii = args[3], args[6]
    none = 0
    for b in range(nb):
        none += _record_env(b, count, in_range, radii, lower, upper, u_target, u_nominal, bias,
                            fparams[ksound.F_BETA_U], pparams[P_DEFAULT_BETA], out_f, out_i, out_o, scal, flags, ints,
                            ctl, in_range_out)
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
           fparams, iparams, np.array([0.0, 0.5]), np.array([1], dtype=np.intp), np.empty((4, B)),
           np.empty((6, B), dtype=np.bool_), np.empty((5, B), dtype=np.intp), np.empty((3, B, 2)),
           np.empty((B, R), dtype=np.bool_), np.zeros(K, dtype=np.intp),
           np.full((B, ksound.NUM_FLOAT_OUTPUTS), np.nan), np.zeros((B, ksound.NUM_INT_OUTPUTS), dtype=np.intp),
           np.full((ksound.NUM_OBSTACLE_OUTPUTS + 1, B, R), np.nan), np.empty((B, K * R, L)), np.empty((B, K * R, L)),
           np.empty((B, K * R, L)), np.empty((B, K * R)), True)
