"""One filter step of the compiled paper engine in one call: parse, box, next-state maps, fused step and record.

:func:`decide` is the single step's entry (:func:`safety_filter.compiled.single_step`): on the observation's entries
cast into one float64 buffer it runs the parse's checks (:func:`safety_filter.kernels.parse.check_batch`), the
robot model's control box and next-state maps (:func:`box`, :func:`next_state`: the numpy
:meth:`~safety_filter.dynamics.DoubleIntegrator.control_box` and ``next_maps`` are their reference, the tests compare
both on random states) and the paper engine's batch entry (:func:`safety_filter.kernels.paper.decide`, called
unchanged on the batch of one), and writes the record into three flat outputs (:data:`F_SCALARS`, ...), whose parts
the single step's ``FilterInfo`` takes as views. A batch of one through the batch entry gives the same record by
construction: the same kernels run on the same arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import paper as kpaper
from . import parse as kparse
from .cvar import notice_compilation

notice_compilation()

DOUBLE_INTEGRATOR, SINGLE_INTEGRATOR = range(2)
"""The robot models of ``model[M_KIND]``: :class:`~safety_filter.dynamics.DoubleIntegrator`, ``SingleIntegrator``."""
M_KIND, M_DT, M_MAX_ACCEL, M_MAX_SPEED, M_BP, M_BV, M_BOUND, M_NOMINAL_BOUND = 0, 1, 2, 3, 4, 8, 12, 13
"""``model``: the kind, the time step [s], the acceleration and speed bounds, ``Bp`` and ``Bv`` (2, 2) each,
row-major (the model's own ``next_maps`` matrices), then the parse's bounds: the largest ``|entry|`` of an
observation and the nominal control's per-axis clip (``problem.MAX_MAGNITUDE``, ``step_model.NOMINAL_BOUND``)."""
MODEL_SIZE = 14
RESULT = ("none", "pending", "inconclusive", "restart_solves", "beta_k", "beta_bar_u", "violation", "feasible",
          "intervened", "certified", "fallback", "num_solves", "num_in_range")
"""The entries of :func:`decide`'s tuple; from ``beta_k`` on the record's scalars (:data:`R_SCALARS` on)."""
R_NONE, R_PENDING, R_INCONCLUSIVE, R_RESTART_SOLVES, R_SCALARS = range(5)
REFUSED = -1
""":func:`decide`'s answer where the parse's checks did not accept the observation (the numpy code must run)."""


CAST_DTYPES = frozenset((np.dtype(data), np.dtype(mask)) for data in ("float32", "float64")
                        for mask in ("int8", "float32", "float64"))
"""The ``(entry dtype, mask dtype)`` pairs :func:`cast` is called on (the env's observation: float32 and int8)."""


@numba.njit(cache=True)
def _put(out, k, entry):
    """``entry``'s values, in C order, into ``out`` from index ``k``; returns the index after them."""
    for x in entry.flat:
        out[k] = x
        k += 1
    return k


@numba.njit(cache=True)
def cast(robot, obs, mask, samples, weights):
    """The observation's entries in one float64 buffer, in order as ``np.concatenate(..., axis=None, dtype=float)``."""
    out = np.empty(robot.size + obs.size + mask.size + samples.size + weights.size)
    k = _put(out, 0, robot)
    k = _put(out, k, obs)
    k = _put(out, k, mask)
    k = _put(out, k, samples)
    _put(out, k, weights)
    return out


@numba.njit(cache=True)
def nan_filled(block, value):
    """``np.where(np.isnan(block), value, block)`` of a (K, R) float64 block, a new array (a record's report)."""
    out = np.empty_like(block)
    for k in range(block.shape[0]):
        for r in range(block.shape[1]):
            x = block[k, r]
            out[k, r] = value if math.isnan(x) else x
    return out


@numba.njit(cache=True)
def box(kind, dt, max_accel, max_speed, v, lower, upper):
    """The robot model's control box at velocity ``v`` (2,) into ``lower``, ``upper`` (2,) (``control_box``)."""
    for k in range(2):
        if kind == SINGLE_INTEGRATOR:
            lower[k], upper[k] = -max_speed, max_speed
            continue
        lo = (-max_speed - v[k]) / dt  # np.maximum(-max_accel, (-max_speed - v) / dt)
        hi = (max_speed - v[k]) / dt
        lo = lo if lo > -max_accel else -max_accel
        hi = hi if hi < max_accel else max_accel
        if lo > hi:  # beyond max_speed: the point of maximal braking, -max_accel * sign(v)
            lo = hi = -max_accel * np.sign(v[k])
        lower[k], upper[k] = lo, hi


@numba.njit(cache=True)
def next_state(kind, dt, p, v, p0, v0):
    """The next-state maps' offsets at position ``p``, velocity ``v`` (2,) into ``p0``, ``v0`` (2,) (``next_maps``)."""
    for k in range(2):
        if kind == SINGLE_INTEGRATOR:
            p0[k], v0[k] = p[k], 0.0
        else:
            p0[k], v0[k] = p[k] + dt * v[k], v[k]


@numba.njit(cache=True)
def decide(flat, rows, size, u, model, fparams, iparams, pparams, modes, out_c, out_r, out_o):
    """The compiled paper engine's step on one observation: its record (:data:`RESULT`), or ``REFUSED`` first.

    Args:
        flat: the observation's ``OBS_KEYS`` entries, float64, in order: robot (7), obstacles (R, 5), mask (R),
            samples (R, L, 2), weights (R, L).
        rows: R.
        size: L.
        u: the nominal control (2,), float64 (read only).
        model: the robot model (``M_*``, :data:`MODEL_SIZE`).
        fparams: :func:`safety_filter.kernels.paper.decide`'s (the risk policy's samples are the parsed ones, its
            levels searched), as the next three.
        iparams: see ``fparams``.
        pparams: see ``fparams``.
        modes: see ``fparams``.
        out_c: float64 (3, 2): the rows ``kernels.paper.CONTROL_ROWS``.
        out_r: bool (R,): the in-range rows.
        out_o: float64 (10, R): the per-obstacle rows ``kernels.paper.RECORD_ROWS``.

    Returns:
        The tuple :data:`RESULT`: the number of envs without obstacles (0 or 1; :data:`REFUSED` where the parse's
        checks did not accept the observation, the rest then unset), the pending flag, the inconclusive flag, the
        restart solves, then the record's scalars (``info.step_record``'s order).
    """
    robot = flat[0:7].reshape(1, 7)
    start = 7 + 5 * rows
    obs = flat[7:start].reshape(1, rows, 5)
    mask = flat[start:start + rows].reshape(1, rows)
    start += rows
    samples = flat[start:start + 2 * rows * size].reshape(1, rows, size, 2)
    start += 2 * rows * size
    weights = flat[start:start + rows * size].reshape(1, rows, size)
    u_nom = np.empty((1, 2))
    in_range = np.empty((1, rows), dtype=np.bool_)
    w = np.empty((1, rows, size))
    if kparse.check_batch(flat, robot, obs, mask, weights, u.reshape(1, 2), model[M_BOUND], model[M_NOMINAL_BOUND], -1,
                          in_range, w, u_nom) != kparse.OK:
        return REFUSED, False, False, 0, 0.0, 0.0, 0.0, False, False, False, False, 0, 0
    u_target = np.empty((1, 2))
    for k in range(2):
        u_target[0, k] = u_nom[0, k] + 0.0  # the nominal plus the zero liveness bias, as the batch path adds it
    kind, dt = int(model[M_KIND]), model[M_DT]
    lower, upper = np.empty((1, 2)), np.empty((1, 2))
    box(kind, dt, model[M_MAX_ACCEL], model[M_MAX_SPEED], robot[0, 2:4], lower[0], upper[0])
    p0, v0 = np.empty((1, 2)), np.empty((1, 2))
    next_state(kind, dt, robot[0, 0:2], robot[0, 2:4], p0[0], v0[0])
    bp, bv = model[M_BP:M_BP + 4].reshape(2, 2).copy(), model[M_BV:M_BV + 4].reshape(2, 2).copy()
    scal, flags, ints = np.empty((4, 1)), np.empty((6, 1), dtype=np.bool_), np.empty((4, 1), dtype=np.intp)
    none = kpaper.decide(robot, obs, in_range, samples, w, np.zeros((1, 1)), p0, v0, bp, bv, lower, upper, u_target,
                         u_nom, np.zeros((1, 2)), fparams, iparams, pparams, modes, scal, flags, ints,
                         out_c.reshape(3, 1, 2), out_r.reshape(1, rows), samples, w, np.zeros((1, 1)), False,
                         out_o.reshape(10, 1, rows))
    return (none, flags[kpaper.B_PENDING, 0], ints[kpaper.I_INCONCLUSIVE, 0] != 0, ints[kpaper.I_RESTART_SOLVES, 0],
            scal[kpaper.S_BETA_K, 0], scal[kpaper.S_BETA_BAR_U, 0], scal[kpaper.S_VIOLATION, 0],
            flags[kpaper.B_FEASIBLE, 0], flags[kpaper.B_INTERVENED, 0], flags[kpaper.B_CERTIFIED, 0],
            flags[kpaper.B_FALLBACK, 0], ints[kpaper.I_SOLVES, 0], ints[kpaper.I_IN_RANGE, 0])


def warmup() -> None:
    """Compile (or load) the kernels of this module (the env's float32 observation and a float64 one)."""
    R, L = 1, 2
    for dtype in (np.float32, np.float64):
        entries = (np.array([0.0, 0.0, 0.5, 0.0, 5.0, 0.0, 0.3], dtype=dtype), np.array([[1.5, 0.0, 0.0, 0.0, 0.3]],
                   dtype=dtype), np.ones(R, dtype=np.int8), np.full((R, L, 2), 1.5, dtype=dtype),
                   np.full((R, L), 0.5, dtype=dtype))
        flat = cast(*entries)
    model = np.zeros(MODEL_SIZE)
    model[[M_DT, M_MAX_ACCEL, M_MAX_SPEED, M_BOUND, M_NOMINAL_BOUND]] = 0.1, 3.0, 2.0, 1e6, 1e4
    model[M_BP:M_BP + 4] = 0.005 * np.eye(2).ravel()
    model[M_BV:M_BV + 4] = 0.1 * np.eye(2).ravel()
    decide(flat, R, L, np.zeros(2), model, np.array([10.0, 0.1, 1e-9, 0.5, 0.99, 1e-3, 1e-6, 0.0]),
           np.array([2, 1, 1, 0, 0, 10, 2, 3], dtype=np.intp), np.array([0.0, 0.5, 0.1, 1.0]),
           np.array([kpaper.SCALE_ONE, kpaper.NOW_PREDICTED], dtype=np.intp), np.empty((3, 2)),
           np.empty(R, dtype=np.bool_), np.empty((10, R)))
    nan_filled(np.full((2, R), np.nan), 0.0)
