"""Exact solver on u alone: Kelley cutting planes and an exact 2-D projection.

With affine barrier samples ``h_ij(u) = a_ij + g_ij . u`` and discrete weights, each obstacle's
constraint ``CVaR_{b_i}(h_i(u)) >= c_i`` is concave and piecewise linear in ``u``:
``CVaR_b(h_i(u)) = min_{w in W_b} sum_j w_j h_ij(u)`` (see :mod:`safety_filter.risk`). So the feasible
set is a convex polygon in R^2 and the problem is the Euclidean projection of ``u_nominal`` onto it:

1. start at ``clip(u_nominal)``;
2. for every obstacle whose constraint is violated by more than ``tol (1 + |c_i|)`` add the supporting
   half-plane ``sum_j w*_j (a_ij + g_ij . u) >= c_i`` at the minimising tail weights ``w*``;
3. project ``u_nominal`` exactly onto box ∩ cuts (:func:`project_polygon`), then repeat.

Every cut contains the feasible set (it is one term of the minimum), so an empty cut polygon
**proves** infeasibility, and each cut is a distinct piece of a finite family, so the loop ends at
the exact optimum (to ``tol``).

Reuse across risk levels: a half-plane computed at level ``b'`` is valid at every ``b <= b'``
(``W_b' ⊆ W_b``) but not at a larger level. Instead of half-planes, :class:`CutPool` stores the
*pieces* (obstacle, order of its samples) and regenerates each half-plane at the level of the
current solve: the tail weights along any fixed order lie in ``W_b`` for every ``b``, so every
stored piece is valid at every level (and for a uniformly relaxed right-hand side ``c - s``, which
:func:`least_violating` uses). Each solve of a search therefore starts from all pieces found by the
earlier ones, and usually ends after one projection and one check.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .. import kernels
from ..problem import LinearizedProblem
from .result import SolveResult

STATUS_NAMES = ("solved", "infeasible", "max_iterations")
"""Status of each code returned by the compiled solver (:mod:`safety_filter.kernels.exact`)."""

_BOX_NX = np.array([1.0, -1.0, 0.0, 0.0])
_BOX_NY = np.array([0.0, 0.0, 1.0, -1.0])


def _project(
    target: np.ndarray, nx: np.ndarray, ny: np.ndarray, d: np.ndarray, tol: float
) -> tuple[np.ndarray | None, bool]:
    """Projection onto ``{u : nx u_0 + ny u_1 <= d}`` (unit normals, bounded); see :func:`project_polygon`."""
    tol_all = tol * (1.0 + np.abs(d))
    bound = d + tol_all
    slack = nx * target[0] + ny * target[1] - d
    viol = slack > tol_all
    if not viol.any():
        return target.copy(), True
    vx, vy, vs = nx[viol], ny[viol], slack[viol]
    # projections onto the violated lines: a feasible one is the optimum (the polygon lies in each
    # half-plane, so its projection is at least as far as the projection onto any one of them)
    ex = target[0] - vs * vx
    ey = target[1] - vs * vy
    feas = (nx[:, None] * ex + ny[:, None] * ey <= bound[:, None]).all(axis=0)
    if feas.any():
        k = int(np.argmax(feas))
        return np.array([ex[k], ey[k]]), True
    # otherwise the optimum is a vertex on a violated line
    vx, vy, vd = vx[:, None], vy[:, None], d[viol][:, None]
    det = vx * ny - vy * nx  # (V, M)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    cx = ((vd * ny - d * vy) / det)[ok]
    cy = ((vx * d - nx * vd) / det)[ok]
    feas = (nx[:, None] * cx + ny[:, None] * cy <= bound[:, None]).all(axis=0)
    if not feas.any():
        return None, False
    dist = np.where(feas, (cx - target[0]) ** 2 + (cy - target[1]) ** 2, np.inf)
    k = int(np.argmin(dist))
    return np.array([cx[k], cy[k]]), True


def _project_small(
    target: np.ndarray, nx: np.ndarray, ny: np.ndarray, d: np.ndarray, tol: float
) -> tuple[np.ndarray | None, bool]:
    """Same as :func:`_project` in plain Python floats (faster for a handful of lines)."""
    t0, t1 = float(target[0]), float(target[1])
    nxl, nyl, dl = nx.tolist(), ny.tolist(), d.tolist()
    lines = range(len(dl))
    bound = [dk + tol * (1.0 + abs(dk)) for dk in dl]
    viol = [k for k in lines if nxl[k] * t0 + nyl[k] * t1 > bound[k]]
    if not viol:
        return target.copy(), True

    def feasible(x: float, y: float) -> bool:
        for m in lines:
            if nxl[m] * x + nyl[m] * y > bound[m]:
                return False
        return True

    for k in viol:
        s = nxl[k] * t0 + nyl[k] * t1 - dl[k]
        x, y = t0 - s * nxl[k], t1 - s * nyl[k]
        if feasible(x, y):
            return np.array([x, y]), True
    best: tuple[float, float] | None = None
    best_dist = float("inf")
    for k in viol:
        ak, bk, dk = nxl[k], nyl[k], dl[k]
        for m in lines:
            det = ak * nyl[m] - bk * nxl[m]
            if -1e-12 <= det <= 1e-12:
                continue
            x = (dk * nyl[m] - dl[m] * bk) / det
            y = (ak * dl[m] - nxl[m] * dk) / det
            dist = (x - t0) ** 2 + (y - t1) ** 2
            if dist < best_dist and feasible(x, y):
                best, best_dist = (x, y), dist
    if best is None:
        return None, False
    return np.array(best), True


def _project_auto(
    target: np.ndarray, nx: np.ndarray, ny: np.ndarray, d: np.ndarray, tol: float
) -> tuple[np.ndarray | None, bool]:
    """Dispatch to the plain-Python projection for few lines, the vectorised one otherwise."""
    if d.shape[0] <= 16:
        return _project_small(target, nx, ny, d, tol)
    return _project(target, nx, ny, d, tol)


def project_polygon(
    target: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    normals: np.ndarray,
    rhs: np.ndarray,
    tol: float = 1e-11,
) -> tuple[np.ndarray, bool]:
    """Euclidean projection of ``target`` onto ``{lower <= u <= upper, normals @ u <= rhs}``.

    The optimum is ``target`` itself, its projection onto a violated line, or a vertex on a
    violated line. A feasible line projection is optimal (the polygon lies inside that half-plane);
    otherwise all vertices on violated lines are enumerated at once and the nearest feasible one
    wins. The polygon is bounded (the box), so no feasible candidate means it is empty.

    Args:
        target: shape (2,).
        lower: lower corner of the box, shape (2,).
        upper: upper corner of the box, shape (2,).
        normals: unit normals of the half-planes, shape (M, 2).
        rhs: shape (M,).
        tol: feasibility tolerance, scaled by ``1 + |rhs|``.

    Returns:
        ``(u, nonempty)``; ``u`` is the projection, or ``clip(target)`` when the polygon is empty.
    """
    normals = np.asarray(normals, dtype=float).reshape(-1, 2)
    nx = np.concatenate([_BOX_NX, normals[:, 0]])
    ny = np.concatenate([_BOX_NY, normals[:, 1]])
    d = np.concatenate([[upper[0], -lower[0], upper[1], -lower[1]], np.asarray(rhs, dtype=float)])
    u, ok = _project(np.asarray(target, dtype=float), nx, ny, d, tol)
    if not ok:
        return np.clip(target, lower, upper), False
    return u, True


class CutPool:
    """The CVaR pieces found so far for one :class:`LinearizedProblem` (see the module docstring).

    A piece is an obstacle ``i`` and an order ``pi`` of its samples (the sorting of ``h_i`` at some
    control). At level ``b`` its half-plane is ``sum_j w_j (a_ij + g_ij . u) >= c_i`` with the tail
    weights ``w_{pi_m} = min(p_{pi_m}, b - sum_{m' < m} p_{pi_m'})_+ / b``.
    """

    def __init__(self, problem: LinearizedProblem, capacity: int = 32) -> None:
        self.problem = problem
        n, L = problem.a.shape
        p = np.asarray(problem.weights, dtype=float)
        self._a = np.ascontiguousarray(problem.a).reshape(-1)
        self._gx = np.ascontiguousarray(problem.g[..., 0]).reshape(-1)
        self._gy = np.ascontiguousarray(problem.g[..., 1]).reshape(-1)
        self.gx2, self.gy2 = self._gx.reshape(n, L), self._gy.reshape(n, L)
        self._p = np.ascontiguousarray(p).reshape(-1)
        self.offsets = (np.arange(n) * L)[:, None]
        # with equal weights within each row the sorted weights do not depend on the order
        self.uniform = bool(np.all(p == p[:, :1])) if n else True
        self._cum_before = np.arange(L)[None, :] * p[:, :1] if self.uniform else None
        self._p_row = p[:, :1] if self.uniform else None
        box = problem.lower, problem.upper
        self.box_d = np.array([box[1][0], -box[0][0], box[1][1], -box[0][1]])
        self.count = 0
        self._obstacle = np.empty(capacity, dtype=np.intp)
        self._flat = np.empty((capacity, L), dtype=np.intp)

    def tail_mass(
        self, levels_col: np.ndarray, flat: np.ndarray | None = None, rows: np.ndarray | None = None
    ) -> np.ndarray:
        """Tail mass of the sorted samples (shape of ``flat``) at levels (column vector)."""
        if self.uniform:
            cb = self._cum_before if rows is None else self._cum_before[rows]
            pr = self._p_row if rows is None else self._p_row[rows]
            return np.minimum(np.maximum(levels_col - cb, 0.0), pr)
        ws = self._p[flat]
        return np.minimum(np.maximum(levels_col - (np.cumsum(ws, axis=1) - ws), 0.0), ws)

    def add(self, obstacle: np.ndarray, flat: np.ndarray) -> None:
        """Add pieces: obstacle indices (K,) and flat sorted sample indices (K, L) into ``a.ravel()``."""
        k = obstacle.shape[0]
        if self.count + k > self._obstacle.shape[0]:
            cap = max(2 * self._obstacle.shape[0], self.count + k)
            ob = np.empty(cap, dtype=np.intp)
            fl = np.empty((cap, self._flat.shape[1]), dtype=np.intp)
            ob[: self.count] = self._obstacle[: self.count]
            fl[: self.count] = self._flat[: self.count]
            self._obstacle, self._flat = ob, fl
        self._obstacle[self.count : self.count + k] = obstacle
        self._flat[self.count : self.count + k] = flat
        self.count += k

    def halfplanes(
        self, levels: np.ndarray, c: np.ndarray, tol_c: np.ndarray, start: int = 0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Half-planes ``nx u_0 + ny u_1 <= d`` (unit normals) of pieces ``start..count``.

        The pieces are evaluated at ``levels`` (N,) with right-hand sides ``c`` (N,); the flag is True
        when a piece alone proves infeasibility.
        """
        k = self.count
        ob = self._obstacle[start:k]
        fl = self._flat[start:k]
        lev = levels[ob][:, None]
        w = self.tail_mass(lev, fl, ob) / lev
        gx = (w * self._gx[fl]).sum(axis=1)
        gy = (w * self._gy[fl]).sum(axis=1)
        bc = c[ob] - (w * self._a[fl]).sum(axis=1)
        norm = np.sqrt(gx * gx + gy * gy)
        flat_cut = norm < 1e-12
        if flat_cut.any():
            # "0 . u >= bc": infeasible if bc > 0, vacuous otherwise
            if np.any(bc[flat_cut] > tol_c[ob[flat_cut]]):
                return gx[:0], gy[:0], bc[:0], True
            keep = ~flat_cut
            gx, gy, bc, norm = gx[keep], gy[keep], bc[keep], norm[keep]
        inv = -1.0 / norm
        return gx * inv, gy * inv, bc * inv, False


