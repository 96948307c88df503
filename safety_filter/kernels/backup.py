"""Compiled horizon check and candidate search of the backup layer (:mod:`safety_filter.backup`).

* :func:`horizon`: a loop translation of :func:`safety_filter.backup.horizon_reference` for the two robot models of
  :mod:`safety_filter.dynamics` (double integrator, holonomic): per env and control, the next state; each backup
  policy's target velocity there (maximal braking, hold, away from the most threatening row, perpendicular to it,
  the free gap); the rollout tracking it within each step's control box; the smallest clearance over the rows and
  steps. Same clearances as the reference (tests compare both).
* :func:`check` (:func:`summarize` and :func:`margins` in one call): the layer's check of the engine's controls of a
  batch, only the margin and its backup; each rollout stops once it can no longer beat the best backup so far or
  the clearance, so the margins that pass and every backup are :func:`horizon`'s, to the bit.
* :func:`candidates` and :func:`search`: the search of :func:`safety_filter.backup.escape` for one env, nearest the
  engine's control first: the horizon check of each candidate as in :func:`check`, then, where it passes, the first
  step on the engine's families (:func:`_first_step`, :func:`safety_filter.certify.certify` in a loop, stopping at
  the first failing row); the loop stops at the first candidate passing both. A verdict within a relative band of
  the tolerance goes back to the caller, who decides it on the numpy check: the chosen control is the numpy
  search's whatever the last bits of either arithmetic.
* :func:`wide`: the wide escape of :func:`safety_filter.backup.wide_escape` for one env: the rollouts of the
  backups and the flee targets from every first control, each stopped once it cannot beat the best margin so far,
  the first controls clearest next state first (a margin never exceeds the next state's clearance; :func:`_ranked`,
  with ``"near_clear"`` only those clear over the near horizon), then the certificate at the chosen one
  (:func:`_first_step`): the reference's control and margin, to the bit.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .sound import _cvar_of, _look_value, _next_state
from .step import _linspace

BRAKE, HOLD, AWAY, LEFT, RIGHT, GAP = 0, 1, 2, 3, 4, 5
"""Policy codes, in the order of :data:`safety_filter.backup.POLICIES`."""
HZ_STEPS, HZ_ACCEL = 0, 1
"""Integer horizon settings (``hz_i``): rollout steps after the next state, double integrator (1) or holonomic (0)."""
HZ_DT, HZ_MAX_ACCEL, HZ_MAX_SPEED, HZ_GAP_RANGE, HZ_CLEARANCE = 0, 1, 2, 3, 4
"""Float horizon settings (``hz_f``): dt [s], acceleration bound [m/s^2], speed bound [m/s], ``GAP_RANGE`` [m], the
clearance a margin must exceed [m]."""
FI_KIND, FI_MODE = 0, 1
"""Integer columns of a family (``fam_i`` (F, 2)): its barrier code (:data:`.sound.BARRIER_CODES`) and look-ahead
mode (:data:`.sound.MODE_CODES`)."""
FF_HORIZON, FF_SHIFT, FF_BASE_WEIGHT = 0, 1, 2
"""Float columns of a family (``fam_f`` (F, 3)): look-ahead T [s], drift [s] and base weight of a second-order
family (:class:`safety_filter.certify.ConstraintFamily`)."""
CF_KAPPA, CF_TOL, CF_BAND = 0, 1, 2
"""Settings of the first-step check (``cert_f`` (3,)): kappa, ``certify_tol`` and the relative band of an undecided
verdict."""
FAIL, PASS, UNDECIDED = 0, 1, 2
"""Verdicts of :func:`_first_step`."""
SO_CHOSEN, SO_FOUND, SO_UNDECIDED, SO_POLICY, SO_CERTIFIED = range(5)
"""Integer outputs of :func:`search`: the chosen candidate, it passes both checks, the candidate whose verdict is
undecided (-1: none), the chosen control's backup (-1: none passes its horizon), its certificate's verdict."""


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
def _targets(p1x, p1y, v1x, v1y, ov, center, r_safe, active, policies, headings, horizon_s, max_speed, gap_range,
             tx, ty):
    """Each backup's target velocity from the state ``(p1, v1)`` into ``tx``, ``ty`` (K,) [m/s]."""
    ax, ay = _away(p1x, p1y, v1x, v1y, ov, center, r_safe, active, horizon_s)
    gx, gy = _gap(p1x, p1y, center, r_safe, active, headings, gap_range)
    for k in range(policies.shape[0]):
        code = policies[k]
        tx[k], ty[k] = 0.0, 0.0
        if code == HOLD:
            tx[k], ty[k] = v1x, v1y
        elif code == AWAY:
            tx[k], ty[k] = max_speed * ax, max_speed * ay
        elif code == LEFT:
            tx[k], ty[k] = -max_speed * ay, max_speed * ax
        elif code == RIGHT:
            tx[k], ty[k] = max_speed * ay, -max_speed * ax
        elif code == GAP:
            tx[k], ty[k] = max_speed * gx, max_speed * gy


