"""Compiled exact 2-D cutting-plane solver (translation of :mod:`safety_filter.solvers.exact`).

Same algorithm, same decisions: Kelley cuts on the CVaR pieces (stored in the caller's
:class:`~safety_filter.solvers.exact.CutPool` arrays, so a pool can be shared with the numpy
path), exact projection onto box ∩ cuts (line projections first, then the vertices on violated
lines), emptiness of the cut polygon as the proof of infeasibility.

Problem data are flat per obstacle row: ``a``, ``gx``, ``gy``, ``p`` shape (N, L) (offsets,
u-gradients, weights), ``c`` (N,), ``levels`` (N,); the box ``lo``, ``hi`` and ``target``
(the nominal control) shape (2,). Pool pieces are ``(obstacle, flat sample order)`` with flat
indices into ``a.ravel()``.
"""

from __future__ import annotations

import numba
import numpy as np

from .cvar import cvar_row, stable_argsort

SOLVED = 0
"""Status code: feasible, every constraint holds at u."""
INFEASIBLE = 1
"""Status code: proved infeasible (a degenerate cut or an empty cut polygon)."""
MAX_ITERATIONS = 2
"""Status code: iteration limit, nothing proved (the caller escalates)."""

PROJECTION_TOL = 1e-11
"""Feasibility tolerance of the 2-D projection (scaled by ``1 + |d|``), as the reference."""


@numba.njit(cache=True)
def _feasible(x: float, y: float, nx: np.ndarray, ny: np.ndarray, bound: np.ndarray, m: int) -> bool:
    for k in range(m):
        if nx[k] * x + ny[k] * y > bound[k]:
            return False
    return True


@numba.njit(cache=True)
def project(
    t0: float, t1: float, nx: np.ndarray, ny: np.ndarray, d: np.ndarray, m: int, tol: float
) -> tuple[float, float, bool]:
    """Projection of ``(t0, t1)`` onto ``{nx u_0 + ny u_1 <= d}`` (first ``m`` lines, unit normals, bounded).

    Returns ``(x, y, nonempty)``.
    """
    bound = np.empty(m)
    for k in range(m):
        bound[k] = d[k] + tol * (1.0 + abs(d[k]))
    viol = np.empty(m, dtype=np.intp)
    nv = 0
    for k in range(m):
        if nx[k] * t0 + ny[k] * t1 > bound[k]:
            viol[nv] = k
            nv += 1
    if nv == 0:
        return t0, t1, True
    for q in range(nv):
        k = viol[q]
        s = nx[k] * t0 + ny[k] * t1 - d[k]
        x = t0 - s * nx[k]
        y = t1 - s * ny[k]
        if _feasible(x, y, nx, ny, bound, m):
            return x, y, True
    best_x = 0.0
    best_y = 0.0
    best = np.inf
    found = False
    for q in range(nv):
        k = viol[q]
        for j in range(m):
            det = nx[k] * ny[j] - ny[k] * nx[j]
            if -1e-12 <= det <= 1e-12:
                continue
            x = (d[k] * ny[j] - d[j] * ny[k]) / det
            y = (nx[k] * d[j] - nx[j] * d[k]) / det
            dist = (x - t0) ** 2 + (y - t1) ** 2
            if dist < best and _feasible(x, y, nx, ny, bound, m):
                best_x, best_y, best = x, y, dist
                found = True
    return best_x, best_y, found


@numba.njit(cache=True)
def _tail_weight(p: np.ndarray, fl: np.ndarray, L: int, level: float, uniform: bool, out: np.ndarray) -> None:
    """``out[m]`` = tail mass / level of the m-th sorted sample of one piece (flat order ``fl``)."""
    before = 0.0
    for q in range(L):
        wq = p[fl[q]]
        cb = q * p[fl[0]] if uniform else before
        mass = level - cb
        mass = max(mass, 0.0)
        mass = min(mass, wq)
        out[q] = mass / level
        before += wq


@numba.njit(cache=True)
def _grow_lines(nx: np.ndarray, ny: np.ndarray, d: np.ndarray, m: int, need: int):
    if need <= nx.shape[0]:
        return nx, ny, d
    cap = max(2 * nx.shape[0], need)
    nx2, ny2, d2 = np.empty(cap), np.empty(cap), np.empty(cap)
    nx2[:m], ny2[:m], d2[:m] = nx[:m], ny[:m], d[:m]
    return nx2, ny2, d2


@numba.njit(cache=True)
def _grow_pool(pool_ob: np.ndarray, pool_fl: np.ndarray, count: int, need: int):
    if need <= pool_ob.shape[0]:
        return pool_ob, pool_fl
    cap = max(2 * pool_ob.shape[0], need)
    ob = np.empty(cap, dtype=np.intp)
    fl = np.empty((cap, pool_fl.shape[1]), dtype=np.intp)
    ob[:count] = pool_ob[:count]
    fl[:count] = pool_fl[:count]
    return ob, fl


