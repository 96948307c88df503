"""Compiled step of the sound formulation (:mod:`safety_filter.sound`), for every env of a batch.

One loop over the envs of a batch (leading axis B, in-range rows ``index[b, :count[b]]`` as in
:mod:`.step`) runs :meth:`safety_filter.sound.SoundStep.run` with the same arithmetic, in the same
order:

* ``h_k`` against the current obstacle after the look-ahead (:func:`safety_filter.certify.relative_now`)
  and the right-hand sides of the stacked families (barrier, guarantee, contact); with ``second_order``
  the barrier and guarantee families are ``psi = h(after a drift of dt) - (1 - gamma) h`` and their
  right-hand sides ``(1 - gamma_2) psi(x_k)`` (``F_SHIFT``, ``F_BASE_WEIGHT``, ``F_GAMMA2``);
* the stacked linearisation about a control with the look-ahead Jacobians
  (:func:`safety_filter.barriers.lookahead`) for the barrier kinds of :data:`BARRIER_CODES`, and
  ``beta_bar_u`` per obstacle (:func:`.cvar.beta_bar_rows`);
* the risk search on the exact solver with per-row levels ``min(max(beta, floor), cap)``
  (:func:`.search.search_rows`): barrier rows ``min(beta, bb)``, guarantee rows ``beta_u``, contact
  rows ``min(beta, bb, beta_u)``; or one solve at the fixed levels;
* the true check, refinement and polish (``SoundStep.refine`` / ``polish``), the grid restarts and
  the "grid" pick (``SoundStep.run``), and the certification of the returned control
  (:func:`safety_filter.certify.certify`).

Envs where nothing is feasible and certified are reported as not found, with what ``SoundStep.run``
reports for them (the first attempt's level, caps, last problem and status): the caller applies the
fallback to that outcome. Envs where a solve reached its iteration limit (an inconclusive answer the
reference dispatcher would escalate) are reported as inconclusive: the caller runs the reference step.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import exact, search
from .cvar import WEIGHTED, beta_bar_rows, cvar_row, cvar_sorted_row, stable_argsort
from .step import _linspace, _same_bits, barrier_xy

BARRIER_CODES = {"distance": 0, "zone": 2, "closing_zone": 3}
"""Barrier kinds of the barrier family with a compiled evaluation (``FilterConfig.barrier`` -> code)."""
DISTANCE, ZONE, CLOSING_ZONE = 0, 2, 3
DISTANCE_CODE = np.intp(DISTANCE)
"""``DISTANCE`` where a kernel passes it to another one (typed: one signature, see :data:`.cvar.WEIGHTED`)."""
MODE_CODES = {"closest": 0, "endpoint": 1}
"""Look-ahead modes (``FilterConfig.lookahead_mode`` -> code)."""
ENDPOINT = 1

EPS = 1e-9
"""Norms below this count as zero (:data:`safety_filter.barriers.EPS`)."""
CLOSING_SPEED_SCALE = 1.0
"""V0 [m/s] of the closing-speed zone (:data:`safety_filter.barriers.CLOSING_SPEED_SCALE`)."""

FAMILY_BARRIER, FAMILY_GUARANTEE, FAMILY_CONTACT = 0, 1, 2
"""Family codes, in the stacking order of ``SoundStep.specs``."""
STATUS_SOLVED, STATUS_GRID, STATUS_INFEASIBLE, STATUS_UNCERTIFIED = 0, 1, 2, 3
"""Status codes: a found step is "solved" (a refined solution) or "grid" (the grid pick); a step not found
reports its first attempt's status, "infeasible" (no level feasible) or "uncertified" (refinement failed)."""
STATUS_NAMES = ("solved", "grid", "infeasible", "uncertified")

(F_KAPPA, F_GAMMA, F_TOL, F_BETA_U, F_BETA_MAX, F_BISECTION_TOL, F_CERTIFY_TOL, F_LOOKAHEAD, F_BETA, F_SHIFT,
 F_BASE_WEIGHT, F_GAMMA2, F_BETA_MIN) = range(13)
"""``F_SHIFT``, ``F_BASE_WEIGHT``: the drift step dt [s] and w = 1 - gamma_1 of the second-order barrier and
guarantee families (both 0: first order); ``F_GAMMA2``: gamma_2 of their right-hand side; ``F_BETA_MIN``: the
floor of the adaptive search (``FilterConfig.beta_min``)."""
(I_BARRIER, I_DERIVE, I_LOWER_TAIL, I_SHARED, I_KIND, I_NUM_CANDIDATES, I_RESTARTS, I_RESTART_GRID, I_MODE,
 I_GUARANTEE, I_CONTACT, I_REFINE, I_RELINEARIZE, I_FIXED) = range(14)
(O_LEVELS, O_CAPS, O_CVAR, O_H_K, O_DELTA, O_RHS, O_CVAR_TRUE, O_CVAR_DIST, O_MARGIN) = range(9)
NUM_OBSTACLE_OUTPUTS = 9
(R_FOUND, R_STATUS, R_SOLVES, R_INCONCLUSIVE, R_CERTIFIED) = range(5)
NUM_INT_OUTPUTS = 5
NUM_FLOAT_OUTPUTS = 5
"""out_f columns: u_safe (2), beta_k, and the linearisation point of the last problem (2)."""


# ---------------------------------------------------------------------------------------- barriers
@numba.njit(cache=True)
def barrier(code: int, px: float, py: float, vx: float, vy: float, r2: float, kappa: float, scale: float):
    """``barriers.evaluate_xy`` of one element: ``(h, dh/dpx, dh/dpy, dh/dvx, dh/dvy, h_dist, delta)``."""
    if code != CLOSING_ZONE:
        return barrier_xy(code, px, py, vx, vy, r2, kappa, scale)
    pn2 = px * px + py * py
    inv = 1.0 / math.sqrt(pn2) if pn2 > EPS * EPS else 0.0
    pv = px * vx + py * vy
    s = -pv * inv / CLOSING_SPEED_SCALE
    z = kappa * s
    e = math.exp(-abs(z))  # one exponential for softplus and its derivative (the sigmoid)
    delta = scale * (max(0.0, z) + math.log1p(e)) / kappa
    dd = scale * (1.0 / (1.0 + e) if z >= 0.0 else e / (1.0 + e)) / CLOSING_SPEED_SCALE
    inv3 = inv * inv * inv
    dpx = dd * -(vx * inv - pv * px * inv3)
    dpy = dd * -(vy * inv - pv * py * inv3)
    dvx = dd * (-px * inv)
    dvy = dd * (-py * inv)
    hd = pn2 - r2
    return hd - r2 * delta, 2.0 * px - r2 * dpx, 2.0 * py - r2 * dpy, -r2 * dvx, -r2 * dvy, hd, delta


