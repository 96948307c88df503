"""Compiled per-env decision of a batch of linearised problems (used by :mod:`safety_filter.batch`).

For each env ``b`` the in-range rows ``index[b, :count[b]]`` of the padded (B, R, ...) arrays are
gathered into one problem, ``beta_bar_u`` is derived per obstacle (if asked), and the risk level is
searched (or fixed) with the compiled exact solver: the same steps, in the same order, as
:meth:`safety_filter.SafetyFilter.filter` on the linearisation about the clipped nominal control.
"""

from __future__ import annotations

import numba
import numpy as np

from . import cvar, exact, search


@numba.njit(cache=True)
def _uniform_rows(w: np.ndarray) -> bool:
    for i in range(w.shape[0]):
        for j in range(1, w.shape[1]):
            if w[i, j] != w[i, 0]:
                return False
    return True


@numba.njit(cache=True)
def decide_env(a, gx, gy, w, c, lo, hi, target, tol, caps, derive, h_dist_next, delta_next, delta_now, r_safe,
               beta_u, gamma, beta_max, lower_tail, shared_scope, kind, bisection_tol, num_candidates):
    """One env: ``beta_bar_u`` (if ``derive``), then the search; arrays are the env's in-range rows.

    Returns:
        ``(u, status, beta, found, num_solves, inconclusive, levels, caps, cvar)``.
    """
    n = a.shape[0]
    uniform = _uniform_rows(w)
    bb = caps
    if derive:
        bb, _ = cvar.beta_bar_rows(h_dist_next, delta_next, delta_now, w, r_safe, beta_u, gamma, beta_max,
                                   lower_tail, uniform)
        if shared_scope:
            bb = np.full(n, bb.max())
    pool_ob = np.empty(32, dtype=np.intp)
    pool_fl = np.empty((32, a.shape[1]), dtype=np.intp)
    res = search.search(a, gx, gy, w, uniform, c, lo, hi, target, tol, 50 + 4 * n, bb, kind, bisection_tol,
                        num_candidates, pool_ob, pool_fl, np.intp(0))
    beta = res[5]
    levels = bb.copy() if kind == search.FIXED else np.minimum(beta, bb)
    cv = res[4]
    if res[6]:  # the exact CVaR at the selected control and levels (the search only bounds it)
        exact.cvar_at(a, gx, gy, w, uniform, c, levels, res[0][0], res[0][1], cv)
    return res[0], res[1], beta, res[6], res[7], res[8], levels, bb, cv