@numba.njit(cache=True)
def _add_halfplanes(
    af, gxf, gyf, pf, L, uniform, c, tol_c, levels, pool_ob, pool_fl, start, stop, nx, ny, d, m, w
):
    """Append the half-planes of pieces ``start..stop``; returns (nx, ny, d, m, proves_infeasible)."""
    nx, ny, d = _grow_lines(nx, ny, d, m, m + stop - start)
    for q in range(start, stop):
        i = pool_ob[q]
        fl = pool_fl[q]
        _tail_weight(pf, fl, L, levels[i], uniform, w)
        sx = 0.0
        sy = 0.0
        sa = 0.0
        for j in range(L):
            sx += w[j] * gxf[fl[j]]
            sy += w[j] * gyf[fl[j]]
            sa += w[j] * af[fl[j]]
        bc = c[i] - sa
        norm = np.sqrt(sx * sx + sy * sy)
        if norm < 1e-12:
            if bc > tol_c[i]:
                return nx, ny, d, m, True
            continue
        inv = -1.0 / norm
        nx[m] = sx * inv
        ny[m] = sy * inv
        d[m] = bc * inv
        m += 1
    return nx, ny, d, m, False


@numba.njit(cache=True)
def _sorted_cvar(h: np.ndarray, p: np.ndarray, i: int, order: np.ndarray, level: float, uniform: bool) -> float:
    """CVaR at ``level`` of row ``i`` with values ``h`` (L,) in the order ``order`` (as the reference loop)."""
    total = 0.0
    before = 0.0
    for q in range(h.shape[0]):
        wq = p[i, order[q]]
        cb = q * p[i, order[0]] if uniform else before
        mass = level - cb
        mass = max(mass, 0.0)
        mass = min(mass, wq)
        total += mass * h[order[q]]
        before += wq
    return total / level


@numba.njit(cache=True)
def cvar_at(a, gx, gy, p, uniform, c, levels, u0, u1, out):
    """CVaR of every row of the linearised problem at ``(u0, u1)`` into ``out`` (N,).

    Returns ``max_i (c_i - CVaR_i)``.
    """
    n, L = a.shape
    h, v, ws = np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    worst = -np.inf
    for i in range(n):
        for j in range(L):
            h[j] = a[i, j] + gx[i, j] * u0 + gy[i, j] * u1
        out[i] = cvar_row(h, p[i], levels[i], uniform, v, ws, order)
        worst = max(worst, c[i] - out[i])
    return worst


@numba.njit(cache=True)
def _box_lines(lo: np.ndarray, hi: np.ndarray, cap: int):
    """The half-planes of the box ``lo <= u <= hi`` in arrays of capacity ``cap``: ``(nx, ny, d, 4)``."""
    nx, ny, d = np.empty(cap), np.empty(cap), np.empty(cap)
    nx[:4] = np.array([1.0, -1.0, 0.0, 0.0])
    ny[:4] = np.array([0.0, 0.0, 1.0, -1.0])
    d[0], d[1], d[2], d[3] = hi[0], -lo[0], hi[1], -lo[1]
    return nx, ny, d, np.intp(4)


@numba.njit(cache=True)
def _cut_and_project(af, gxf, gyf, pf, L, uniform, c, tol_c, levels, pool_ob, pool_fl, start, stop, nx, ny, d, m, w,
                     target, lo, hi):
    """Add the cuts of pieces ``start..stop`` and project ``target`` onto the lines.

    Returns ``(nx, ny, d, m, u0, u1, infeasible)``; ``(u0, u1)`` is the projection clipped to the box (only
    meaningful where ``infeasible`` is False).
    """
    nx, ny, d, m, proof = _add_halfplanes(af, gxf, gyf, pf, L, uniform, c, tol_c, levels, pool_ob, pool_fl,
                                          start, stop, nx, ny, d, m, w)
    if proof:
        return nx, ny, d, m, 0.0, 0.0, True
    x, y, ok = project(target[0], target[1], nx, ny, d, m, PROJECTION_TOL)
    if not ok:
        return nx, ny, d, m, 0.0, 0.0, True
    return nx, ny, d, m, min(max(x, lo[0]), hi[0]), min(max(y, lo[1]), hi[1]), False


@numba.njit(cache=True)
def _violated_rows(a, gx, gy, p, uniform, c, levels, tol_c, u0, u1, cv, h, order, pool_ob, pool_fl, count):
    """One cutting-plane pass at ``(u0, u1)``: the cuts of the rows violated beyond ``tol_c`` join the pool.

    Rows whose smallest sample already satisfies the constraint are not sorted. Returns
    ``(worst, added, pool_ob, pool_fl, count)``: the largest violation ``c_i - CVaR_i`` (or its bound) and
    the number of cuts added.
    """
    n, L = a.shape
    worst = -np.inf
    added = 0
    for i in range(n):
        hmin = np.inf
        for j in range(L):
            h[j] = a[i, j] + gx[i, j] * u0 + gy[i, j] * u1
            hmin = min(hmin, h[j])
        if hmin >= c[i]:
            # CVaR >= min_j h_j >= c_i: the constraint holds, no sort needed (exact CVaR filled in below)
            worst = max(worst, c[i] - hmin)
            continue
        stable_argsort(h, order)
        cv[i] = _sorted_cvar(h, p, i, order, levels[i], uniform)
        viol = c[i] - cv[i]
        worst = max(worst, viol)
        if viol > tol_c[i]:
            pool_ob, pool_fl = _grow_pool(pool_ob, pool_fl, count, count + 1)
            pool_ob[count] = i
            for q in range(L):
                pool_fl[count, q] = i * L + order[q]
            count += 1
            added += 1
    return worst, added, pool_ob, pool_fl, count