@numba.njit(cache=True)
def _rollout(px, py, vx, vy, tx, ty, stop, steps, dt, accel, max_accel, max_speed, ov, center, reach, active):
    """The smallest clearance over the rollout tracking ``(tx, ty)`` from the state ``(p, v)`` at step 0 [m].

    Returns early, with the running minimum (a value ``<= stop``), once that minimum is ``<= stop``; with
    ``stop = -inf`` the whole rollout.
    """
    low = _clearance(px, py, np.intp(0), dt, ov, center, reach, active)
    if low <= stop:
        return low
    for j in range(1, steps + 1):
        ux = _track(vx, tx, accel, max_accel, max_speed, dt)
        uy = _track(vy, ty, accel, max_accel, max_speed, dt)
        px, py, vx, vy = _advance(px, py, vx, vy, ux, uy, accel, dt)
        low = min(low, _clearance(px, py, j, dt, ov, center, reach, active))
        if low <= stop:
            return low
    return low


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
    k_count = policies.shape[0]
    tx, ty = np.empty(k_count), np.empty(k_count)
    for b in range(b_count):
        for g in range(g_count):
            p1x, p1y, v1x, v1y = _advance(position[b, 0], position[b, 1], velocity[b, 0], velocity[b, 1],
                                          controls[b, g, 0], controls[b, g, 1], accel, dt)
            _targets(p1x, p1y, v1x, v1y, ov[b], center[b], r_safe[b], active[b], policies, headings, horizon_s,
                     max_speed, gap_range, tx, ty)
            for k in range(k_count):
                out[b, g, k] = _rollout(p1x, p1y, v1x, v1y, tx[k], ty[k], -np.inf, steps, dt, accel, max_accel,
                                        max_speed, ov[b], center[b], reach[b], active[b])


@numba.njit(cache=True)
def _margin(px, py, vx, vy, u0, u1, floor, ov, center, r_safe, reach, active, policies, headings, hz_i, hz_f, tx, ty):
    """The horizon margin of the control ``(u0, u1)`` at the state ``(p, v)``: ``(margin, policy)``.

    ``policy`` is the first backup of largest clearance and ``margin`` that clearance (both exactly as
    :func:`horizon` and its maximum give them) where the margin exceeds ``floor``; otherwise ``policy`` is -1 and
    ``margin`` some value ``<= floor``. Each rollout stops once it cannot beat the best so far (nor ``floor``).
    ``hz_i``, ``hz_f``: the ``HZ_*`` settings; ``tx``, ``ty``: (K,) scratch.
    """
    steps, accel = hz_i[HZ_STEPS], hz_i[HZ_ACCEL] != 0
    dt, max_accel, max_speed = hz_f[HZ_DT], hz_f[HZ_MAX_ACCEL], hz_f[HZ_MAX_SPEED]
    p1x, p1y, v1x, v1y = _advance(px, py, vx, vy, u0, u1, accel, dt)
    _targets(p1x, p1y, v1x, v1y, ov, center, r_safe, active, policies, headings, steps * dt, max_speed,
             hz_f[HZ_GAP_RANGE], tx, ty)
    best, policy = floor, -1
    for k in range(policies.shape[0]):
        low = _rollout(p1x, p1y, v1x, v1y, tx[k], ty[k], best, steps, dt, accel, max_accel, max_speed, ov, center,
                       reach, active)
        if low > best:
            best, policy = low, k
    return best, policy