@numba.njit(cache=True)
def decide(
    a: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    w: np.ndarray,
    c: np.ndarray,
    index: np.ndarray,
    count: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
    tol: float,
    caps: np.ndarray,
    derive: bool,
    h_dist_next: np.ndarray,
    delta_next: np.ndarray,
    delta_now: np.ndarray,
    r_safe: np.ndarray,
    beta_u: float,
    gamma: float,
    beta_max: float,
    lower_tail: bool,
    shared_scope: bool,
    kind: int,
    bisection_tol: float,
    num_candidates: int,
    u_out: np.ndarray,
    status_out: np.ndarray,
    beta_out: np.ndarray,
    found_out: np.ndarray,
    solves_out: np.ndarray,
    inconclusive_out: np.ndarray,
    levels_out: np.ndarray,
    caps_out: np.ndarray,
    cvar_out: np.ndarray,
) -> None:
    """Decide every env of the batch; results are written into the ``*_out`` arrays.

    Only the first ``count[b]`` entries of the (B, R) outputs are written, in the order of ``index``.

    Args:
        a: offsets of the linearised barrier samples, (B, R, L).
        gx: u_0-gradients of the linearised barrier samples, (B, R, L).
        gy: u_1-gradients of the linearised barrier samples, (B, R, L).
        w: sample weights, (B, R, L).
        c: right-hand sides, (B, R).
        index: in-range rows of each env, (B, R) (first ``count[b]`` used).
        count: number of in-range rows of each env, (B,).
        lo: lower corner of the control box, (B, 2).
        hi: upper corner of the control box, (B, 2).
        target: nominal control, (B, 2).
        tol: constraint tolerance.
        caps: per-obstacle caps (adaptive: ``beta_u``, replaced when ``derive``) or fixed levels, (B, R).
        derive: derive ``beta_bar_u`` from the zone barrier (``risk.beta_bar``).
        h_dist_next: ``h^D_{k+1}`` on the samples, (B, R, L) [m^2].
        delta_next: ``Delta_{k+1}`` on the samples, (B, R, L).
        delta_now: ``Delta_k``, (B, R).
        r_safe: safe radii, (B, R) [m].
        beta_u: ``FilterConfig.beta_u``, the user-defined risk level.
        gamma: ``FilterConfig.gamma``, the CBF decay rate.
        beta_max: ``FilterConfig.beta_max``, the cap on ``beta_bar_u``.
        lower_tail: lower-tail (True) or upper-tail CVaR of Delta (``FilterConfig.delta_tail``).
        shared_scope: one ``beta_bar_u`` (the largest) for every obstacle of an env.
        kind: the search kind (:mod:`.search` codes).
        bisection_tol: tolerance of the bisection search on beta.
        num_candidates: number of candidate levels of the grid search.
        u_out: output safe controls, (B, 2).
        status_out: output solver status codes, (B,).
        beta_out: output risk levels, (B,).
        found_out: output flags, True where a feasible control was found, (B,).
        solves_out: output numbers of solves, (B,).
        inconclusive_out: output flags of inconclusive searches, (B,).
        levels_out: output per-obstacle levels, (B, R).
        caps_out: output per-obstacle caps used, (B, R).
        cvar_out: output per-obstacle CVaR at the selected control and levels, (B, R).
    """
    nb = a.shape[0]
    L = a.shape[2]
    for b in range(nb):
        n = count[b]
        if n == 0:
            continue
        rows = index[b, :n]
        ab = np.empty((n, L))
        gxb = np.empty((n, L))
        gyb = np.empty((n, L))
        wb = np.empty((n, L))
        hd = np.empty((n, L))
        dn = np.empty((n, L))
        cb = np.empty(n)
        bb = np.empty(n)
        dk = np.empty(n)
        rs = np.empty(n)
        for q in range(n):
            r = rows[q]
            ab[q] = a[b, r]
            gxb[q] = gx[b, r]
            gyb[q] = gy[b, r]
            wb[q] = w[b, r]
            hd[q] = h_dist_next[b, r]
            dn[q] = delta_next[b, r]
            cb[q] = c[b, r]
            bb[q] = caps[b, r]
            dk[q] = delta_now[b, r]
            rs[q] = r_safe[b, r]
        u, status, beta, found, solves, inconclusive, levels, caps_used, cv = decide_env(
            ab, gxb, gyb, wb, cb, lo[b], hi[b], target[b], tol, bb, derive, hd, dn, dk, rs, beta_u, gamma,
            beta_max, lower_tail, shared_scope, kind, bisection_tol, num_candidates)
        u_out[b, 0] = min(max(u[0], lo[b, 0]), hi[b, 0])
        u_out[b, 1] = min(max(u[1], lo[b, 1]), hi[b, 1])
        status_out[b] = status
        beta_out[b] = beta
        found_out[b] = found
        solves_out[b] = solves
        inconclusive_out[b] = inconclusive
        for q in range(n):
            caps_out[b, q] = caps_used[q]
            levels_out[b, q] = levels[q]
            cvar_out[b, q] = cv[q]


def warmup() -> None:
    """Compile (or load) the kernel of this module."""
    B, R, L = 1, 1, 2
    f3 = np.ones((B, R, L))
    f2 = np.ones((B, R))
    box = np.ones((B, 2))
    decide(f3, f3 * 0, f3 * 0, f3 * 0.5, f2 * 0, np.zeros((B, R), dtype=np.intp), np.ones(B, dtype=np.intp),
           -box, box, box * 0, 1e-9, f2 * 0.5, True, f3, f3, f2, f2, 0.5, 0.1, 0.99, True, False, 0, 1e-3, 10,
           np.empty((B, 2)), np.empty(B, dtype=np.intp), np.empty(B), np.empty(B, dtype=np.bool_),
           np.empty(B, dtype=np.intp), np.empty(B, dtype=np.bool_), np.empty((B, R)), np.empty((B, R)),
           np.empty((B, R)))
