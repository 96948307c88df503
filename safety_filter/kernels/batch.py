"""Compiled decision of one env's linearised problem (used by the fused step, :mod:`.step`).

:func:`decide_env` derives ``beta_bar_u`` per obstacle (if asked) and searches (or fixes) the risk level with the
compiled exact solver: the same steps, in the same order, as :meth:`safety_filter.SafetyFilter.decide_reference` on
the linearisation about the clipped nominal control.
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
               beta_u, gamma, beta_max, lower_tail, shared_scope, kind, bisection_tol, num_candidates, beta_min):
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
                        num_candidates, beta_min, pool_ob, pool_fl, np.intp(0))
    beta = res[5]
    levels = bb.copy() if kind == search.FIXED else np.minimum(beta, bb)
    cv = res[4]
    if res[6]:  # the exact CVaR at the selected control and levels (the search only bounds it)
        exact.cvar_at(a, gx, gy, w, uniform, c, levels, res[0][0], res[0][1], cv)
    return res[0], res[1], beta, res[6], res[7], res[8], levels, bb, cv