def _levels(problem: LinearizedProblem, beta: np.ndarray | float) -> np.ndarray:
    levels = np.asarray(beta, dtype=float)
    if levels.shape != (problem.a.shape[0],):
        levels = np.broadcast_to(levels, (problem.a.shape[0],))
    if not ((levels > 0).all() and (levels <= 1).all()):
        raise ValueError(f"beta = {beta!r} is not allowed; risk levels must lie in (0, 1]")
    return levels


def solve(
    problem: LinearizedProblem,
    beta: np.ndarray | float,
    *,
    pool: CutPool | None = None,
    tol: float = 1e-9,
    shift: float = 0.0,
    max_iter: int | None = None,
    compiled: bool | None = None,
) -> SolveResult:
    """Solve the linearised problem exactly at risk level(s) ``beta`` (scalar or shape (N,)).

    Args:
        problem: the linearised problem.
        beta: risk level per obstacle (or one for all), in (0, 1].
        pool: pieces to reuse and extend (must belong to ``problem``); a fresh pool if None.
        tol: constraint tolerance, scaled by ``1 + |c_i|``.
        shift: solve with right-hand sides ``c - shift`` instead of ``c`` (used by the fallback).
        max_iter: cutting-plane rounds before giving up (default ``50 + 4 N``); reaching it proves
            nothing (status "max_iterations", which the dispatcher escalates to a certifying backend).
        compiled: run the compiled kernel (True), the numpy reference (False), or the default of
            :func:`safety_filter.kernels.use_compiled` (None). Both give the same decisions.

    Returns:
        A :class:`SolveResult`; ``extras["cvar"]`` holds the linearised CVaR per obstacle at ``u``.
    """
    t0 = time.perf_counter()
    levels = _levels(problem, beta)
    if pool is None:
        pool = CutPool(problem)
    elif pool.problem is not problem:
        raise ValueError("pool belongs to a different problem; create one CutPool per LinearizedProblem")
    lo, hi, target = problem.lower, problem.upper, problem.u_nominal
    a, gx, gy = problem.a, pool.gx2, pool.gy2
    c = problem.c - shift if shift else problem.c
    tol_c = tol * (1.0 + np.abs(c))
    lev_col = levels[:, None]
    mass_uniform = pool.tail_mass(lev_col) if pool.uniform else None
    max_iter = 50 + 4 * problem.num_obstacles if max_iter is None else max_iter
    if kernels.use_compiled(compiled):
        return _solve_compiled(problem, levels, pool, tol, c, max_iter, t0)
    n_cuts0 = pool.count

    def done(u: np.ndarray, feasible: bool, status: str, it: int, viol: float, cv: np.ndarray | None) -> SolveResult:
        return SolveResult(
            u=u, feasible=feasible, status=status, solver="exact", iterations=it,
            num_cuts=pool.count - n_cuts0, max_violation=viol, solve_time=time.perf_counter() - t0,
            extras={} if cv is None else {"cvar": cv},
        )

    u = np.minimum(np.maximum(target, lo), hi)
    nx, ny, d = _BOX_NX, _BOX_NY, pool.box_d
    if pool.count:
        cx, cy, cd, proof = pool.halfplanes(levels, c, tol_c)
        if proof:
            return done(u, False, "infeasible", 0, float("inf"), None)
        nx, ny, d = np.concatenate([nx, cx]), np.concatenate([ny, cy]), np.concatenate([d, cd])
        u_new, nonempty = _project_auto(target, nx, ny, d, 1e-11)
        if not nonempty:
            return done(u, False, "infeasible", 0, float("inf"), None)
        u = np.minimum(np.maximum(u_new, lo), hi)
    for it in range(1, max_iter + 1):
        h = a + gx * u[0] + gy * u[1]
        flat = np.argsort(h, axis=1) + pool.offsets
        mass = mass_uniform if mass_uniform is not None else pool.tail_mass(lev_col, flat)
        cv = (mass * h.ravel()[flat]).sum(axis=1) / levels
        viol = c - cv
        bad = viol > tol_c
        if not bad.any():
            return done(u, True, "solved", it, float(viol.max()), cv)
        idx = np.flatnonzero(bad)
        start = pool.count
        pool.add(idx, flat[idx])
        cx, cy, cd, proof = pool.halfplanes(levels, c, tol_c, start)
        if proof:
            return done(u, False, "infeasible", it, float(viol.max()), None)
        nx, ny, d = np.concatenate([nx, cx]), np.concatenate([ny, cy]), np.concatenate([d, cd])
        u_new, nonempty = _project_auto(target, nx, ny, d, 1e-11)
        if not nonempty:
            return done(u, False, "infeasible", it, float(viol.max()), None)
        u = np.minimum(np.maximum(u_new, lo), hi)
    cv = problem.cvar(u, levels)
    worst = float(np.max(c - cv))
    if np.all(c - cv <= tol_c):
        return done(u, True, "solved", max_iter, worst, cv)
    return done(u, False, "max_iterations", max_iter, worst, cv)


