"""Compiled horizon check of the backup layer (:mod:`safety_filter.backup`).

A loop translation of :func:`safety_filter.backup.horizon_reference` for the two robot models of
:mod:`safety_filter.dynamics` (double integrator, holonomic): per env and control, the next state; each backup
policy's target velocity there (maximal braking, hold, away from the most threatening row, perpendicular to it,
the free gap); the rollout tracking it within each step's control box; the smallest clearance over the rows and
steps. Same clearances as the reference (tests compare both).
"""

from __future__ import annotations

import math

import numba
import numpy as np

BRAKE, HOLD, AWAY, LEFT, RIGHT, GAP = 0, 1, 2, 3, 4, 5
"""Policy codes, in the order of :data:`safety_filter.backup.POLICIES`."""


@numba.njit(cache=True)
def _box(v: float, accel: bool, max_accel: float, max_speed: float, dt: float) -> tuple[float, float]:
    """Per-axis control bounds of :meth:`DoubleIntegrator.control_box` / :meth:`SingleIntegrator.control_box`."""
    if not accel:
        return -max_speed, max_speed
    lo = max(-max_accel, (-max_speed - v) / dt)
    hi = min(max_accel, (max_speed - v) / dt)
    if lo > hi:
        brake = -max_accel * np.sign(v)
        return brake, brake
    return lo, hi


@numba.njit(cache=True)
def _track(v: float, target: float, accel: bool, max_accel: float, max_speed: float, dt: float) -> float:
    lo, hi = _box(v, accel, max_accel, max_speed, dt)
    want = (target - v) / dt if accel else target
    return min(max(want, lo), hi)


@numba.njit(cache=True)
def _away(px, py, vx, vy, ov, center, r_safe, active, horizon):
    """Unit direction away from the most threatening active row (0, 0 without one)."""
    best, bx, by = np.inf, 0.0, 0.0
    for r in range(center.shape[0]):
        if not active[r]:
            continue
        rx, ry = px - center[r, 0], py - center[r, 1]
        wx, wy = vx - ov[r, 0], vy - ov[r, 1]
        t = -(rx * wx + ry * wy) / max(wx * wx + wy * wy, 1e-12)
        t = min(max(t, 0.0), horizon)
        gap = math.sqrt((rx + t * wx) ** 2 + (ry + t * wy) ** 2) - r_safe[r]
        if gap < best:
            best, bx, by = gap, rx, ry
    norm = math.sqrt(bx * bx + by * by)
    if norm > 1e-12:
        return bx / norm, by / norm
    return 0.0, 0.0


@numba.njit(cache=True)
def _gap(px, py, center, r_safe, active, headings, gap_range):
    """The heading of largest angular clearance to the active rows within ``gap_range``, as (cos, sin)."""
    rows = center.shape[0]
    bearing, half = np.empty(rows), np.empty(rows)
    count = 0
    for r in range(rows):
        if not active[r]:
            continue
        dx, dy = center[r, 0] - px, center[r, 1] - py
        dist = math.sqrt(dx * dx + dy * dy)
        if dist - r_safe[r] >= gap_range:
            continue
        bearing[count] = math.atan2(dy, dx)
        half[count] = math.asin(min(max(r_safe[r] / max(dist, 1e-12), 0.0), 1.0))
        count += 1
    best_score, best = -np.inf, 0.0
    two_pi = 2.0 * math.pi
    for m in range(headings.shape[0]):
        score = math.pi
        for i in range(count):
            d = (headings[m] - bearing[i]) % two_pi
            score = min(score, min(d, two_pi - d) - half[i])
        if score > best_score:
            best_score, best = score, headings[m]
    return math.cos(best), math.sin(best)


@numba.njit(cache=True)
def _clearance(px, py, step, dt, ov, center, reach, active):
    low = np.inf
    for r in range(center.shape[0]):
        if active[r]:
            dx = px - (center[r, 0] + step * dt * ov[r, 0])
            dy = py - (center[r, 1] + step * dt * ov[r, 1])
            low = min(low, math.sqrt(dx * dx + dy * dy) - reach[r])
    return low


@numba.njit(cache=True)
def _advance(px, py, vx, vy, ux, uy, accel, dt):
    if accel:
        return (px + dt * vx + 0.5 * dt * dt * ux, py + dt * vy + 0.5 * dt * dt * uy, vx + dt * ux, vy + dt * uy)
    return px + dt * ux, py + dt * uy, ux, uy


