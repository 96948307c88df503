"""Compiled update of the online calibration (:mod:`safety_filter.calibration`).

A loop translation of ``Calibrator._update_reference``: per env, restart on a reset or a robot jump; per row,
the nonconformity score of last step's samples against the observed position, the miss, quantile tracking per
rate and the discounted pinball loss; the env's pooled tracker; fresh rows from the pooled tracker; the radius
of the rate with the smallest loss. Same state and outputs as the reference (tests compare both). With ``grow``
it also writes the obstacle rows the filter sees (``Calibrator._apply``'s ``"radius"`` case); :func:`finite` is
the calibration layer's check of its input.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _pinball(e: float, q: float, alpha: float) -> float:
    if e > q:
        return (1.0 - alpha) * (e - q)
    return alpha * (q - e)


@numba.njit(cache=True)
def _score(prev: np.ndarray, px: float, py: float, rx: float, ry: float, egocentric: bool) -> float:
    """Score of one row: ``prev`` (L, 2) last step's samples, observed position (px, py), robot (rx, ry)."""
    best = np.inf
    for j in range(prev.shape[0]):
        if egocentric:
            dx, dy = prev[j, 0] - rx, prev[j, 1] - ry
        else:
            dx, dy = prev[j, 0] - px, prev[j, 1] - py
        d = math.sqrt(dx * dx + dy * dy)
        if d < best:
            best = d
    if egocentric:
        return max(best - math.sqrt((px - rx) ** 2 + (py - ry) ** 2), 0.0)
    return best


@numba.njit(cache=True)
def _pool(b: int, e_row: np.ndarray, scored: np.ndarray, pooled_q: np.ndarray, pooled_loss: np.ndarray,
          rates: np.ndarray, alpha: float, qmax: float, discount: float) -> None:
    """Update env ``b``'s pooled tracker with the mean miss and mean pinball loss of its scored rows."""
    count = 0
    for i in range(scored.shape[0]):
        count += scored[i]
    if count == 0:
        return
    for k in range(rates.shape[0]):
        err, pin = 0.0, 0.0
        for i in range(scored.shape[0]):
            if scored[i]:
                err += 1.0 if e_row[i] > pooled_q[b, k] else 0.0
                pin += _pinball(e_row[i], pooled_q[b, k], alpha)
        pooled_loss[b, k] = discount * pooled_loss[b, k] + pin / count
        pooled_q[b, k] = min(max(pooled_q[b, k] + rates[k] * (err / count - alpha), 0.0), qmax)


@numba.njit(cache=True)
def finite(robot, obstacles, mask, samples):
    """Whether every entry of the four arrays is finite (``np.isfinite(...).all()`` of each)."""
    for a in (robot.ravel(), obstacles.ravel(), mask.ravel()):
        for x in a:
            if not math.isfinite(x):
                return False
    for x in samples.ravel():
        if not math.isfinite(x):
            return False
    return True


@numba.njit(cache=True)
def _grown(obstacles, in_range, radius, out):
    """``out``: the obstacle rows with each in-range row's radius grown by ``radius``; whether any radius is nonzero.

    ``q = np.where(in_range, radius, 0.0)``; ``out = obstacles.copy(); out[..., 4] += q`` (``Calibrator._apply``).
    """
    nonzero = False
    for b in range(obstacles.shape[0]):
        for i in range(obstacles.shape[1]):
            q = radius[b, i] if in_range[b, i] else 0.0
            if q != 0.0:
                nonzero = True
            for c in range(4):
                out[b, i, c] = obstacles[b, i, c]
            out[b, i, 4] = obstacles[b, i, 4] + q
    return nonzero


@numba.njit(cache=True)
def update(robot, position, in_range, samples, valid, prev_samples, prev_position, prev_radius, q, loss, pooled_q,
           pooled_loss, prev_robot, started, rates, alpha, qmax, initial, discount, jump, egocentric, radius, miss,
           score, grow, grown):
    """One calibration step of B envs in place (state arrays) and into ``radius``, ``miss``, ``score`` (B, R).

    ``robot`` (B, >= 2) and ``position`` (B, R, >= 2) are read in their first two columns (the robot's and the
    obstacles' positions), so the observation's rows may be passed as they are. With ``grow``, ``grown`` (B, R, 5)
    gets the obstacle rows ``position`` (B, R, 5) with the radii added (:func:`_grown`), and the return value says
    whether any radius is nonzero; else ``grown`` is not read and False is returned.
    """
    nb, nr = in_range.shape
    nk = rates.shape[0]
    e_row = np.zeros(nr)
    scored = np.zeros(nr, dtype=np.bool_)
    for b in range(nb):
        dx, dy = robot[b, 0] - prev_robot[b, 0], robot[b, 1] - prev_robot[b, 1]
        if not started[b] or dx * dx + dy * dy > jump * jump:
            for i in range(nr):
                valid[b, i] = False
            for k in range(nk):
                pooled_q[b, k] = initial
                pooled_loss[b, k] = 0.0
            started[b] = True
        for i in range(nr):
            mx, my = position[b, i, 0] - prev_position[b, i, 0], position[b, i, 1] - prev_position[b, i, 1]
            scored[i] = valid[b, i] and in_range[b, i] and mx * mx + my * my <= jump * jump
            e_row[i] = 0.0
            score[b, i] = np.nan
            miss[b, i] = np.nan
            if scored[i]:
                e = _score(prev_samples[b, i], position[b, i, 0], position[b, i, 1], robot[b, 0], robot[b, 1],
                           egocentric)
                e_row[i] = e
                score[b, i] = e
                miss[b, i] = 1.0 if e > prev_radius[b, i] else 0.0
                for k in range(nk):
                    loss[b, i, k] = discount * loss[b, i, k] + _pinball(e, q[b, i, k], alpha)
                    err = 1.0 if e > q[b, i, k] else 0.0
                    q[b, i, k] = min(max(q[b, i, k] + rates[k] * (err - alpha), 0.0), qmax)
        _pool(b, e_row, scored, pooled_q, pooled_loss, rates, alpha, qmax, discount)
        for i in range(nr):
            if in_range[b, i] and not scored[i]:
                for k in range(nk):
                    q[b, i, k] = pooled_q[b, k]
                    loss[b, i, k] = pooled_loss[b, k]
            best = 0
            for k in range(1, nk):
                if loss[b, i, k] < loss[b, i, best]:
                    best = k
            chosen = q[b, i, best]
            radius[b, i] = chosen if in_range[b, i] else np.nan
            prev_radius[b, i] = chosen if in_range[b, i] else 0.0
            valid[b, i] = in_range[b, i]
            prev_position[b, i, 0] = position[b, i, 0]
            prev_position[b, i, 1] = position[b, i, 1]
            for j in range(samples.shape[2]):
                prev_samples[b, i, j, 0] = samples[b, i, j, 0]
                prev_samples[b, i, j, 1] = samples[b, i, j, 1]
        prev_robot[b, 0] = robot[b, 0]
        prev_robot[b, 1] = robot[b, 1]
    if grow:
        return _grown(position, in_range, radius, grown)
    return False
