"""An independent re-check of one safety-filter step, written from the paper's definitions.

Nothing here imports :mod:`safety_filter`: the risk measures, the barriers, the robot models, the
control box and the observation parsing are re-derived in plain numpy so that a bug in the filter
cannot hide behind the same bug in its checker. A filter configuration is only *read* (its field
values) to know which constraint a paper preset imposes (:meth:`Constraint.from_config`).

Definitions (paper, section "Preliminaries" and "Dynamic Zones"):

* ``VaR_beta(h) = sup{zeta : P(h >= zeta) >= 1 - beta}`` (lower tail of a barrier value ``h``).
* ``CVaR_beta(h) = -inf_zeta E[zeta + (-h - zeta)_+ / beta]`` (Rockafellar-Uryasev, eq. cvar_opt), the
  mean of the worst ``beta`` probability mass of ``h``. On a weighted discrete distribution the infimum
  is attained at ``zeta = -VaR_beta(h)``, which gives the closed form used by :func:`cvar`:
  ``CVaR_beta = (sum_{h_j < q} p_j h_j + (beta - P(h < q)) q) / beta`` with ``q = VaR_beta``.
* ``h^D = ||p_rel||^2 - R^2`` (eq. hd), ``h^C = <p_rel, v_rel> + ||v_rel|| sqrt(||p_rel||^2 - R^2)`` (eq. cone),
  ``h^Z = ||p_rel||^2 - R^2 (1 + Delta)`` with ``Delta = scale softplus_kappa(-cos(p_rel, v_rel))`` (eq. hz and
  its footnote); ``p_rel = p - p_o`` [m], ``v_rel = v - v_o`` [m/s], ``R = R_safe`` [m].
* The constraint of a paper preset: ``CVaR_{beta_i}(h_{i,k+1}(u)) >= (1 - gamma) h_{i,k}`` (eq. cvar_bc), on the
  exact (not linearised) barrier at the executed control ``u``.
* The sound formulation (not in the paper) is re-checked on its first constraint family only: the same
  condition on a look-ahead barrier (the relative position after T seconds, or the closest approach within
  T, at constant relative velocity), with the closing-speed zone ``Delta = scale softplus_kappa(s / v0)``,
  ``s = -<p_rel, v_rel> / ||p_rel||``, and ``h_k`` against the current obstacle position.
* No predicted contact at the declared level: ``CVaR_{beta_i}(h^D_{i,k+1}(u)) >= 0`` (eq. psafe then gives
  ``P(h^D_{k+1} >= 0) >= 1 - beta_i`` under the samples' distribution).

Shapes: N in-range obstacles, L samples; vectors in a trailing axis of size 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

ROBOT_KINDS = ("double_integrator", "holonomic")
BARRIER_KINDS = ("distance", "cone", "zone", "closing_zone")
OBSTACLE_AT_K = ("predicted", "current")
ZONE_SCALES = ("relative", "obstacle_speed")
LOOKAHEAD_MODES = ("endpoint", "closest")
TINY = 1e-9
"""Norms below this [m or m/s] count as zero (the cosine of the dynamic zone is then 0)."""

PAPER_PRESETS = (
    "Proposed",
    "CVaR(Dist) beta=0.01",
    "CVaR(Dist) beta=0.99",
    "CBF(Cone)",
    "RCBF(Cone)",
    "w/o zone: Dist-based",
    "w/o zone: Cone-based",
    "w/o adaptation: beta=0.01",
    "w/o adaptation: beta=0.99",
)
"""Presets whose constraint is one of the paper's (the checker can re-evaluate it)."""