@numba.njit(cache=True)
def horizon(position, velocity, controls, ov, center, r_safe, reach, active, policies, headings, steps, dt, accel,
            max_accel, max_speed, gap_range, out):
    """Each backup's smallest clearance over the horizon, written to ``out`` (B, G, K) [m].

    Args:
        position: (B, 2) robot positions [m].
        velocity: (B, 2) robot velocities [m/s].
        controls: (B, G, 2) first controls.
        ov: (B, R, 2) obstacle velocities [m/s].
        center: (B, R, 2) sample means (positions at k+1) [m].
        r_safe: (B, R) safe radii [m].
        reach: (B, R) safe radii plus the samples' spread [m].
        active: (B, R) bool, the rows in range.
        policies: (K,) policy codes.
        headings: (H,) headings of the gap policy [rad].
        steps: rollout steps after the next state.
        dt: time step [s].
        accel: double integrator (else holonomic).
        max_accel: acceleration bound [m/s^2] (double integrator).
        max_speed: speed bound per axis [m/s].
        gap_range: [m], :data:`safety_filter.backup.GAP_RANGE`.
        out: (B, G, K) output.
    """
    b_count, g_count = controls.shape[0], controls.shape[1]
    horizon_s = steps * dt
    for b in range(b_count):
        for g in range(g_count):
            p1x, p1y, v1x, v1y = _advance(position[b, 0], position[b, 1], velocity[b, 0], velocity[b, 1],
                                          controls[b, g, 0], controls[b, g, 1], accel, dt)
            ax, ay = _away(p1x, p1y, v1x, v1y, ov[b], center[b], r_safe[b], active[b], horizon_s)
            gx, gy = _gap(p1x, p1y, center[b], r_safe[b], active[b], headings, gap_range)
            for k in range(policies.shape[0]):
                code = policies[k]
                tx, ty = 0.0, 0.0
                if code == HOLD:
                    tx, ty = v1x, v1y
                elif code == AWAY:
                    tx, ty = max_speed * ax, max_speed * ay
                elif code == LEFT:
                    tx, ty = -max_speed * ay, max_speed * ax
                elif code == RIGHT:
                    tx, ty = max_speed * ay, -max_speed * ax
                elif code == GAP:
                    tx, ty = max_speed * gx, max_speed * gy
                px, py, vx, vy = p1x, p1y, v1x, v1y
                low = _clearance(px, py, np.intp(0), dt, ov[b], center[b], reach[b], active[b])
                for j in range(1, steps + 1):
                    ux = _track(vx, tx, accel, max_accel, max_speed, dt)
                    uy = _track(vy, ty, accel, max_accel, max_speed, dt)
                    px, py, vx, vy = _advance(px, py, vx, vy, ux, uy, accel, dt)
                    low = min(low, _clearance(px, py, j, dt, ov[b], center[b], reach[b], active[b]))
                out[b, g, k] = low


@numba.njit(cache=True)
def summarize(samples, weights, active, r_safe, worst, center, r_out, reach):
    """Per row: the samples' weighted mean, the safe radius (0 off range) and the clearance reach.

    Args:
        samples: (B, R, L, 2) [m].
        weights: (B, R, L).
        active: (B, R) bool, the rows in range.
        r_safe: (B, R) safe radii [m] (NaN off range).
        worst: add the samples' largest distance from their mean to the reach.
        center: (B, R, 2) output [m].
        r_out: (B, R) output: the safe radius, 0 off range [m].
        reach: (B, R) output [m].
    """
    for b in range(samples.shape[0]):
        for r in range(samples.shape[1]):
            n = samples.shape[2]
            total, cx, cy = 0.0, 0.0, 0.0
            for j in range(n):
                w = weights[b, r, j] if active[b, r] else 1.0
                total += w
            for j in range(n):
                w = (weights[b, r, j] if active[b, r] else 1.0) / total
                cx += w * samples[b, r, j, 0]
                cy += w * samples[b, r, j, 1]
            center[b, r, 0], center[b, r, 1] = cx, cy
            radius = r_safe[b, r] if active[b, r] else 0.0
            spread = 0.0
            if worst:
                for j in range(n):
                    dx, dy = samples[b, r, j, 0] - cx, samples[b, r, j, 1] - cy
                    spread = max(spread, dx * dx + dy * dy)
            r_out[b, r] = radius
            reach[b, r] = radius + math.sqrt(spread)