@numba.njit(cache=True)
def margins(position, velocity, controls, ov, center, r_safe, reach, active, policies, headings, hz_i, hz_f, floor,
            out_margin, out_policy):
    """The horizon margin and backup of one control per env (:func:`_margin`), written to the outputs.

    Args:
        position: (B, 2) robot positions [m].
        velocity: (B, 2) robot velocities [m/s].
        controls: (B, 2) controls applied at the current state.
        ov: (B, R, 2) obstacle velocities [m/s].
        center: (B, R, 2) sample means (positions at k+1) [m].
        r_safe: (B, R) safe radii [m].
        reach: (B, R) safe radii plus the samples' spread [m].
        active: (B, R) bool, the rows in range.
        policies: (K,) policy codes.
        headings: (H,) headings of the gap policy [rad].
        hz_i: (2,) the ``HZ_STEPS``, ``HZ_ACCEL`` settings.
        hz_f: (5,) the ``HZ_DT``, ``HZ_MAX_ACCEL``, ``HZ_MAX_SPEED``, ``HZ_GAP_RANGE``, ``HZ_CLEARANCE`` settings.
        floor: margins at or below it are not computed exactly (their backup is -1) [m].
        out_margin: (B,) the margin [m] (exact where ``out_policy >= 0``).
        out_policy: (B,) the backup that attains it, -1 where the margin is ``<= floor``.
    """
    tx, ty = np.empty(policies.shape[0]), np.empty(policies.shape[0])
    for b in range(controls.shape[0]):
        out_margin[b], out_policy[b] = _margin(position[b, 0], position[b, 1], velocity[b, 0], velocity[b, 1],
                                               controls[b, 0], controls[b, 1], floor, ov[b], center[b], r_safe[b],
                                               reach[b], active[b], policies, headings, hz_i, hz_f, tx, ty)


@numba.njit(cache=True)
def _row(f, i, fam_i, fam_f, kappa, pn0, pn1, vn0, vn1, smp, w, ov, r2, scale, c, row_levels, declared, h, v, ws,
         order):
    """Row ``i`` of family ``f`` of :func:`_first_step` (``f = F``: the contact check): ``(CVaR, margin, rhs)``."""
    contact = f == fam_i.shape[0]
    kind, mode = (0, 0) if contact else (fam_i[f, FI_KIND], fam_i[f, FI_MODE])
    T, shift, bw = (0.0, 0.0, 0.0) if contact else (fam_f[f, FF_HORIZON], fam_f[f, FF_SHIFT], fam_f[f, FF_BASE_WEIGHT])
    vx, vy = vn0 - ov[i, 0], vn1 - ov[i, 1]
    for j in range(smp.shape[1]):
        px, py = pn0 - smp[i, j, 0], pn1 - smp[i, j, 1]
        h[j] = _look_value(kind, px, py, vx, vy, T, mode, kappa, r2[i], scale[i])
        if bw != 0.0:
            h[j] = (_look_value(kind, px + shift * vx, py + shift * vy, vx, vy, T, mode, kappa, r2[i], scale[i])
                    - bw * h[j])
    if contact:
        cv = _cvar_of(h, w[i], declared[i], v, ws, order)
        return cv, cv, 0.0
    n = declared.shape[0]
    cv = _cvar_of(h, w[i], row_levels[f * n + i], v, ws, order)
    return cv, cv - c[f * n + i], c[f * n + i]


@numba.njit(cache=True)
def _first_step(u0, u1, fam_i, fam_f, cert_f, smp, w, ov, r2, scale, p0, v0, bp, bv, c, row_levels, declared, hint,
                cvar_true, cvar_dist, margin):
    """:func:`safety_filter.certify.certify` at ``(u0, u1)``, robust to the last bits of its arithmetic.

    Every family f (its own kind, look-ahead and drift, as :func:`safety_filter.certify.family_cvar` evaluates
    it) on every row, ``CVaR - rhs >= -tol (1 + |rhs|)``, then the contact check ``CVaR(h^D) >= -tol`` at the
    declared levels. Returns :data:`FAIL` where some row fails even at the tolerance grown by the relative band
    ``CF_BAND``, :data:`PASS` where every row passes even at the tolerance shrunk by it, :data:`UNDECIDED` otherwise
    (the caller decides on the numpy check). The values at ``u`` go to ``cvar_true`` (the first family),
    ``cvar_dist`` and ``margin`` (the smallest over the families), (n,).

    ``hint`` (2,) int: None, or the family and row that failed last; that row is checked first and the check stops
    at the first failing row (the verdict is the same, the values are then incomplete); it is updated.
    """
    n, L = smp.shape[0], smp.shape[1]
    kappa, tol, band = cert_f[CF_KAPPA], cert_f[CF_TOL], cert_f[CF_BAND]
    loose, strict = tol * (1.0 + band), tol * (1.0 - band)
    pn0, pn1, vn0, vn1 = _next_state(p0, v0, bp, bv, u0, u1)
    h, v, ws = np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    if hint is not None and hint[0] >= 0:
        _, m, rhs = _row(hint[0], hint[1], fam_i, fam_f, kappa, pn0, pn1, vn0, vn1, smp, w, ov, r2, scale, c,
                         row_levels, declared, h, v, ws, order)
        if not m >= -loose * (1.0 + abs(rhs)):
            return FAIL
    verdict = PASS
    for f in range(fam_i.shape[0] + 1):
        for i in range(n):
            cv, m, rhs = _row(f, i, fam_i, fam_f, kappa, pn0, pn1, vn0, vn1, smp, w, ov, r2, scale, c, row_levels,
                              declared, h, v, ws, order)
            if f == fam_i.shape[0]:
                cvar_dist[i] = cv
            else:
                margin[i] = m if f == 0 else min(margin[i], m)
                if f == 0:
                    cvar_true[i] = cv
            if not m >= -loose * (1.0 + abs(rhs)):
                if hint is not None:
                    hint[0], hint[1] = f, i
                    return FAIL
                verdict = FAIL
            elif verdict == PASS and not m >= -strict * (1.0 + abs(rhs)):
                verdict = UNDECIDED
    return verdict


