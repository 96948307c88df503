"""Independent certification of a returned control on the true (nonlinear) barriers.

A filter step imposes one or more *constraint families*, each one CVaR constraint per in-range
obstacle ``i`` on the barrier samples at the next state:

    CVaR_{levels_i}( h_i(x_{k+1}(u)) ) >= rhs_i .

:func:`certify` re-evaluates every family at the RETURNED control ``u_safe`` (after clipping) from the
robot model and the prediction samples alone -- not from the linearised problem the solver saw -- and
adds the contact check of the filter's own samples at each obstacle's declared level,

    CVaR_{levels_i}( h^D_{i,k+1}(u_safe) ) >= 0,    h^D = ||p_rel||^2 - R_safe^2 .

A step is *certified* when every family holds within the tolerance and no obstacle is predicted in
contact. Both checks use the same samples and weights the filter used (for the "mean" risk policy:
the mean prediction as one atom).

Look-ahead families (:attr:`ConstraintFamily.horizon` ``T > 0``) evaluate the barrier at the
relative position reached by a further look-ahead of at most ``T`` seconds at constant relative
velocity from ``x_{k+1}`` (:func:`safety_filter.barriers.lookahead`: the point of closest approach
within T, or the endpoint ``p_rel + T v_rel``), against sample ``s_j`` moved on with the obstacle's
velocity; ``v_rel`` is unchanged. With ``T = 0`` this is the plain next-state barrier.

Every evaluation is vectorised over a leading axis of candidate controls (shape (G, 2)), which the
restart ranking and the safe fallback reuse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import barriers, risk
from .dynamics import LinearDynamics
from .problem import BarrierModel, Scene


@dataclass(frozen=True)
class ConstraintFamily:
    """One CVaR barrier constraint per in-range obstacle (N obstacles).

    Attributes:
        name: what the family is for ("barrier", "guarantee", "contact"), for reports.
        kind: barrier function, "distance" | "cone" | "zone" | "closing_zone".
        horizon: look-ahead T [s] (0: the barrier at x_{k+1}).
        mode: look-ahead mode, "closest" | "endpoint" | "braking" (:func:`safety_filter.barriers.lookahead`).
        levels: risk level of each obstacle's constraint, shape (N,), in (0, 1].
        rhs: right-hand side of each constraint, shape (N,) [units of the barrier].
        shift: a drift step [s] taken before the look-ahead: the barrier is evaluated at
            ``p_rel + shift v_rel`` (robot and sample moved on at constant velocity), then the look-ahead.
        base_weight: w of a second-order (two-step) family: the value is ``h(shift) - w h(0)``, both
            after the look-ahead (0: the plain barrier).
    """

    name: str
    kind: str
    horizon: float
    mode: str
    levels: np.ndarray
    rhs: np.ndarray
    shift: float = 0.0
    base_weight: float = 0.0


@dataclass(frozen=True)
class Certificate:
    """Outcome of :func:`certify` (N in-range obstacles).

    Attributes:
        certified: every family holds within tolerance and no obstacle is predicted in contact.
        margins: per family (same order as given), ``CVaR - rhs`` of the true barrier, each shape (N,).
        cvar_true: true ``CVaR`` of the first family at ``u_safe``, shape (N,).
        cvar_dist: ``CVaR_{levels_i}(h^D_{k+1}(u_safe))`` at the declared levels, shape (N,) [m^2].
    """

    certified: bool
    margins: tuple[np.ndarray, ...]
    cvar_true: np.ndarray
    cvar_dist: np.ndarray


def relative_next(
    scene: Scene, maps: tuple[np.ndarray, ...], controls: np.ndarray, samples: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Relative state at k+1 after control(s) ``controls`` (no look-ahead).

    Args:
        scene: the parsed observation.
        maps: the next-state map ``(p0, Bp, v0, Bv)`` (:meth:`LinearDynamics.next_maps` at the scene's state).
        controls: shape (G, 2).
        samples: obstacle samples at k+1, shape (N, L, 2) [m].

    Returns:
        ``(p_rel, v_rel)`` with shapes (G, N, L, 2) [m] and (G, N, 1, 2) [m/s].
    """
    p0, bp, v0, bv = maps
    u = np.asarray(controls, dtype=float).reshape(-1, 2)
    p = p0 + u @ bp.T  # (G, 2)
    v = v0 + u @ bv.T
    v_rel = v[:, None, :] - scene.obstacle_velocity[None, :, :]  # (G, N, 2)
    p_rel = p[:, None, None, :] - samples[None]
    return p_rel, v_rel[:, :, None, :]


