"""Configuration of the safety filter and the named presets of the paper's Tables I and II.

One parametrised filter serves every method; a preset is only a :class:`FilterConfig`.

============================================  =========  ==========  =======================================
preset                                        barrier    risk        notes
============================================  =========  ==========  =======================================
``"Proposed"``                                zone       adaptive    beta_u = 0.5, beta_bar_u derived
``"CVaR(Dist) beta=0.01"``                    distance   fixed       beta = 0.01
``"CVaR(Dist) beta=0.99"``                    distance   fixed       beta = 0.99
``"CBF(Cone)"``                               cone       mean        CBF on the mean predicted position
``"RCBF(Cone)"``                              cone       worst       robust over every sample
``"w/o zone: Dist-based"``                    distance   adaptive    beta_bar_u = beta_u
``"w/o zone: Cone-based"``                    cone       adaptive    beta_bar_u = beta_u
``"w/o adaptation: beta=0.01"``               zone       fixed       beta = 0.01
``"w/o adaptation: beta=0.99"``               zone       fixed       beta = 0.99
``"Proposed (sound)"``                        closing    adaptive    formulation "sound" (not in the paper):
                                              zone                   chained h_k, look-ahead, second-order
                                                                     CBF (gamma_2 = 0.15), contact floor,
                                                                     explicit beta_u guarantee, min-risk
                                                                     fallback, liveness rule (bias 6 m/s^2
                                                                     after 1 s below 0.15 m/s of progress),
                                                                     0.6 s of braking after an infeasible step
``"Proposed (calibrated)"``                   closing    adaptive    "Proposed (sound)" with the online
                                              zone                   calibration of the prediction samples
                                                                     (alpha = 0.01, a bank of five rates;
                                                                     :mod:`safety_filter.calibration`)
``"Proposed (backup)"``                       closing    adaptive    "Proposed (calibrated)" with the certified
                                              zone                   backup horizon (:mod:`safety_filter.backup`)
``"Proposed (backup, escape)"``               closing    adaptive    "Proposed (backup)" with the wider escape
                                              zone                   search on steps no candidate passes
                                                                     (``backup_escape``)
``"Proposed (dense)"``                        closing    fixed       "Proposed (backup, escape)" with the
                                              zone                   barrier family's risk level fixed at
                                                                     0.35 instead of the adaptive smallest
                                                                     feasible level (the beta_u = 0.5
                                                                     guarantee unchanged; dense crowds with
                                                                     wide prediction noise)
``"Proposed (backup, near-clear escape)"``    closing    adaptive    the default: "Proposed (backup, escape)"
                                              zone                   whose escape rolls out 3 s and ranks by
                                                                     that margin only the controls clear over
                                                                     1.5 s (``backup_escape_rank``)
============================================  =========  ==========  =======================================

``"Proposed (calibrated)"`` is ``"Proposed (sound)"`` with the online calibration of :mod:`safety_filter.calibration`;
``"Proposed (backup)"`` adds the certified backup horizon of :mod:`safety_filter.backup` to it (horizon 1.5 s, every
backup policy, a clearance reserve of 0.2 m; chosen on development configurations, sweeps/dev_backup_variants.toml;
docs/PROTOCOL.md section 2d). ``"Proposed (backup, escape)"`` adds the wider escape search
(:func:`safety_filter.backup.wide_escape`, compiled) on the steps where no candidate passes both checks;
``"Proposed (backup, near-clear escape)"``, the default (:data:`DEFAULT_PRESET`), rolls that escape out over 3 s and
ranks by the 3 s margin only the controls clear over the layer's 1.5 s (chosen on development configurations,
section 2d). The defaults before it, ``"Proposed (backup)"`` and ``"Proposed (backup, escape)"``, stay as they were
(the tables recorded under them keep their meaning).

Every field belongs to one concern group (:data:`GROUPS`, from each field's declaration): ``barrier``, ``velocity``,
``risk``, ``formulation``, ``solve``, ``fallback``, ``liveness``, ``calibration``, ``backup``. The fields keep their
flat names (``cfg.beta``, ``make_config("Proposed", beta=0.3)``, a sweep's ``filter.beta``); a group is read with
:meth:`FilterConfig.group`, what a config changes with :meth:`FilterConfig.changes` / :meth:`FilterConfig.describe`,
and several groups are overridden at once with :meth:`FilterConfig.replace_groups` (as the sound presets below are
written).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from .barriers import LOOKAHEAD_MODES, Barrier
from .calibration import APPLIES as CALIBRATION_APPLIES
from .calibration import SCORES as CALIBRATION_SCORES

HOLD = "hold"
"""The fallback-only look-ahead mode (``fallback_lookahead_mode``) of :func:`safety_filter.fallback.hold_clearance`."""

BACKUP_POLICIES = ("brake", "hold", "away", "left", "right", "gap")
"""The backup policies of :mod:`safety_filter.backup` (its module docstring, step 1)."""
BACKUP_RISKS = ("worst", "mean")
"""How the backup layer reads the prediction samples (``FilterConfig.backup_risk``)."""
BACKUP_ESCAPE_RANKS = ("margin", "near_clear")
"""How the wide escape ranks its first controls (``FilterConfig.backup_escape_rank``)."""
PAPER_KERNEL, SOUND_KERNEL = "compiled paper", "compiled sound"
"""The compiled engines (:mod:`safety_filter.engines`), as the field declarations below name them."""
COMPILED = (PAPER_KERNEL, SOUND_KERNEL)
ABOVE_ENGINES = "above the engines"
"""A field's declaration for a layer above the engines (calibration, backup): no engine reads it."""
REFERENCE_ONLY: tuple[str, ...] = ()
"""A field's declaration when no compiled engine implements it (the reference engine only)."""