@numba.njit(cache=True)
def candidates(velocity, lo, hi, u_engine, first, grid, hz_i, hz_f, out):
    """The candidates of :func:`safety_filter.backup.search_inputs`, nearest ``u_engine`` first, into ``out``.

    :func:`safety_filter.fallback.candidates` (the ``grid`` x ``grid`` grid over the box, maximal braking, the
    engine's control clipped to the box) and the backups' first controls, in that order, then sorted (stable) by
    the squared distance to ``u_engine``: the same arithmetic as the numpy reference.

    Args:
        velocity: (2,) robot velocity [m/s].
        lo: (2,) the control box's lower bounds.
        hi: (2,) its upper bounds.
        u_engine: (2,) the engine's control.
        first: (K, 2) the backups' first controls, clipped to the box.
        grid: points per axis.
        hz_i: (2,) ``HZ_*`` integer settings (the robot model).
        hz_f: (5,) ``HZ_*`` float settings.
        out: (grid^2 + 2 + K, 2) output.
    """
    accel, dt, max_accel, max_speed = hz_i[HZ_ACCEL] != 0, hz_f[HZ_DT], hz_f[HZ_MAX_ACCEL], hz_f[HZ_MAX_SPEED]
    xs, ys = _linspace(lo[0], hi[0], grid), _linspace(lo[1], hi[1], grid)
    raw = np.empty_like(out)
    for i in range(grid):
        for j in range(grid):
            raw[i * grid + j, 0], raw[i * grid + j, 1] = xs[j], ys[i]
    q = grid * grid
    for a in range(2):
        brake = 0.0
        if accel:  # DoubleIntegrator.brake: -v / dt within the model's box
            box_lo, box_hi = _box(velocity[a], accel, max_accel, max_speed, dt)
            brake = min(max(-velocity[a] / dt, box_lo), box_hi)
        raw[q, a] = min(max(brake, lo[a]), hi[a])
        raw[q + 1, a] = min(max(u_engine[a], lo[a]), hi[a])
        for k in range(first.shape[0]):
            raw[q + 2 + k, a] = first[k, a]
    dist = np.empty(raw.shape[0])
    for g in range(raw.shape[0]):
        dx, dy = raw[g, 0] - u_engine[0], raw[g, 1] - u_engine[1]
        dist[g] = dx * dx + dy * dy
    order = np.argsort(dist, kind="mergesort")
    for g in range(raw.shape[0]):
        out[g, 0], out[g, 1] = raw[order[g], 0], raw[order[g], 1]


