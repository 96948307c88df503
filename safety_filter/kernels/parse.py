"""Compiled checks and normalisation of a parsed batch of observations (:func:`safety_filter.problem.parse_batch`).

:func:`check_batch` is the value part of ``parse_batch`` in one loop over the float64 buffer it has already cast: the
magnitude bound (which also excludes NaN and inf), the mask, the radii, the nominal controls, the in-range rows and
the weights' normalisation, with numpy's own arithmetic (:func:`row_sum` is numpy's pairwise sum). It accepts or
hands back a code; on any nonzero code ``parse_batch`` runs its numpy code, which raises naming the key (or, for
:data:`RANK`, ranks the obstacles). The numpy code is the reference: the tests compare both on random and on bad
inputs.
"""

from __future__ import annotations

import numba
import numpy as np

from .cvar import notice_compilation

notice_compilation()

OK, REFUSED, RANK = 0, 1, 2
"""Codes of :func:`check_batch`: accepted; an entry refused (the numpy code raises); more in-range obstacles than
``max_obstacles`` (the numpy code ranks them)."""


@numba.njit(cache=True)
def row_sum(a: np.ndarray, start: int, n: int) -> float:
    """``a[start:start + n].sum()`` as numpy sums a contiguous float64 row (pairwise, blocks of 8 up to 128)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[start + i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
        r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
        i = 8
        m = n - (n % 8)
        while i < m:
            r0 += a[start + i]
            r1 += a[start + i + 1]
            r2 += a[start + i + 2]
            r3 += a[start + i + 3]
            r4 += a[start + i + 4]
            r5 += a[start + i + 5]
            r6 += a[start + i + 6]
            r7 += a[start + i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[start + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return row_sum(a, start, n2) + row_sum(a, start + n2, n - n2)


@numba.njit(cache=True)
def _check_env(b, robot, obs, mask, u, nominal_bound, max_obstacles, u_out):
    """Env ``b``'s robot radius, mask, radii and nominal (clipped into ``u_out``); a code of :func:`check_batch`."""
    if not robot[b, 6] > 0:
        return REFUSED
    count = 0
    for r in range(mask.shape[1]):
        m = mask[b, r]
        radius = obs[b, r, 4]
        if not radius >= 0:
            return REFUSED
        if m == 1:
            if radius == 0:
                return REFUSED
            count += 1
        elif m != 0:
            return REFUSED
    if 0 <= max_obstacles < count:
        return RANK
    for j in range(2):
        x = u[b, j]
        if not np.isfinite(x):
            return REFUSED
        y = x if x > -nominal_bound else -nominal_bound  # np.minimum(np.maximum(x, -bound), bound)
        u_out[b, j] = y if y < nominal_bound else nominal_bound
    return OK


@numba.njit(cache=True)
def _normalise(mask, weights, in_range, w_out):
    """The in-range rows (``mask == 1``) and their weights divided by their sums; a code of :func:`check_batch`."""
    nb, rows, L = weights.shape
    flat = weights.reshape(-1)
    uniform = 1.0 / max(L, 1)
    for b in range(nb):
        for r in range(rows):
            inside = mask[b, r] == 1
            in_range[b, r] = inside
            if not inside:
                w_out[b, r, :] = uniform
                continue
            start = (b * rows + r) * L
            total = 0.0 + row_sum(flat, start, L)
            if not total > 0:
                return REFUSED
            for j in range(L):
                x = flat[start + j]
                if x < 0:
                    return REFUSED
                w_out[b, r, j] = x / total
    return OK


@numba.njit(cache=True)
def check_batch(flat: np.ndarray, robot: np.ndarray, obs: np.ndarray, mask: np.ndarray, weights: np.ndarray,
                u: np.ndarray, bound: float, nominal_bound: float, max_obstacles: int, in_range: np.ndarray,
                w_out: np.ndarray, u_out: np.ndarray) -> int:
    """Check a batch's values and normalise its weights; returns :data:`OK`, :data:`REFUSED` or :data:`RANK`.

    Args:
        flat: every observation entry, float64 (the buffer the next four arrays are C-contiguous views of).
        robot: (B, 7).
        obs: (B, R, 5).
        mask: (B, R).
        weights: (B, R, L).
        u: the nominal controls, float64 (B, 2).
        bound: largest ``|entry|`` accepted (:data:`safety_filter.problem.MAX_MAGNITUDE`).
        nominal_bound: clip ``u`` to +- this per axis (``inf``: as given).
        max_obstacles: at most this many in-range rows per env (-1: any number).
        in_range: output (B, R) bool, ``mask == 1``.
        w_out: output (B, R, L): the weights normalised on in-range rows, ``1 / L`` elsewhere.
        u_out: output (B, 2): ``u`` clipped (may be ``u`` itself).
    """
    for k in range(flat.shape[0]):
        if not abs(flat[k]) <= bound:
            return REFUSED
    for b in range(robot.shape[0]):
        code = _check_env(b, robot, obs, mask, u, nominal_bound, max_obstacles, u_out)
        if code != OK:
            return code
    return _normalise(mask, weights, in_range, w_out)


def warmup() -> None:
    """Compile (or load) the kernels of this module."""
    B, R, L = 1, 1, 2
    flat = np.ones(7 + 5 + 1 + 2 * L + L)
    robot, obs, mask = flat[:7].reshape(B, 7), flat[7:12].reshape(B, R, 5), flat[12:13].reshape(B, R)
    weights = flat[13 + 2 * L:].reshape(B, R, L)
    check_batch(flat, robot, obs, mask, weights, np.zeros((B, 2)), 1e6, 1e3, -1, np.empty((B, R), dtype=np.bool_),
                np.empty((B, R, L)), np.empty((B, 2)))