def _solve_compiled(
    problem: LinearizedProblem, levels: np.ndarray, pool: CutPool, tol: float, c: np.ndarray, max_iter: int, t0: float
) -> SolveResult:
    """:func:`solve` on the compiled kernel, sharing ``pool``'s pieces (same decisions as the numpy loop)."""
    from ..kernels import exact as kexact

    n, L = problem.a.shape
    n_cuts0 = pool.count
    c64 = _kernel_array
    u, code, it, viol, cv, pool._obstacle, pool._flat, pool.count = kexact.solve(
        c64(problem.a), c64(pool.gx2), c64(pool.gy2), c64(pool._p.reshape(n, L)), pool.uniform, c64(c), c64(levels),
        c64(problem.lower), c64(problem.upper), c64(problem.u_nominal), float(tol), int(max_iter),
        pool._obstacle, pool._flat, pool.count, True,
    )
    return SolveResult(
        u=u, feasible=code == kexact.SOLVED, status=STATUS_NAMES[code], solver="exact", iterations=int(it),
        num_cuts=pool.count - n_cuts0, max_violation=float(viol), solve_time=time.perf_counter() - t0,
        extras={} if code == kexact.INFEASIBLE else {"cvar": cv},
    )


def _kernel_array(x: np.ndarray) -> np.ndarray:
    """``x`` as a C-contiguous, writable float64 array (one compiled signature for every call)."""
    return np.require(x, dtype=float, requirements=("C", "W"))