@numba.njit(cache=True)
def search(position, velocity, cand, ov, center, r_safe, reach, policies, headings, hz_i, hz_f, fam_i, fam_f, cert_f,
           smp, w, r2, scale, p0, v0, bp, bv, c, row_levels, declared, decided, start, cand_margin, cand_policy,
           out_i, out_f, cvar_true, cvar_dist, margin):
    """The candidate search of one env (:func:`safety_filter.backup.escape`, steps 3-4), nearest first.

    Candidates ``start..G-1`` in order: the horizon check (margin above ``HZ_CLEARANCE``), then the first-step
    check (:func:`_first_step`, or ``decided[g]`` where the caller already decided it: 0 fails, 1 passes); the first
    passing both is chosen and the loop stops. An undecided verdict stops the call (``out_i[SO_UNDECIDED] = g``)
    for the caller to decide it and call again from ``start = g``. Where none passes, the candidate of largest
    horizon margin (the first of them) is chosen. The certificate's values at the chosen control go to
    ``cvar_true``, ``cvar_dist``, ``margin`` (n,), its verdict to ``out_i[SO_CERTIFIED]``.

    Args:
        position: (2,) robot position [m].
        velocity: (2,) robot velocity [m/s].
        cand: (G, 2) candidates, nearest the engine's control first.
        ov: (n, 2) the in-range rows' velocities [m/s].
        center: (n, 2) their sample means [m].
        r_safe: (n,) their safe radii [m].
        reach: (n,) the safe radii plus the samples' spread [m] (the crowd of :func:`horizon`, one env).
        policies: (K,) policy codes.
        headings: (H,) headings of the gap policy [rad].
        hz_i: (2,) ``HZ_*`` integer settings (:func:`margins`).
        hz_f: (5,) ``HZ_*`` float settings.
        fam_i: (F, 2) the families' ``FI_*`` columns (the engine's families, in order).
        fam_f: (F, 3) their ``FF_*`` columns.
        cert_f: (3,) ``CF_*`` settings.
        smp: (n, L, 2) samples at k+1 [m].
        w: (n, L) their weights.
        r2: (n,) squared safe radii [m^2].
        scale: (n,) zone scales.
        p0: (2,) next position at u = 0 [m].
        v0: (2,) next velocity at u = 0 [m/s].
        bp: (2, 2) ``d p_{k+1} / du``.
        bv: (2, 2) ``d v_{k+1} / du``.
        c: (F n,) right-hand sides of the stacked families.
        row_levels: (F n,) their levels.
        declared: (n,) the declared levels (the contact check's).
        decided: (G,) int8, -1 or the caller's verdict of a candidate's first step.
        start: the first candidate to check.
        cand_margin: (G,) the candidates' margins [m], exact where ``cand_policy >= 0`` (kept between calls).
        cand_policy: (G,) their backups, -1 where the margin does not exceed the clearance.
        out_i: (5,) ``SO_*`` outputs.
        out_f: (1,) the chosen control's horizon margin [m].
        cvar_true: (n,) output: the certificate's CVaR of the first family at the chosen control.
        cvar_dist: (n,) output: its contact CVaR at the declared levels.
        margin: (n,) output: its margins, the smallest over the families.
    """
    g_count = cand.shape[0]
    n = declared.shape[0]
    active = np.ones(n, dtype=np.bool_)
    tx, ty = np.empty(policies.shape[0]), np.empty(policies.shape[0])
    px, py, vx, vy = position[0], position[1], velocity[0], velocity[1]
    out_i[SO_UNDECIDED] = -1
    hint = np.full(2, -1, dtype=np.intp)
    for g in range(start, g_count):
        m, k = _margin(px, py, vx, vy, cand[g, 0], cand[g, 1], hz_f[HZ_CLEARANCE], ov, center, r_safe, reach, active,
                       policies, headings, hz_i, hz_f, tx, ty)
        cand_margin[g], cand_policy[g] = m, k
        if k < 0:
            continue
        verdict = decided[g]
        if verdict < 0:
            verdict = _first_step(cand[g, 0], cand[g, 1], fam_i, fam_f, cert_f, smp, w, ov, r2, scale, p0, v0, bp, bv,
                                  c, row_levels, declared, hint, cvar_true, cvar_dist, margin)
        elif verdict == PASS:  # the certificate's values at the control the caller decided
            _first_step(cand[g, 0], cand[g, 1], fam_i, fam_f, cert_f, smp, w, ov, r2, scale, p0, v0, bp, bv, c,
                        row_levels, declared, None, cvar_true, cvar_dist, margin)
        if verdict == UNDECIDED:
            out_i[SO_UNDECIDED] = g
            return
        if verdict == PASS:
            out_i[SO_CHOSEN], out_i[SO_FOUND], out_i[SO_POLICY], out_i[SO_CERTIFIED] = g, 1, k, PASS
            out_f[0] = m
            return
    pick, best = -1, -np.inf
    for g in range(g_count):  # none passes: the largest margin among those above the clearance, if any
        if cand_policy[g] >= 0 and (pick < 0 or cand_margin[g] > best):
            pick, best = g, cand_margin[g]
    if pick < 0:  # no margin above the clearance: every margin, each rollout stopped once it cannot win
        for g in range(g_count):
            m, k = _margin(px, py, vx, vy, cand[g, 0], cand[g, 1], best, ov, center, r_safe, reach, active, policies,
                           headings, hz_i, hz_f, tx, ty)
            if k >= 0 or pick < 0:
                pick, best = g, m
        cand_policy[pick] = -1
    out_i[SO_CHOSEN], out_i[SO_FOUND], out_i[SO_POLICY] = pick, 0, cand_policy[pick]
    out_f[0] = best
    out_i[SO_CERTIFIED] = _first_step(cand[pick, 0], cand[pick, 1], fam_i, fam_f, cert_f, smp, w, ov, r2, scale, p0,
                                      v0, bp, bv, c, row_levels, declared, None, cvar_true, cvar_dist, margin)