@numba.njit(cache=True)
def lookahead_position(px: float, py: float, vx: float, vy: float, horizon: float, mode: int):
    """``barriers.lookahead_position`` of one relative state: ``(px', py')``."""
    if horizon <= 0.0:
        return px, py
    if mode == ENDPOINT:
        return px + horizon * vx, py + horizon * vy
    vv = vx * vx + vy * vy
    t = -(px * vx + py * vy) / vv if vv > EPS * EPS else 0.0
    t = min(max(t, 0.0), horizon)
    return px + t * vx, py + t * vy


@numba.njit(cache=True)
def lookahead_jacobian(px, py, vx, vy, horizon, mode, bp, bv):
    """``barriers.lookahead`` composed with the next-state maps: ``(px', py', d00, d01, d10, d11)``.

    ``d = dp'/dp_rel Bp + dp'/dv_rel Bv`` is the u-Jacobian of the look-ahead position.
    """
    if horizon <= 0.0:
        return px, py, bp[0, 0] + 0.0, bp[0, 1] + 0.0, bp[1, 0] + 0.0, bp[1, 1] + 0.0
    if mode == ENDPOINT:
        return (px + horizon * vx, py + horizon * vy, bp[0, 0] + horizon * bv[0, 0], bp[0, 1] + horizon * bv[0, 1],
                bp[1, 0] + horizon * bv[1, 0], bp[1, 1] + horizon * bv[1, 1])
    vv = vx * vx + vy * vy
    pv = px * vx + py * vy
    moving = vv > EPS * EPS
    vvs = vv if moving else 1.0
    t_free = -pv / vvs if moving else 0.0
    t = min(max(t_free, 0.0), horizon)
    tpx = tpy = tvx = tvy = 0.0
    if moving and t_free > 0.0 and t_free < horizon:
        tpx, tpy = -vx / vvs, -vy / vvs
        k = pv / (vvs * vvs)
        tvx = -px / vvs + 2.0 * k * vx
        tvy = -py / vvs + 2.0 * k * vy
    jp00, jp01, jp10, jp11 = 1.0 + vx * tpx, 0.0 + vx * tpy, 0.0 + vy * tpx, 1.0 + vy * tpy
    jv00, jv01, jv10, jv11 = t * 1.0 + vx * tvx, t * 0.0 + vx * tvy, t * 0.0 + vy * tvx, t * 1.0 + vy * tvy
    d00 = (jp00 * bp[0, 0] + jp01 * bp[1, 0]) + (jv00 * bv[0, 0] + jv01 * bv[1, 0])
    d01 = (jp00 * bp[0, 1] + jp01 * bp[1, 1]) + (jv00 * bv[0, 1] + jv01 * bv[1, 1])
    d10 = (jp10 * bp[0, 0] + jp11 * bp[1, 0]) + (jv10 * bv[0, 0] + jv11 * bv[1, 0])
    d11 = (jp10 * bp[0, 1] + jp11 * bp[1, 1]) + (jv10 * bv[0, 1] + jv11 * bv[1, 1])
    return px + t * vx, py + t * vy, d00, d01, d10, d11


# ---------------------------------------------------------------------------------------- one env
@numba.njit(cache=True)
def _next_state(p0, v0, bp, bv, u0, u1):
    """``p_{k+1}`` and ``v_{k+1}`` at ``u`` (``p0 + u @ Bp.T``, as ``certify.relative_next``)."""
    pn0 = p0[0] + (u0 * bp[0, 0] + u1 * bp[0, 1])
    pn1 = p0[1] + (u0 * bp[1, 0] + u1 * bp[1, 1])
    vn0 = v0[0] + (u0 * bv[0, 0] + u1 * bv[0, 1])
    vn1 = v0[1] + (u0 * bv[1, 0] + u1 * bv[1, 1])
    return pn0, pn1, vn0, vn1


@numba.njit(cache=True)
def _row_at(code, qx, qy, d00, d01, d10, d11, vx, vy, kappa, r2, scale, bv):
    """One barrier row at the look-ahead position ``(qx, qy)`` (u-Jacobian ``d``): ``(h, dh/du0, dh/du1, h^D, Delta)``.

    ``code`` is the barrier kind (``DISTANCE`` for the guarantee family).
    """
    if code == DISTANCE:
        hpx, hpy = 2.0 * qx, 2.0 * qy
        h = qx * qx + qy * qy - r2
        return h, hpx * d00 + hpy * d10, hpx * d01 + hpy * d11, h, 0.0
    h, hpx, hpy, hvx, hvy, hdist, delta = barrier(code, qx, qy, vx, vy, r2, kappa, scale)
    g0 = hpx * d00 + hpy * d10
    g1 = hpx * d01 + hpy * d11
    return h, g0 + hvx * bv[0, 0] + hvy * bv[1, 0], g1 + hvx * bv[0, 1] + hvy * bv[1, 1], hdist, delta