# --------------------------------------------------------------------------- risk measures
def _rows(values: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Values (..., L) and normalised weights of the same shape (uniform when ``weights`` is None)."""
    h = np.asarray(values, dtype=float)
    if weights is None:
        p = np.full(h.shape, 1.0 / h.shape[-1])
    else:
        p = np.broadcast_to(np.asarray(weights, dtype=float), h.shape)
        p = p / p.sum(axis=-1, keepdims=True)
    return h, p


def _levels(beta: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
    b = np.broadcast_to(np.asarray(beta, dtype=float), shape)
    if not np.all((b > 0.0) & (b <= 1.0)):
        raise ValueError(f"risk level beta = {beta!r} must lie in (0, 1]")
    return b


def var(values: np.ndarray, weights: np.ndarray | None, beta: np.ndarray | float) -> np.ndarray:
    """Lower-tail ``VaR_beta``: the smallest atom ``q`` with ``P(h <= q) > beta`` (the largest atom when
    there is none, e.g. ``beta = 1``), i.e. ``sup{zeta : P(h < zeta) <= beta}``. Shape (...)."""
    h, p = _rows(values, weights)
    b = _levels(beta, h.shape[:-1])
    order = np.argsort(h, axis=-1)
    hs = np.take_along_axis(h, order, -1)
    ps = np.take_along_axis(p, order, -1)
    cdf = np.cumsum(ps, axis=-1)
    above = (cdf > b[..., None] * (1.0 + 1e-12)) & (ps > 0)
    last = hs.shape[-1] - 1 - np.argmax((ps > 0)[..., ::-1], axis=-1)
    idx = np.where(above.any(axis=-1), np.argmax(above, axis=-1), last)
    return np.take_along_axis(hs, idx[..., None], -1)[..., 0]


def cvar(values: np.ndarray, weights: np.ndarray | None, beta: np.ndarray | float) -> np.ndarray:
    """Lower-tail ``CVaR_beta`` from the Rockafellar-Uryasev objective at its minimiser ``zeta = -VaR``.

    Args:
        values: barrier samples, shape (..., L).
        weights: sample probabilities, shape (..., L) (normalised here) or None for uniform.
        beta: level(s) in (0, 1], scalar or shape (...).

    Returns:
        shape (...): ``VaR - E[(VaR - h)_+] / beta``.
    """
    h, p = _rows(values, weights)
    b = _levels(beta, h.shape[:-1])
    q = var(h, p, b)
    shortfall = np.sum(p * np.maximum(q[..., None] - h, 0.0), axis=-1)
    return q - shortfall / b


def cvar_by_sorting(values: np.ndarray, weights: np.ndarray | None, beta: float) -> float:
    """Brute force for one row: walk the sorted atoms, taking mass until ``beta`` is used up."""
    h, p = _rows(np.asarray(values, dtype=float).reshape(-1), None if weights is None else np.reshape(weights, -1))
    taken, total = 0.0, 0.0
    for j in np.argsort(h, kind="stable"):
        if taken >= beta:
            break
        share = min(p[j], beta - taken)
        taken += share
        total += share * h[j]
    return total / beta


def cvar_by_grid(values: np.ndarray, weights: np.ndarray | None, beta: float, points: int = 20001) -> float:
    """Brute force for one row: ``-min_zeta E[zeta + (-h - zeta)_+ / beta]`` over a fine grid of zeta
    spanning the samples (scipy-free); exact to the grid spacing."""
    h, p = _rows(np.asarray(values, dtype=float).reshape(-1), None if weights is None else np.reshape(weights, -1))
    zeta = np.linspace(-h.max() - 1.0, -h.min() + 1.0, points)
    objective = zeta + (p[None, :] * np.maximum(-h[None, :] - zeta[:, None], 0.0)).sum(axis=1) / beta
    return float(-objective.min())


# --------------------------------------------------------------------------- barriers
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


def barrier_distance(p_rel: np.ndarray, r_safe: np.ndarray | float) -> np.ndarray:
    """``h^D = ||p_rel||^2 - R^2`` [m^2], shape (...)."""
    p = np.asarray(p_rel, dtype=float)
    return _dot(p, p) - np.asarray(r_safe, dtype=float) ** 2


def barrier_cone(p_rel: np.ndarray, v_rel: np.ndarray, r_safe: np.ndarray | float) -> np.ndarray:
    """``h^C = <p_rel, v_rel> + ||v_rel|| sqrt(max(||p_rel||^2 - R^2, 0))`` [m^2/s], shape (...)."""
    p = np.asarray(p_rel, dtype=float)
    v = np.broadcast_to(np.asarray(v_rel, dtype=float), p.shape)
    inside = np.maximum(barrier_distance(p, r_safe), 0.0)
    return _dot(p, v) + np.sqrt(_dot(v, v)) * np.sqrt(inside)


def zone_inflation(
    p_rel: np.ndarray, v_rel: np.ndarray, kappa: float | None, scale: np.ndarray | float = 1.0
) -> np.ndarray:
    """``Delta = scale (-cos(p_rel, v_rel))_+``, the positive part smoothed as ``ln(1 + e^{kappa x}) / kappa``
    (``kappa=None``: the exact positive part). ``cos = 0`` where a norm is below :data:`TINY`."""
    p = np.asarray(p_rel, dtype=float)
    v = np.broadcast_to(np.asarray(v_rel, dtype=float), p.shape)
    norms = np.sqrt(_dot(p, p)) * np.sqrt(_dot(v, v))
    ok = (np.sqrt(_dot(p, p)) > TINY) & (np.sqrt(_dot(v, v)) > TINY)
    cos = np.where(ok, _dot(p, v) / np.where(ok, norms, 1.0), 0.0)
    if kappa is None:
        positive = np.maximum(-cos, 0.0)
    else:
        positive = np.logaddexp(0.0, -kappa * cos) / kappa
    return np.asarray(scale, dtype=float) * positive


def closing_inflation(
    p_rel: np.ndarray, v_rel: np.ndarray, kappa: float | None, scale: np.ndarray | float = 1.0, v0: float = 1.0
) -> np.ndarray:
    """Closing-speed inflation (the sound formulation's zone, not the paper's): ``Delta = scale
    softplus_kappa(s / v0)`` with the closing speed ``s = -<p_rel, v_rel> / ||p_rel||`` [m/s] (0 where
    ``||p_rel||`` is below :data:`TINY`) and ``v0`` [m/s]; ``kappa=None``: the exact positive part."""
    p = np.asarray(p_rel, dtype=float)
    v = np.broadcast_to(np.asarray(v_rel, dtype=float), p.shape)
    norm = np.sqrt(_dot(p, p))
    ok = norm > TINY
    closing = np.where(ok, -_dot(p, v) / np.where(ok, norm, 1.0), 0.0)
    x = closing / v0
    positive = np.maximum(x, 0.0) if kappa is None else np.logaddexp(0.0, kappa * x) / kappa
    return np.asarray(scale, dtype=float) * positive


def barrier_zone(
    p_rel: np.ndarray, v_rel: np.ndarray, r_safe: np.ndarray | float, kappa: float | None, scale: np.ndarray | float
) -> np.ndarray:
    """``h^Z = ||p_rel||^2 - R^2 (1 + Delta)`` [m^2], shape (...)."""
    r2 = np.asarray(r_safe, dtype=float) ** 2
    p = np.asarray(p_rel, dtype=float)
    return _dot(p, p) - r2 * (1.0 + zone_inflation(p_rel, v_rel, kappa, scale))


# --------------------------------------------------------------------------- robot
@dataclass(frozen=True)
class RobotModel:
    """The env's robot: ``double_integrator`` (u = acceleration: p+ = p + dt v + dt^2/2 u, v+ = v + dt u,
    |u_i| <= max_accel, |v+_i| <= max_speed) or ``holonomic`` (u = velocity: p+ = p + dt u, |u_i| <= max_speed).

    Attributes:
        kind: "double_integrator" | "holonomic".
        dt: step [s]; max_accel [m/s^2]; max_speed [m/s] (per axis).
    """

    kind: str = "double_integrator"
    dt: float = 0.1
    max_accel: float = 3.0
    max_speed: float = 2.0

    def __post_init__(self) -> None:
        if self.kind not in ROBOT_KINDS:
            raise ValueError(f"RobotModel.kind = {self.kind!r} is not allowed; choose one of {list(ROBOT_KINDS)}")
        for name in ("dt", "max_accel", "max_speed"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RobotModel.{name} = {value!r} is not allowed; it must be a finite number > 0")

    @classmethod
    def from_env_config(cls, config: Any) -> RobotModel:
        """From a ``CrowdNavConfig`` (fields ``robot``, ``dt``, ``max_accel``, ``max_speed``)."""
        return cls(str(config.robot), float(config.dt), float(config.max_accel), float(config.max_speed))

    def next_state(self, position: np.ndarray, velocity: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next position [m] and velocity [m/s], each shape (2,)."""
        p, v, u = (np.asarray(x, dtype=float) for x in (position, velocity, u))
        if self.kind == "holonomic":
            return p + self.dt * u, u.copy()
        return p + self.dt * v + 0.5 * self.dt**2 * u, v + self.dt * u

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis admissible controls ``(lower, upper)``, shape (2,) each. For the double integrator the
        input bound meets the next-velocity bound; an axis whose speed no admissible input brings back
        within ``max_speed`` in one step admits only full braking on it."""
        if self.kind == "holonomic":
            return np.full(2, -self.max_speed), np.full(2, self.max_speed)
        v = np.asarray(velocity, dtype=float)
        lower = np.maximum(-self.max_accel, (-self.max_speed - v) / self.dt)
        upper = np.minimum(self.max_accel, (self.max_speed - v) / self.dt)
        stuck = lower > upper
        full_brake = -self.max_accel * np.sign(v)
        return np.where(stuck, full_brake, lower), np.where(stuck, full_brake, upper)

    def in_box(self, velocity: np.ndarray, u: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether ``u`` is finite and within :meth:`control_box` (to ``tol``)."""
        u = np.asarray(u, dtype=float)
        lower, upper = self.control_box(velocity)
        return bool(np.all(np.isfinite(u)) and np.all(u >= lower - tol) and np.all(u <= upper + tol))