GROUP_NAMES = ("barrier", "velocity", "risk", "formulation", "solve", "fallback", "liveness", "calibration", "backup")
"""The concern groups of the :class:`FilterConfig` fields, in declaration order (each has a ``_check_<group>``)."""


def option(engines: str | tuple[str, ...], default: Any = None, *, group: str, factory: Any = None) -> Any:
    """A :class:`FilterConfig` field with its concern group and the engines that implement it at any value.

    ``engines`` (its ``metadata["engines"]``): :data:`PAPER_KERNEL`, :data:`SOUND_KERNEL`, :data:`COMPILED` (both),
    :data:`ABOVE_ENGINES` or :data:`REFERENCE_ONLY`. A compiled engine takes a config only while every field it does
    not implement is at its default (:func:`safety_filter.engines.implements`). ``group`` (its
    ``metadata["group"]``): one of :data:`GROUP_NAMES`.
    """
    if group not in GROUP_NAMES:
        raise ValueError(f"option group = {group!r} is not allowed; choose one of {list(GROUP_NAMES)}")
    metadata = {"engines": frozenset((engines,) if isinstance(engines, str) else engines), "group": group}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)

RISK_POLICIES = ("fixed", "adaptive", "mean", "worst")
ADAPTIVE_SEARCHES = ("grid", "bisection")
ON_INFEASIBLE = ("fallback", "raise")
FALLBACKS = ("least_violating", "brake", "nominal", "min_risk", "first_order")
FORMULATIONS = ("paper", "sound")
ZONE_VARIANTS = ("relative", "obstacle_speed")
DELTA_TAILS = ("lower", "upper")
BETA_BAR_SCOPES = ("obstacle", "shared")
H_K_OBSTACLE = ("current", "predicted")
H_K_CENTERS = ("mean", "nominal")
VELOCITY_BOUNDS = ("box", "dcbf")


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"FilterConfig.{name} = {value!r} is not allowed; choose one of {list(allowed)}")


def _check_solver(value: Any) -> None:
    if value == "exact":
        return
    # imported here, so that qpsolvers loads only when a QP backend is asked for
    from .solvers import available_solvers

    _choice("solver", value, tuple(available_solvers()))