@numba.njit(cache=True)
def _linearise(u0, u1, fam, code, horizon, mode, shift, bw, kappa, smp, ov, r2, scale, p0, v0, bp, bv, a, gx, gy,
               hd, dl, hv):
    """``SoundStep.linearise`` about ``(u0, u1)``.

    The stacked rows go into ``a``, ``gx``, ``gy`` (K n, L) and their values at ``(u0, u1)`` into ``hv`` (K n, L,
    the true barriers of :func:`_certify` at that control), the barrier family's h^D and Delta on the
    samples (at x_{k+1}, no drift) into ``hd``, ``dl`` (n, L). With ``bw != 0`` the barrier and guarantee
    rows are second order: the value after a drift of ``shift`` s minus ``bw`` times the value without it.
    The look-ahead position and its Jacobian are computed once per sample (and once after the drift) and
    shared by the families.
    """
    n, L = smp.shape[0], smp.shape[1]
    nf = fam.shape[0]
    pn0, pn1, vn0, vn1 = _next_state(p0, v0, bp, bv, u0, u1)
    bps = bp + shift * bv  # d p_rel / du after the drift step
    for i in range(n):
        vx, vy = vn0 - ov[i, 0], vn1 - ov[i, 1]
        for j in range(L):
            px, py = pn0 - smp[i, j, 0], pn1 - smp[i, j, 1]
            qx, qy, d00, d01, d10, d11 = lookahead_jacobian(px, py, vx, vy, horizon, mode, bp, bv)
            sx = sy = s00 = s01 = s10 = s11 = 0.0
            if bw != 0.0:
                sx, sy, s00, s01, s10, s11 = lookahead_jacobian(px + shift * vx, py + shift * vy, vx, vy, horizon,
                                                                mode, bps, bv)
            for f in range(nf):
                row = f * n + i
                if fam[f] == FAMILY_CONTACT:  # the contact family has T = 0
                    h = px * px + py * py - r2[i]
                    g0 = 2.0 * px * bp[0, 0] + 2.0 * py * bp[1, 0]
                    g1 = 2.0 * px * bp[0, 1] + 2.0 * py * bp[1, 1]
                else:
                    kind = DISTANCE if fam[f] == FAMILY_GUARANTEE else code
                    h, g0, g1, hdist, delta = _row_at(kind, qx, qy, d00, d01, d10, d11, vx, vy, kappa, r2[i],
                                                      scale[i], bv)
                    if fam[f] == FAMILY_BARRIER:
                        hd[i, j], dl[i, j] = hdist, delta
                    if bw != 0.0:
                        hs, gs0, gs1, _, _ = _row_at(kind, sx, sy, s00, s01, s10, s11, vx, vy, kappa, r2[i],
                                                     scale[i], bv)
                        h, g0, g1 = hs - bw * h, gs0 - bw * g0, gs1 - bw * g1
                gx[row, j] = g0
                gy[row, j] = g1
                a[row, j] = h - g0 * u0 - g1 * u1
                hv[row, j] = h


@numba.njit(cache=True)
def _row_levels(fam, beta, bb, fixed, beta_fixed, beta_u, out):
    """Levels of the stacked rows at shared level ``beta`` (``SoundStep.families``) into ``out`` (K n,)."""
    n = bb.shape[0]
    for f in range(fam.shape[0]):
        for i in range(n):
            declared = beta_fixed if fixed else min(beta, bb[i])
            if fam[f] == FAMILY_BARRIER:
                out[f * n + i] = declared
            elif fam[f] == FAMILY_GUARANTEE:
                out[f * n + i] = beta_u
            else:
                out[f * n + i] = min(declared, beta_u)


@numba.njit(cache=True)
def _row_bounds(fam, bb, beta_u, floor, cap):
    """Per-row ``floor`` and ``cap`` with ``min(max(beta, floor), cap)`` = the adaptive row levels."""
    n = bb.shape[0]
    for f in range(fam.shape[0]):
        for i in range(n):
            r = f * n + i
            if fam[f] == FAMILY_BARRIER:
                floor[r], cap[r] = 0.0, bb[i]
            elif fam[f] == FAMILY_GUARANTEE:
                floor[r], cap[r] = beta_u, beta_u
            else:
                floor[r], cap[r] = 0.0, min(bb[i], beta_u)


@numba.njit(cache=True)
def _cvar_of(h, w, level, v, ws, order) -> float:
    """``risk.cvar`` of one row of values ``h`` (L,) with weights ``w`` (L,) at ``level`` (:func:`.cvar.cvar_row`)."""
    return cvar_row(h, w, level, WEIGHTED, v, ws, order)


@numba.njit(cache=True)
def _true_cvar(u0, u1, kind, T, mode, shift, bw, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, levels, out):
    """``certify.family_cvar`` of one family at ``u``, into ``out`` (n,).

    The true barrier ``kind`` after the look-ahead T on the samples (second order with ``bw != 0``: after a
    drift of ``shift`` s, minus ``bw`` times the value without it), its CVaR at ``levels`` (n,).
    """
    n, L = smp.shape[0], smp.shape[1]
    pn0, pn1, vn0, vn1 = _next_state(p0, v0, bp, bv, u0, u1)
    h, v, ws = np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    for i in range(n):
        vx, vy = vn0 - ov[i, 0], vn1 - ov[i, 1]
        for j in range(L):
            px, py = pn0 - smp[i, j, 0], pn1 - smp[i, j, 1]
            h[j] = _look_value(kind, px, py, vx, vy, T, mode, kappa, r2[i], scale[i])
            if bw != 0.0:
                h[j] = _look_value(kind, px + shift * vx, py + shift * vy, vx, vy, T, mode, kappa, r2[i],
                                   scale[i]) - bw * h[j]
        out[i] = _cvar_of(h, w[i], levels[i], v, ws, order)


@numba.njit(cache=True)
def _value_at(kind, qx, qy, vx, vy, kappa, r2, scale) -> float:
    """The true barrier ``kind`` at the look-ahead position ``(qx, qy)``."""
    if kind == DISTANCE:
        return qx * qx + qy * qy - r2
    return barrier(kind, qx, qy, vx, vy, r2, kappa, scale)[0]


@numba.njit(cache=True)
def _look_value(kind, px, py, vx, vy, T, mode, kappa, r2, scale) -> float:
    """The true barrier ``kind`` at the look-ahead position of one relative state."""
    qx, qy = lookahead_position(px, py, vx, vy, T, mode)
    return _value_at(kind, qx, qy, vx, vy, kappa, r2, scale)


@numba.njit(cache=True)
def _holds(a, gx, gy, w, c, levels, declared, u0, u1, certify_tol, contact_floor, smp, ov, r2, p0, v0, bp, bv,
           mode) -> bool:
    """``SoundStep._holds``: every stacked row of the problem linearised about ``u`` holds at ``u``.

    Without contact rows, no contact at the declared levels is checked too. A row whose smallest sample
    already meets the threshold holds (CVaR >= min) without a sort, as in :func:`.exact.solve`.
    """
    rows, L = a.shape
    h, v, ws = np.empty(L), np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    for r in range(rows):
        hmin = np.inf
        for j in range(L):
            h[j] = a[r, j] + gx[r, j] * u0 + gy[r, j] * u1
            hmin = min(hmin, h[j])
        bound = c[r] - certify_tol * (1.0 + abs(c[r]))
        if hmin >= bound:
            continue
        if not _cvar_of(h, w[r], levels[r], v, ws, order) >= bound:
            return False
    if not contact_floor:
        n = declared.shape[0]
        cd = np.empty(n)
        _true_cvar(u0, u1, DISTANCE_CODE, 0.0, mode, 0.0, 0.0, 1.0, smp, w, ov, r2, r2, p0, v0, bp, bv, declared, cd)
        for i in range(n):
            if not cd[i] >= -certify_tol:
                return False
    return True


