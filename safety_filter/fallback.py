"""The "min_risk" emergency action: the control that minimises the predicted contact risk.

Used when no control satisfies the step's constraints (``FilterConfig.fallback="min_risk"``, the
default of the sound preset). It never trades a constraint that already admits contact (such as the
zone condition inside the zone) against the nominal; it only looks at contact:

1. Candidates: a ``fallback_grid`` x ``fallback_grid`` grid over the control box, the maximal
   braking control (:meth:`LinearDynamics.brake`) and the clipped nominal.
2. Immediate clearance ``s1(u) = min_i CVaR_{levels_i}(h^D_{i,k+1}(u))`` [m^2] on the filter's own
   samples at the given levels, and look-ahead clearance ``s2(u) = min_i CVaR_{levels_i}(h^D_T)``
   with the look-ahead ``T = FilterConfig.lookahead`` (``s2 = s1`` for ``T = 0``). With
   ``mode="hold"`` (``FilterConfig.fallback_lookahead_mode``), ``s2`` is instead the smallest clearance
   over the steps of holding ``u`` for T (clipped to each step's control box, so the robot's speed limit
   holds), the obstacles' samples moving at their observed velocities (:func:`hold_clearance`).
3. If some candidates predict no contact at k+1 (``s1 >= 0``), the one among them with the largest
   ``s2`` is chosen; otherwise the one with the largest ``s1``. Ties (within 1e-9) go to the
   candidate closest to the nominal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import risk
from .certify import distance_cvar
from .config import HOLD
from .dynamics import LinearDynamics
from .problem import BarrierModel, Scene, control_grid


@dataclass(frozen=True)
class FallbackChoice:
    """The emergency action and its predicted clearances.

    Attributes:
        u: the control, shape (2,).
        clearance_next: ``s1`` at ``u`` [m^2].
        clearance_lookahead: ``s2`` at ``u`` [m^2].
    """

    u: np.ndarray
    clearance_next: float
    clearance_lookahead: float


def candidates(dynamics: LinearDynamics, velocity: np.ndarray, box: tuple[np.ndarray, np.ndarray],
               u_nominal: np.ndarray, grid: int) -> np.ndarray:
    """Grid over the box, maximal braking and the clipped nominal, shape (grid^2 + 2, 2)."""
    lo, hi = box
    extra = np.stack([np.clip(dynamics.brake(velocity), lo, hi), np.clip(u_nominal, lo, hi)])
    return np.concatenate([control_grid(lo, hi, grid), extra])


def min_risk(
    model: BarrierModel, scene: Scene, dynamics: LinearDynamics, box: tuple[np.ndarray, np.ndarray],
    u_nominal: np.ndarray, levels: np.ndarray, horizon: float, grid: int, mode: str = "closest",
) -> FallbackChoice:
    """The emergency action of the module docstring.

    Args:
        model: barrier geometry.
        scene: the parsed observation (N >= 1).
        dynamics: the robot model.
        box: control bounds.
        u_nominal: nominal control, shape (2,).
        levels: risk level per obstacle, shape (N,).
        horizon: look-ahead T [s].
        grid: points per axis.
        mode: look-ahead mode ("closest" | "endpoint" | "braking" | "hold").
    """
    cand = candidates(dynamics, scene.velocity, box, u_nominal, grid)
    s1 = np.min(distance_cvar(model, scene, dynamics, cand, scene.samples, scene.weights, levels), axis=1)
    if horizon > 0 and mode == HOLD:
        s2 = np.minimum(s1, hold_clearance(model, scene, dynamics, cand, levels, horizon))
    elif horizon > 0:
        s2 = np.min(distance_cvar(model, scene, dynamics, cand, scene.samples, scene.weights, levels, horizon,
                                   mode), axis=1)
    else:
        s2 = s1
    safe = s1 >= 0.0
    score = np.where(safe, s2, -np.inf) if safe.any() else s1
    best = np.max(score)
    ties = np.flatnonzero(score >= best - 1e-9)
    dist = np.sum((cand[ties] - np.clip(u_nominal, *box)) ** 2, axis=1)
    i = int(ties[np.argmin(dist)])
    return FallbackChoice(cand[i].copy(), float(s1[i]), float(s2[i]))


def hold_clearance(
    model: BarrierModel, scene: Scene, dynamics: LinearDynamics, controls: np.ndarray, levels: np.ndarray,
    horizon: float,
) -> np.ndarray:
    """Smallest ``CVaR_{levels_i}(h^D)`` over the steps 2..m of holding each control, shape (G,) [m^2].

    The robot applies ``controls[g]`` (clipped to each step's box) for ``m = round(horizon / dt)`` steps; at
    step j the obstacle samples (positions at k+1) have moved on by ``(j - 1) dt`` times the obstacle's
    observed velocity.

    Args:
        model: barrier geometry (``r_safe`` per obstacle).
        scene: the parsed observation (N >= 1).
        dynamics: the robot model.
        controls: candidate controls, shape (G, 2).
        levels: risk level per obstacle, shape (N,).
        horizon: T [s].
    """
    dt = float(dynamics.dt)
    steps = max(int(round(horizon / dt)), 1)
    g = controls.shape[0]
    p = np.broadcast_to(scene.position, (g, 2)).astype(float)
    v = np.broadcast_to(scene.velocity, (g, 2)).astype(float)
    r2 = np.asarray(model.r_safe, dtype=float) ** 2  # (N,)
    weights = scene.weights[None]  # (1, N, L)
    out = np.full(g, np.inf)
    for j in range(1, steps + 1):
        lo, hi = dynamics.control_box(v)
        u = np.clip(controls, lo, hi)
        maps = dynamics.next_maps(p, v)
        p, v = maps.p0 + u @ maps.Bp.T, maps.v0 + u @ maps.Bv.T
        if j == 1:
            continue  # the next step is s1's
        shifted = scene.samples + ((j - 1) * dt) * scene.obstacle_velocity[:, None, :]  # (N, L, 2)
        h = np.sum((p[:, None, None, :] - shifted[None]) ** 2, axis=-1) - r2[None, :, None]  # (G, N, L)
        cv = risk.cvar(h, np.broadcast_to(weights, h.shape), np.broadcast_to(levels, h.shape[:-1]))
        out = np.minimum(out, np.min(cv, axis=1))
    return out