# --------------------------------------------------------------------------- observation
@dataclass(frozen=True)
class Observed:
    """The in-range part of one ``CrowdNav-CVaR-v0`` observation, in float64.

    Attributes:
        rows: observation rows of the in-range obstacles, shape (N,).
        position, velocity: robot [m], [m/s], shape (2,).
        robot_radius: [m].
        obstacle_position, obstacle_velocity: shape (N, 2).
        obstacle_radius: shape (N,).
        samples: predicted positions at k+1, shape (N, L, 2).
        weights: normalised sample probabilities, shape (N, L).
        num_rows: obstacle rows in the observation.
    """

    rows: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    robot_radius: float
    obstacle_position: np.ndarray
    obstacle_velocity: np.ndarray
    obstacle_radius: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    num_rows: int

    @classmethod
    def parse(cls, observation: dict[str, Any]) -> Observed:
        """Read the keys ``robot`` (7,), ``obstacles`` (N, 5), ``obstacle_mask`` (N,),
        ``prediction_samples`` (N, L, 2), ``prediction_weights`` (N, L)."""
        robot = np.asarray(observation["robot"], dtype=float)
        table = np.asarray(observation["obstacles"], dtype=float)
        rows = np.nonzero(np.asarray(observation["obstacle_mask"]) == 1)[0]
        samples = np.asarray(observation["prediction_samples"], dtype=float)[rows]
        weights = np.asarray(observation["prediction_weights"], dtype=float)[rows]
        weights = weights / weights.sum(axis=1, keepdims=True) if rows.size else weights
        return cls(
            rows=rows,
            position=robot[0:2].copy(),
            velocity=robot[2:4].copy(),
            robot_radius=float(robot[6]),
            obstacle_position=table[rows, 0:2],
            obstacle_velocity=table[rows, 2:4],
            obstacle_radius=table[rows, 4],
            samples=samples,
            weights=weights,
            num_rows=int(table.shape[0]),
        )

    @property
    def mean_prediction(self) -> np.ndarray:
        """Weighted mean of the samples, shape (N, 2)."""
        return np.einsum("nl,nlk->nk", self.weights, self.samples)


