"""Compiled CVaR of weighted samples and the adaptive bound ``beta_bar_u`` (row by row).

Translations of :func:`safety_filter.risk.cvar`, :func:`safety_filter.risk.beta_bar` (both its
uniform-weight and general branches) and the segment-wise inverse of the CVaR profile
(``risk._inverse_sorted``); see those functions for the mathematics. Rows are sorted with a stable
sort, as in the reference.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import notice_compilation

notice_compilation()  # every kernel module imports this one: one stderr line when this process compiles a kernel

WEIGHTED = np.bool_(False)
"""``uniform=False`` where a kernel passes it to another one: a typed constant. numba compiles a kernel once per
argument type, and a bare ``False`` (or ``0``) is typed as that very constant (a literal), so it would compile the
callee once more beside its ``bool`` (``int64``) version; ``np.bool_`` / ``np.intp`` constants keep one signature."""

SMALL = 32
"""Rows up to this length are sorted by insertion (stable, no allocation); longer ones by merge sort."""


@numba.njit(cache=True)
def stable_argsort(x: np.ndarray, order: np.ndarray) -> None:
    """Stable ascending order of ``x`` (L,) into ``order`` (L,), the order of ``np.argsort(kind="stable")``."""
    L = x.shape[0]
    if L > SMALL:
        order[:] = np.argsort(x, kind="mergesort")
        return
    for j in range(L):
        order[j] = j
    for j in range(1, L):
        k = order[j]
        v = x[k]
        m = j - 1
        while m >= 0 and x[order[m]] > v:
            order[m + 1] = order[m]
            m -= 1
        order[m + 1] = k


@numba.njit(cache=True)
def cvar_sorted_row(v: np.ndarray, w: np.ndarray, beta: float, uniform: bool) -> float:
    """Lower-tail ``CVaR_beta`` of one row already sorted by value (v, w shape (L,)).

    With ``uniform`` the mass before sorted atom ``j`` is ``j w_0`` (as the reference's uniform
    branch), otherwise the running sum of the sorted weights.
    """
    total = 0.0
    before = 0.0
    for j in range(v.shape[0]):
        wj = w[j]
        cb = j * w[0] if uniform else before
        m = beta - cb
        m = max(m, 0.0)
        m = min(m, wj)
        total += m * v[j]
        before += wj
    return total / beta


@numba.njit(cache=True)
def _smallest(x: np.ndarray, k: int, order: np.ndarray) -> bool:
    """The first ``k`` indices of the stable ascending order of ``x`` (L,) into ``order[:k]``.

    Returns False (``order`` unspecified) where ``x`` has a value that is not finite. A partial insertion
    sort: ``order[:k]`` is kept sorted, ties in index order (as :func:`stable_argsort`).
    """
    cnt = 0
    for i in range(x.shape[0]):
        xi = x[i]
        if not math.isfinite(xi):
            return False
        if cnt < k:
            m = cnt - 1
            cnt += 1
        elif k > 0 and xi < x[order[k - 1]]:
            m = k - 2  # the last of the k drops out
        else:
            continue
        while m >= 0 and x[order[m]] > xi:
            order[m + 1] = order[m]
            m -= 1
        order[m + 1] = i
    return True


@numba.njit(cache=True)
def cvar_row(x: np.ndarray, w: np.ndarray, beta: float, uniform: bool, v: np.ndarray, ws: np.ndarray,
             order: np.ndarray) -> float:
    """``CVaR_beta`` of one unsorted row ``x`` (L,) with weights ``w`` (L,): bit for bit sort + :func:`cvar_sorted_row`.

    ``v``, ``ws`` (L,) and ``order`` (L,) are scratch space. Where every weight of the row is one value
    ``w0``, only the atoms before the tail mass reaches ``beta`` weigh in (the mass of each later atom is 0,
    and ``total + 0 * v_j`` is ``total`` unless ``total`` is zero): they are selected (:func:`_smallest`)
    rather than the whole row sorted, and summed in the same order. A zero total, a
    value that is not finite or unequal weights take the full sort.
    """
    L = x.shape[0]
    w0 = w[0]
    same = True
    for j in range(1, L):
        if w[j] != w0:
            same = False
            break
    if same:
        k = L
        before = 0.0
        for j in range(L):
            cb = j * w0 if uniform else before
            if cb >= beta:  # the mass of atom j and of every later one is 0
                k = j
                break
            before += w0
        if _smallest(x, k, order):
            total = 0.0
            before = 0.0
            for j in range(k):
                cb = j * w0 if uniform else before
                m = beta - cb
                m = max(m, 0.0)
                m = min(m, w0)
                total += m * x[order[j]]
                before += w0
            if total != 0.0:
                return total / beta
    stable_argsort(x, order)
    for j in range(L):
        v[j] = x[order[j]]
        ws[j] = w[order[j]]
    return cvar_sorted_row(v, ws, beta, uniform)


@numba.njit(cache=True)
def cvar_rows(values: np.ndarray, weights: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """``CVaR_{beta_i}`` of each row: values, weights shape (M, L), beta shape (M,); returns (M,)."""
    m, L = values.shape
    out = np.empty(m)
    v = np.empty(L)
    w = np.empty(L)
    order = np.empty(L, dtype=np.intp)
    for i in range(m):
        stable_argsort(values[i], order)
        for j in range(L):
            v[j] = values[i, order[j]]
            w[j] = weights[i, order[j]]
        out[i] = cvar_sorted_row(v, w, beta[i], WEIGHTED)
    return out


@numba.njit(cache=True)
def inverse_sorted_row(v: np.ndarray, w: np.ndarray, target: float, lo: float, beta_high: float) -> float:
    """Largest beta in ``[lo, beta_high]`` with ``CVaR_beta <= target`` on one sorted row (no lo check)."""
    cum = 0.0
    gsum = 0.0
    out = beta_high
    for j in range(v.shape[0]):
        wj = w[j]
        wv = wj * v[j]
        cb = cum
        gb = gsum
        cum += wj
        gsum += wv
        end = gsum / (cum if cum > 0.0 else 1.0)
        if cum > lo and end > target and wj > 0.0:
            denom = v[j] - target
            out = (v[j] * cb - gb) / denom if denom > 0.0 else beta_high
            break
    out = max(out, lo)
    out = min(out, beta_high)
    return out


@numba.njit(cache=True)
def _sort_row(x: np.ndarray, w: np.ndarray, sign: float, v_out: np.ndarray, w_out: np.ndarray,
              order: np.ndarray) -> None:
    """``sign * x`` sorted (stable) into ``v_out`` with its weights in ``w_out``."""
    for j in range(x.shape[0]):
        v_out[j] = sign * x[j]
    stable_argsort(v_out, order)
    for j in range(x.shape[0]):
        w_out[j] = w[order[j]]
        v_out[j] = sign * x[order[j]]


@numba.njit(cache=True)
def beta_bar_rows(
    h_dist_next: np.ndarray,
    delta_next: np.ndarray,
    delta_now: np.ndarray,
    weights: np.ndarray,
    r_safe: np.ndarray,
    beta_u: float,
    gamma: float,
    beta_max: float,
    lower_tail: bool,
    uniform: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """``(beta_bar_u, delta_{k+1})`` per row, shapes (N,); inputs as :func:`safety_filter.risk.beta_bar`.

    ``uniform``: every row has equal weights (the reference then uses its uniform branch).
    """
    n, L = h_dist_next.shape
    bb = np.full(n, beta_u)
    delta = np.empty(n)
    v = np.empty(L)
    w = np.empty(L)
    high = max(beta_u, beta_max)
    order = np.empty(L, dtype=np.intp)
    x = np.empty(L)
    for i in range(n):
        sign = 1.0 if lower_tail else -1.0
        for j in range(L):
            x[j] = sign * delta_next[i, j]
        tail = sign * cvar_row(x, weights[i], beta_u, uniform, v, w, order)
        d = (tail - (1.0 - gamma) * delta_now[i]) * r_safe[i] * r_safe[i]
        delta[i] = d
        if d > 0.0:
            _sort_row(h_dist_next[i], weights[i], 1.0, v, w, order)
            target = cvar_sorted_row(v, w, beta_u, uniform) + d
            b = inverse_sorted_row(v, w, target, beta_u, high)
            bb[i] = max(beta_u, b)
    return bb, delta


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    x = np.array([[0.0, 1.0]])
    w = np.full((1, 2), 0.5)
    cvar_rows(x, w, np.array([0.5]))
    beta_bar_rows(x, x, np.zeros(1), w, np.ones(1), 0.5, 0.1, 0.99, True, True)
