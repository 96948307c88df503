"""Compiled whole filter step for the built-in barriers: linearisation, decision and restarts in one loop.

For the barrier kinds of :data:`BARRIER_CODES` ("distance", "cone", "zone") the per-sample barrier
values and their u-gradients (:func:`safety_filter.barriers.evaluate_xy`, translated element-wise in
:func:`barrier_xy`) are computed inside the per-env loop, so a step costs no numpy call per
obstacle (other barrier kinds take the reference engine: ``accepts`` of :data:`safety_filter.compiled.PAPER`).
The decision is :func:`safety_filter.kernels.batch.decide_env`, on the solver and search kernels. When no level is
feasible at the first linearisation, the kernel also runs the filter's linearisation restarts (the best points of a
grid over the box by the true, nonlinear constraint margin); only steps that stay infeasible need the reference path
(its fallback).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import batch as kbatch
from .cvar import WEIGHTED, cvar_row

BARRIER_CODES = {"distance": 0, "cone": 1, "zone": 2}
"""Barrier kinds with a compiled element-wise evaluation (``FilterConfig.barrier`` -> code)."""

EPS = 1e-9
"""Norms below this count as zero (as :data:`safety_filter.barriers.EPS`)."""

F_KAPPA, F_GAMMA, F_TOL, F_BETA_U, F_BETA_MAX, F_BISECTION_TOL, F_CERTIFY_TOL, F_BETA_MIN = range(8)
I_BARRIER, I_DERIVE, I_LOWER_TAIL, I_SHARED, I_KIND, I_NUM_CANDIDATES, I_RESTARTS, I_RESTART_GRID = range(8)
O_LEVELS, O_CAPS, O_CVAR, O_H_K, O_DELTA, O_CVAR_TRUE, O_CVAR_DIST = range(7)


@numba.njit(cache=True)
def barrier_xy(code: int, px: float, py: float, vx: float, vy: float, r2: float, kappa: float, scale: float):
    """One barrier value: ``(h, dh/dpx, dh/dpy, dh/dvx, dh/dvy, h_dist, delta)`` (delta 0 unless zone)."""
    hd = px * px + py * py - r2
    if code == 0:
        return hd, 2.0 * px, 2.0 * py, 0.0, 0.0, hd, 0.0
    if code == 1:
        s = math.sqrt(max(hd, 0.0))
        vn = math.sqrt(vx * vx + vy * vy)
        h = px * vx + py * vy + vn * s
        a = vn / s if s > EPS else 0.0
        b2 = s / vn if vn > EPS else 0.0
        return h, vx + a * px, vy + a * py, px + b2 * vx, py + b2 * vy, hd, 0.0
    pn2 = px * px + py * py
    vn2 = vx * vx + vy * vy
    if pn2 > EPS * EPS and vn2 > EPS * EPS:
        inv = 1.0 / math.sqrt(pn2 * vn2)
    else:
        pn2, vn2, inv = 1.0, 1.0, 0.0
    c = (px * vx + py * vy) * inv
    cp = c / pn2
    cv = c / vn2
    z = -kappa * c
    e = math.exp(-abs(z))  # one exponential for softplus and its derivative (the sigmoid)
    delta = scale * ((max(0.0, z)) + math.log1p(e)) / kappa
    dd = -scale * (1.0 / (1.0 + e) if z >= 0.0 else e / (1.0 + e))
    dpx, dpy = dd * (vx * inv - cp * px), dd * (vy * inv - cp * py)
    dvx, dvy = dd * (px * inv - cv * vx), dd * (py * inv - cv * vy)
    return hd - r2 * delta, 2.0 * px - r2 * dpx, 2.0 * py - r2 * dpy, -r2 * dvx, -r2 * dvy, hd, delta


@numba.njit(cache=True)
def _linearize_env(code, b, rows, samples, weights, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, u0, u1,
                   a, gx, gy, w, hd, dn, hv):
    """Barrier samples of env ``b``'s rows linearised about ``(u0, u1)`` into a, gx, gy (and w, h^D, Delta, h)."""
    L = weights.shape[2]
    pn0 = p0[b, 0] + (bp[0, 0] * u0 + bp[0, 1] * u1)
    pn1 = p0[b, 1] + (bp[1, 0] * u0 + bp[1, 1] * u1)
    vn0 = v0[b, 0] + (bv[0, 0] * u0 + bv[0, 1] * u1)
    vn1 = v0[b, 1] + (bv[1, 0] * u0 + bv[1, 1] * u1)
    for q in range(rows.shape[0]):
        r = rows[q]
        rr = r_safe[b, r]
        ovx, ovy = obstacles[b, r, 2], obstacles[b, r, 3]
        for j in range(L):
            h, hpx, hpy, hvx, hvy, hdist, delta = barrier_xy(
                code, pn0 - samples[b, r, j, 0], pn1 - samples[b, r, j, 1], vn0 - ovx, vn1 - ovy, rr * rr, kappa,
                scale[b, r],
            )
            g0 = hpx * bp[0, 0] + hpy * bp[1, 0] + hvx * bv[0, 0] + hvy * bv[1, 0]
            g1 = hpx * bp[0, 1] + hpy * bp[1, 1] + hvx * bv[0, 1] + hvy * bv[1, 1]
            gx[q, j] = g0
            gy[q, j] = g1
            a[q, j] = h - g0 * u0 - g1 * u1
            w[q, j] = weights[b, r, j]
            hd[q, j] = hdist
            dn[q, j] = delta
            hv[q, j] = h