# --------------------------------------------------------------------------- constraint of a preset
@dataclass(frozen=True)
class Constraint:
    """Which paper constraint a preset imposes (eq. cvar_bc with barrier ``barrier``).

    Attributes:
        barrier: "distance" | "cone" | "zone" | "closing_zone" (the zone barrier with
            :func:`closing_inflation`).
        gamma: decay rate in (0, 1].
        kappa: softplus sharpness of Delta (None: exact positive part).
        zone_scale: "relative" (Delta's scale is 1) | "obstacle_speed" (||v_o|| / v_est).
        v_est: [m/s].
        margin: added to R_safe = r_robot + r_obstacle [m].
        obstacle_at_k: obstacle position in h_k: "predicted" (mean prediction at k+1) | "current".
        mean_atom: the barrier is taken at the samples' weighted mean only (a deterministic CBF: the
            "mean" risk policy); else on every sample.
        lookahead: T [s]: the barrier is evaluated at a relative position reached at constant relative
            velocity within T more seconds (0: the paper's barrier at the state itself).
        lookahead_mode: "endpoint" (``p_rel + T v_rel``) or "closest" (``p_rel + t* v_rel`` with
            ``t* = clip(-<p_rel, v_rel> / ||v_rel||^2, 0, T)``, the closest approach within T; ``t* = 0`` where
            ``||v_rel||`` is below :data:`TINY`).
        closing_speed: v0 [m/s] of the closing-speed zone.
        second_order_gamma: gamma_2 of a second-order (two-step) condition (None: first order). Then with
            psi(x) = h(x after one more step of dt at constant velocity) - (1 - gamma) h(x), the constraint is
            ``CVaR(psi(x_{k+1})) >= (1 - gamma_2) psi(x_k)``.
    """

    barrier: str = "zone"
    gamma: float = 0.1
    kappa: float | None = 10.0
    zone_scale: str = "relative"
    v_est: float = 1.0
    margin: float = 0.0
    obstacle_at_k: str = "predicted"
    mean_atom: bool = False
    lookahead: float = 0.0
    lookahead_mode: str = "endpoint"
    closing_speed: float = 1.0
    second_order_gamma: float | None = None

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("barrier", self.barrier, BARRIER_KINDS),
            ("zone_scale", self.zone_scale, ZONE_SCALES),
            ("obstacle_at_k", self.obstacle_at_k, OBSTACLE_AT_K),
            ("lookahead_mode", self.lookahead_mode, LOOKAHEAD_MODES),
        ):
            if value not in allowed:
                raise ValueError(f"Constraint.{name} = {value!r} is not allowed; choose one of {list(allowed)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"Constraint.gamma = {self.gamma!r} is not allowed; it must lie in (0, 1]")
        if not (math.isfinite(self.lookahead) and self.lookahead >= 0.0):
            raise ValueError(f"Constraint.lookahead = {self.lookahead!r} is not allowed; it must be a number >= 0")
        if self.second_order_gamma is not None and not 0.0 < self.second_order_gamma <= 1.0:
            raise ValueError(f"Constraint.second_order_gamma = {self.second_order_gamma!r} is not allowed; it must "
                             "be None or lie in (0, 1]")

    @staticmethod
    def covers(config: Any) -> bool:
        """Whether :meth:`from_config` describes the configuration's (first) barrier constraint: the paper's
        formulation, or the "sound" one's barrier family (a look-ahead barrier, ``h_k`` at the current
        obstacle position, first or second order; its further constraint families are not re-checked here)."""
        return (
            getattr(config, "formulation", "paper") in ("paper", "sound")
            and config.barrier in BARRIER_KINDS
            and getattr(config, "lookahead_mode", "endpoint") in LOOKAHEAD_MODES
        )

    @classmethod
    def from_config(cls, config: Any) -> Constraint:
        """Read a filter configuration's field values (``barrier``, ``gamma``, ``kappa``, ``zone_variant``,
        ``v_est``, ``margin``, ``h_k_obstacle``, ``risk``; ``lookahead`` where ``formulation`` is "sound")."""
        sound = getattr(config, "formulation", "paper") == "sound"
        return cls(
            barrier=str(config.barrier),
            gamma=float(config.gamma),
            kappa=float(config.kappa),
            zone_scale=str(config.zone_variant),
            v_est=float(config.v_est),
            margin=float(config.margin),
            obstacle_at_k=str(config.h_k_obstacle),
            mean_atom=config.risk == "mean",
            lookahead=float(getattr(config, "lookahead", 0.0)) if sound else 0.0,
            lookahead_mode=str(getattr(config, "lookahead_mode", "endpoint")),
            second_order_gamma=float(config.second_order_gamma) if getattr(config, "second_order", False) else None,
        )

    def _ahead(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The look-ahead relative position (see ``lookahead_mode``), shape of ``p``."""
        v = np.broadcast_to(v, p.shape)
        if self.lookahead_mode == "endpoint":
            return p + self.lookahead * v
        vv = _dot(v, v)
        moving = np.sqrt(vv) > TINY
        t = np.where(moving, -_dot(p, v) / np.where(moving, vv, 1.0), 0.0)
        return p + np.clip(t, 0.0, self.lookahead)[..., None] * v

    def evaluate(self, p_rel: np.ndarray, v_rel: np.ndarray, r_safe: np.ndarray, v_obstacle: np.ndarray) -> np.ndarray:
        """The barrier at relative states (..., 2); ``r_safe`` and ``v_obstacle`` broadcast against (...)."""
        if self.lookahead:
            p_rel = self._ahead(np.asarray(p_rel, dtype=float), np.asarray(v_rel, dtype=float))
        if self.barrier == "distance":
            return barrier_distance(p_rel, r_safe)
        if self.barrier == "cone":
            return barrier_cone(p_rel, v_rel, r_safe)
        speed = np.sqrt(_dot(v_obstacle, v_obstacle))
        scale = np.ones_like(speed) if self.zone_scale == "relative" else speed / self.v_est
        if self.barrier == "closing_zone":
            inflation = closing_inflation(p_rel, v_rel, self.kappa, scale, self.closing_speed)
            return barrier_distance(p_rel, r_safe) - np.asarray(r_safe, dtype=float) ** 2 * inflation
        return barrier_zone(p_rel, v_rel, r_safe, self.kappa, scale)


# --------------------------------------------------------------------------- the check
@dataclass(frozen=True)
class StepCheck:
    """The independent verdict on one executed control (per-obstacle arrays over the N in-range rows).

    Attributes:
        rows: observation rows, shape (N,).
        levels: declared risk levels, shape (N,).
        cvar_dist: ``CVaR_{level}(h^D_{k+1}(u))`` on the preset's own samples (the observation's; their
            weighted mean for the "mean" risk policy) [m^2], shape (N,).
        min_gap: smallest predicted surface gap over those samples [m], shape (N,).
        gap_now: surface gap to the obstacle's current position [m], shape (N,).
        barrier_cvar: ``CVaR_{level}(h_{k+1}(u))`` of the preset's barrier, shape (N,) (None: not checked).
        rhs: ``(1 - gamma) h_k``, shape (N,) (None: not checked).
        in_box: ``u`` is finite and within the control box.
        tol: tolerance of the verdicts: ``tol`` on ``cvar_dist`` [m^2], ``tol (1 + |rhs|)`` on the constraint.
    """

    rows: np.ndarray
    levels: np.ndarray
    cvar_dist: np.ndarray
    min_gap: np.ndarray
    gap_now: np.ndarray
    barrier_cvar: np.ndarray | None
    rhs: np.ndarray | None
    in_box: bool
    tol: float

    @property
    def contact_free(self) -> bool:
        """No obstacle's samples predict contact at its declared level (``cvar_dist >= -tol``)."""
        return bool(np.all(self.cvar_dist >= -self.tol))

    @property
    def clear_now(self) -> bool:
        """The robot does not overlap any obstacle's current position (``gap_now >= 0``)."""
        return bool(np.all(self.gap_now >= 0.0))

    @property
    def constraint_margin(self) -> np.ndarray | None:
        """``barrier_cvar - rhs`` (>= 0 where the preset's true constraint holds), shape (N,)."""
        return None if self.barrier_cvar is None else self.barrier_cvar - self.rhs

    @property
    def constraint_holds(self) -> bool | None:
        """The preset's true nonlinear constraint holds for every obstacle (None: not checked)."""
        margin = self.constraint_margin
        return None if margin is None else bool(np.all(margin >= -self.scaled_tol))

    @property
    def certified(self) -> bool | None:
        """``constraint_holds and contact_free`` (None when the constraint is not checked)."""
        holds = self.constraint_holds
        return None if holds is None else bool(holds and self.contact_free)

    @property
    def scaled_tol(self) -> np.ndarray | None:
        """Per-obstacle tolerance of the constraint, ``tol (1 + |rhs|)``, shape (N,)."""
        return None if self.rhs is None else self.tol * (1.0 + np.abs(self.rhs))


def check_step(
    observation: dict[str, Any],
    u: np.ndarray,
    robot: RobotModel,
    levels: np.ndarray,
    constraint: Constraint | None = None,
    margin: float = 0.0,
    tol: float = 1e-6,
) -> StepCheck:
    """Re-check the executed control ``u`` at ``observation``.

    Args:
        observation: a ``CrowdNav-CVaR-v0`` observation dict (the one the filter saw).
        u: executed control, shape (2,), physical units.
        robot: the robot model.
        levels: declared risk level per observation row, shape (num_rows,) (NaN out of range); the
            in-range entries must lie in (0, 1].
        constraint: the preset's constraint to re-evaluate (None: only the contact and box checks).
        margin: extra safety distance of the contact check [m] (``constraint.margin`` when given).
        tol: tolerance of the verdicts (absolute on the contact check [m^2], scaled by ``1 + |rhs|`` on the
            constraint); 1e-6 m^2 is about a micrometre of clearance.

    Returns:
        a :class:`StepCheck`.
    """
    obs = Observed.parse(observation)
    u = np.asarray(u, dtype=float).reshape(2)
    in_box = robot.in_box(obs.velocity, u)
    lev = np.asarray(levels, dtype=float).reshape(-1)[obs.rows]
    if constraint is not None:
        margin = constraint.margin
    if obs.rows.size == 0:
        empty = np.zeros(0)
        return StepCheck(obs.rows, lev, empty, empty, empty, None if constraint is None else empty,
                         None if constraint is None else empty, in_box, tol)
    r_safe = obs.robot_radius + obs.obstacle_radius + margin
    p_next, v_next = robot.next_state(obs.position, obs.velocity, u)
    # the filter's own samples: the observation's, or their weighted mean for the "mean" risk policy
    own, own_weights = _own_samples(obs, constraint)
    p_rel = p_next[None, None, :] - own  # (N, L, 2)
    h_dist = barrier_distance(p_rel, r_safe[:, None])
    cvar_dist = cvar(h_dist, own_weights, lev)
    gap = np.sqrt(np.einsum("nlk,nlk->nl", p_rel, p_rel)) - r_safe[:, None]
    weighted_gap = np.where(own_weights > 0, gap, np.inf)
    barrier_cvar = rhs = None
    if constraint is not None:
        barrier_cvar, rhs = _constraint_sides(obs, constraint, r_safe, p_next, v_next, lev, robot.dt)
    gap_now = np.sqrt(barrier_distance(obs.position - obs.obstacle_position, 0.0)) - r_safe
    return StepCheck(obs.rows, lev, cvar_dist, weighted_gap.min(axis=1), gap_now, barrier_cvar, rhs, in_box, tol)


def _own_samples(obs: Observed, constraint: Constraint | None) -> tuple[np.ndarray, np.ndarray]:
    """The samples the preset reasons on, (N, L', 2), and their weights (N, L'): one atom at the weighted
    mean for a ``mean_atom`` constraint, else the observation's samples."""
    if constraint is not None and constraint.mean_atom:
        return obs.mean_prediction[:, None, :], np.ones((obs.rows.size, 1))
    return obs.samples, obs.weights


def _constraint_sides(
    obs: Observed, constraint: Constraint, r_safe: np.ndarray, p_next: np.ndarray, v_next: np.ndarray,
    lev: np.ndarray, dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``CVaR_{lev}(h_{k+1}(u))`` and ``(1 - gamma) h_k`` of the preset's barrier, shape (N,) each; for a
    second-order constraint ``CVaR_{lev}(psi(x_{k+1}))`` and ``(1 - gamma_2) psi(x_k)`` (drift step ``dt`` [s])."""
    targets, weights = _own_samples(obs, constraint)
    v_obs = obs.obstacle_velocity[:, None, :]
    obstacle_k = obs.mean_prediction if constraint.obstacle_at_k == "predicted" else obs.obstacle_position
    rel_next, vel_next = p_next - targets, v_next - v_obs
    rel_now, vel_now = obs.position - obstacle_k, obs.velocity - obs.obstacle_velocity
    h_next = constraint.evaluate(rel_next, vel_next, r_safe[:, None], v_obs)
    h_now = constraint.evaluate(rel_now, vel_now, r_safe, obs.obstacle_velocity)
    if constraint.second_order_gamma is None:
        return cvar(h_next, weights, lev), (1.0 - constraint.gamma) * h_now
    w = 1.0 - constraint.gamma
    psi_next = constraint.evaluate(rel_next + dt * vel_next, vel_next, r_safe[:, None], v_obs) - w * h_next
    psi_now = constraint.evaluate(rel_now + dt * vel_now, vel_now, r_safe, obs.obstacle_velocity) - w * h_now
    return cvar(psi_next, weights, lev), (1.0 - constraint.second_order_gamma) * psi_now


# --------------------------------------------------------------------------- statistics
def binomial_interval(events: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion, by bisection on the binomial CDF.

    Args:
        events: k >= 0; trials: n >= k (n = 0 gives (0, 1)).
        confidence: two-sided level.

    Returns:
        ``(lower, upper)``: ``P(X >= k | lower) = alpha / 2`` and ``P(X <= k | upper) = alpha / 2``.
    """
    if trials <= 0:
        return 0.0, 1.0
    alpha = 1.0 - confidence

    def cdf(k: int, p: float) -> float:  # P(X <= k), X ~ Bin(trials, p), 0 < p < 1; decreasing in p
        logs = [
            math.lgamma(trials + 1) - math.lgamma(j + 1) - math.lgamma(trials - j + 1)
            + j * math.log(p) + (trials - j) * math.log1p(-p)
            for j in range(k + 1)
        ]
        top = max(logs)
        return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in logs))

    def root(k: int, target: float) -> float:  # p with cdf(k, p) = target
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if cdf(k, mid) > target:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    lower = 0.0 if events == 0 else root(events - 1, 1.0 - alpha / 2)
    upper = 1.0 if events >= trials else root(events, alpha / 2)
    return lower, upper