def relative_now(
    scene: Scene, obstacle_now: np.ndarray, horizon: float, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """Relative state at step k against ``obstacle_now`` (N, 2) after the look-ahead: (N, 2), (N, 2)."""
    v_rel = scene.velocity - scene.obstacle_velocity
    return barriers.lookahead_position(scene.position - obstacle_now, v_rel, horizon, mode), v_rel


def family_values(
    model: BarrierModel, family_kind: str, horizon: float, mode: str, scene: Scene, maps: tuple[np.ndarray, ...],
    controls: np.ndarray, samples: np.ndarray, shift: float = 0.0,
) -> np.ndarray:
    """True barrier ``family_kind`` on the samples at each control (G, 2), shape (G, N, L).

    The one numpy next-state barrier without gradients (:func:`safety_filter.problem.next_barrier` is the one
    with). The barrier is taken after a drift of ``shift`` seconds at constant relative velocity (0: none), then
    the look-ahead (``horizon``, ``mode``; 0: the barrier at x_{k+1}). ``maps`` as in :func:`relative_next`.
    """
    p_rel, v_rel = relative_next(scene, maps, controls, samples)
    if shift:
        p_rel = p_rel + shift * v_rel
    p_rel = barriers.lookahead_position(p_rel, v_rel, horizon, mode)
    scale = model.scale if barriers.is_zone(family_kind) else 0.0
    scale_b = np.asarray(scale, dtype=float)
    if scale_b.ndim:
        scale_b = scale_b[:, None]
    return barriers.evaluate_xy(family_kind, p_rel[..., 0], p_rel[..., 1], v_rel[..., 0], v_rel[..., 1],
                                model.r_safe[:, None], model.kappa, scale_b)[0]


def family_cvar(
    model: BarrierModel, family: ConstraintFamily, scene: Scene, dynamics: LinearDynamics,
    controls: np.ndarray, samples: np.ndarray, weights: np.ndarray,
) -> np.ndarray:
    """``CVaR_{levels_i}`` of the true barrier of ``family`` at each control, shape (G, N)."""
    maps = dynamics.next_maps(scene.position, scene.velocity)
    h = family_values(model, family.kind, family.horizon, family.mode, scene, maps, controls, samples, family.shift)
    if family.base_weight:
        h = h - family.base_weight * family_values(model, family.kind, family.horizon, family.mode, scene, maps,
                                                   controls, samples)
    return risk.cvar(h, np.broadcast_to(weights, h.shape), np.broadcast_to(family.levels, h.shape[:-1]))


def distance_cvar(
    model: BarrierModel, scene: Scene, dynamics: LinearDynamics, controls: np.ndarray,
    samples: np.ndarray, weights: np.ndarray, levels: np.ndarray, horizon: float = 0.0, mode: str = "closest",
) -> np.ndarray:
    """``CVaR_{levels_i}(h^D)`` at the next state (or after a look-ahead), shape (G, N) [m^2]."""
    fam = ConstraintFamily("contact", "distance", horizon, mode, np.asarray(levels, dtype=float),
                           np.zeros(len(levels)))
    return family_cvar(model, fam, scene, dynamics, controls, samples, weights)


def tolerance(rhs: np.ndarray, tol: float) -> np.ndarray:
    """Constraint tolerance ``tol (1 + |rhs|)``, the scaling of the exact solver, shape of ``rhs``."""
    return tol * (1.0 + np.abs(rhs))


def certify(
    model: BarrierModel,
    families: tuple[ConstraintFamily, ...],
    scene: Scene,
    dynamics: LinearDynamics,
    u_safe: np.ndarray,
    samples: np.ndarray,
    weights: np.ndarray,
    declared_levels: np.ndarray,
    tol: float,
) -> Certificate:
    """Check every family and the contact condition at ``u_safe`` (see the module docstring).

    Args:
        model: barrier geometry (radii, zone parameters).
        families: the constraints the step imposed (at least one).
        scene: the parsed observation.
        dynamics: the robot model.
        u_safe: the returned control, shape (2,).
        samples: the filter's obstacle samples, shape (N, L, 2) [m].
        weights: the filter's sample weights, shape (N, L).
        declared_levels: each obstacle's declared risk level, shape (N,).
        tol: tolerance, scaled by ``1 + |rhs|``.

    Returns:
        A :class:`Certificate`.
    """
    u = np.asarray(u_safe, dtype=float).reshape(1, 2)
    margins = []
    ok = True
    for fam in families:
        cv = family_cvar(model, fam, scene, dynamics, u, samples, weights)[0]
        m = cv - fam.rhs
        margins.append(m)
        ok = ok and bool(np.all(m >= -tolerance(fam.rhs, tol)))
        if fam is families[0]:
            cvar_true = cv
    cvar_dist = distance_cvar(model, scene, dynamics, u, samples, weights, declared_levels)[0]
    ok = ok and bool(np.all(cvar_dist >= -tol))
    return Certificate(ok, tuple(margins), cvar_true, cvar_dist)