@numba.njit(cache=True)
def _limit_check(a, gx, gy, p, c, levels, tol_c, u0, u1, cv):
    """At the iteration limit: every row's CVaR at ``(u0, u1)`` into ``cv``; ``(worst violation, all hold)``."""
    n, L = a.shape
    h = np.empty(L)
    worst = -np.inf
    ok_all = True
    v = np.empty(L)
    ws = np.empty(L)
    for i in range(n):
        for j in range(L):
            h[j] = a[i, j] + gx[i, j] * u0 + gy[i, j] * u1
        order = np.argsort(h, kind="mergesort")
        for j in range(L):
            v[j] = h[order[j]]
            ws[j] = p[i, order[j]]
        total = 0.0
        before = 0.0
        for q in range(L):
            mass = levels[i] - before
            mass = max(mass, 0.0)
            mass = min(mass, ws[q])
            total += mass * v[q]
            before += ws[q]
        cv[i] = total / levels[i]
        worst = max(worst, c[i] - cv[i])
        if c[i] - cv[i] > tol_c[i]:
            ok_all = False
    return worst, ok_all


@numba.njit(cache=True)
def solve(
    a: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    p: np.ndarray,
    uniform: bool,
    c: np.ndarray,
    levels: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
    tol: float,
    max_iter: int,
    pool_ob: np.ndarray,
    pool_fl: np.ndarray,
    count: int,
    want_cvar: bool,
):
    """Exact cutting-plane solve (see the module docstring).

    Rows whose smallest sample already satisfies the constraint (``min_j h_ij >= c_i``, a lower
    bound of the CVaR) are not sorted; the decisions are those of the reference.

    Returns:
        ``(u (2,), status, iterations, max_violation, cvar (N,), pool_ob, pool_fl, count)``; the pool
        arrays may be reallocated (larger) and hold ``count`` pieces. With ``want_cvar`` False,
        ``cvar`` and ``max_violation`` of a "solved" result are only bounds (:func:`cvar_at` gives
        the exact values).
    """
    n, L = a.shape
    af, gxf, gyf, pf = a.ravel(), gx.ravel(), gy.ravel(), p.ravel()
    tol_c = tol * (1.0 + np.abs(c))
    w = np.empty(L)
    cv = np.zeros(n)
    u0 = min(max(target[0], lo[0]), hi[0])
    u1 = min(max(target[1], lo[1]), hi[1])
    nx, ny, d, m = _box_lines(lo, hi, 4 + count + 2 * n)
    if count > 0:
        nx, ny, d, m, x, y, stop = _cut_and_project(af, gxf, gyf, pf, L, uniform, c, tol_c, levels, pool_ob, pool_fl,
                                                    np.intp(0), count, nx, ny, d, m, w, target, lo, hi)
        if stop:
            return np.array([u0, u1]), INFEASIBLE, 0, np.inf, cv, pool_ob, pool_fl, count
        u0, u1 = x, y
    h = np.empty(L)
    order = np.empty(L, dtype=np.intp)
    for it in range(1, max_iter + 1):
        worst, nbad, pool_ob, pool_fl, count = _violated_rows(a, gx, gy, p, uniform, c, levels, tol_c, u0, u1, cv, h,
                                                              order, pool_ob, pool_fl, count)
        if nbad == 0:
            if want_cvar:
                worst = cvar_at(a, gx, gy, p, uniform, c, levels, u0, u1, cv)
            return np.array([u0, u1]), SOLVED, it, worst, cv, pool_ob, pool_fl, count
        nx, ny, d, m, x, y, stop = _cut_and_project(af, gxf, gyf, pf, L, uniform, c, tol_c, levels, pool_ob, pool_fl,
                                                    count - nbad, count, nx, ny, d, m, w, target, lo, hi)
        if stop:
            return np.array([u0, u1]), INFEASIBLE, it, worst, cv, pool_ob, pool_fl, count
        u0, u1 = x, y
    # iteration limit: the constraint may still hold at the last projection
    worst, ok_all = _limit_check(a, gx, gy, p, c, levels, tol_c, u0, u1, cv)
    status = SOLVED if ok_all else MAX_ITERATIONS
    return np.array([u0, u1]), status, max_iter, worst, cv, pool_ob, pool_fl, count


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    a = np.ones((1, 2))
    g = np.zeros((1, 2))
    solve(a, g, g, np.full((1, 2), 0.5), True, np.zeros(1), np.full(1, 0.5), -np.ones(2), np.ones(2),
          np.zeros(2), 1e-9, 10, np.empty(4, dtype=np.intp), np.empty((4, 2), dtype=np.intp), 0, True)