@numba.njit(cache=True)
def _summarize_row(samples, weights, active, r_safe, worst):
    """One row of :func:`summarize`: ``(center_x, center_y, r_safe (0 off range), reach)``."""
    n = samples.shape[0]
    total, cx, cy = 0.0, 0.0, 0.0
    for j in range(n):
        w = weights[j] if active else 1.0
        total += w
    for j in range(n):
        w = (weights[j] if active else 1.0) / total
        cx += w * samples[j, 0]
        cy += w * samples[j, 1]
    radius = r_safe if active else 0.0
    spread = 0.0
    if worst:
        for j in range(n):
            dx, dy = samples[j, 0] - cx, samples[j, 1] - cy
            spread = max(spread, dx * dx + dy * dy)
    return cx, cy, radius, radius + math.sqrt(spread)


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
            center[b, r, 0], center[b, r, 1], r_out[b, r], reach[b, r] = _summarize_row(
                samples[b, r], weights[b, r], active[b, r], r_safe[b, r], worst)


@numba.njit(cache=True)
def check(robot, obstacles, samples, weights, active, r_safe, worst, controls, policies, headings, hz_i, hz_f, floor,
          out_margin, out_policy):
    """:func:`summarize` and :func:`margins` in one call, on the observation's arrays (B envs, R rows).

    Args:
        robot: (B, 7) robot rows (position, velocity, ...).
        obstacles: (B, R, 5) obstacle rows (position, velocity, radius).
        samples: (B, R, L, 2) predicted positions at k+1 [m].
        weights: (B, R, L) their weights.
        active: (B, R) bool, the rows in range.
        r_safe: (B, R) safe radii [m] (NaN off range).
        worst: the ``"worst"`` risk (the reach grown by the samples' spread).
        controls: (B, 2) controls applied at the current state.
        policies: (K,) policy codes.
        headings: (H,) headings of the gap policy [rad].
        hz_i: (2,) ``HZ_*`` integer settings.
        hz_f: (5,) ``HZ_*`` float settings.
        floor: as in :func:`margins` [m].
        out_margin: (B,) output, as in :func:`margins` [m].
        out_policy: (B,) output, as in :func:`margins`.
    """
    rows = active.shape[1]
    center, r_out, reach = np.empty((rows, 2)), np.empty(rows), np.empty(rows)
    ov = np.empty((rows, 2))
    tx, ty = np.empty(policies.shape[0]), np.empty(policies.shape[0])
    for b in range(controls.shape[0]):
        for r in range(rows):
            center[r, 0], center[r, 1], r_out[r], reach[r] = _summarize_row(samples[b, r], weights[b, r], active[b, r],
                                                                            r_safe[b, r], worst)
            ov[r, 0], ov[r, 1] = obstacles[b, r, 2], obstacles[b, r, 3]
        out_margin[b], out_policy[b] = _margin(robot[b, 0], robot[b, 1], robot[b, 2], robot[b, 3], controls[b, 0],
                                               controls[b, 1], floor, ov, center, r_out, reach, active[b], policies,
                                               headings, hz_i, hz_f, tx, ty)