@numba.njit(cache=True)
def _certify(u0, u1, fam, code, horizon, mode, shift, bw, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, c, row_levels,
             declared, tol, cvar_true, cvar_dist, margin, hv, at_lin) -> bool:
    """``certify.certify`` at ``u`` for the stacked families; returns the verdict.

    ``cvar_true`` (first family), ``cvar_dist`` (declared levels) and the smallest margin over the
    families, each (n,), are written. With ``at_lin`` ``u`` is (bit for bit) the point a problem was linearised
    about and ``hv`` (K n, L) its rows' values there (:func:`_linearise`): the same values as the true barriers
    here, read instead of evaluated again.
    """
    n = declared.shape[0]
    L = w.shape[1]
    cv = np.empty(n)
    v, ws = np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    ok = True
    contact = -1
    for f in range(fam.shape[0]):
        kind = code if fam[f] == FAMILY_BARRIER else DISTANCE
        T = horizon if fam[f] != FAMILY_CONTACT else 0.0
        sh, b_w = (shift, bw) if fam[f] != FAMILY_CONTACT else (0.0, 0.0)
        if fam[f] == FAMILY_CONTACT:
            contact = f
        if at_lin:
            for i in range(n):
                cv[i] = cvar_row(hv[f * n + i], w[i], row_levels[f * n + i], WEIGHTED, v, ws, order)
        else:
            _true_cvar(u0, u1, kind, T, mode, sh, b_w, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv,
                       row_levels[f * n:(f + 1) * n], cv)
        for i in range(n):
            rhs = c[f * n + i]
            m = cv[i] - rhs
            margin[i] = m if f == 0 else min(margin[i], m)
            if f == 0:
                cvar_true[i] = cv[i]
            if not m >= -tol * (1.0 + abs(rhs)):
                ok = False
    if at_lin and contact >= 0:  # the distance at x_{k+1}: the contact family's values
        for i in range(n):
            cvar_dist[i] = cvar_row(hv[contact * n + i], w[i], declared[i], WEIGHTED, v, ws, order)
    else:
        _true_cvar(u0, u1, DISTANCE_CODE, 0.0, mode, 0.0, 0.0, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, declared,
                   cvar_dist)
    for i in range(n):
        if not cvar_dist[i] >= -tol:
            ok = False
    return ok


@numba.njit(cache=True)
def _sorted_values(h, w, v, ws, order) -> None:
    """``h`` (L,) sorted (stable) into ``v`` with its weights ``w`` into ``ws``."""
    stable_argsort(h, order)
    for j in range(h.shape[0]):
        v[j] = h[order[j]]
        ws[j] = w[order[j]]


@numba.njit(cache=True)
def _grid_margins(fam, code, horizon, mode, shift, bw, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, c, row_levels,
                  declared, tol, xs, ys):
    """``SoundStep.grid_margins``: the true margin of every point of the ``xs`` x ``ys`` mesh, shape (G,).

    Point ``i * len(xs) + j`` is ``(xs[j], ys[i])``. The families share their evaluations: the barrier and
    guarantee families one look-ahead position per sample, the contact family and the contact check at the
    declared levels one sort (the same values as :func:`_true_cvar`, the same minimum over all terms).
    """
    k = xs.shape[0]
    n, L = smp.shape[0], smp.shape[1]
    margins = np.empty(k * ys.shape[0])
    hb, hg, hc = np.empty(L), np.empty(L), np.empty(L)
    v, ws = np.empty(L), np.empty(L)
    order = np.empty(L, dtype=np.intp)
    nf = fam.shape[0]
    for gi in range(ys.shape[0]):
        for gj in range(k):
            pn0, pn1, vn0, vn1 = _next_state(p0, v0, bp, bv, xs[gj], ys[gi])
            m = np.inf
            for i in range(n):
                vx, vy = vn0 - ov[i, 0], vn1 - ov[i, 1]
                for j in range(L):
                    px, py = pn0 - smp[i, j, 0], pn1 - smp[i, j, 1]
                    qx, qy = lookahead_position(px, py, vx, vy, horizon, mode)
                    hb[j] = _value_at(code, qx, qy, vx, vy, kappa, r2[i], scale[i])
                    hg[j] = _value_at(DISTANCE_CODE, qx, qy, vx, vy, kappa, r2[i], scale[i])
                    if bw != 0.0:
                        sx, sy = lookahead_position(px + shift * vx, py + shift * vy, vx, vy, horizon, mode)
                        hb[j] = _value_at(code, sx, sy, vx, vy, kappa, r2[i], scale[i]) - bw * hb[j]
                        hg[j] = _value_at(DISTANCE_CODE, sx, sy, vx, vy, kappa, r2[i], scale[i]) - bw * hg[j]
                    hc[j] = px * px + py * py - r2[i]
                for f in range(nf):
                    if fam[f] == FAMILY_BARRIER:
                        _sorted_values(hb, w[i], v, ws, order)
                    elif fam[f] == FAMILY_GUARANTEE:
                        _sorted_values(hg, w[i], v, ws, order)
                    else:
                        continue  # the contact family: below, with the contact check
                    rhs = c[f * n + i]
                    m = min(m, cvar_sorted_row(v, ws, row_levels[f * n + i], WEIGHTED) - rhs + tol * (1.0 + abs(rhs)))
                _sorted_values(hc, w[i], v, ws, order)
                for f in range(nf):
                    if fam[f] == FAMILY_CONTACT:
                        rhs = c[f * n + i]
                        m = min(m, cvar_sorted_row(v, ws, row_levels[f * n + i], WEIGHTED) - rhs
                                + tol * (1.0 + abs(rhs)))
                m = min(m, cvar_sorted_row(v, ws, declared[i], WEIGHTED) + tol)
            margins[gi * k + gj] = m
    return margins