@numba.njit(cache=True)
def _true_margin(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, u0, u1, c, levels,
                 h, v, ws, order):
    """``min_i CVaR_{levels_i}(h_i(u)) - c_i`` of the nonlinear barrier at ``u = (u0, u1)`` (``risk.cvar``)."""
    L = w.shape[1]
    pn0 = p0[b, 0] + (bp[0, 0] * u0 + bp[0, 1] * u1)
    pn1 = p0[b, 1] + (bp[1, 0] * u0 + bp[1, 1] * u1)
    vn0 = v0[b, 0] + (bv[0, 0] * u0 + bv[0, 1] * u1)
    vn1 = v0[b, 1] + (bv[1, 0] * u0 + bv[1, 1] * u1)
    margin = np.inf
    for q in range(rows.shape[0]):
        r = rows[q]
        rr = r_safe[b, r]
        for j in range(L):
            h[j] = barrier_xy(code, pn0 - samples[b, r, j, 0], pn1 - samples[b, r, j, 1], vn0 - obstacles[b, r, 2],
                              vn1 - obstacles[b, r, 3], rr * rr, kappa, scale[b, r])[0]
        margin = min(margin, cvar_row(h, w[q], levels[q], WEIGHTED, v, ws, order) - c[q])
    return margin


@numba.njit(cache=True)
def _certify_env(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, u0, u1, c, levels, tol,
                 out_obstacle, h_lin, hd_lin, at_lin):
    """Certify env ``b`` at the returned control ``u = (u0, u1)``.

    This is :func:`safety_filter.certify.certify` for the paper's one family: the true barrier's and the
    distance barrier's CVaR at each row's declared level go into ``out_obstacle`` (``O_CVAR_TRUE``,
    ``O_CVAR_DIST``); returns whether every row holds, ``CVaR - c >= -tol (1 + |c|)`` and
    ``CVaR(h^D) >= -tol``. With ``at_lin`` ``u`` is (bit for bit) the last linearisation point, whose barrier
    values ``h_lin`` and ``hd_lin`` (n, L) are then read instead of evaluated again (the same values).
    """
    L = w.shape[1]
    pn0 = p0[b, 0] + (bp[0, 0] * u0 + bp[0, 1] * u1)
    pn1 = p0[b, 1] + (bp[1, 0] * u0 + bp[1, 1] * u1)
    vn0 = v0[b, 0] + (bv[0, 0] * u0 + bv[0, 1] * u1)
    vn1 = v0[b, 1] + (bv[1, 0] * u0 + bv[1, 1] * u1)
    h, hd, v, ws = np.empty(L), np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    ok = True
    for q in range(rows.shape[0]):
        r = rows[q]
        rr = r_safe[b, r]
        if at_lin:
            h[:] = h_lin[q]
            hd[:] = hd_lin[q]
        else:
            for j in range(L):
                res = barrier_xy(code, pn0 - samples[b, r, j, 0], pn1 - samples[b, r, j, 1],
                                 vn0 - obstacles[b, r, 2], vn1 - obstacles[b, r, 3], rr * rr, kappa, scale[b, r])
                h[j] = res[0]
                hd[j] = res[5]
        cv_true = cvar_row(h, w[q], levels[q], WEIGHTED, v, ws, order)
        cv_dist = cvar_row(hd, w[q], levels[q], WEIGHTED, v, ws, order)
        out_obstacle[O_CVAR_TRUE, b, r] = cv_true
        out_obstacle[O_CVAR_DIST, b, r] = cv_dist
        if not (cv_true - c[q] >= -tol * (1.0 + abs(c[q])) and cv_dist >= -tol):
            ok = False
    return ok


@numba.njit(cache=True)
def _same_bits(x: float, y: float) -> bool:
    """Whether two floats are the same value with the same sign (``0.0`` and ``-0.0`` differ)."""
    return x == y and math.copysign(1.0, x) == math.copysign(1.0, y)