@numba.njit(cache=True)
def _wide_margin(p1x, p1y, v1x, v1y, floor, cap, flee, ov, center, r_safe, reach, active, policies, headings, hz_i,
                 hz_f, tx, ty):
    """The margin of a next state over the backups and the fixed targets ``flee`` (E, 2) [m/s], above ``floor``.

    The largest over the rollouts (the backups' targets from the next state, then each row of ``flee``) of the
    smallest clearance, exact where it exceeds ``floor``; otherwise some value ``<= floor`` (each rollout stops
    once it cannot beat the best so far). ``cap``: the next state's clearance, which no rollout exceeds (the
    rollouts stop once one reaches it). ``tx``, ``ty``: (K,) scratch.
    """
    steps, accel = hz_i[HZ_STEPS], hz_i[HZ_ACCEL] != 0
    dt, max_accel, max_speed = hz_f[HZ_DT], hz_f[HZ_MAX_ACCEL], hz_f[HZ_MAX_SPEED]
    _targets(p1x, p1y, v1x, v1y, ov, center, r_safe, active, policies, headings, steps * dt, max_speed,
             hz_f[HZ_GAP_RANGE], tx, ty)
    k_count = policies.shape[0]
    best = floor
    for k in range(k_count + flee.shape[0]):
        gx, gy = (tx[k], ty[k]) if k < k_count else (flee[k - k_count, 0], flee[k - k_count, 1])
        best = max(best, _rollout(p1x, p1y, v1x, v1y, gx, gy, best, steps, dt, accel, max_accel, max_speed, ov,
                                  center, reach, active))
        if best >= cap:
            break
    return best


@numba.njit(cache=True)
def _clearest_first(key):
    """The indices of ``key`` (G,) largest first, ties by index (NaN as -inf): a stable bottom-up merge sort.

    Written out rather than ``np.argsort(kind="mergesort")``, whose generic implementation takes most of this
    module's compile time where it is inlined.
    """
    n = key.shape[0]
    k = np.empty(n)
    for g in range(n):
        k[g] = key[g] if key[g] == key[g] else -np.inf
    a, b = np.arange(n), np.empty(n, dtype=np.intp)
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid, hi = min(lo + width, n), min(lo + 2 * width, n)
            i, j = lo, mid
            for m in range(lo, hi):
                if j < hi and (i >= mid or k[a[j]] > k[a[i]]):
                    b[m] = a[j]
                    j += 1
                else:
                    b[m] = a[i]
                    i += 1
        a, b = b, a
        width *= 2
    return a


@numba.njit(cache=True)
def _repeats(cand, order, block, i):
    """Whether candidate ``order[i]`` repeats one of ``order[block:i]`` (earlier ones: the same margin, which wins)."""
    g = order[i]
    for h in order[block:i]:
        if cand[h, 0] == cand[g, 0] and cand[h, 1] == cand[g, 1]:
            return True
    return False


@numba.njit(cache=True)
def _ranked(order, clear, state, cand, flee, near, ov, center, r_safe, reach, active, policies, headings, hz_i, hz_f,
            tx, ty):
    """The first control of largest margin among those whose next state is clear: ``(pick, margin)``, -1 for none.

    Branch and bound over ``order`` (:func:`_clearest_first` of ``clear``): a margin never exceeds its next state's
    clearance; ties go to the first candidate, as the reference's argmax. ``near``: 0, or the rollout steps over
    which a first control's margin must be positive to be ranked at all (``hz_i`` with its steps replaced).
    """
    near_i = hz_i.copy()
    near_i[HZ_STEPS] = near
    pick, best, block = -1, -np.inf, 0
    for i in range(order.shape[0]):
        g = order[i]
        if not (clear[g] > 0.0 and clear[g] >= best):
            break
        if clear[g] != clear[order[block]]:
            block = i
        if (pick >= 0 and clear[g] == best and g > pick) or _repeats(cand, order, block, i):
            continue
        if near > 0 and not _wide_margin(state[g, 0], state[g, 1], state[g, 2], state[g, 3], 0.0, clear[g], flee, ov,
                                         center, r_safe, reach, active, policies, headings, near_i, hz_f, tx,
                                         ty) > 0.0:
            continue
        floor = best if pick < 0 or g > pick else np.nextafter(best, -np.inf)
        m = _wide_margin(state[g, 0], state[g, 1], state[g, 2], state[g, 3], floor, clear[g], flee, ov, center,
                         r_safe, reach, active, policies, headings, hz_i, hz_f, tx, ty)
        if m > floor:
            pick, best = g, m
    return pick, best