@numba.njit(cache=True)
def _search(a, gx, gy, w, uniform, c, lo, hi, target, fam, bb, fparams, iparams):
    """``SoundStep.search`` on one linearisation: ``(u0, u1, feasible, beta, num_solves, inconclusive)``."""
    rows, L = a.shape
    beta_u = fparams[F_BETA_U]
    tol = fparams[F_TOL]
    pool_ob = np.empty(32, dtype=np.intp)
    pool_fl = np.empty((32, L), dtype=np.intp)
    max_iter = 50 + 4 * rows
    if iparams[I_FIXED] != 0:
        levels = np.empty(rows)
        _row_levels(fam, fparams[F_BETA], bb, np.bool_(True), fparams[F_BETA], beta_u, levels)
        r = exact.solve(a, gx, gy, w, uniform, c, levels, lo, hi, target, tol, max_iter, pool_ob, pool_fl, np.intp(0),
                        False)
        return r[0][0], r[0][1], r[1] == exact.SOLVED, fparams[F_BETA], 1, r[1] == exact.MAX_ITERATIONS
    floor, cap = np.empty(rows), np.empty(rows)
    _row_bounds(fam, bb, beta_u, floor, cap)
    res = search.search_rows(a, gx, gy, w, uniform, c, lo, hi, target, tol, max_iter, cap, floor, iparams[I_KIND],
                             fparams[F_BISECTION_TOL], iparams[I_NUM_CANDIDATES], fparams[F_BETA_MIN], pool_ob, pool_fl,
                             np.intp(0))
    beta = res[5] if res[6] else bb.max()
    return res[0][0], res[0][1], res[6], beta, res[7], res[8]


@numba.njit(cache=True)
def _derive_bb(hd, dl, delta_k, w, rs, fparams, iparams, uniform):
    """``beta_bar_u`` per obstacle at a linearisation (``risk.beta_bar``; the shared scope takes the max)."""
    bb, _ = beta_bar_rows(hd, dl, delta_k, w, rs, fparams[F_BETA_U], fparams[F_GAMMA], fparams[F_BETA_MAX],
                          iparams[I_LOWER_TAIL] != 0, uniform)
    if iparams[I_SHARED] != 0:
        bb = np.full(bb.shape[0], bb.max())
    return bb


@numba.njit(cache=True)
def _refine(ul0, ul1, fam, smp, w, wk, ov, r2, rs, scale, delta_k, c, p0, v0, bp, bv, lo, hi, target, uniform,
            fparams, iparams):
    """``SoundStep.refine`` about ``(ul0, ul1)``.

    Returns:
        ``(found, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, solves, inconclusive, status)``: the attempt's
        control (when found), its level, caps and last problem (``a``, ``gx``, ``gy`` about ``(lin0, lin1)``, ``hv``
        its rows' values there).
    """
    n, L = smp.shape[0], smp.shape[1]
    rows = fam.shape[0] * n
    code, T, mode = iparams[I_BARRIER], fparams[F_LOOKAHEAD], iparams[I_MODE]
    shift, bw = fparams[F_SHIFT], fparams[F_BASE_WEIGHT]
    kappa, ctol, beta_u = fparams[F_KAPPA], fparams[F_CERTIFY_TOL], fparams[F_BETA_U]
    derive = iparams[I_DERIVE] != 0
    fixed = iparams[I_FIXED] != 0
    contact_floor = iparams[I_CONTACT] != 0
    a, gx, gy, hv = np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L))
    hd, dl = np.empty((n, L)), np.empty((n, L))
    _linearise(ul0, ul1, fam, code, T, mode, shift, bw, kappa, smp, ov, r2, scale, p0, v0, bp, bv, a, gx, gy, hd, dl,
               hv)
    bb = _derive_bb(hd, dl, delta_k, w, rs, fparams, iparams, uniform) if derive else np.full(n, beta_u)
    x0, x1, feasible, beta, solves, inc = _search(a, gx, gy, wk, uniform, c, lo, hi, target, fam, bb, fparams,
                                                  iparams)
    levels = np.empty(rows)
    declared = np.empty(n)
    a2, gx2, gy2, hv2 = np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L))
    for it in range(iparams[I_REFINE] + 1):
        if inc or not feasible:
            return False, x0, x1, beta, bb, a, gx, gy, hv, ul0, ul1, solves, inc, STATUS_INFEASIBLE
        u0 = min(max(x0, lo[0]), hi[0])
        u1 = min(max(x1, lo[1]), hi[1])
        _row_levels(fam, beta, bb, fixed, fparams[F_BETA], beta_u, levels)
        declared[:] = levels[:n]
        if _same_bits(u0, ul0) and _same_bits(u1, ul1):  # the problem about u is the one in hand (hd, dl too)
            a2[:], gx2[:], gy2[:], hv2[:] = a, gx, gy, hv
        else:
            _linearise(u0, u1, fam, code, T, mode, shift, bw, kappa, smp, ov, r2, scale, p0, v0, bp, bv, a2, gx2, gy2,
                       hd, dl, hv2)
        if _holds(a2, gx2, gy2, wk, c, levels, declared, u0, u1, ctol, contact_floor, smp, ov, r2, p0, v0, bp, bv,
                  mode):
            return _polish(u0, u1, beta, bb, levels, declared, a2, gx2, gy2, hv2, solves, fam, smp, w, wk, ov, r2,
                           scale, c, p0, v0, bp, bv, lo, hi, target, uniform, fparams, iparams)
        if it == iparams[I_REFINE]:
            break
        a, a2 = a2, a
        gx, gx2 = gx2, gx
        gy, gy2 = gy2, gy
        hv, hv2 = hv2, hv
        ul0, ul1 = u0, u1
        if derive:
            bb = _derive_bb(hd, dl, delta_k, w, rs, fparams, iparams, uniform)
        x0, x1, feasible, beta, s, inc = _search(a, gx, gy, wk, uniform, c, lo, hi, target, fam, bb, fparams,
                                                 iparams)
        solves += s
    return False, x0, x1, beta, bb, a, gx, gy, hv, ul0, ul1, solves, inc, STATUS_UNCERTIFIED