def _number(name: str, value: Any, low: float, high: float, *, low_open: bool = False, high_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        raise ValueError(
            f"FilterConfig.{name} = {value!r} is not allowed; it must be a number in {left}{low}, {high}{right}"
        )


def _integer(name: str, value: Any, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"FilterConfig.{name} = {value!r} is not allowed; it must be an int in [{low}, {high}]")


def _flag(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"FilterConfig.{name} = {value!r} is not allowed; use True or False")


def _text(value: Any) -> str:
    """A field value as :meth:`FilterConfig.describe` writes it (strings unquoted)."""
    return value if isinstance(value, str) else repr(value)


@dataclass(frozen=True, kw_only=True)
class FilterConfig:
    """Every setting of :class:`safety_filter.SafetyFilter` (paper notation in brackets), by concern group.

    Each field declares its concern group and which compiled engines implement it (:func:`option`);
    :mod:`safety_filter.engines` reads the engine declarations. The fields keep flat names (``cfg.beta``,
    ``cfg.replace(beta=0.3)``, ``make_config("Proposed", beta=0.3)``, a sweep's ``filter.beta``); the groups are
    read through :data:`GROUPS` (``FilterConfig.GROUPS``: group -> field names), :meth:`group`, :meth:`changes`
    and :meth:`describe`, and overridden with :meth:`replace_groups`, e.g.
    ``cfg.replace_groups(risk={"risk": "fixed", "beta": 0.35}, backup={"backup_clearance": 0.1})``. Fields are
    keyword-only. Each group is validated by its own ``_check_<group>``; the rules that tie groups together
    (``formulation="sound"`` needs ``h_k_obstacle="current"``, ...) by ``_check_across``.

    barrier (the barrier h and its safe set):
        barrier: "distance" (h^D, eq. hd) | "cone" (h^C, eq. cone) | "zone" (h^Z, eq. hz) |
            "closing_zone" (ours: Delta driven by the closing speed, see :mod:`safety_filter.barriers`).
        kappa: softplus sharpness of the dynamic zone Delta (10, as the authors' code).
        zone_variant: "relative" (the paper: Delta from the relative velocity only) or
            "obstacle_speed" (the authors' code: Delta scaled by ||v_o|| / v_est).
        v_est: speed normalisation of the "obstacle_speed" variant [m/s].
        margin: extra safety distance added to R_safe = r_robot + r_obstacle [m].
        gamma: decay rate gamma of the discrete-time CBF condition, in (0, 1].
        h_k_obstacle: obstacle position used in h_k: "predicted" (default: the mean prediction at
            k+1, as the authors' code that produced the paper's tables) or "current" (the literal
            reading of the paper's eq. safeset). See docs/PROTOCOL.md for the measured difference.
        h_k_center: what "predicted" means: "mean" (default: the samples' weighted mean) or
            "nominal" (the authors' code: the noise-free constant-velocity prediction p_o + dt v_o).
            The two coincide for the env's default antithetic samples; they differ for pdf-weighted ones.
        distance_inflation: factor s on R_safe^2 in the distance barrier h^D = ||p_rel||^2 - s R_safe^2
            (1: the paper; 1.05: the authors' code, an effective radius sqrt(1.05) R_safe). It applies
            to ``barrier="distance"`` only, as in the authors' code (their zone barrier has no factor).
            ``FilterInfo.r_safe`` reports the effective radius sqrt(s) R_safe.
    velocity (the velocity bound; double integrator; the holonomic robot's control is its velocity):
        velocity_bound: "box" (default: the next velocity stays within +-max_speed per axis,
            |v_i + dt u_i| <= max_speed) or "dcbf" (the authors' code: a discrete-time CBF per axis on
            h = max_speed -+ v_i, h_{k+1} >= (1 - velocity_gamma) h_k, i.e.
            -velocity_gamma (max_speed + v_i) / dt <= u_i <= velocity_gamma (max_speed - v_i) / dt).
        velocity_gamma: decay rate of the "dcbf" velocity bound, in (0, 1] (0.1 in the authors' code;
            1 gives the box).
    risk (the risk level of the CVaR constraints):
        risk: "fixed" (a given beta), "adaptive" (eq. beta_k), "mean" (risk-neutral CBF on the
            mean predicted position) or "worst" (robust over every sample).
        beta: the risk level of the "fixed" policy, in (0, 1].
        beta_u: desired risk level beta_u of the "adaptive" policy.
        beta_min: floor of the "adaptive" search, in [0, 1] (0, the default: the paper's interval
            (0, beta_bar_u]): beta_k is the smallest feasible level in [beta_min, beta_bar_u], so the
            filter is never more risk-averse than beta_min where beta_min is feasible. The cap wins over
            the floor: the search starts at min(beta_min, max_i beta_bar_u,i), so when every beta_bar_u,i
            is below beta_min it tests max_i beta_bar_u,i alone, and an obstacle with beta_bar_u,i <
            beta_min keeps beta_bar_u,i (its level is min(beta_k, beta_bar_u,i), as always). The bisection
            starts at max(beta_min, bisection_tol); the grid's candidates below beta_min are raised to it.
            A positive beta_min needs risk "adaptive".
        derive_beta_bar: for the zone barrier, derive beta_bar_u per obstacle from eq.
            cvar_relation (else beta_bar_u = beta_u). Distance and cone always use beta_u.
        beta_max: cap on beta_bar_u, in [beta_u, 1].
        beta_bar_scope: "obstacle" (default: obstacle i's constraint uses min(beta_k, beta_bar_u,i),
            so every obstacle keeps the distance barrier's guarantee at beta_u) or "shared" (one
            beta_bar_u = max_i beta_bar_u,i bounds the single beta_k used for every obstacle, the
            literal reading of eq. beta_k).
        delta_tail: tail of CVaR(Delta_{k+1}) in the offset delta_{k+1}: "lower" (sound, default)
            or "upper" (the paper's remark CVaR(Delta) >= E(Delta)); see ``risk.beta_bar``.
        adaptive_search: "bisection" (default: eq. beta_k's minimum over the interval [beta_min, beta_bar_u],
            found to ``bisection_tol``) or "grid" (the paper's implementation: B candidates
            beta_bar * j / B, j = 1..B). Both use monotonicity in beta.
        num_candidates: B, the grid size.
        bisection_tol: absolute tolerance on beta_k of the "bisection" search.
    formulation (the constraints of one step; see :mod:`safety_filter.sound`):
        formulation: "paper" (the paper's single CVaR barrier constraint per obstacle) or "sound"
            (forward-invariant chain, look-ahead, explicit beta_u guarantee, contact floor, checked
            on the true barrier). "sound" needs ``h_k_obstacle="current"`` and risk "adaptive" or "fixed".
        lookahead: look-ahead T [s] of the sound formulation's barriers (0: the next state only) and
            of the "min_risk" fallback's look-ahead clearance.
        lookahead_mode: "closest" (the relative position of closest approach within T),
            "endpoint" (the relative position after exactly T) or "braking" (the relative position pulled
            toward the obstacle by the robot's stopping distance along the closing direction,
            ``s^2 / (2 a_b)`` with braking time capped at T); :func:`safety_filter.barriers.lookahead`.
        explicit_guarantee: sound: impose CVaR_{beta_u}(h^D_T,k+1) >= (1 - gamma) h^D_T,k explicitly.
        contact_floor: sound: impose CVaR_{min(level_i, beta_u)}(h^D_{k+1}) >= 0.
        refine_iters: sound: re-linearisations about a solution that fails the true check.
        certify_tol: tolerance of :func:`safety_filter.certify.certify` (scaled by 1 + |rhs|).
        second_order: sound: replace the barrier and guarantee families by a second-order (two-step)
            discrete CBF: with ``psi(x) = h(f0(x)) - (1 - gamma) h(x)`` (``f0``: one drift step of dt at
            constant velocity), impose ``CVaR(psi(x_{k+1})) >= (1 - second_order_gamma) psi(x_k)``.
        second_order_gamma: gamma_2 in (0, 1] of that condition (``gamma`` is gamma_1).
    solve (the problem's linearisation and its solver):
        relinearize_iters: extra linearisations of h_{k+1} about the previous solution (the first
            is about the clipped nominal control). Sound formulation: each one is a full search about
            the last certified solution, kept only if it is feasible and certified again.
        linearization_restarts: when the problem linearised about the nominal is infeasible at the
            largest allowed risk level, re-linearise about up to this many other controls (the points
            of a ``restart_grid`` x ``restart_grid`` grid over the control box with the largest true,
            nonlinear constraint margin) and search again. 0 disables it.
        restart_grid: points per axis of that grid.
        max_obstacles: keep only this many nearest in-range obstacles (None = all; the authors'
            code keeps 5).
        solver: "exact" (default, exact 2-D cutting planes) or a qpsolvers name ("piqp",
            "clarabel", "osqp", ...).
        solver_options: keyword arguments passed to the qpsolvers backend.
        tol: feasibility tolerance on each CVaR constraint [units of h].
        nonlinear_solve: paper formulation (:mod:`safety_filter.nonlinear`): solve each risk level's problem on
            the TRUE barrier h_{k+1}(u) (no linearisation): a lattice over the control box, then local
            refinement; every returned feasible control is checked on the true constraint. Replaces the
            linearisation restarts and ``relinearize_iters``.
        nonlinear_grid: lattice points per axis.
        nonlinear_refine: linearisations about the current point in the refinement.
    fallback (what an infeasible step returns):
        on_infeasible: "fallback" (return ``fallback``'s action, feasible=False) or "raise"
            (:class:`safety_filter.errors.InfeasibleError`).
        fallback: "least_violating" (the control maximising the smallest constraint margin at the
            largest allowed risk levels, then closest to the nominal), "brake" (double integrator:
            clip(-v/dt); holonomic: zero velocity), "nominal" (the clipped nominal control) or
            "min_risk" (:mod:`safety_filter.fallback`: the candidate control with the largest predicted
            clearance, braking included) or "first_order" (second-order sound configs only: the
            first-order sound step of the same config where it finds a certified control, else
            "min_risk").
        fallback_grid: points per axis of the "min_risk" candidate grid.
        fallback_lookahead_mode: look-ahead mode of the "min_risk" look-ahead clearance (one of
            ``lookahead_mode``'s values, or "hold": the control held for the look-ahead,
            :func:`safety_filter.fallback.hold_clearance`), or None for ``lookahead_mode``.
    liveness (changes of the nominal after a deadlock or an infeasible step; :mod:`safety_filter.liveness`):
        liveness: add a tangential bias to the nominal after a deadlock.
        stall_speed: average progress toward the goal [m/s] below which the robot counts as stalled.
        stall_time: window over which that progress is measured [s].
        stall_goal_distance: no stall is counted within this distance of the goal [m].
        liveness_bias: bias magnitude [m/s^2 for the double integrator, m/s for the holonomic robot].
        liveness_hold: how long the bias stays on after a deadlock [s].
        recovery_hold: after an infeasible step the nominal is replaced by maximal braking for this long
            [s] (0: off); like the bias, it changes only the nominal.
    calibration (:mod:`safety_filter.calibration`; a layer above the step, any formulation):
        calibration: grow each obstacle's safety radius online by an adaptive conformal quantile of the
            prediction error observed so far (per env and obstacle).
        calibration_alpha: target miscoverage alpha of the calibrated prediction set per obstacle and step,
            in (0, 0.5].
        calibration_score: "egocentric" (how much closer the obstacle came than the closest sample) or
            "isotropic" (the distance to the nearest sample) [m].
        calibration_apply: "radius" (add the radius to the obstacle's radius) or "shift" (move the samples
            toward the robot by it).
        calibration_rates: quantile-tracking rates [m per step], one (a single tracker) or several (a bank:
            the rate with the smallest discounted pinball loss is used).
        calibration_max: upper clamp of the radius [m].
        calibration_initial: radius of an env before its first observed error [m].
        calibration_horizon: calibrate the backup rollout per horizon step: each step k's clearance uses the
            safe radius plus a radius q_k tracked on the k-step errors of the carried-forward samples
            (:class:`safety_filter.calibration.HorizonCalibrator`) instead of the one-step radius; needs
            ``calibration`` (``calibration_apply="radius"``) and ``backup``.
    backup (the certified backup horizon, :mod:`safety_filter.backup`; a layer above the step, formulation "sound"):
        backup: keep only controls from whose next state some backup policy keeps a positive clearance
            over ``backup_horizon``; otherwise search the candidates, else execute the best escape.
        backup_horizon: rollout horizon T of the backup policies [s], in (0, 10].
        backup_policies: the backup policies (names of :data:`BACKUP_POLICIES`), 1 to 6 distinct.
        backup_risk: "worst" (the clearance of every prediction sample) or "mean" (of the samples' weighted
            mean) [m].
        backup_clearance: the horizon margin a control must exceed to pass [m], in [0, 1] (0: positive).
        backup_escape: on a step where no candidate passes both checks, execute the escape of a wider search
            (:func:`safety_filter.backup.wide_escape`: a dense grid of first controls and full- and half-speed
            flee targets along ``backup_escape_headings`` headings, chosen by worst-case clearance over the
            horizon) instead of the best of the regular candidates; needs ``backup``.
        backup_escape_grid: points per axis of the escape search's grid of first controls, in [2, 41].
        backup_escape_headings: headings of the escape search's flee targets and first controls, in [4, 128].
        backup_escape_horizon: rollout horizon of the escape search [s], in [0, 10] (0: ``backup_horizon``).
        backup_escape_rank: how the escape search ranks its first controls: "margin" (the largest horizon
            margin over ``backup_escape_horizon``) or "near_clear" (that margin only among the first controls whose
            margin over ``backup_horizon`` is positive; where none is, the largest margin over ``backup_horizon``);
            "near_clear" needs ``backup_escape`` and ``backup_escape_horizon`` above ``backup_horizon``.
    """

    GROUPS: ClassVar[Mapping[str, tuple[str, ...]]]
    """Group -> its field names in declaration order (:data:`GROUPS`)."""

    # barrier: the barrier function h, its dynamic zone and the obstacle position h_k is measured at
    barrier: str = option(COMPILED, "zone", group="barrier")
    kappa: float = option(COMPILED, 10.0, group="barrier")
    zone_variant: str = option(COMPILED, "relative", group="barrier")
    v_est: float = option(COMPILED, 1.0, group="barrier")
    margin: float = option(COMPILED, 0.0, group="barrier")
    gamma: float = option(COMPILED, 0.1, group="barrier")
    h_k_obstacle: str = option(COMPILED, "predicted", group="barrier")
    h_k_center: str = option(PAPER_KERNEL, "mean", group="barrier")
    distance_inflation: float = option(PAPER_KERNEL, 1.0, group="barrier")

    # velocity: the bound on the robot's next velocity
    velocity_bound: str = option(PAPER_KERNEL, "box", group="velocity")
    velocity_gamma: float = option(PAPER_KERNEL, 0.1, group="velocity")

    # risk: the risk policy and its levels (fixed beta, adaptive beta_k and its bound beta_bar_u, the search)
    risk: str = option(COMPILED, "adaptive", group="risk")
    beta: float = option(COMPILED, 0.5, group="risk")
    beta_u: float = option(COMPILED, 0.5, group="risk")
    beta_min: float = option(COMPILED, 0.0, group="risk")
    derive_beta_bar: bool = option(COMPILED, True, group="risk")
    beta_max: float = option(COMPILED, 0.99, group="risk")
    beta_bar_scope: str = option(COMPILED, "obstacle", group="risk")
    delta_tail: str = option(COMPILED, "lower", group="risk")
    adaptive_search: str = option(COMPILED, "bisection", group="risk")
    num_candidates: int = option(COMPILED, 10, group="risk")
    bisection_tol: float = option(COMPILED, 1e-3, group="risk")

    # formulation: the paper's constraint or the sound chain (look-ahead, guarantee, floor, second order)
    formulation: str = option(COMPILED, "paper", group="formulation")
    lookahead: float = option(SOUND_KERNEL, 0.0, group="formulation")
    lookahead_mode: str = option(SOUND_KERNEL, "closest", group="formulation")
    explicit_guarantee: bool = option(SOUND_KERNEL, True, group="formulation")
    contact_floor: bool = option(SOUND_KERNEL, True, group="formulation")
    refine_iters: int = option(SOUND_KERNEL, 3, group="formulation")
    certify_tol: float = option(SOUND_KERNEL, 1e-6, group="formulation")
    second_order: bool = option(SOUND_KERNEL, False, group="formulation")
    second_order_gamma: float = option(SOUND_KERNEL, 0.1, group="formulation")

    # solve: linearisation, restarts, obstacle cap, solver backend and the exact nonlinear search
    relinearize_iters: int = option(SOUND_KERNEL, 0, group="solve")
    linearization_restarts: int = option(COMPILED, 2, group="solve")
    restart_grid: int = option(COMPILED, 7, group="solve")
    max_obstacles: int | None = option(COMPILED, None, group="solve")
    solver: str = option(REFERENCE_ONLY, "exact", group="solve")
    solver_options: Mapping[str, Any] = option(PAPER_KERNEL, group="solve", factory=dict)
    tol: float = option(COMPILED, 1e-9, group="solve")
    nonlinear_solve: bool = option(REFERENCE_ONLY, False, group="solve")
    nonlinear_grid: int = option(REFERENCE_ONLY, 31, group="solve")
    nonlinear_refine: int = option(REFERENCE_ONLY, 3, group="solve")

    # fallback: what an infeasible step returns (or raises)
    on_infeasible: str = option(COMPILED, "fallback", group="fallback")
    fallback: str = option(COMPILED, "least_violating", group="fallback")
    fallback_grid: int = option(SOUND_KERNEL, 9, group="fallback")
    fallback_lookahead_mode: str | None = option(SOUND_KERNEL, None, group="fallback")

    # liveness: the nominal's deadlock bias and its braking after an infeasible step
    liveness: bool = option(SOUND_KERNEL, False, group="liveness")
    stall_speed: float = option(SOUND_KERNEL, 0.05, group="liveness")
    stall_time: float = option(SOUND_KERNEL, 2.0, group="liveness")
    stall_goal_distance: float = option(SOUND_KERNEL, 0.5, group="liveness")
    liveness_bias: float = option(SOUND_KERNEL, 2.0, group="liveness")
    liveness_hold: float = option(SOUND_KERNEL, 1.0, group="liveness")
    recovery_hold: float = option(SOUND_KERNEL, 0.0, group="liveness")

    # calibration: the online conformal radius of the predictions (and of the backup rollout's steps)
    calibration: bool = option(ABOVE_ENGINES, False, group="calibration")
    calibration_alpha: float = option(ABOVE_ENGINES, 0.05, group="calibration")
    calibration_score: str = option(ABOVE_ENGINES, "egocentric", group="calibration")
    calibration_apply: str = option(ABOVE_ENGINES, "radius", group="calibration")
    calibration_rates: tuple[float, ...] = option(ABOVE_ENGINES, (0.002,), group="calibration")
    calibration_max: float = option(ABOVE_ENGINES, 0.3, group="calibration")
    calibration_initial: float = option(ABOVE_ENGINES, 0.0, group="calibration")
    calibration_horizon: bool = option(ABOVE_ENGINES, False, group="calibration")

    # backup: the certified backup horizon and its wider escape search
    backup: bool = option(ABOVE_ENGINES, False, group="backup")
    backup_horizon: float = option(ABOVE_ENGINES, 1.5, group="backup")
    backup_policies: tuple[str, ...] = option(ABOVE_ENGINES, BACKUP_POLICIES, group="backup")
    backup_risk: str = option(ABOVE_ENGINES, "worst", group="backup")
    backup_clearance: float = option(ABOVE_ENGINES, 0.0, group="backup")
    backup_escape: bool = option(ABOVE_ENGINES, False, group="backup")
    backup_escape_grid: int = option(ABOVE_ENGINES, 11, group="backup")
    backup_escape_headings: int = option(ABOVE_ENGINES, 24, group="backup")
    backup_escape_horizon: float = option(ABOVE_ENGINES, 0.0, group="backup")
    backup_escape_rank: str = option(ABOVE_ENGINES, "margin", group="backup")

    def __post_init__(self) -> None:
        for group in GROUP_NAMES:
            getattr(self, f"_check_{group}")()
        self._check_across()

    # ------------------------------------------------------------------------------------ one check per group
    def _check_barrier(self) -> None:
        if isinstance(self.barrier, Barrier):
            object.__setattr__(self, "barrier", self.barrier.value)
        _choice("barrier", self.barrier, tuple(b.value for b in Barrier))
        _number("kappa", self.kappa, 0.0, 1e6, low_open=True)
        _choice("zone_variant", self.zone_variant, ZONE_VARIANTS)
        _number("v_est", self.v_est, 0.0, 1e3, low_open=True)
        _number("margin", self.margin, 0.0, 10.0)
        _number("gamma", self.gamma, 0.0, 1.0, low_open=True)
        _choice("h_k_obstacle", self.h_k_obstacle, H_K_OBSTACLE)
        _choice("h_k_center", self.h_k_center, H_K_CENTERS)
        _number("distance_inflation", self.distance_inflation, 1.0, 4.0)

    def _check_velocity(self) -> None:
        _choice("velocity_bound", self.velocity_bound, VELOCITY_BOUNDS)
        _number("velocity_gamma", self.velocity_gamma, 0.0, 1.0, low_open=True)

    def _check_risk(self) -> None:
        _choice("risk", self.risk, RISK_POLICIES)
        _number("beta", self.beta, 0.0, 1.0, low_open=True)
        _number("beta_u", self.beta_u, 0.0, 1.0, low_open=True)
        _number("beta_min", self.beta_min, 0.0, 1.0)
        if self.beta_min > 0 and self.risk != "adaptive":
            raise ValueError(f"FilterConfig.beta_min = {self.beta_min!r} is not allowed with risk={self.risk!r}; "
                             "use risk='adaptive' (the floor of its search) or beta_min=0")
        _flag("derive_beta_bar", self.derive_beta_bar)
        _number("beta_max", self.beta_max, self.beta_u, 1.0)
        _choice("delta_tail", self.delta_tail, DELTA_TAILS)
        _choice("beta_bar_scope", self.beta_bar_scope, BETA_BAR_SCOPES)
        _choice("adaptive_search", self.adaptive_search, ADAPTIVE_SEARCHES)
        _integer("num_candidates", self.num_candidates, 1, 10_000)
        _number("bisection_tol", self.bisection_tol, 0.0, 0.5, low_open=True)

    def _check_formulation(self) -> None:
        _choice("formulation", self.formulation, FORMULATIONS)
        _number("lookahead", self.lookahead, 0.0, 10.0)
        _choice("lookahead_mode", self.lookahead_mode, LOOKAHEAD_MODES)
        for name in ("explicit_guarantee", "contact_floor", "second_order"):
            _flag(name, getattr(self, name))
        _integer("refine_iters", self.refine_iters, 0, 100)
        _number("certify_tol", self.certify_tol, 0.0, 1e-2, low_open=True)
        _number("second_order_gamma", self.second_order_gamma, 0.0, 1.0, low_open=True)
        if self.second_order and self.formulation != "sound":
            raise ValueError(
                f"FilterConfig.second_order = True is not allowed with formulation={self.formulation!r}; "
                "use formulation='sound'"
            )

    def _check_solve(self) -> None:
        _integer("relinearize_iters", self.relinearize_iters, 0, 100)
        _integer("linearization_restarts", self.linearization_restarts, 0, 1000)
        _integer("restart_grid", self.restart_grid, 2, 101)
        if self.max_obstacles is not None:
            _integer("max_obstacles", self.max_obstacles, 1, 100_000)
        _check_solver(self.solver)
        if not isinstance(self.solver_options, Mapping):
            raise ValueError(f"FilterConfig.solver_options = {self.solver_options!r} is not allowed; use a dict")
        _number("tol", self.tol, 0.0, 1e-3, low_open=True)
        _flag("nonlinear_solve", self.nonlinear_solve)
        _integer("nonlinear_grid", self.nonlinear_grid, 2, 401)
        _integer("nonlinear_refine", self.nonlinear_refine, 0, 100)

    def _check_fallback(self) -> None:
        _choice("on_infeasible", self.on_infeasible, ON_INFEASIBLE)
        _choice("fallback", self.fallback, FALLBACKS)
        _integer("fallback_grid", self.fallback_grid, 2, 101)
        if self.fallback_lookahead_mode is not None:
            _choice("fallback_lookahead_mode", self.fallback_lookahead_mode, (*LOOKAHEAD_MODES, HOLD))

    def _check_liveness(self) -> None:
        _flag("liveness", self.liveness)
        _number("stall_speed", self.stall_speed, 0.0, 10.0, low_open=True)
        _number("stall_time", self.stall_time, 0.0, 1e4, low_open=True)
        _number("stall_goal_distance", self.stall_goal_distance, 0.0, 1e3)
        _number("liveness_bias", self.liveness_bias, 0.0, 100.0)
        _number("liveness_hold", self.liveness_hold, 0.0, 1e4)
        _number("recovery_hold", self.recovery_hold, 0.0, 1e4)

    def _check_calibration(self) -> None:
        """Validate the calibration fields (:mod:`safety_filter.calibration`)."""
        _flag("calibration", self.calibration)
        _number("calibration_alpha", self.calibration_alpha, 0.0, 0.5, low_open=True)
        _choice("calibration_score", self.calibration_score, CALIBRATION_SCORES)
        _choice("calibration_apply", self.calibration_apply, CALIBRATION_APPLIES)
        rates = self.calibration_rates
        if isinstance(rates, list):
            rates = tuple(rates)
            object.__setattr__(self, "calibration_rates", rates)
        if not isinstance(rates, tuple) or not 1 <= len(rates) <= 32:
            raise ValueError(
                f"FilterConfig.calibration_rates = {rates!r} is not allowed; use a tuple of 1 to 32 rates [m per step]"
            )
        for rate in rates:
            _number("calibration_rates", rate, 0.0, 1.0, low_open=True)
        _number("calibration_max", self.calibration_max, 0.0, 5.0, low_open=True)
        _number("calibration_initial", self.calibration_initial, 0.0, self.calibration_max)
        _flag("calibration_horizon", self.calibration_horizon)

    def _check_backup(self) -> None:
        """Validate the backup fields (:mod:`safety_filter.backup`)."""
        _flag("backup", self.backup)
        _number("backup_horizon", self.backup_horizon, 0.0, 10.0, low_open=True)
        policies = self.backup_policies
        if isinstance(policies, list):
            policies = tuple(policies)
            object.__setattr__(self, "backup_policies", policies)
        if (not isinstance(policies, tuple) or not 1 <= len(policies) <= len(BACKUP_POLICIES)
                or len(set(policies)) != len(policies) or not set(policies) <= set(BACKUP_POLICIES)):
            raise ValueError(
                f"FilterConfig.backup_policies = {policies!r} is not allowed; use a tuple of distinct names of "
                f"{list(BACKUP_POLICIES)}"
            )
        _choice("backup_risk", self.backup_risk, BACKUP_RISKS)
        _number("backup_clearance", self.backup_clearance, 0.0, 1.0)
        _flag("backup_escape", self.backup_escape)
        if self.backup_escape and not self.backup:
            raise ValueError("FilterConfig.backup_escape = True is not allowed with backup=False; use backup=True")
        _integer("backup_escape_grid", self.backup_escape_grid, 2, 41)
        _integer("backup_escape_headings", self.backup_escape_headings, 4, 128)
        _number("backup_escape_horizon", self.backup_escape_horizon, 0.0, 10.0)
        _choice("backup_escape_rank", self.backup_escape_rank, BACKUP_ESCAPE_RANKS)
        if self.backup_escape_rank != "margin":
            if not self.backup_escape:
                raise ValueError(f"FilterConfig.backup_escape_rank = {self.backup_escape_rank!r} is not allowed with "
                                 "backup_escape=False; use backup_escape=True")
            if not self.backup_escape_horizon > self.backup_horizon:
                raise ValueError(
                    f"FilterConfig.backup_escape_rank = {self.backup_escape_rank!r} is not allowed with "
                    f"backup_escape_horizon={self.backup_escape_horizon!r} and backup_horizon={self.backup_horizon!r}; "
                    "use a backup_escape_horizon above backup_horizon (the near horizon the first controls must stay "
                    "clear over)"
                )

    def _check_across(self) -> None:
        """The rules between groups: what the fallback, the layers above and the sound formulation need."""
        if self.fallback == "first_order" and not self.second_order:
            raise ValueError(
                f"FilterConfig.fallback = 'first_order' is not allowed with second_order={self.second_order!r}; "
                "use second_order=True (formulation='sound') or another fallback of " + repr(FALLBACKS)
            )
        if self.backup and self.formulation != "sound":
            raise ValueError(
                f"FilterConfig.backup = True is not allowed with formulation={self.formulation!r}; "
                "use formulation='sound'"
            )
        if self.calibration_horizon:
            for name, needed in (("calibration", True), ("backup", True), ("calibration_apply", "radius")):
                if getattr(self, name) != needed:
                    raise ValueError(f"FilterConfig.calibration_horizon = True is not allowed with {name}="
                                     f"{getattr(self, name)!r}; use {name}={needed!r}")
        if self.formulation == "sound":
            if self.h_k_obstacle != "current":
                raise ValueError(
                    f"FilterConfig.h_k_obstacle = {self.h_k_obstacle!r} is not allowed with formulation='sound'; "
                    "use 'current' (the forward-invariant chain)"
                )
            if self.risk not in ("adaptive", "fixed"):
                raise ValueError(
                    f"FilterConfig.risk = {self.risk!r} is not allowed with formulation='sound'; "
                    "choose one of ['adaptive', 'fixed']"
                )

    # ------------------------------------------------------------------------------------ copies and reading
    def replace(self, **overrides: Any) -> FilterConfig:
        """A validated copy with some fields changed; unknown names raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown FilterConfig field(s) {unknown}; valid fields: {sorted(names)}")
        return dataclasses.replace(self, **overrides)

    def replace_groups(self, **groups: Mapping[str, Any]) -> FilterConfig:
        """A validated copy with fields changed group by group, e.g. ``replace_groups(risk={"beta": 0.3})``.

        Each keyword is a group of :data:`GROUPS`, its value a mapping of that group's field names to values; the
        copy is validated once, with every group changed (so ``formulation={"formulation": "sound"}`` and
        ``barrier={"h_k_obstacle": "current"}`` go together in one call).

        Raises:
            ValueError: an unknown group, a field not in its group (naming the group, its fields and the
                field's own group), or a value the config does not allow.
        """
        overrides: dict[str, Any] = {}
        for group, values in groups.items():
            fields = GROUPS.get(group)
            if fields is None:
                raise ValueError(f"unknown FilterConfig group {group!r}; valid groups: {list(GROUPS)}")
            if not isinstance(values, Mapping):
                raise ValueError(f"FilterConfig group {group!r} = {values!r} is not allowed; use a dict of its fields "
                                 f"{list(fields)}")
            for name in values:
                if name not in fields:
                    where = f" (a field of group {GROUP_OF[name]!r})" if name in GROUP_OF else ""
                    raise ValueError(f"FilterConfig group {group!r} has no field {name!r}{where}; "
                                     f"its fields: {list(fields)}")
            overrides.update(values)
        return self.replace(**overrides)

    def group(self, name: str) -> dict[str, Any]:
        """The fields of group ``name`` (one of :data:`GROUPS`) and their values, in declaration order."""
        if name not in GROUPS:
            raise ValueError(f"unknown FilterConfig group {name!r}; valid groups: {list(GROUPS)}")
        return {field_name: getattr(self, field_name) for field_name in GROUPS[name]}

    def changes(self, base: FilterConfig | None = None) -> dict[str, dict[str, Any]]:
        """The fields that differ from ``base`` (default: ``FilterConfig()``), by group (groups without one left out).

        ``base.replace_groups(**cfg.changes(base)) == cfg`` for every config.
        """
        base = FilterConfig() if base is None else base
        out: dict[str, dict[str, Any]] = {}
        for group, names in GROUPS.items():
            changed = {n: getattr(self, n) for n in names if getattr(self, n) != getattr(base, n)}
            if changed:
                out[group] = changed
        return out

    def describe(self, base: FilterConfig | None = None) -> str:
        """:meth:`changes` as one line, e.g. ``"risk: fixed, beta=0.35"`` (``"the defaults"`` when there is none).

        A group's field of the group's own name is written as its bare value first (``"backup: on"`` for a flag).
        """
        parts = []
        for group, changed in self.changes(base).items():
            words = []
            for name, value in changed.items():
                if name == group:
                    words.insert(0, ("on" if value else "off") if isinstance(value, bool) else _text(value))
                else:
                    words.append(f"{name}={_text(value)}")
            parts.append(f"{group}: {', '.join(words)}")
        return "; ".join(parts) or "the defaults"


def _group_of() -> dict[str, str]:
    """Field name -> group, from the declarations; a field declared without :func:`option` fails the import."""
    undeclared = [f.name for f in dataclasses.fields(FilterConfig) if "group" not in f.metadata]
    if undeclared:
        raise TypeError(f"FilterConfig field(s) {undeclared} declare no group; declare them with "
                        "option(..., group=...)")
    return {f.name: f.metadata["group"] for f in dataclasses.fields(FilterConfig)}


GROUP_OF: Mapping[str, str] = MappingProxyType(_group_of())
"""Field name -> its concern group (each field's ``metadata["group"]``, :func:`option`)."""
GROUPS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {g: tuple(n for n, of in GROUP_OF.items() if of == g) for g in GROUP_NAMES}
)
"""Concern group -> its field names in declaration order, derived from the field declarations (:func:`option`)."""
FilterConfig.GROUPS = GROUPS

PRESETS: dict[str, FilterConfig] = {
    "Proposed": FilterConfig(barrier="zone", risk="adaptive", beta_u=0.5),
    "CVaR(Dist) beta=0.01": FilterConfig(barrier="distance", risk="fixed", beta=0.01),
    "CVaR(Dist) beta=0.99": FilterConfig(barrier="distance", risk="fixed", beta=0.99),
    "CBF(Cone)": FilterConfig(barrier="cone", risk="mean"),
    "RCBF(Cone)": FilterConfig(barrier="cone", risk="worst"),
    "w/o zone: Dist-based": FilterConfig(barrier="distance", risk="adaptive", beta_u=0.5),
    "w/o zone: Cone-based": FilterConfig(barrier="cone", risk="adaptive", beta_u=0.5),
    "w/o adaptation: beta=0.01": FilterConfig(barrier="zone", risk="fixed", beta=0.01),
    "w/o adaptation: beta=0.99": FilterConfig(barrier="zone", risk="fixed", beta=0.99),
    "Proposed (sound)": FilterConfig().replace_groups(
        barrier={"barrier": "closing_zone", "h_k_obstacle": "current"},
        risk={"risk": "adaptive", "beta_u": 0.5},
        formulation={"formulation": "sound", "lookahead": 1.0, "second_order": True, "second_order_gamma": 0.15},
        solve={"relinearize_iters": 2},
        fallback={"fallback": "min_risk"},
        liveness={"liveness": True, "stall_speed": 0.15, "stall_time": 1.0, "liveness_bias": 6.0,
                  "recovery_hold": 0.6},
    ),
}
PRESETS["Proposed (calibrated)"] = PRESETS["Proposed (sound)"].replace_groups(
    calibration={"calibration": True, "calibration_alpha": 0.01,
                 "calibration_rates": (0.001, 0.002, 0.005, 0.01, 0.02)},
)
PRESETS["Proposed (backup)"] = PRESETS["Proposed (calibrated)"].replace_groups(
    backup={"backup": True, "backup_clearance": 0.2},
)
PRESETS["Proposed (backup, escape)"] = PRESETS["Proposed (backup)"].replace_groups(backup={"backup_escape": True})
PRESETS["Proposed (dense)"] = PRESETS["Proposed (backup, escape)"].replace_groups(risk={"risk": "fixed", "beta": 0.35})
PRESETS["Proposed (backup, near-clear escape)"] = PRESETS["Proposed (backup, escape)"].replace_groups(
    backup={"backup_escape_horizon": 3.0, "backup_escape_rank": "near_clear"},
)
"""The methods of the paper's Tables I and II, by name, and the sound preset (:mod:`safety_filter.sound`).

The sound presets are written group by group (:meth:`FilterConfig.replace_groups`), each from the one before;
``PRESETS[name].describe()`` reads any of them back by group."""

DEFAULT_PRESET = "Proposed (backup, near-clear escape)"
"""The preset every wrapper and :class:`safety_filter.SafetyFilter` uses when none is named (one default)."""


def make_config(name_or_config: str | FilterConfig = "Proposed", **overrides: Any) -> FilterConfig:
    """A :class:`FilterConfig` from a preset name (see :data:`PRESETS`) or a config, with overrides.

    ``overrides`` are flat field names (``beta=0.3``); to override by group use
    :meth:`FilterConfig.replace_groups` on the result (``make_config(name).replace_groups(risk={"beta": 0.3})``).
    """
    if isinstance(name_or_config, FilterConfig):
        base = name_or_config
    elif isinstance(name_or_config, str):
        if name_or_config not in PRESETS:
            raise ValueError(f"unknown preset {name_or_config!r}; valid names: {list(PRESETS)}")
        base = PRESETS[name_or_config]
    else:
        raise ValueError(
            f"preset = {name_or_config!r} is not allowed; pass a FilterConfig or one of {list(PRESETS)}"
        )
    return base.replace(**overrides) if overrides else base