@numba.njit(cache=True)
def wide(position, velocity, cand, flee, near, ov, center, r_safe, reach, policies, headings, hz_i, hz_f, fam_i,
         fam_f, cert_f, smp, w, r2, scale, p0, v0, bp, bv, c, row_levels, declared, out_i, out_f, cvar_true, cvar_dist,
         margin):
    """The wider escape of one env (:func:`safety_filter.backup.wide_escape`): the chosen first control.

    Among the candidates whose next state is clear of every prediction set (clearance at rollout step 0 above 0),
    the first of largest margin over the backups and the ``flee`` targets (:func:`_wide_margin`; a candidate whose
    next-state clearance cannot beat the best so far is skipped: its margin is at most that clearance); where none
    is clear, the first of largest next-state clearance and its whole margin. With ``near`` > 0 (``"near_clear"``)
    only the candidates whose margin over ``near`` rollout steps is positive are ranked; where none is, the ranking
    above over ``near`` steps instead of ``hz_i[HZ_STEPS]``. Then the certificate at the chosen control
    (:func:`_first_step`, no hint): its values to ``cvar_true``, ``cvar_dist``, ``margin`` (n,), its verdict to
    ``out_i[1]`` (an :data:`UNDECIDED` one is the caller's to decide).

    Args:
        position: (2,) robot position [m].
        velocity: (2,) robot velocity [m/s].
        cand: (G, 2) first controls, in the order the reference's ties go by.
        flee: (E, 2) the flee targets [m/s].
        near: 0, or the near horizon's rollout steps (``"near_clear"``).
        ov: (n, 2) the in-range rows' velocities [m/s].
        center: (n, 2) their sample means [m].
        r_safe: (n,) their safe radii [m].
        reach: (n,) the safe radii plus the samples' spread [m].
        policies: (K,) policy codes.
        headings: (H,) headings of the gap policy [rad].
        hz_i: (2,) ``HZ_*`` integer settings, ``HZ_STEPS`` the escape's rollout steps.
        hz_f: (5,) ``HZ_*`` float settings.
        fam_i: (F, 2) the families' ``FI_*`` columns.
        fam_f: (F, 3) their ``FF_*`` columns.
        cert_f: (3,) ``CF_*`` settings.
        smp: (n, L, 2) samples at k+1 [m].
        w: (n, L) their weights.
        r2: (n,) squared safe radii [m^2].
        scale: (n,) zone scales.
        p0: (2,) next position at u = 0 [m].
        v0: (2,) next velocity at u = 0 [m/s].
        bp: (2, 2) ``d p_{k+1} / du``.
        bv: (2, 2) ``d v_{k+1} / du``.
        c: (F n,) right-hand sides of the stacked families.
        row_levels: (F n,) their levels.
        declared: (n,) the declared levels.
        out_i: (2,) output: the chosen candidate, its certificate's verdict.
        out_f: (1,) output: its margin [m].
        cvar_true: (n,) output: the certificate's CVaR of the first family at the chosen control.
        cvar_dist: (n,) output: its contact CVaR at the declared levels.
        margin: (n,) output: its margins, the smallest over the families.
    """
    accel, dt = hz_i[HZ_ACCEL] != 0, hz_f[HZ_DT]
    g_count = cand.shape[0]
    active = np.ones(declared.shape[0], dtype=np.bool_)
    tx, ty = np.empty(policies.shape[0]), np.empty(policies.shape[0])
    state, clear = np.empty((g_count, 4)), np.empty(g_count)
    near_g = 0
    for g in range(g_count):
        p1x, p1y, v1x, v1y = _advance(position[0], position[1], velocity[0], velocity[1], cand[g, 0], cand[g, 1],
                                      accel, dt)
        state[g, 0], state[g, 1], state[g, 2], state[g, 3] = p1x, p1y, v1x, v1y
        clear[g] = _clearance(p1x, p1y, np.intp(0), dt, ov, center, reach, active)
        if clear[g] > clear[near_g]:
            near_g = g
    order = _clearest_first(clear)
    rank_i = hz_i
    pick, best = _ranked(order, clear, state, cand, flee, near, ov, center, r_safe, reach, active, policies,
                         headings, hz_i, hz_f, tx, ty)
    if near > 0 and pick < 0:  # no first control clear over the near horizon: the ranking over it
        rank_i = hz_i.copy()
        rank_i[HZ_STEPS] = near
        pick, best = _ranked(order, clear, state, cand, flee, 0, ov, center, r_safe, reach, active, policies,
                             headings, rank_i, hz_f, tx, ty)
    if pick < 0:  # no next state clear: the clearest one (the contact put off), its whole margin
        pick = near_g
        best = _wide_margin(state[pick, 0], state[pick, 1], state[pick, 2], state[pick, 3], -np.inf, np.inf, flee, ov,
                            center, r_safe, reach, active, policies, headings, rank_i, hz_f, tx, ty)
    out_i[0], out_f[0] = pick, best
    out_i[1] = _first_step(cand[pick, 0], cand[pick, 1], fam_i, fam_f, cert_f, smp, w, ov, r2, scale, p0, v0, bp, bv,
                           c, row_levels, declared, None, cvar_true, cvar_dist, margin)