class ExactBackend:
    """The exact cutting-plane backend behind the :class:`~safety_filter.solvers.base.Backend` interface.

    Its answers are always conclusive except at the iteration limit ("max_iterations").
    """

    name = "exact"

    def solve(
        self, problem: LinearizedProblem, levels: np.ndarray, pool: Any, tol: float, **options: Any
    ) -> SolveResult:
        """:func:`solve` (options: ``shift``, ``max_iter``, ``compiled``)."""
        return solve(problem, levels, pool=pool, tol=tol, **options)


def minimax_affine(
    gx: np.ndarray, gy: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, float]:
    """Exact ``min_{lower <= u <= upper} max_k (b_k - gx_k u_0 - gy_k u_1)`` (a 3-variable LP).

    The optimum is a vertex of the epigraph: a box corner, a box edge where two pieces are equal,
    or a point where three pieces are equal; all are enumerated at once (vectorised).

    Returns:
        ``(u, value)``.
    """
    m = b.shape[0]
    corners_x = np.array([lower[0], upper[0], lower[0], upper[0]])
    corners_y = np.array([lower[1], lower[1], upper[1], upper[1]])
    cx, cy = [corners_x], [corners_y]
    if m >= 2:
        ia, ib = np.triu_indices(m, 1)
        dx, dy, db = gx[ia] - gx[ib], gy[ia] - gy[ib], b[ia] - b[ib]  # pieces equal: dx u0 + dy u1 = db
        okx = np.abs(dx) > 1e-12
        oky = np.abs(dy) > 1e-12
        for y in (lower[1], upper[1]):
            cx.append(((db - dy * y) / np.where(okx, dx, 1.0))[okx])
            cy.append(np.full(int(okx.sum()), y))
        for x in (lower[0], upper[0]):
            cy.append(((db - dx * x) / np.where(oky, dy, 1.0))[oky])
            cx.append(np.full(int(oky.sum()), x))
    if m >= 3:
        ia, ib, ic = (t.ravel() for t in np.meshgrid(np.arange(m), np.arange(m), np.arange(m), indexing="ij"))
        keep = (ia < ib) & (ib < ic)
        ia, ib, ic = ia[keep], ib[keep], ic[keep]
        a11, a12, r1 = gx[ia] - gx[ib], gy[ia] - gy[ib], b[ia] - b[ib]
        a21, a22, r2 = gx[ia] - gx[ic], gy[ia] - gy[ic], b[ia] - b[ic]
        det = a11 * a22 - a12 * a21
        ok = np.abs(det) > 1e-12
        det = np.where(ok, det, 1.0)
        cx.append(((r1 * a22 - a12 * r2) / det)[ok])
        cy.append(((a11 * r2 - r1 * a21) / det)[ok])
    x = np.concatenate(cx)
    y = np.concatenate(cy)
    inside = (x >= lower[0] - 1e-12) & (x <= upper[0] + 1e-12) & (y >= lower[1] - 1e-12) & (y <= upper[1] + 1e-12)
    x, y = np.clip(x[inside], lower[0], upper[0]), np.clip(y[inside], lower[1], upper[1])
    f = np.max(b[:, None] - gx[:, None] * x - gy[:, None] * y, axis=0)
    k = int(np.argmin(f))
    return np.array([x[k], y[k]]), float(f[k])