@numba.njit(cache=True)
def _polish(u0, u1, beta, bb, levels, declared, a, gx, gy, hv, solves, fam, smp, w, wk, ov, r2, scale, c, p0, v0, bp,
            bv, lo, hi, target, uniform, fparams, iparams):
    """``SoundStep.polish`` from the certified ``(u0, u1)`` with ``a``, ``gx``, ``gy`` linearised about it."""
    n, L = smp.shape[0], smp.shape[1]
    rows = a.shape[0]
    code, T, mode = iparams[I_BARRIER], fparams[F_LOOKAHEAD], iparams[I_MODE]
    t0 = min(max(target[0], lo[0]), hi[0])
    t1 = min(max(target[1], lo[1]), hi[1])
    a2, gx2, gy2, hv2 = np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L)), np.empty((rows, L))
    hd, dl = np.empty((n, L)), np.empty((n, L))
    for _ in range(iparams[I_RELINEARIZE]):
        if max(abs(u0 - t0), abs(u1 - t1)) < 1e-9:
            break
        solves += 1
        pool_ob = np.empty(32, dtype=np.intp)
        pool_fl = np.empty((32, L), dtype=np.intp)
        r = exact.solve(a, gx, gy, wk, uniform, c, levels, lo, hi, target, fparams[F_TOL], 50 + 4 * rows, pool_ob,
                        pool_fl, np.intp(0), False)
        if r[1] == exact.MAX_ITERATIONS:
            return False, u0, u1, beta, bb, a, gx, gy, hv, u0, u1, solves, True, STATUS_INFEASIBLE
        if r[1] != exact.SOLVED:
            break
        v0_ = min(max(r[0][0], lo[0]), hi[0])
        v1_ = min(max(r[0][1], lo[1]), hi[1])
        if _same_bits(v0_, u0) and _same_bits(v1_, u1):
            break  # the same point: its problem is the one in hand, which holds (a move of 0)
        _linearise(v0_, v1_, fam, code, T, mode, fparams[F_SHIFT], fparams[F_BASE_WEIGHT], fparams[F_KAPPA], smp, ov,
                   r2, scale, p0, v0, bp, bv, a2, gx2, gy2, hd, dl, hv2)
        if not _holds(a2, gx2, gy2, wk, c, levels, declared, v0_, v1_, fparams[F_CERTIFY_TOL],
                      iparams[I_CONTACT] != 0, smp, ov, r2, p0, v0, bp, bv, mode):
            break
        moved = max(abs(v0_ - u0), abs(v1_ - u1))
        u0, u1 = v0_, v1_
        a, a2 = a2, a
        gx, gx2 = gx2, gx
        gy, gy2 = gy2, gy
        hv, hv2 = hv2, hv
        if moved < 1e-6:
            break
    return True, u0, u1, beta, bb, a, gx, gy, hv, u0, u1, solves, False, STATUS_SOLVED


@numba.njit(cache=True)
def _family_rhs(fam, code, T, mode, kappa, shift, bw, g1, g2, px, py, vx, vy, r2q, scale_q, h_kq, hd_now, q, n, c):
    """Right-hand sides of obstacle ``q``'s rows of every family into ``c`` (K n,).

    ``h_kq`` is its barrier and ``hd_now`` its distance barrier at the look-ahead position of step k.
    """
    for f in range(fam.shape[0]):
        if fam[f] == FAMILY_BARRIER:
            if bw != 0.0:  # second order: psi(x_k) = h(drift of x_k) - w h(x_k), against the current obstacle
                c[f * n + q] = g2 * (_look_value(code, px + shift * vx, py + shift * vy, vx, vy, T, mode, kappa,
                                                 r2q, scale_q) - bw * h_kq)
            else:
                c[f * n + q] = g1 * h_kq
        elif fam[f] == FAMILY_GUARANTEE:
            if bw != 0.0:
                c[f * n + q] = g2 * (_look_value(DISTANCE_CODE, px + shift * vx, py + shift * vy, vx, vy, T, mode,
                                                 kappa, r2q, scale_q) - bw * hd_now)
            else:
                c[f * n + q] = g1 * hd_now


@numba.njit(cache=True)
def _gather(b, rows_b, robot, obstacles, samples, weights, r_safe, scale_all, fam, fparams, iparams):
    """Env ``b``'s in-range rows and their step-k barrier values.

    Returns ``(smp, w, ov, r2, rs, scale, h_k, delta_k, c, uniform)``: samples (n, L, 2), weights (n, L),
    obstacle velocities (n, 2), squared and plain safe radii, zone scales, ``h_k`` and ``Delta_k`` (n,), the
    right-hand sides of every family (K n,) and whether every row's weights are uniform.
    """
    n = rows_b.shape[0]
    L = weights.shape[2]
    k = fam.shape[0]
    code, T, mode = iparams[I_BARRIER], fparams[F_LOOKAHEAD], iparams[I_MODE]
    kappa, gamma = fparams[F_KAPPA], fparams[F_GAMMA]
    shift, bw, g2 = fparams[F_SHIFT], fparams[F_BASE_WEIGHT], 1.0 - fparams[F_GAMMA2]
    smp = np.empty((n, L, 2))
    w = np.empty((n, L))
    ov = np.empty((n, 2))
    r2, rs, scale, h_k, delta_k = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    c = np.zeros(k * n)
    g1 = 1.0 - gamma
    uniform = True
    for q in range(n):
        r = rows_b[q]
        smp[q] = samples[b, r]
        w[q] = weights[b, r]
        for j in range(1, L):
            if w[q, j] != w[q, 0]:
                uniform = False
        ov[q, 0], ov[q, 1] = obstacles[b, r, 2], obstacles[b, r, 3]
        rs[q] = r_safe[b, r]
        r2[q] = rs[q] * rs[q]
        scale[q] = scale_all[b, r]
        vx, vy = robot[b, 2] - ov[q, 0], robot[b, 3] - ov[q, 1]
        px, py = robot[b, 0] - obstacles[b, r, 0], robot[b, 1] - obstacles[b, r, 1]
        qx, qy = lookahead_position(px, py, vx, vy, T, mode)
        res = barrier(code, qx, qy, vx, vy, r2[q], kappa, scale[q])
        h_k[q] = res[0]
        delta_k[q] = res[6]
        hd_now = qx * qx + qy * qy - r2[q]
        _family_rhs(fam, code, T, mode, kappa, shift, bw, g1, g2, px, py, vx, vy, r2[q], scale[q], h_k[q], hd_now, q,
                    n, c)
    return smp, w, ov, r2, rs, scale, h_k, delta_k, c, uniform


