"""Compiled search for the adaptive risk level (translation of :mod:`safety_filter.adaptive`).

The oracle solves the problem at the per-obstacle levels ``min(beta, beta_bar_u,i)`` with the
compiled exact solver and one shared cut pool, exactly as the filter's Python oracle does. Any
solve that stops at its iteration limit (nothing proved) is reported through ``inconclusive`` so
that the caller can take the certified reference path for that step.
"""

from __future__ import annotations

import numba
import numpy as np

from . import exact

BISECTION = 0
"""Search code: bisection to an absolute tolerance on beta (``adaptive.search_bisection``)."""
GRID = 1
"""Search code: the paper's grid ``beta_hi j / B`` (``adaptive.search_grid``)."""
FIXED = 2
"""Search code: one solve at the given caps (non-adaptive policies)."""


@numba.njit(cache=True)
def _oracle(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, floor, beta, pool_ob, pool_fl, count):
    levels = np.minimum(np.maximum(beta, floor), bb)  # floor 0: min(beta, bb), beta > 0
    return exact.solve(a, gx, gy, p, uniform, c, levels, lo, hi, target, tol, max_iter, pool_ob, pool_fl, count,
                       False)


@numba.njit(cache=True)
def search(
    a: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    p: np.ndarray,
    uniform: bool,
    c: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
    tol: float,
    max_iter: int,
    bb: np.ndarray,
    kind: int,
    bisection_tol: float,
    num_candidates: int,
    beta_min: float,
    pool_ob: np.ndarray,
    pool_fl: np.ndarray,
    count: int,
):
    """Smallest feasible shared ``beta`` in ``[beta_min, max(bb)]`` (or one solve at ``bb`` for ``FIXED``).

    The problem arguments are those of :func:`exact.solve` (layout in the :mod:`.exact` docstring).

    Args:
        a: offsets of the linearised barrier samples, shape (N, L).
        gx: u_0-gradients of the samples, shape (N, L).
        gy: u_1-gradients of the samples, shape (N, L).
        p: sample weights, shape (N, L).
        uniform: every row's samples share one weight.
        c: right-hand sides, shape (N,).
        lo: lower corner of the control box, shape (2,).
        hi: upper corner of the control box, shape (2,).
        target: nominal control, shape (2,).
        tol: constraint tolerance (scaled by ``1 + |c|``).
        max_iter: iteration limit of each cutting-plane solve.
        bb: per-obstacle caps ``beta_bar_u,i`` (``FIXED``: the levels themselves), shape (N,).
        kind: :data:`BISECTION`, :data:`GRID` or :data:`FIXED`.
        bisection_tol: absolute tolerance on beta of :data:`BISECTION` (``FilterConfig``).
        num_candidates: number of grid levels of :data:`GRID` (``FilterConfig``).
        beta_min: floor of the search (``FilterConfig.beta_min``; 0: the paper's ``(0, max(bb)]``), as
            :func:`safety_filter.adaptive.search_bisection` and :func:`~safety_filter.adaptive.grid_candidates`
            apply it (never above ``max(bb)``).
        pool_ob: obstacle index of each piece of the shared cut pool, shape (capacity,).
        pool_fl: flat sorted sample indices of each piece, shape (capacity, L).
        count: number of pieces in the pool.

    Returns:
        ``(u, status, iterations, max_violation, cvar, beta, found, num_solves, inconclusive,
        pool_ob, pool_fl, count)`` where the solve outputs belong to the selected level (or the last
        infeasible solve when nothing is feasible, ``found = False``; then ``beta = max(bb)``).
        ``cvar`` and ``max_violation`` are bounds only (the solves skip rows far from their
        constraint); :func:`safety_filter.kernels.exact.cvar_at` gives the exact values.
    """
    return search_rows(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, np.zeros_like(bb), kind,
                       bisection_tol, num_candidates, beta_min, pool_ob, pool_fl, count)


