"""Barrier functions of the paper, as pure vectorised numpy functions.

Notation (paper, section "Dynamic Zones for CVaR Barrier Functions"):

* ``p_rel = p - p_o`` [m] and ``v_rel = v - v_o`` [m/s]: robot minus obstacle position / velocity.
* ``R_safe`` [m]: robot radius + obstacle radius (+ an optional margin), see :func:`safe_radius`.
* ``h_dist`` (eq. hd): ``||p_rel||^2 - R_safe^2`` [m^2].
* ``h_cone`` (eq. cone): ``<p_rel, v_rel> + ||v_rel|| sqrt(||p_rel||^2 - R_safe^2)`` [m^2/s]
  (``||p_rel|| ||v_rel|| cos(phi)`` with ``cos(phi) = sqrt(||p_rel||^2 - R^2)/||p_rel||``).
* ``h_zone`` (eq. hz): ``||p_rel||^2 - R_safe^2 (1 + Delta)`` [m^2], with the dynamic-zone inflation
  ``Delta = scale * softplus_kappa(-cos(p_rel, v_rel))``, ``softplus_kappa(x) = ln(1 + e^{kappa x}) / kappa``
  (the paper's ``(.)_+`` smoothed as in its footnote; ``kappa = 10`` as in the authors' code).
  ``scale = 1`` is the paper's variant; the authors' code uses ``scale = ||v_o|| / v_est``
  (:func:`zone_scale`).
* ``h_closing_zone`` (ours, for the sound formulation): the same form with the inflation driven by
  the CLOSING SPEED instead of the angle alone, ``Delta = scale * softplus_kappa(s / V0)``,
  ``s = -<p_rel, v_rel> / ||p_rel||`` [m/s], ``V0 = 1 m/s``. It equals the paper's zone's
  ``-cos(p_rel, v_rel)`` times ``||v_rel||``, so it vanishes smoothly as the relative velocity goes
  to 0, where the paper's Delta jumps between 0 and 1 with the direction of an arbitrarily small
  ``v_rel`` (its gradient in ``v_rel`` is unbounded there).

Every function works on arrays of any leading shape ``(...)`` (e.g. ``(N, L)`` for N obstacles
and L samples) with vectors in a trailing axis of size 2, and returns the value together with its
partial derivatives with respect to ``p_rel`` and ``v_rel`` (:class:`BarrierEval`). The chain rule to
the control ``u`` (``p_{k+1} = p0 + Bp u``, ``v_{k+1} = v0 + Bv u``) is :func:`chain_rule`
(:func:`safety_filter.problem.next_barrier` at the next state).

Degenerate inputs are guarded so that every result stays finite: when ``||p_rel||`` or
``||v_rel||`` is below ``EPS`` the cosine is taken as 0 with zero gradient (as the authors' numeric
path does); inside the safe radius the square root of ``h_cone`` is 0 and its gradient term is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

EPS = 1e-9
"""Norms below this [m or m/s] count as zero."""


class Barrier(str, Enum):
    """Which barrier function the filter uses."""

    DISTANCE = "distance"
    CONE = "cone"
    ZONE = "zone"
    CLOSING_ZONE = "closing_zone"


def is_zone(kind: Barrier | str) -> bool:
    """Whether barrier ``kind`` has a dynamic-zone inflation Delta ("zone", "closing_zone")."""
    return Barrier(kind) in (Barrier.ZONE, Barrier.CLOSING_ZONE)


@dataclass(frozen=True)
class BarrierEval:
    """A barrier value and its partial derivatives.

    Attributes:
        h: value, shape (...).
        dh_dp: derivative with respect to ``p_rel``, shape (..., 2).
        dh_dv: derivative with respect to ``v_rel``, shape (..., 2).
        h_dist: the distance barrier at the same point (zone barrier only), shape (...).
        delta: the zone inflation Delta at the same point (zone barrier only), shape (...).
    """

    h: np.ndarray
    dh_dp: np.ndarray
    dh_dv: np.ndarray
    h_dist: np.ndarray | None = None
    delta: np.ndarray | None = None


def safe_radius(robot_radius: float, obstacle_radius: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """R_safe [m] = robot radius + obstacle radius + margin, shape of ``obstacle_radius``."""
    return robot_radius + np.asarray(obstacle_radius, dtype=float) + margin


def radius_factor(kind: Barrier | str, distance_inflation: float) -> float:
    """The factor on R_safe of barrier ``kind`` (``FilterConfig.distance_inflation`` s, distance barrier only).

    ``||p||^2 - s R^2 = ||p||^2 - (sqrt(s) R)^2``: ``sqrt(s)`` for the distance barrier, else 1.
    """
    if Barrier(kind) is Barrier.DISTANCE and distance_inflation != 1.0:
        return math.sqrt(distance_inflation)
    return 1.0


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _norm(a: np.ndarray) -> np.ndarray:
    return np.sqrt(_dot(a, a))


# The math is written once, on x/y components (arrays of any broadcastable shapes); the public
# functions below take (..., 2) vectors and stack the component results.


def _cos_xy(px, py, vx, vy):
    """cos(p, v) and its partial derivatives in px, py, vx, vy (0 where a norm is below EPS)."""
    pn2 = px * px + py * py
    vn2 = vx * vx + vy * vy
    ok = (pn2 > EPS * EPS) & (vn2 > EPS * EPS)
    pn2 = np.where(ok, pn2, 1.0)
    vn2 = np.where(ok, vn2, 1.0)
    inv = np.where(ok, 1.0 / np.sqrt(pn2 * vn2), 0.0)
    c = (px * vx + py * vy) * inv
    cp = c / pn2
    cv = c / vn2
    return c, vx * inv - cp * px, vy * inv - cp * py, px * inv - cv * vx, py * inv - cv * vy


def _zone_delta_xy(px, py, vx, vy, kappa, scale):
    """Delta = scale softplus_kappa(-cos) and its partial derivatives."""
    c, cpx, cpy, cvx, cvy = _cos_xy(px, py, vx, vy)
    z = -kappa * c
    delta = scale * np.logaddexp(0.0, z) / kappa
    dd = -scale * (0.5 * (1.0 + np.tanh(0.5 * z)))  # dDelta/dc = -scale sigmoid(-kappa c)
    return delta, dd * cpx, dd * cpy, dd * cvx, dd * cvy


CLOSING_SPEED_SCALE = 1.0
"""V0 [m/s] of the closing-speed zone."""


def _closing_delta_xy(px, py, vx, vy, kappa, scale):
    """Delta = scale softplus_kappa(s / V0), s = -<p, v>/||p||, and its partial derivatives."""
    pn2 = px * px + py * py
    ok = pn2 > EPS * EPS
    inv = np.where(ok, 1.0 / np.sqrt(np.where(ok, pn2, 1.0)), 0.0)
    pv = px * vx + py * vy
    s = -pv * inv / CLOSING_SPEED_SCALE
    z = kappa * s
    delta = scale * np.logaddexp(0.0, z) / kappa
    dd = scale * (0.5 * (1.0 + np.tanh(0.5 * z))) / CLOSING_SPEED_SCALE  # dDelta/ds, s in m/s
    inv3 = inv * inv * inv
    dpx = -(vx * inv - pv * px * inv3)
    dpy = -(vy * inv - pv * py * inv3)
    return delta, dd * dpx, dd * dpy, dd * (-px * inv), dd * (-py * inv)


def evaluate_xy(kind, px, py, vx, vy, r_safe, kappa=10.0, scale=1.0):
    """Barrier ``kind`` on components: ``(h, dh/dpx, dh/dpy, dh/dvx, dh/dvy, h_dist, delta)``.

    ``delta`` is None except for the zone barrier; ``h_dist`` is the distance barrier at the same point.
    """
    kind = Barrier(kind)
    r2 = np.asarray(r_safe, dtype=float) ** 2
    d2 = px * px + py * py
    hd = d2 - r2
    if kind is Barrier.DISTANCE:
        zero = np.zeros(np.broadcast_shapes(np.shape(hd), np.shape(vx), np.shape(vy)))
        return hd, 2.0 * px + zero, 2.0 * py + zero, zero, zero, hd, None
    if kind is Barrier.CONE:
        s = np.sqrt(np.maximum(hd, 0.0))
        vn = np.sqrt(vx * vx + vy * vy)
        h = px * vx + py * vy + vn * s
        a = np.where(s > EPS, vn / np.where(s > EPS, s, 1.0), 0.0)
        b2 = np.where(vn > EPS, s / np.where(vn > EPS, vn, 1.0), 0.0)
        return h, vx + a * px, vy + a * py, px + b2 * vx, py + b2 * vy, hd, None
    inflation = _closing_delta_xy if kind is Barrier.CLOSING_ZONE else _zone_delta_xy
    delta, dpx, dpy, dvx, dvy = inflation(px, py, vx, vy, kappa, scale)
    return hd - r2 * delta, 2.0 * px - r2 * dpx, 2.0 * py - r2 * dpy, -r2 * dvx, -r2 * dvy, hd, delta


def chain_rule(hpx, hpy, hvx, hvy, dp_du: np.ndarray, dv_du: np.ndarray) -> np.ndarray:
    """``dh/du`` (..., 2) from the partials of :func:`evaluate_xy` and the u-Jacobians of ``p_rel`` and ``v_rel``.

    ``dp_du``: (2, 2) or (..., 2, 2); ``dv_du``: (2, 2); ``hvx`` None: ``h`` does not depend on ``v_rel``.
    """
    gx = hpx * dp_du[..., 0, 0] + hpy * dp_du[..., 1, 0]
    gy = hpx * dp_du[..., 0, 1] + hpy * dp_du[..., 1, 1]
    if hvx is not None:
        gx = gx + hvx * dv_du[0, 0] + hvy * dv_du[1, 0]
        gy = gy + hvx * dv_du[0, 1] + hvy * dv_du[1, 1]
    return np.stack([gx, gy], axis=-1)


def _split(p_rel: np.ndarray, v_rel: np.ndarray):
    p_rel = np.asarray(p_rel, dtype=float)
    v_rel = np.asarray(v_rel, dtype=float)
    return p_rel[..., 0], p_rel[..., 1], v_rel[..., 0], v_rel[..., 1]


def _stack(x: np.ndarray, y: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return np.stack(np.broadcast_arrays(x + np.zeros(shape), y), axis=-1)


def zone_scale(obstacle_velocity: np.ndarray, variant: str = "relative", v_est: float = 1.0) -> np.ndarray:
    """Factor multiplying Delta, shape (...) for ``obstacle_velocity`` of shape (..., 2).

    ``variant="relative"`` (the paper): 1. ``variant="obstacle_speed"`` (the authors' code):
    ``||v_o|| / v_est`` with ``v_est`` [m/s] (1.0 in their code).
    """
    if variant == "relative":
        return np.ones(np.shape(obstacle_velocity)[:-1])
    if variant == "obstacle_speed":
        return _norm(np.asarray(obstacle_velocity, dtype=float)) / v_est
    raise ValueError(f"zone variant = {variant!r} is not allowed; choose 'relative' or 'obstacle_speed'")


def evaluate(
    kind: Barrier | str,
    p_rel: np.ndarray,
    v_rel: np.ndarray,
    r_safe: np.ndarray | float,
    kappa: float = 10.0,
    scale: np.ndarray | float = 1.0,
) -> BarrierEval:
    """Evaluate barrier ``kind`` ("distance" | "cone" | "zone" | "closing_zone") at relative states (..., 2)."""
    h, hpx, hpy, hvx, hvy, hd, delta = evaluate_xy(
        kind, *_split(p_rel, v_rel), r_safe, kappa, np.asarray(scale, dtype=float)
    )
    shape = np.shape(h)
    return BarrierEval(h, _stack(hpx, hpy, shape), _stack(hvx, hvy, shape), h_dist=hd, delta=delta)


LOOKAHEAD_MODES = ("closest", "endpoint", "braking")
"""How a look-ahead of T seconds moves the relative position (see :func:`lookahead`)."""

BRAKING_DECEL = 3.0
"""Deceleration a_b [m/s^2] of the "braking" look-ahead: the double integrator's default per-axis bound
``max_accel``, so the robot can reach it in every direction (a per-axis box contains the disc of that radius)."""


def _braking_terms(p: np.ndarray, v: np.ndarray, horizon: float, decel: float) -> tuple[np.ndarray, ...]:
    """Pieces of the "braking" look-ahead (see :func:`lookahead`).

    Args:
        p: relative positions, shape (..., 2) [m].
        v: relative velocities, shape (..., 2) [m/s].
        horizon: cap T on the braking time [s].
        decel: deceleration a_b [m/s^2].

    Returns:
        ``(n, ||p||, d, dd/ds, ds/dp, ds/dv)``: unit direction (..., 2), norm (...), stopping distance (...) [m],
        its derivative in the closing speed ``s = -<n, v>`` (...) [s], and the gradients of ``s``, (..., 2) each.
    """
    r = _norm(p)
    ok = r > EPS
    r_safe = np.where(ok, r, 1.0)
    n = np.where(ok[..., None], p / r_safe[..., None], 0.0)
    s = -_dot(n, v)
    closing = s > 0.0
    t_stop = np.where(closing, s / decel, 0.0)
    full = t_stop <= horizon  # stops within the horizon: d = s^2 / (2 a_b)
    d = np.where(closing, np.where(full, 0.5 * s * s / decel, s * horizon - 0.5 * decel * horizon**2), 0.0)
    dd_ds = np.where(closing, np.where(full, s / decel, horizon), 0.0)
    # ds/dp = -(I - n n^T) v / ||p||, ds/dv = -n
    ds_dp = np.where(ok[..., None], -(v - _dot(n, v)[..., None] * n) / r_safe[..., None], 0.0)
    return n, r, d, dd_ds, ds_dp, -n


def braking_position(p_rel: np.ndarray, v_rel: np.ndarray, horizon: float, decel: float = BRAKING_DECEL) -> np.ndarray:
    """The "braking" look-ahead position alone (see :func:`lookahead`), shape of ``p_rel`` [m]."""
    p = np.asarray(p_rel, dtype=float)
    v = np.broadcast_to(np.asarray(v_rel, dtype=float), p.shape)
    n, r, d, *_ = _braking_terms(p, v, horizon, decel)
    return np.maximum(r - d, 0.0)[..., None] * n


def lookahead_position(p_rel: np.ndarray, v_rel: np.ndarray, horizon: float, mode: str = "closest") -> np.ndarray:
    """The relative position of :func:`lookahead` alone (no Jacobians), shape of ``p_rel``."""
    p = np.asarray(p_rel, dtype=float)
    if horizon <= 0.0:
        return p
    v = np.asarray(v_rel, dtype=float)
    if mode == "endpoint":
        return p + horizon * v
    if mode == "braking":
        return braking_position(p, v, horizon)
    if mode != "closest":
        raise ValueError(f"look-ahead mode = {mode!r} is not allowed; choose one of {list(LOOKAHEAD_MODES)}")
    vv = _dot(v, v)
    moving = vv > EPS * EPS
    t = np.clip(np.where(moving, -_dot(p, v) / np.where(moving, vv, 1.0), 0.0), 0.0, horizon)
    return p + t[..., None] * v


def lookahead(
    p_rel: np.ndarray, v_rel: np.ndarray, horizon: float, mode: str = "closest"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The relative position after a look-ahead at constant relative velocity, with its Jacobians.

    * ``mode="endpoint"``: ``p' = p_rel + T v_rel`` (the position after exactly T seconds).
    * ``mode="closest"``: ``p' = p_rel + t* v_rel`` with ``t* = clip(-<p_rel, v_rel>/||v_rel||^2, 0, T)``,
      the point of closest approach within the horizon; unlike the endpoint, it cannot jump past an
      obstacle that the straight path sweeps through. ``t* = 0`` when receding (``p' = p_rel``).
    * ``mode="braking"``: ``p' = max(||p_rel|| - d, 0) p_rel / ||p_rel||``, the relative position pulled
      toward the obstacle by the distance the gap closes while the robot brakes at
      ``a_b = BRAKING_DECEL`` for at most T seconds: with closing speed ``s = -<p_rel, v_rel>/||p_rel||``,
      ``d = s^2 / (2 a_b)`` if ``s / a_b <= T``, else ``s T - a_b T^2 / 2``; ``d = 0`` when receding. The
      distance barrier at ``p'`` is ``>= 0`` exactly when ``||p_rel|| >= R_safe + d``: the safe radius grown
      by the stopping distance along the closing direction.

    Args:
        p_rel: relative positions, shape (..., 2) [m].
        v_rel: relative velocities, broadcastable to ``p_rel`` [m/s].
        horizon: T [s] (0: ``p' = p_rel``).
        mode: "closest" | "endpoint".

    Returns:
        ``(p', dp'/dp_rel, dp'/dv_rel)`` with shapes (..., 2), (..., 2, 2), (..., 2, 2).
    """
    if mode not in LOOKAHEAD_MODES:
        raise ValueError(f"look-ahead mode = {mode!r} is not allowed; choose one of {list(LOOKAHEAD_MODES)}")
    p = np.asarray(p_rel, dtype=float)
    v = np.broadcast_to(np.asarray(v_rel, dtype=float), p.shape)
    eye = np.broadcast_to(np.eye(2), (*p.shape[:-1], 2, 2))
    if horizon <= 0.0:
        return p.copy(), eye.copy(), np.zeros_like(eye)
    if mode == "endpoint":
        return p + horizon * v, eye.copy(), horizon * eye
    if mode == "braking":
        return _braking_lookahead(p, v, horizon, eye)
    vv = _dot(v, v)
    pv = _dot(p, v)
    moving = vv > EPS * EPS
    vv_safe = np.where(moving, vv, 1.0)
    t_free = np.where(moving, -pv / vv_safe, 0.0)
    t = np.clip(t_free, 0.0, horizon)
    interior = moving & (t_free > 0.0) & (t_free < horizon)
    # dt/dp = -v/|v|^2 and dt/dv = -p/|v|^2 + 2 <p,v> v/|v|^4 where t* is interior, else 0
    dt_dp = np.where(interior[..., None], -v / vv_safe[..., None], 0.0)
    dt_dv = np.where(interior[..., None], -p / vv_safe[..., None] + 2.0 * (pv / vv_safe**2)[..., None] * v, 0.0)
    p_new = p + t[..., None] * v
    jp = eye + v[..., :, None] * dt_dp[..., None, :]
    jv = t[..., None, None] * eye + v[..., :, None] * dt_dv[..., None, :]
    return p_new, jp, jv


def _braking_lookahead(
    p: np.ndarray, v: np.ndarray, horizon: float, eye: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`lookahead` for ``mode="braking"``.

    ``p' = (||p|| - d) n`` (0 where ``d >= ||p||``) with the Jacobians
    ``dp'/dp = I - d (I - n n^T) / ||p|| - dd/ds n (ds/dp)^T`` and ``dp'/dv = dd/ds n n^T`` (0 at the clamp).
    """
    n, r, d, dd_ds, ds_dp, ds_dv = _braking_terms(p, v, horizon, BRAKING_DECEL)
    inside = (r - d > 0.0) & (r > EPS)
    r_safe = np.where(r > EPS, r, 1.0)
    nn = n[..., :, None] * n[..., None, :]
    jp = (eye - (d / r_safe)[..., None, None] * (eye - nn)
          - dd_ds[..., None, None] * n[..., :, None] * ds_dp[..., None, :])
    jv = -dd_ds[..., None, None] * n[..., :, None] * ds_dv[..., None, :]
    mask = inside[..., None, None]
    p_new = np.maximum(r - d, 0.0)[..., None] * n
    return p_new, np.where(mask, jp, 0.0), np.where(mask, jv, 0.0)
