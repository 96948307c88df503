"""Diagnosis of infeasible filter steps on the exact (not linearised) barrier, in plain numpy.

Table II's fixed-risk zone rows end most paper-protocol episodes at an infeasible step. This module says, for
one such step, WHY: it re-evaluates the step's constraints

    CVaR_{beta_i}(h_i(x_{k+1}(u))) >= (1 - gamma) h_{i,k}      for every in-range obstacle i

on a dense lattice of controls over the filter's control box with its own risk measure and barriers (nothing
from :mod:`safety_filter.risk` or :mod:`safety_filter.barriers`; only the filter's configuration and control box
are read), and decomposes the failure of the most infeasible obstacle into the part the noise-free prediction
already has and the part the sample spread adds.

Notation: ``p_rel = p - p_o`` [m], ``v_rel = v - v_o`` [m/s] (robot minus obstacle), ``R`` the safe radius [m],
``h^D = ||p_rel||^2 - s R^2`` (``s`` the distance inflation), ``h^Z = ||p_rel||^2 - R^2 (1 + Delta)``,
``Delta = scale softplus_kappa(-cos(p_rel, v_rel))`` with ``scale = 1`` (paper) or ``||v_o|| / v_est`` (authors'
code). The double integrator moves as ``p_{k+1} = p + dt v + dt^2 u / 2``, ``v_{k+1} = v + dt u``.
Shapes: N in-range obstacles, L samples, G lattice controls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

ZERO_NORM = 1e-9
"""Norms [m or m/s] below this make the cosine 0 (as the filter's guard)."""
SUPPORTED_BARRIERS = ("distance", "zone")
"""Barriers this diagnosis re-derives (the rows of Table II it is for: the zone and distance presets)."""
SUPPORTED_RISKS = ("fixed", "adaptive")
"""Risk policies whose per-obstacle levels ``FilterInfo.levels`` reports directly."""


def lower_cvar(values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    """Lower-tail CVaR: the mean of the smallest ``beta`` probability mass of ``values``.

    Args:
        values: samples, shape (..., L).
        weights: probabilities, shape (..., L) (rows sum to 1; broadcast to ``values``).
        beta: risk level(s) in (0, 1], scalar or shape (...).

    Returns:
        shape (...).
    """
    values = np.asarray(values, dtype=float)
    weights = np.broadcast_to(np.asarray(weights, dtype=float), values.shape)
    beta = np.broadcast_to(np.asarray(beta, dtype=float), values.shape[:-1])
    if np.any(~(beta > 0.0)) or np.any(beta > 1.0):
        raise ValueError(f"beta = {beta!r}: every risk level must lie in (0, 1]")
    order = np.argsort(values, axis=-1, kind="stable")
    v = np.take_along_axis(values, order, axis=-1)
    w = np.take_along_axis(weights, order, axis=-1)
    mass_before = np.cumsum(w, axis=-1) - w
    taken = np.minimum(np.maximum(beta[..., None] - mass_before, 0.0), w)
    return np.sum(taken * v, axis=-1) / beta


def cosine(p_rel: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
    """cos(p_rel, v_rel), 0 where a norm is below :data:`ZERO_NORM`; shape (...) for (..., 2) vectors."""
    pn = np.hypot(p_rel[..., 0], p_rel[..., 1])
    vn = np.hypot(v_rel[..., 0], v_rel[..., 1])
    ok = (pn > ZERO_NORM) & (vn > ZERO_NORM)
    dot = p_rel[..., 0] * v_rel[..., 0] + p_rel[..., 1] * v_rel[..., 1]
    return np.where(ok, dot / np.where(ok, pn * vn, 1.0), 0.0)


def zone_inflation(p_rel: np.ndarray, v_rel: np.ndarray, kappa: float, scale: np.ndarray | float) -> np.ndarray:
    """Delta = scale softplus_kappa(-cos(p_rel, v_rel)), shape (...) for vectors of shape (..., 2)."""
    return np.asarray(scale) * np.logaddexp(0.0, -kappa * cosine(p_rel, v_rel)) / kappa


@dataclass(frozen=True)
class Geometry:
    """The barrier of one filter configuration on the in-range obstacles of one step.

    Attributes:
        kind: "zone" or "distance".
        r_safe: safe radius R per obstacle [m], shape (N,).
        inflation: factor s on R^2 of the distance barrier.
        kappa: softplus sharpness of Delta.
        scale: Delta's scale per obstacle, shape (N,).
        gamma: CBF decay rate.
    """

    kind: str
    r_safe: np.ndarray
    inflation: float
    kappa: float
    scale: np.ndarray
    gamma: float

    def value(self, p_rel: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """The barrier [m^2], shape (..., N, L), for ``p_rel`` (..., N, L, 2) and ``v_rel`` broadcastable to it."""
        r2 = (self.r_safe**2)[:, None]
        d2 = p_rel[..., 0] ** 2 + p_rel[..., 1] ** 2
        if self.kind == "distance":
            return d2 - self.inflation * r2
        return d2 - r2 * (1.0 + zone_inflation(p_rel, v_rel, self.kappa, self.scale[:, None]))

    def at_k(self, p_rel: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """The barrier [m^2] of one relative state per obstacle, (N, 2) vectors -> shape (N,)."""
        return self.value(p_rel[:, None, :], v_rel[:, None, :])[:, 0]

    def inflation_delta(self, p_rel: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """Delta per obstacle for (N, 2) vectors (0 for the distance barrier), shape (N,)."""
        if self.kind == "distance":
            return np.zeros(p_rel.shape[0])
        return zone_inflation(p_rel, v_rel, self.kappa, self.scale)


@dataclass(frozen=True)
class StepScene:
    """What one filter step sees, parsed from a ``CrowdNav-CVaR-v0`` observation (in-range obstacles only).

    Attributes:
        position, velocity: robot position [m], velocity [m/s], shape (2,).
        rows: observation rows of the in-range obstacles, shape (N,).
        obstacle_position, obstacle_velocity: shape (N, 2).
        obstacle_radius: shape (N,).
        samples: predicted positions at k+1, shape (N, L, 2); weights: shape (N, L), rows sum to 1.
        robot_radius: [m].
    """

    position: np.ndarray
    velocity: np.ndarray
    rows: np.ndarray
    obstacle_position: np.ndarray
    obstacle_velocity: np.ndarray
    obstacle_radius: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    robot_radius: float

    @classmethod
    def from_observation(cls, obs: dict[str, Any], rows: np.ndarray) -> StepScene:
        """The obstacles ``rows`` of observation ``obs`` (keys robot, obstacles, prediction_samples/_weights)."""
        robot = np.asarray(obs["robot"], dtype=float)
        obstacles = np.asarray(obs["obstacles"], dtype=float)[rows]
        weights = np.asarray(obs["prediction_weights"], dtype=float)[rows]
        return cls(
            position=robot[0:2], velocity=robot[2:4], rows=np.asarray(rows), obstacle_position=obstacles[:, 0:2],
            obstacle_velocity=obstacles[:, 2:4], obstacle_radius=obstacles[:, 4],
            samples=np.asarray(obs["prediction_samples"], dtype=float)[rows],
            weights=weights / weights.sum(axis=1, keepdims=True), robot_radius=float(robot[6]),
        )

    @property
    def mean_prediction(self) -> np.ndarray:
        """The samples' weighted mean, shape (N, 2)."""
        return np.einsum("nl,nlk->nk", self.weights, self.samples)


def geometry_for(config: Any, scene: StepScene) -> Geometry:
    """The barrier of a ``FilterConfig`` (read by field name) on ``scene``'s obstacles.

    Raises:
        ValueError: the configuration's barrier is not in :data:`SUPPORTED_BARRIERS`.
    """
    if config.barrier not in SUPPORTED_BARRIERS:
        raise ValueError(f"barrier = {config.barrier!r} is not diagnosed; choose one of {list(SUPPORTED_BARRIERS)}")
    n = scene.rows.shape[0]
    if config.zone_variant == "obstacle_speed":
        scale = np.hypot(scene.obstacle_velocity[:, 0], scene.obstacle_velocity[:, 1]) / config.v_est
    else:
        scale = np.ones(n)
    return Geometry(config.barrier, scene.robot_radius + scene.obstacle_radius + config.margin,
                    float(config.distance_inflation), float(config.kappa), scale, float(config.gamma))


def obstacle_at_k(config: Any, scene: StepScene, dt: float) -> np.ndarray:
    """Obstacle positions (N, 2) that h_k is evaluated against (``h_k_obstacle``, ``h_k_center``)."""
    if config.h_k_obstacle == "current":
        return scene.obstacle_position
    if config.h_k_center == "nominal":
        return scene.obstacle_position + dt * scene.obstacle_velocity
    return scene.mean_prediction


def control_lattice(lower: np.ndarray, upper: np.ndarray, points: int) -> np.ndarray:
    """A ``points x points`` lattice over the box [lower, upper] (per axis), shape (G, 2)."""
    gx, gy = np.meshgrid(np.linspace(lower[0], upper[0], points), np.linspace(lower[1], upper[1], points))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def next_barrier(geom: Geometry, scene: StepScene, controls: np.ndarray, dt: float,
                 samples: np.ndarray | None = None) -> np.ndarray:
    """The barrier at k+1 for every control and sample, shape (G, N, L) [m^2].

    Args:
        geom: the barrier.
        scene: the step.
        controls: accelerations, shape (G, 2) [m/s^2].
        dt: step [s].
        samples: obstacle positions at k+1 (N, L, 2) (default: the scene's prediction samples).
    """
    samples = scene.samples if samples is None else samples
    p_next = scene.position + dt * scene.velocity + 0.5 * dt * dt * controls  # (G, 2)
    v_next = scene.velocity + dt * controls
    p_rel = p_next[:, None, None, :] - samples[None]
    v_rel = (v_next[:, None, :] - scene.obstacle_velocity[None])[:, :, None, :]
    return geom.value(p_rel, v_rel)


@dataclass(frozen=True)
class ObstacleReport:
    """The most infeasible obstacle of a step and why.

    Attributes:
        row: its observation row.
        distance: centre distance robot - obstacle at k [m]; gap: distance - R [m].
        h_k: the barrier at k (against the obstacle position of ``h_k_obstacle``) [m^2]; negative: the robot is
            inside the dynamic zone. h_dist_k: ``||p_rel||^2 - R^2`` at the same point [m^2].
        delta_k: Delta at k; cos_k: cos(p_rel, v_rel) at k (-1: closing head-on).
        closing_speed: ``-<p_rel, v_rel> / ||p_rel||`` at k [m/s]; obstacle_speed: ``||v_o||`` [m/s].
        robot_closing_speed: the robot's own velocity toward the obstacle position of h_k [m/s] (with h_k against
            the predicted obstacle, the obstacle's predicted motion cancels from the condition; the robot's does not).
        level: the risk level the filter used.
        rhs: ``(1 - gamma) h_k``.
        best_margin: ``max_u CVaR_level(h_{k+1}(u)) - rhs`` over the lattice, this obstacle alone.
        best_margin_mean: the same with every sample moved onto the samples' mean (no spread).
        steps_in_range: steps this obstacle had been in sensor range before this one.

    The best margin splits into ``budget - approach_cost - spread_cost`` (properties): the decay budget
    ``gamma h_k``, the fall of the noise-free barrier over the step at the best control, and what the samples'
    spread at the filter's level takes on top.
    """

    row: int
    distance: float
    gap: float
    h_k: float
    h_dist_k: float
    delta_k: float
    cos_k: float
    closing_speed: float
    obstacle_speed: float
    robot_closing_speed: float
    level: float
    rhs: float
    best_margin: float
    best_margin_mean: float
    steps_in_range: int
    gamma: float = 0.1

    @property
    def budget(self) -> float:
        """The decay budget ``gamma h_k`` [m^2]."""
        return self.gamma * self.h_k

    @property
    def approach_cost(self) -> float:
        """``h_k - max_u h_{k+1}`` on the samples' mean [m^2]: how far the noise-free barrier must fall."""
        return self.budget - self.best_margin_mean

    @property
    def spread_cost(self) -> float:
        """``best_margin_mean - best_margin`` [m^2]: what the samples' spread at the filter's level adds."""
        return self.best_margin_mean - self.best_margin


@dataclass(frozen=True)
class StepDiagnosis:
    """One infeasible step on the exact barrier.

    Attributes:
        step: index of the step in the episode (0: the first). speed: robot speed at k [m/s].
        num_in_range: obstacles constrained.
        lattice_feasible: some lattice control satisfies every obstacle's exact constraint (then the filter's
            infeasible verdict is an artefact of the linearisation).
        best_joint_margin: ``max_u min_i (CVaR_i(u) - rhs_i)`` over the lattice [m^2].
        lattice_feasible_mean: the same joint test with every sample moved onto its obstacle's mean prediction
            (False: even the noise-free prediction leaves no control).
        infeasible_alone: obstacles whose constraint is infeasible on its own.
        worst: the obstacle with the smallest ``best_margin``.
    """

    step: int
    speed: float
    num_in_range: int
    lattice_feasible: bool
    best_joint_margin: float
    lattice_feasible_mean: bool
    infeasible_alone: int
    worst: ObstacleReport


def diagnose_step(obs: dict[str, Any], config: Any, box: tuple[np.ndarray, np.ndarray], levels: np.ndarray,
                  dt: float, step: int, steps_in_range: np.ndarray, points: int = 161) -> StepDiagnosis:
    """Re-evaluate an (infeasible) filter step on the exact barrier over a control lattice.

    Args:
        obs: the observation the filter was given (before the step).
        config: the filter's ``FilterConfig`` (barrier "zone" or "distance", risk "fixed" or "adaptive").
        box: the filter's control box ``(lower, upper)``, (2,) each [m/s^2].
        levels: per-observation-row risk levels the filter used (``FilterInfo.levels``; NaN out of range).
        dt: step [s].
        step: the step's index in the episode.
        steps_in_range: per observation row, steps it had been in range before this one, shape (rows,).
        points: lattice points per axis.

    Raises:
        ValueError: an unsupported barrier or risk policy, or no obstacle in range.
    """
    if config.risk not in SUPPORTED_RISKS:
        raise ValueError(f"risk = {config.risk!r} is not diagnosed; choose one of {list(SUPPORTED_RISKS)}")
    levels = np.asarray(levels, dtype=float)
    rows = np.flatnonzero(np.isfinite(levels))
    if rows.size == 0:
        raise ValueError("no obstacle in range: nothing to diagnose")
    scene = StepScene.from_observation(obs, rows)
    geom = geometry_for(config, scene)
    lvl = levels[rows]
    at_k = obstacle_at_k(config, scene, dt)
    p_rel_k = scene.position - at_k
    v_rel_k = scene.velocity - scene.obstacle_velocity
    h_k = geom.at_k(p_rel_k, v_rel_k)
    rhs = (1.0 - geom.gamma) * h_k
    controls = control_lattice(np.asarray(box[0], float), np.asarray(box[1], float), points)
    margin = lower_cvar(next_barrier(geom, scene, controls, dt), scene.weights[None], lvl[None]) - rhs  # (G, N)
    mean = np.repeat(scene.mean_prediction[:, None, :], scene.samples.shape[1], axis=1)
    margin_mean = next_barrier(geom, scene, controls, dt, samples=mean)[..., 0] - rhs
    best = margin.max(axis=0)
    joint = margin.min(axis=1)
    i = int(np.argmin(best))
    dist = np.hypot(*(scene.position - scene.obstacle_position[i]))
    pr, vr = p_rel_k[i], v_rel_k[i]
    closing = -float(pr @ vr) / max(float(np.hypot(*pr)), ZERO_NORM)
    robot_closing = -float(pr @ scene.velocity) / max(float(np.hypot(*pr)), ZERO_NORM)
    worst = ObstacleReport(
        row=int(rows[i]), distance=float(dist), gap=float(dist - geom.r_safe[i]), h_k=float(h_k[i]),
        h_dist_k=float(pr @ pr - geom.r_safe[i] ** 2), delta_k=float(geom.inflation_delta(p_rel_k, v_rel_k)[i]),
        cos_k=float(cosine(pr, vr)), closing_speed=closing,
        obstacle_speed=float(np.hypot(*scene.obstacle_velocity[i])), robot_closing_speed=robot_closing,
        level=float(lvl[i]), rhs=float(rhs[i]), best_margin=float(best[i]),
        best_margin_mean=float(margin_mean[:, i].max()), steps_in_range=int(steps_in_range[rows[i]]),
        gamma=geom.gamma,
    )
    return StepDiagnosis(step=step, speed=float(np.hypot(*scene.velocity)), num_in_range=int(rows.size),
                         lattice_feasible=bool(joint.max() >= 0.0), best_joint_margin=float(joint.max()),
                         lattice_feasible_mean=bool(margin_mean.min(axis=1).max() >= 0.0),
                         infeasible_alone=int(np.sum(best < 0.0)), worst=worst)


def fraction(flags: list[bool]) -> float:
    """Share of True in ``flags`` (NaN for none)."""
    return float(np.mean(flags)) if flags else math.nan


def episode_totals(rates: tuple[float, ...], low: int, high: int, decimals: int = 3) -> list[int]:
    """Episode totals N in [low, high] for which every rate is some k/N rounded to ``decimals`` decimals.

    A published table's rates (SR, FR, CR of one row) are counts over the same N episodes; this lists the N
    that they are consistent with (half-way cases count as either rounding).

    Args:
        rates: the published rates, each in [0, 1].
        low: the smallest N searched.
        high: the largest N searched.
        decimals: decimals the rates were printed with.
    """
    half = 0.5 * 10.0**-decimals + 1e-12
    out = []
    for n in range(max(low, 1), high + 1):
        if all(min(abs(k / n - r) for k in (math.floor(r * n), math.ceil(r * n))) <= half for r in rates):
            out.append(n)
    return out