@numba.njit(cache=True)
def search_rows(
    a: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    p: np.ndarray,
    uniform: bool,
    c: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
    tol: float,
    max_iter: int,
    bb: np.ndarray,
    floor: np.ndarray,
    kind: int,
    bisection_tol: float,
    num_candidates: int,
    beta_min: float,
    pool_ob: np.ndarray,
    pool_fl: np.ndarray,
    count: int,
):
    """:func:`search` with per-row levels ``min(max(beta, floor_i), bb_i)`` (``floor`` shape (N,)).

    A row with ``floor_i = bb_i`` keeps a fixed level; ``floor = 0`` is :func:`search`. The upper end
    of the search is ``max(bb)``; the levels stay non-decreasing in ``beta``, so the search is exact.
    """
    beta_hi = bb.max()
    if kind == FIXED:
        r = exact.solve(a, gx, gy, p, uniform, c, bb, lo, hi, target, tol, max_iter, pool_ob, pool_fl, count, False)
        inc = r[1] == exact.MAX_ITERATIONS
        return r[0], r[1], r[2], r[3], r[4], beta_hi, r[1] == exact.SOLVED, 1, inc, r[5], r[6], r[7]
    floor_beta = min(beta_min, beta_hi)  # the cap wins over the floor
    if kind == GRID:
        first = max(floor_beta, (beta_hi * 1) / num_candidates)
    else:
        first = min(max(beta_min, bisection_tol), beta_hi)
    r = _oracle(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, floor, first, pool_ob, pool_fl, count)
    pool_ob, pool_fl, count = r[5], r[6], r[7]
    inc = r[1] == exact.MAX_ITERATIONS
    if r[1] == exact.SOLVED:
        return r[0], r[1], r[2], r[3], r[4], first, True, 1, inc, pool_ob, pool_fl, count
    single = num_candidates == 1 if kind == GRID else first == beta_hi
    if single:
        return r[0], r[1], r[2], r[3], r[4], beta_hi, False, 1, inc, pool_ob, pool_fl, count
    top = max(floor_beta, beta_hi * num_candidates / num_candidates) if kind == GRID else beta_hi
    best = _oracle(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, floor, top, pool_ob, pool_fl, count)
    pool_ob, pool_fl, count = best[5], best[6], best[7]
    inc = inc or best[1] == exact.MAX_ITERATIONS
    solves = 2
    if best[1] != exact.SOLVED:
        return best[0], best[1], best[2], best[3], best[4], beta_hi, False, solves, inc, pool_ob, pool_fl, count
    if kind == GRID:
        lo_i, hi_i = 0, num_candidates - 1
        while hi_i - lo_i > 1:
            mid = (lo_i + hi_i) // 2
            r = _oracle(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, floor,
                        max(floor_beta, (beta_hi * (mid + 1)) / num_candidates), pool_ob, pool_fl, count)
            pool_ob, pool_fl, count = r[5], r[6], r[7]
            inc = inc or r[1] == exact.MAX_ITERATIONS
            solves += 1
            if r[1] == exact.SOLVED:
                hi_i, best = mid, r
            else:
                lo_i = mid
        beta = max(floor_beta, (beta_hi * (hi_i + 1)) / num_candidates)
        return best[0], best[1], best[2], best[3], best[4], beta, True, solves, inc, pool_ob, pool_fl, count
    b_lo, b_hi = first, beta_hi
    while b_hi - b_lo > bisection_tol:
        mid = 0.5 * (b_lo + b_hi)
        r = _oracle(a, gx, gy, p, uniform, c, lo, hi, target, tol, max_iter, bb, floor, mid, pool_ob, pool_fl, count)
        pool_ob, pool_fl, count = r[5], r[6], r[7]
        inc = inc or r[1] == exact.MAX_ITERATIONS
        solves += 1
        if r[1] == exact.SOLVED:
            b_hi, best = mid, r
        else:
            b_lo = mid
    return best[0], best[1], best[2], best[3], best[4], b_hi, True, solves, inc, pool_ob, pool_fl, count


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    a = np.ones((1, 2))
    g = np.zeros((1, 2))
    for kind in (BISECTION, GRID, FIXED):
        search(a, g, g, np.full((1, 2), 0.5), True, np.zeros(1), -np.ones(2), np.ones(2), np.zeros(2), 1e-9, 10,
               np.full(1, 0.5), kind, 1e-3, 10, 0.0, np.empty(4, dtype=np.intp), np.empty((4, 2), dtype=np.intp), 0)