def least_violating(
    problem: LinearizedProblem,
    beta: np.ndarray | float,
    *,
    pool: CutPool | None = None,
    tol: float = 1e-9,
    max_iter: int = 50,
) -> tuple[SolveResult, float]:
    """The control closest to ``u_nominal`` among those with the least uniform violation.

    ``s* = min_{u in box} max_i (c_i - CVaR_i(u))`` is found by Kelley's method on the pieces
    (each round an exact 3-variable LP, :func:`minimax_affine`, gives a lower bound; the true
    violation at its solution an upper bound), then the problem with right-hand sides ``c - s*``
    is solved exactly. With ``s* <= 0`` it is the ordinary solution.

    Returns:
        ``(result, s*)``; ``result.feasible`` is True only if ``s* <= 0`` (within ``tol``).
    """
    levels = _levels(problem, beta)
    pool = CutPool(problem) if pool is None else pool
    c = problem.c
    first = solve(problem, levels, pool=pool, tol=tol)
    if first.feasible:
        return first, 0.0
    lo, hi = problem.lower, problem.upper
    s_tol = 1e-7 * (1.0 + float(np.max(np.abs(c))))
    lev_col = levels[:, None]
    u = np.clip(problem.u_nominal, lo, hi)
    lower_bound = -np.inf
    best_u, upper_bound = u, float("inf")
    for _ in range(max_iter):
        h = problem.h(u)
        flat = np.argsort(h, axis=1) + pool.offsets
        viol = c - np.sum(pool.tail_mass(lev_col, flat) * h.ravel()[flat], axis=1) / levels
        if viol.max() < upper_bound:
            best_u, upper_bound = u, float(viol.max())
        if upper_bound - lower_bound <= s_tol:
            break
        new = np.flatnonzero(viol > lower_bound + s_tol)
        pool.add(new, flat[new])
        k = pool.count
        ob, fl = pool._obstacle[:k], pool._flat[:k]
        lev = levels[ob][:, None]
        w = pool.tail_mass(lev, fl, ob) / lev
        gxk = np.sum(w * pool._gx[fl], axis=1)
        gyk = np.sum(w * pool._gy[fl], axis=1)
        bk = c[ob] - np.sum(w * pool._a[fl], axis=1)
        u, lower_bound = minimax_affine(gxk, gyk, bk, lo, hi)
    shift = max(upper_bound, 0.0) + s_tol
    best = solve(problem, levels, pool=pool, tol=tol, shift=shift)
    if not best.feasible:  # pragma: no cover - best_u is feasible at this shift
        best = SolveResult(u=best_u, feasible=False, status="infeasible", solver="exact")
    best.feasible = False
    best.status = "infeasible"
    return best, shift