@numba.njit(cache=True)
def _linspace(start: float, stop: float, num: int) -> np.ndarray:
    """``np.linspace(start, stop, num)`` (same arithmetic)."""
    out = np.empty(num)
    div = num - 1
    step = (stop - start) / div
    for j in range(num):
        out[j] = (j / div) * (stop - start) + start if step == 0.0 else j * step + start
    out[num - 1] = stop
    return out


@numba.njit(cache=True)
def _restart_points(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, c, levels, lo, hi,
                    grid, num):
    """Return the ``num`` controls of a ``grid`` x ``grid`` mesh over the box with the largest true margin.

    Best first, shape (num, 2), as the filter's ``_restart_points`` (ties keep the mesh order).
    """
    L = w.shape[1]
    xs = _linspace(lo[0], hi[0], grid)
    ys = _linspace(lo[1], hi[1], grid)
    m = grid * grid
    margins = np.empty(m)
    h, v, ws = np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    for i in range(grid):
        for j in range(grid):
            margins[i * grid + j] = _true_margin(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv,
                                                 kappa, xs[j], ys[i], c, levels, h, v, ws, order)
    best = np.argsort(-margins, kind="mergesort")
    k = min(num, m)
    out = np.empty((k, 2))
    for q in range(k):
        out[q, 0] = xs[best[q] % grid]
        out[q, 1] = ys[best[q] // grid]
    return out


@numba.njit(cache=True)
def step(
    robot: np.ndarray,
    obstacles: np.ndarray,
    index: np.ndarray,
    count: np.ndarray,
    samples: np.ndarray,
    weights: np.ndarray,
    obstacle_now: np.ndarray,
    r_safe: np.ndarray,
    scale: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    bp: np.ndarray,
    bv: np.ndarray,
    box: np.ndarray,
    u_nominal: np.ndarray,
    caps: np.ndarray,
    fparams: np.ndarray,
    iparams: np.ndarray,
    out_f: np.ndarray,
    out_i: np.ndarray,
    out_obstacle: np.ndarray,
) -> None:
    """Linearise about the clipped nominal and decide (with linearisation restarts), for every env.

    Args:
        robot: the observation's robot rows, (B, 7) float64.
        obstacles: the observation's obstacle rows, (B, R, 5) float64.
        index: in-range rows of each env, (B, R) (first ``count[b]`` of ``index[b]`` used).
        count: number of in-range rows of each env, (B,).
        samples: predicted obstacle positions at k+1, (B, R, L, 2) [m].
        weights: normalised sample weights, (B, R, L).
        obstacle_now: obstacle position in ``h_k``, (B, R, 2) [m].
        r_safe: safe radii, (B, R) [m].
        scale: dynamic-zone scales of the barrier, (B, R).
        p0: next robot position at zero control, (B, 2) [m].
        v0: next robot velocity at zero control, (B, 2) [m/s].
        bp: control-to-next-position map, (2, 2) (``p_{k+1} = p0 + bp u``).
        bv: control-to-next-velocity map, (2, 2) (``v_{k+1} = v0 + bv u``).
        box: control box ``lo0, lo1, hi0, hi1``, (B, 4).
        u_nominal: nominal controls, (B, 2).
        caps: ``beta_u`` caps (adaptive) or the fixed levels, (B, R).
        fparams: kappa, gamma, tol, beta_u, beta_max, bisection_tol, certify_tol, beta_min (indices ``F_*``).
        iparams: barrier code, derive, lower tail, shared scope, search kind, num_candidates,
            linearization_restarts, restart_grid (``I_*``).
        out_f: output u_safe (2) and beta, (B, 3).
        out_i: output status, found, num_solves, inconclusive, the solves spent in restarts (all of
            which failed when ``found`` is 0), and certified (the check of :func:`_certify_env` at the
            returned control; computed where ``found``), (B, 6).
        out_obstacle: output levels, caps, cvar, h_k, delta, and on found envs the true barrier's and the
            distance barrier's CVaR at u_safe, on in-range rows (untouched elsewhere), (7, B, R).
    """
    nb, _, L = weights.shape
    code = iparams[I_BARRIER]
    kappa, gamma = fparams[F_KAPPA], fparams[F_GAMMA]
    derive, kind = iparams[I_DERIVE] != 0, iparams[I_KIND]
    lo = np.empty(2)
    hi = np.empty(2)
    target = np.empty(2)
    for b in range(nb):
        n = count[b]
        if n == 0:
            continue
        rows = index[b, :n]
        lo[0], lo[1], hi[0], hi[1] = box[b, 0], box[b, 1], box[b, 2], box[b, 3]
        target[0], target[1] = u_nominal[b, 0], u_nominal[b, 1]
        u0 = min(max(target[0], lo[0]), hi[0])
        u1 = min(max(target[1], lo[1]), hi[1])
        a, gx, gy, w = np.empty((n, L)), np.empty((n, L)), np.empty((n, L)), np.empty((n, L))
        hd, dn, hv = np.empty((n, L)), np.empty((n, L)), np.empty((n, L))
        c, dk, rs, bb = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        _linearize_env(code, b, rows, samples, weights, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, u0, u1,
                       a, gx, gy, w, hd, dn, hv)
        lin0, lin1 = u0, u1
        for q in range(n):
            r = rows[q]
            rr = r_safe[b, r]
            h, _, _, _, _, _, delta = barrier_xy(
                code, robot[b, 0] - obstacle_now[b, r, 0], robot[b, 1] - obstacle_now[b, r, 1],
                robot[b, 2] - obstacles[b, r, 2], robot[b, 3] - obstacles[b, r, 3], rr * rr, kappa, scale[b, r],
            )
            c[q] = (1.0 - gamma) * h
            dk[q] = delta
            rs[q] = rr
            bb[q] = caps[b, r]
            out_obstacle[O_H_K, b, r] = h
            out_obstacle[O_DELTA, b, r] = delta
        args = (fparams[F_TOL], iparams[I_LOWER_TAIL] != 0, iparams[I_SHARED] != 0, fparams[F_BISECTION_TOL],
                iparams[I_NUM_CANDIDATES], fparams[F_BETA_MIN])
        res = kbatch.decide_env(a, gx, gy, w, c, lo, hi, target, args[0], bb, derive, hd, dn, dk, rs,
                                fparams[F_BETA_U], gamma, fparams[F_BETA_MAX], args[1], args[2], kind, args[3],
                                args[4], args[5])
        solves = res[4]
        restart_solves = 0
        inconclusive = res[5]
        if not res[3] and iparams[I_RESTARTS] > 0 and not inconclusive:
            relaxed = res[7]  # the most relaxed levels: the fixed levels or the caps beta_bar_u
            points = _restart_points(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, c,
                                     relaxed, lo, hi, iparams[I_RESTART_GRID], iparams[I_RESTARTS])
            for k in range(points.shape[0]):
                _linearize_env(code, b, rows, samples, weights, obstacles, r_safe, scale, p0, v0, bp, bv, kappa,
                               points[k, 0], points[k, 1], a, gx, gy, w, hd, dn, hv)
                lin0, lin1 = points[k, 0], points[k, 1]
                res2 = kbatch.decide_env(a, gx, gy, w, c, lo, hi, target, args[0], bb, derive, hd, dn, dk, rs,
                                         fparams[F_BETA_U], gamma, fparams[F_BETA_MAX], args[1], args[2], kind,
                                         args[3], args[4], args[5])
                solves += res2[4]
                restart_solves += res2[4]
                inconclusive = inconclusive or res2[5]
                if res2[3] or inconclusive:
                    res = res2
                    break
        u, status, beta, found, _, _, levels, caps_used, cv = res
        out_f[b, 0] = min(max(u[0], lo[0]), hi[0])
        out_f[b, 1] = min(max(u[1], lo[1]), hi[1])
        out_f[b, 2] = beta
        out_i[b, 0] = status
        out_i[b, 1] = found
        out_i[b, 2] = solves
        out_i[b, 3] = inconclusive
        out_i[b, 4] = restart_solves
        for q in range(n):
            r = rows[q]
            out_obstacle[O_LEVELS, b, r] = levels[q]
            out_obstacle[O_CAPS, b, r] = caps_used[q]
            out_obstacle[O_CVAR, b, r] = cv[q]
        if found:
            at_lin = _same_bits(out_f[b, 0], lin0) and _same_bits(out_f[b, 1], lin1)
            out_i[b, 5] = _certify_env(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa,
                                       out_f[b, 0], out_f[b, 1], c, levels, fparams[F_CERTIFY_TOL], out_obstacle,
                                       hv, hd, at_lin)


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    B, R, L = 1, 1, 2
    f2 = np.ones((B, R))
    step(np.ones((B, 7)), np.ones((B, R, 5)), np.zeros((B, R), dtype=np.intp), np.ones(B, dtype=np.intp),
         np.zeros((B, R, L, 2)), np.full((B, R, L), 0.5), np.zeros((B, R, 2)), f2, f2, np.zeros((B, 2)),
         np.zeros((B, 2)), np.eye(2), np.eye(2), np.array([[-1.0, -1.0, 1.0, 1.0]]), np.zeros((B, 2)), f2 * 0.5,
         np.array([10.0, 0.1, 1e-9, 0.5, 0.99, 1e-3, 1e-6, 0.0]), np.array([2, 1, 1, 0, 0, 10, 2, 3], dtype=np.intp),
         np.empty((B, 3)), np.empty((B, 6), dtype=np.intp), np.full((7, B, R), np.nan))