@numba.njit(cache=True)
def _grid_choice(margins, xs, ys, g, lo, hi, target):
    """The grid point with a non-negative margin nearest the clipped target (index), or -1."""
    t0 = min(max(target[0], lo[0]), hi[0])
    t1 = min(max(target[1], lo[1]), hi[1])
    best, pick = np.inf, -1
    for q in range(margins.shape[0]):
        if margins[q] >= 0.0:
            d = (xs[q % g] - t0) ** 2 + (ys[q // g] - t1) ** 2
            if d < best:
                best, pick = d, q
    return pick


@numba.njit(cache=True)
def _restart(att, fam, smp, w, wk, ov, r2, rs, scale, delta_k, c, p0, v0, bp, bv, lo, hi, target, uniform, fparams,
             iparams):
    """``SoundStep.run`` after a first attempt ``att`` that found nothing: the restarts, then the grid's choice.

    Returns an attempt tuple as :func:`_refine`'s (``status`` :data:`STATUS_GRID` where the grid chose).
    """
    found, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, solves, inc, status = att
    n = smp.shape[0]
    k = fam.shape[0]
    code, T, mode = iparams[I_BARRIER], fparams[F_LOOKAHEAD], iparams[I_MODE]
    kappa, ctol, beta_u = fparams[F_KAPPA], fparams[F_CERTIFY_TOL], fparams[F_BETA_U]
    shift, bw = fparams[F_SHIFT], fparams[F_BASE_WEIGHT]
    fixed = iparams[I_FIXED] != 0
    first_bb = bb
    beta_hi = fparams[F_BETA] if fixed else bb.max()
    levels = np.empty(k * n)
    _row_levels(fam, beta_hi, first_bb, fixed, fparams[F_BETA], beta_u, levels)
    declared = levels[:n].copy()
    g = iparams[I_RESTART_GRID]
    xs = _linspace(lo[0], hi[0], g)
    ys = _linspace(lo[1], hi[1], g)
    margins = _grid_margins(fam, code, T, mode, shift, bw, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, c, levels,
                            declared, ctol, xs, ys)
    order = np.argsort(-margins, kind="mergesort")
    for q in range(min(iparams[I_RESTARTS], margins.shape[0])):
        pt = order[q]
        att2 = _refine(xs[pt % g], ys[pt // g], fam, smp, w, wk, ov, r2, rs, scale, delta_k, c, p0, v0, bp, bv,
                       lo, hi, target, uniform, fparams, iparams)
        ok2, x0, x1, beta2, bb2, a2, gx2, gy2, hv2, l0, l1, s2, inc2, st2 = att2
        solves += s2
        if inc2:
            inc = True
            break
        if ok2:
            found, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1 = ok2, x0, x1, beta2, bb2, a2, gx2, gy2, hv2, l0, l1
            status = st2
            break
    if not found and not inc:
        pick = _grid_choice(margins, xs, ys, g, lo, hi, target)
        if pick >= 0:
            cvt, cvd, mg = np.empty(n), np.empty(n), np.empty(n)
            if _certify(xs[pick % g], ys[pick // g], fam, code, T, mode, shift, bw, kappa, smp, w, ov, r2, scale,
                        p0, v0, bp, bv, c, levels, declared, ctol, cvt, cvd, mg, hv, False):
                found, u0, u1, beta, bb, status = True, xs[pick % g], ys[pick // g], beta_hi, first_bb, STATUS_GRID
    return found, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, solves, inc, status


@numba.njit(cache=True)
def _write_found(b, rows_b, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, fam, smp, w, ov, r2, scale, h_k, delta_k, c,
                 p0, v0, bp, bv, lo, hi, fparams, iparams, out_f, out_i, out_obstacle):
    """Certify the found control ``(u0, u1)`` of env ``b`` and write its outputs.

    ``a``, ``gx``, ``gy`` are its last problem, linearised about ``(lin0, lin1)``, ``hv`` the values there.
    """
    n = rows_b.shape[0]
    k = fam.shape[0]
    code, T, mode = iparams[I_BARRIER], fparams[F_LOOKAHEAD], iparams[I_MODE]
    u0 = min(max(u0, lo[0]), hi[0])
    u1 = min(max(u1, lo[1]), hi[1])
    levels = np.empty(k * n)
    _row_levels(fam, beta, bb, iparams[I_FIXED] != 0, fparams[F_BETA], fparams[F_BETA_U], levels)
    declared = levels[:n].copy()
    cv_lin = np.empty(n)
    exact.cvar_at(a[:n], gx[:n], gy[:n], w, WEIGHTED, c[:n], declared, u0, u1, cv_lin)
    cvt, cvd, mg = np.empty(n), np.empty(n), np.empty(n)
    at_lin = _same_bits(u0, lin0) and _same_bits(u1, lin1)
    certified = _certify(u0, u1, fam, code, T, mode, fparams[F_SHIFT], fparams[F_BASE_WEIGHT], fparams[F_KAPPA], smp,
                         w, ov, r2, scale, p0, v0, bp, bv, c, levels, declared, fparams[F_CERTIFY_TOL], cvt, cvd, mg,
                         hv, at_lin)
    out_f[b, 0], out_f[b, 1] = u0, u1
    out_i[b, R_CERTIFIED] = 1 if certified else 0
    for q in range(n):
        r = rows_b[q]
        out_obstacle[O_LEVELS, b, r] = declared[q]
        out_obstacle[O_CVAR, b, r] = cv_lin[q]
        out_obstacle[O_H_K, b, r] = h_k[q]
        out_obstacle[O_DELTA, b, r] = delta_k[q]
        out_obstacle[O_RHS, b, r] = c[q]
        out_obstacle[O_CVAR_TRUE, b, r] = cvt[q]
        out_obstacle[O_CVAR_DIST, b, r] = cvd[q]
        out_obstacle[O_MARGIN, b, r] = mg[q]


@numba.njit(cache=True)
def _env_step(b, rows_b, robot, obstacles, samples, weights, r_safe, scale_all, p0_all, v0_all, bp, bv, box,
              u_target, fam, fparams, iparams, out_f, out_i, out_obstacle, prob_a, prob_gx, prob_gy, prob_c,
              want_problem):
    """``SoundStep.run`` for env ``b`` (in-range rows ``rows_b``) with its certification, into the outputs."""
    n = rows_b.shape[0]
    L = weights.shape[2]
    k = fam.shape[0]
    smp, w, ov, r2, rs, scale, h_k, delta_k, c, uniform = _gather(b, rows_b, robot, obstacles, samples, weights,
                                                                  r_safe, scale_all, fam, fparams, iparams)
    lo = np.array([box[b, 0], box[b, 1]])
    hi = np.array([box[b, 2], box[b, 3]])
    target = np.array([u_target[b, 0], u_target[b, 1]])
    p0 = np.array([p0_all[b, 0], p0_all[b, 1]])
    v0 = np.array([v0_all[b, 0], v0_all[b, 1]])
    wk = np.empty((k * n, L))
    for f in range(k):
        wk[f * n:(f + 1) * n] = w
    att = _refine(min(max(target[0], lo[0]), hi[0]), min(max(target[1], lo[1]), hi[1]),
                  fam, smp, w, wk, ov, r2, rs, scale, delta_k, c, p0, v0, bp, bv, lo, hi, target, uniform, fparams,
                  iparams)
    if not att[0] and not att[12]:
        att = _restart(att, fam, smp, w, wk, ov, r2, rs, scale, delta_k, c, p0, v0, bp, bv, lo, hi, target, uniform,
                       fparams, iparams)
    found, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, solves, inc, status = att
    out_i[b, R_SOLVES] = solves
    out_i[b, R_INCONCLUSIVE] = 1 if inc else 0
    out_i[b, R_FOUND] = 1 if found and not inc else 0
    if inc:
        return
    out_f[b, 2], out_f[b, 3], out_f[b, 4] = beta, lin0, lin1
    out_i[b, R_STATUS] = status
    for q in range(n):
        out_obstacle[O_CAPS, b, rows_b[q]] = bb[q]
    if want_problem:
        prob_a[b, :k * n] = a
        prob_gx[b, :k * n] = gx
        prob_gy[b, :k * n] = gy
        prob_c[b, :k * n] = c
    if found:
        _write_found(b, rows_b, u0, u1, beta, bb, a, gx, gy, hv, lin0, lin1, fam, smp, w, ov, r2, scale, h_k, delta_k,
                     c, p0, v0, bp, bv, lo, hi, fparams, iparams, out_f, out_i, out_obstacle)


@numba.njit(cache=True)
def step(
    robot: np.ndarray,
    obstacles: np.ndarray,
    index: np.ndarray,
    count: np.ndarray,
    samples: np.ndarray,
    weights: np.ndarray,
    r_safe: np.ndarray,
    scale: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    bp: np.ndarray,
    bv: np.ndarray,
    box: np.ndarray,
    u_target: np.ndarray,
    families: np.ndarray,
    fparams: np.ndarray,
    iparams: np.ndarray,
    out_f: np.ndarray,
    out_i: np.ndarray,
    out_obstacle: np.ndarray,
    prob_a: np.ndarray,
    prob_gx: np.ndarray,
    prob_gy: np.ndarray,
    prob_c: np.ndarray,
    want_problem: bool,
) -> None:
    """``SoundStep.run`` and the certification of its control for every env with obstacles in range.

    Args:
        robot: (B, 7), the observation's robot rows (float64).
        obstacles: (B, R, 5), the observation's obstacle rows.
        index: (B, R), in-range rows of each env (the first ``count[b]`` of ``index[b]``).
        count: (B,), number of in-range rows.
        samples: (B, R, L, 2), predicted obstacle positions at k+1 [m].
        weights: (B, R, L), their normalised weights.
        r_safe: (B, R), safe radii [m].
        scale: (B, R), zone Delta scale.
        p0: (B, 2), next position at u = 0 [m].
        v0: (B, 2), next velocity at u = 0 [m/s].
        bp: (2, 2), ``d p_{k+1} / du``.
        bv: (2, 2), ``d v_{k+1} / du``.
        box: (B, 4), ``lo0, lo1, hi0, hi1``.
        u_target: (B, 2), the nominal (plus the liveness bias).
        families: (K,), the stacked families (``FAMILY_*`` codes, barrier first).
        fparams: ``F_*`` settings.
        iparams: ``I_*`` settings.
        out_f: (B, 5): u_safe (found envs), beta_k and the last problem's linearisation point (envs not
            inconclusive; of the first attempt where nothing was found, as ``SoundStep.run`` reports them).
        out_i: (B, 5), ``R_*`` (found, status code, num_solves, inconclusive, certified).
        out_obstacle: (9, B, R), ``O_*`` per-obstacle outputs on in-range rows: ``O_CAPS`` on envs not
            inconclusive, the others on found envs.
        prob_a: (B, K R, L), the last problem's offsets (with ``want_problem``, envs not inconclusive).
        prob_gx: (B, K R, L), its gradients in u_0.
        prob_gy: (B, K R, L), its gradients in u_1.
        prob_c: (B, K R), its right-hand sides.
        want_problem: write the ``prob_*`` outputs.
    """
    for b in range(weights.shape[0]):
        n = count[b]
        if n == 0:
            continue
        _env_step(b, index[b, :n], robot, obstacles, samples, weights, r_safe, scale, p0, v0, bp, bv, box,
                  u_target, families, fparams, iparams, out_f, out_i, out_obstacle, prob_a, prob_gx, prob_gy, prob_c,
                  want_problem)


def warmup() -> None:
    """Compile (or load) the kernel of this module."""
    B, R, L = 1, 1, 2
    f2 = np.ones((B, R))
    obstacles = np.array([[[1.0, 0.0, -0.5, 0.0, 0.3]]])
    robot = np.array([[0.0, 0.0, 0.5, 0.0, 5.0, 0.0, 0.3]])
    samples = np.array([[[[0.95, 0.0], [0.95, 0.1]]]])
    fparams = np.array([10.0, 0.1, 1e-9, 0.5, 0.99, 1e-3, 1e-6, 1.0, 0.5, 0.0, 0.0, 0.1, 0.0])
    iparams = np.array([3, 1, 1, 0, 0, 10, 2, 3, 0, 1, 1, 3, 2, 0], dtype=np.intp)
    step(robot, obstacles, np.zeros((B, R), dtype=np.intp), np.ones(B, dtype=np.intp), samples,
         np.full((B, R, L), 0.5), f2 * 0.6, f2, np.zeros((B, 2)), np.zeros((B, 2)), 0.005 * np.eye(2),
         0.1 * np.eye(2), np.array([[-1.0, -1.0, 1.0, 1.0]]), np.zeros((B, 2)), np.array([0, 1, 2], dtype=np.intp),
         fparams, iparams, np.zeros((B, NUM_FLOAT_OUTPUTS)), np.zeros((B, NUM_INT_OUTPUTS), dtype=np.intp),
         np.full((NUM_OBSTACLE_OUTPUTS, B, R), np.nan), np.zeros((1, 1, 1)), np.zeros((1, 1, 1)),
         np.zeros((1, 1, 1)), np.zeros((1, 1)), False)
