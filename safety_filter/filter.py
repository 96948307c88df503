"""The risk-adaptive CVaR barrier-function safety filter (paper eqs. opt3, beta_k, cvar_relation).

:meth:`SafetyFilter.filter` takes one ``CrowdNav-CVaR-v0`` observation and a nominal control and
returns the safe control with a :class:`FilterInfo`. Per step:

1. Parse the in-range obstacles (``obstacle_mask == 1``; optionally the ``max_obstacles`` nearest).
   NaN/inf anywhere in the observation or the nominal control, an observation entry beyond
   ``problem.MAX_MAGNITUDE`` (1e6), a complex value or a nominal control of another shape than (2,) raise
   ``ValueError`` naming the key (:meth:`Scene.from_observation <safety_filter.problem.Scene.from_observation>`).
2. The control box from the dynamics (input bounds and next-step velocity bounds; with
   ``velocity_bound="dcbf"`` the velocity DCBF of the authors' code, :meth:`SafetyFilter.control_box`);
   ``u0 = clip(u_nominal)``. With no obstacle in range, ``u0`` is returned.
3. ``h_k`` (and ``Delta_k``) at the current robot state against the obstacle's mean prediction at
   k+1 (``h_k_obstacle``); ``h_{k+1}`` on the L samples linearised about ``u0``
   (:mod:`safety_filter.problem`).
4. Risk levels by policy: "fixed" (beta for every obstacle), "mean" (one atom: the barrier at the
   mean predicted position, i.e. a deterministic CBF), "worst" (every sample: level = the smallest
   sample probability, at which CVaR equals the minimum), "adaptive" (below).
5. Solve (default: exact cutting planes; or a qpsolvers backend); optionally re-linearise about the
   solution with the levels fixed, keeping the last feasible solution. With ``nonlinear_solve=True``
   each level's problem is solved on the true barrier instead (:mod:`safety_filter.nonlinear`; no
   restarts, step 6, are needed then).
6. If the linearisation about ``u0`` is infeasible at the most relaxed level, re-linearise about the
   best controls of a coarse grid over the box (ranked by the true nonlinear constraint margin,
   ``linearization_restarts``) and search again: a poor linearisation point must not be mistaken for
   an infeasible step.
7. If nothing is feasible: the fallback action (``FilterConfig.fallback``), ``feasible=False``,
   ``fallback=True``; or :class:`~safety_filter.errors.InfeasibleError` with ``on_infeasible="raise"``.
   ``fallback="first_order"`` (second-order sound configs) first tries the first-order sound step of
   the same config and returns its control where that step certifies one (``status="first_order"``).
8. Certification (every preset, every step): :func:`safety_filter.certify.certify` re-evaluates the
   true barrier constraint(s) and the contact condition at the returned control (``certified``).

Steps 3-8 run on the engine :func:`safety_filter.engines.select` picks for the config: where a compiled engine
applies (and :func:`safety_filter.kernels.use_compiled`), the paper formulation's steps 3-6 and 8 in one fused kernel
(:data:`safety_filter.compiled.PAPER`), the sound formulation's (:mod:`safety_filter.sound`) in another
(:data:`safety_filter.compiled.SOUND`), both equal to the numpy steps to 1e-9; a single step is the compiled engine's
batch of one, and a step it does not finish (the fallback, an inconclusive solve) runs the numpy steps above. With
``liveness=True`` a deadlock bias is added to the nominal first (:mod:`safety_filter.liveness`).

What ``feasible`` certifies for the paper's presets
---------------------------------------------------
For ``"Proposed"`` and the other paper presets, ``feasible=True`` says only that the LINEARISED
constraint ``CVaR_{level_i}(a_i + g_i u) >= (1 - gamma) h_k,i`` holds at ``u_safe`` for every obstacle.
It does not say that (a) the true, nonlinear zone or cone constraint holds at ``u_safe`` (the
linearisation is a lower bound only for the distance barrier), nor that (b) no contact is predicted:
inside an obstacle's dynamic zone ``h^Z_k < 0``, so the right-hand side is negative and the zone
condition admits a next state in contact; and with ``h_k_obstacle="predicted"`` step k's right-hand
side starts from the obstacle's prediction, not from what step k-1 bounded, so ``{h >= 0}`` is not
forward invariant. ``certified`` reports (a) and (b) at the returned control; ``"Proposed (sound)"``
reports ``feasible=True`` only for certified controls.

Adaptive risk with per-obstacle ``beta_bar_u`` (decision of this project)
-------------------------------------------------------------------------
The paper defines ``beta_bar_u`` per obstacle (eq. cvar_relation involves that obstacle's
``h^D_{k+1}`` and ``delta_{k+1}``) but searches one ``beta_k``. We compute ``beta_bar_u,i`` for every
in-range obstacle at the linearisation point (``risk.beta_bar``; ``delta_{k+1} <= 0`` gives
``beta_u``; capped at ``beta_max``), search one shared ``beta_k`` over ``(0, max_i beta_bar_u,i]``, and
obstacle ``i``'s constraint uses the level ``min(beta_k, beta_bar_u,i)``. Every obstacle therefore
keeps the guarantee of the distance barrier at ``beta_u`` AS EVALUATED AT THE LINEARISATION POINT, ON
THE LINEARISED zone barrier (not at ``u_safe`` on the true barrier; ``delta_{k+1} <= 0`` gives no
bound), while approaching obstacles may relax further. The sound formulation imposes the beta_u
guarantee as a constraint of its own instead. The levels are non-decreasing in ``beta_k``, so
feasibility stays monotone in ``beta_k`` and the searches of :mod:`safety_filter.adaptive` are exact.
``FilterInfo.beta_bar_u`` reports ``max_i beta_bar_u,i`` and ``FilterInfo.beta_bar_u_per_obstacle``
the individual values. For the distance and cone barriers (and with ``derive_beta_bar=False``) ``beta_bar_u = beta_u``.

Infeasible steps report ``beta_k`` as the largest level that was tried (``max_i beta_bar_u,i`` for
"adaptive"), and the fallback acts at those levels.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import adaptive, backup, barriers, engines, fallback, kernels, risk
from .calibration import CalibrationSettings, Calibrator, HorizonCalibrator, calibrate_observation
from .certify import ConstraintFamily, certify, family_values
from .config import FilterConfig, make_config
from .dynamics import DoubleIntegrator, LinearDynamics, RobotDynamics, Unicycle, dynamics_for_env, step_box
from .errors import InfeasibleError
from .info import PER_OBSTACLE_INFO, BatchInfo, FilterInfo, empty_step_info
from .liveness import LivenessMonitor
from .nonlinear import NonlinearSolver, TrueConstraint
from .problem import BarrierModel, LinearizedProblem, Scene, build_step, control_grid, linearize, nominal_array
from .risk_policy import RiskPolicy, beta_bar_caps, derives_beta_bar, risk_policy
from .solvers import CutPool, SolveResult, exact, get_backend
from .solvers import solve as solve_problem
from .sound import SoundStep
from .step_model import NOMINAL_BOUND, Executed, StepModel, StepOutcome, identity_cache

__all__ = ["FIRST_ORDER_STATUS", "NOMINAL_BOUND", "PER_OBSTACLE_INFO", "Executed", "FilterInfo", "SafetyFilter",
           "StepModel", "StepOutcome"]

FIRST_ORDER_STATUS = "first_order"
"""``FilterInfo.status`` of an infeasible step whose control the ``fallback="first_order"`` cascade chose."""

_risk_policy = identity_cache(risk_policy)
""":func:`~safety_filter.risk_policy.risk_policy` once per config object (the policies are frozen)."""


def horizon_calibrator(sf: SafetyFilter, settings: CalibrationSettings,
                       config: FilterConfig) -> HorizonCalibrator | None:
    """A per-horizon-step tracker over ``sf``'s backup rollout steps when ``config.calibration_horizon``, else None."""
    layer = backup.settings_of(sf)
    if not config.calibration_horizon or layer is None:
        return None
    return HorizonCalibrator(settings, max(layer.steps, layer.escape_steps), float(sf.dynamics.dt))


class SafetyFilter:
    """Risk-adaptive CVaR barrier-function safety filter (see the module docstring).

    Args:
        config: a :class:`FilterConfig` or a preset name (:data:`safety_filter.PRESETS`).
        dynamics: the robot model (default :class:`DoubleIntegrator` with the paper's limits). A
            :class:`~safety_filter.dynamics.Unicycle` is filtered as the single integrator of its point model:
            :attr:`robot_model` is the unicycle, :attr:`dynamics` the point model every engine uses, and
            :meth:`filter` / :meth:`filter_batch` map the observation and the controls (see :meth:`filter`).
        **overrides: fields of :class:`FilterConfig` to change.

    With ``liveness=True`` the filter keeps a stall timer between calls (:mod:`safety_filter.liveness`);
    call :meth:`reset` at the start of an episode (a jump of the robot position is also recognised).

    Example:
        >>> sf = SafetyFilter("Proposed", DoubleIntegrator())
        >>> u_safe, info = sf.filter(observation, u_nominal)  # doctest: +SKIP
    """

    def __init__(
        self, config: FilterConfig | str = "Proposed", dynamics: RobotDynamics | None = None, **overrides: Any
    ) -> None:
        self.config = make_config(config, **overrides)
        self.robot_model: RobotDynamics = dynamics if dynamics is not None else DoubleIntegrator()
        self.unicycle = self.robot_model if isinstance(self.robot_model, Unicycle) else None
        self.dynamics: LinearDynamics = self.robot_model if self.unicycle is None else self.unicycle.point_model
        get_backend(self.config.solver)  # raises SolverNotFound for an unknown or uninstalled backend
        self.liveness: LivenessMonitor | None = self._new_monitor()
        self._env_monitors: list[LivenessMonitor] = []
        self._state: tuple[FilterConfig, dict[str, Any]] = (self.config, {})  # see _per_config

    def _new_monitor(self) -> LivenessMonitor | None:
        """A fresh liveness monitor from the config (None when neither ``liveness`` nor ``recovery_hold`` is on)."""
        cfg = self.config
        if not cfg.liveness and cfg.recovery_hold <= 0.0:
            return None
        return LivenessMonitor(
            dt=float(self.dynamics.dt), stall_speed=cfg.stall_speed, stall_time=cfg.stall_time,
            goal_distance=cfg.stall_goal_distance, bias=cfg.liveness_bias if cfg.liveness else 0.0,
            hold=cfg.liveness_hold, recovery=cfg.recovery_hold,
        )

    def nominal_change(self, monitor: Any, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray,
                       u_nominal: np.ndarray) -> np.ndarray:
        """Advance ``monitor`` one step; what it adds to the nominal ``u_nominal``, shape (2,).

        The tangential bias after a deadlock, or (``recovery_hold``, while recovering) the change that turns
        the nominal into maximal braking.
        """
        bias = monitor.update(position, goal)
        if monitor.braking:
            lo, hi = self.control_box(velocity)
            bias = np.clip(self.dynamics.brake(velocity), lo, hi) - u_nominal
        return bias

    def env_liveness(self, index: int) -> LivenessMonitor | None:
        """The liveness monitor of env ``index`` of a batch (:meth:`filter_batch`), None when no nominal rule is on.

        One per env, so that the envs of a vector env never share a stall history.
        """
        if self.liveness is None:
            return None
        while len(self._env_monitors) <= index:
            self._env_monitors.append(self._new_monitor())
        return self._env_monitors[index]

    def calibrator(self, batched: bool = False) -> Calibrator | None:
        """The calibration state of :meth:`filter` (``batched=False``) or :meth:`filter_batch`; None when off."""
        if not self.config.calibration:
            return None
        def make() -> tuple[Calibrator, ...]:  # (single, batch)
            settings = CalibrationSettings.from_config(self.config)
            return tuple(Calibrator(settings, horizon_calibrator(self, settings, self.config)) for _ in range(2))

        return self._per_config("calibrators", make)[batched]

    def _per_config(self, name: str, make: Callable[[], Any]) -> Any:
        """``make()``, kept on this filter while its config object stays the same (a new config starts anew)."""
        if self._state[0] is not self.config:
            self._state = (self.config, {})
        values = self._state[1]
        if name not in values:
            values[name] = make()
        return values[name]

    def reset(self, index: int | None = None) -> None:
        """Start a new episode: clear the liveness stall history and the calibration (every env, or env ``index``)."""
        calibrators = self._state[1].get("calibrators")
        if calibrators is not None:
            if index is None:
                calibrators[0].reset()
            calibrators[1].reset(index)
        if self.liveness is None:
            return
        monitors = [self.liveness, *self._env_monitors] if index is None else [self.env_liveness(index)]
        for monitor in monitors:
            monitor.reset()

    @classmethod
    def for_env(cls, env: Any, config: FilterConfig | str = "Proposed", **overrides: Any) -> SafetyFilter:
        """A filter with the robot model of ``env`` (kind, dt and limits from ``env.unwrapped.config``).

        Args:
            env: a ``CrowdNav-CVaR-v0`` env (any wrapping), its ``CrowdNavConfig`` or a dict with its keys.
            config: a :class:`FilterConfig` or a preset name.
            **overrides: fields of :class:`FilterConfig` to change.
        """
        return cls(config, dynamics_for_env(env), **overrides)  # a unicycle env: the unicycle model

    # ------------------------------------------------------------------ helpers
    def solve(self, problem: LinearizedProblem, levels: np.ndarray, pool: CutPool | None) -> SolveResult:
        """Solve ``problem`` at the rows' risk levels ``levels`` with the config's solver, tolerance and options."""
        cfg = self.config
        return solve_problem(problem, levels, cfg.solver, pool=pool, tol=cfg.tol, **dict(cfg.solver_options))

    def _barrier_model(self, scene: Scene) -> BarrierModel:
        """Barrier geometry of the in-range obstacles of ``scene`` (radii, zone scale) from the config."""
        cfg = self.config
        r_safe = barriers.safe_radius(scene.robot_radius, scene.obstacle_radius, cfg.margin)
        factor = barriers.radius_factor(cfg.barrier, cfg.distance_inflation)
        if factor != 1.0:
            r_safe = r_safe * factor  # ||p||^2 - s R^2 = ||p||^2 - (sqrt(s) R)^2
        if barriers.is_zone(cfg.barrier):
            scale = barriers.zone_scale(scene.obstacle_velocity, cfg.zone_variant, cfg.v_est)
        else:
            scale = np.zeros(scene.num_obstacles)  # Delta is not part of the distance and cone barriers
        return BarrierModel(cfg.barrier, r_safe, cfg.gamma, cfg.kappa, scale)

    @property
    def risk_policy(self) -> RiskPolicy:
        """The :class:`~safety_filter.risk_policy.RiskPolicy` of ``config.risk`` (frozen; one per config object)."""
        return _risk_policy(self.config)

    def _h_k_obstacle(self, scene: Scene) -> np.ndarray:
        """Obstacle positions (N, 2) [m] that h_k is evaluated against (``h_k_obstacle``, ``h_k_center``)."""
        cfg = self.config
        if cfg.h_k_obstacle == "current":
            return scene.obstacle_position
        if cfg.h_k_center == "nominal":
            return scene.obstacle_position + self.dynamics.dt * scene.obstacle_velocity
        return scene.predicted_next

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis bounds ``(lower, upper)`` on u at ``velocity`` [m/s], each of its shape ((2,), or a batch's (B, 2)).

        The robot model's box (:meth:`LinearDynamics.control_box`), tightened by the velocity DCBF when
        ``velocity_bound="dcbf"``. The DCBF (double integrator only) keeps ``h = max_speed -+ v_i`` with
        ``h_{k+1} >= (1 - g) h_k``, ``g = velocity_gamma``, i.e.
        ``-g (max_speed + v_i) / dt <= u_i <= g (max_speed - v_i) / dt``. Where that interval misses the
        input bounds, the box is the input bound nearest to it (a point).
        """
        lo, hi = self.dynamics.control_box(velocity)
        cfg = self.config
        if cfg.velocity_bound != "dcbf" or self.dynamics.control != "acceleration":
            return lo, hi
        dyn = self.dynamics
        v = np.asarray(velocity, dtype=float)
        g = cfg.velocity_gamma / dyn.dt
        lo_v, hi_v = -g * (dyn.max_speed + v), g * (dyn.max_speed - v)
        accel = dyn.action_limit
        lo2 = np.clip(np.maximum(lo, lo_v), -accel, accel)
        hi2 = np.clip(np.minimum(hi, hi_v), -accel, accel)
        empty = lo2 > hi2
        if np.any(empty):  # |v_i| beyond max_speed: brake as hard as the input bound allows
            point = np.clip(np.where(hi_v < lo, lo, hi), -accel, accel)
            lo2, hi2 = np.where(empty, point, lo2), np.where(empty, point, hi2)
        return lo2, hi2

    def _fallback(
        self, problem: LinearizedProblem, levels: np.ndarray, pool: CutPool | None, scene: Scene,
        model: BarrierModel, obstacle_levels: np.ndarray,
    ) -> tuple[np.ndarray, float, int]:
        """Fallback control, the relaxation it needed, and the number of solves.

        ``levels`` are the rows' levels of ``problem``; ``obstacle_levels`` (N,) the declared ones.
        """
        kind = self.config.fallback
        lo, hi = problem.lower, problem.upper
        if kind in ("min_risk", "first_order"):  # "first_order": the cascade found nothing (see _execute)
            choice = fallback.min_risk(model, scene, self.dynamics, (lo, hi), problem.u_nominal, obstacle_levels,
                                       self.config.lookahead, self.config.fallback_grid,
                                       self.config.fallback_lookahead_mode or self.config.lookahead_mode)
            return choice.u, float(max(np.max(problem.violation(choice.u, levels)), 0.0)), 0
        if kind == "least_violating":
            try:
                res, shift = exact.least_violating(problem, levels, pool=pool, tol=self.config.tol)
                if np.all(np.isfinite(res.u)):
                    return np.clip(res.u, lo, hi), float(shift), 1
            except (FloatingPointError, ValueError):  # pragma: no cover - defensive
                pass
            kind = "brake"
        if kind == "brake":
            u = np.clip(self.dynamics.brake(scene.velocity), lo, hi)
        else:
            u = np.clip(problem.u_nominal, lo, hi)
        return u, float(max(np.max(problem.violation(u, levels)), 0.0)), 0

    def _restart_points(self, model, scene, maps, samples, weights, c, levels, lo, hi) -> list[np.ndarray]:
        """Controls of a grid over the box, best first by their true (nonlinear) constraint margin.

        The margin is ``min_i CVaR_{levels_i}(h_i(u)) - c_i``; at most ``linearization_restarts`` controls.
        """
        grid = control_grid(lo, hi, self.config.restart_grid)
        h = family_values(model, model.kind, 0.0, "closest", scene, maps, grid, samples)  # (G, N, L)
        cv = risk.cvar(h, np.broadcast_to(weights, h.shape), np.broadcast_to(levels, h.shape[:-1]))
        margins = np.min(cv - c, axis=1)
        order = np.argsort(-margins)[: self.config.linearization_restarts]
        return [grid[i] for i in order]

    def filter_batch(self, observations: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, BatchInfo]:
        """Filter a batch (leading axis B): ``(u_safe (B, 2), BatchInfo)``, equal to ``filter`` per env.

        With ``calibration`` each env's observation is calibrated first (its own state per env; see
        :meth:`filter`). See :func:`safety_filter.engines.filter_batch`.
        """
        if self.unicycle is not None:
            return self._unicycle_call(self._filter_batch_model, observations, u_nominal)
        return self._filter_batch_model(observations, u_nominal)

    def _filter_batch_model(self, observations: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, BatchInfo]:
        """:meth:`filter_batch` in the units of :attr:`dynamics`."""
        cal = self.calibrator(batched=True)
        step = None
        if cal is not None:
            observations, step = calibrate_observation(cal, observations, batched=True)
        u, info = engines.filter_batch(self, observations, u_nominal)
        ok = step is not None and step.radius.shape == info.in_range.shape
        info.extra["calibration_radius"] = step.radius if ok else np.full(info.in_range.shape, np.nan)
        info.extra["calibration_miss"] = step.miss if ok else np.full(info.in_range.shape, np.nan)
        info.extra["calibration_scored"] = np.isfinite(info.extra["calibration_miss"])
        if self.config.backup:
            return backup.apply_batch(self, observations, info), info
        b = u.shape[0]
        info.extra.update(backup_policy=np.full(b, -1, np.int64), backup_margin=np.zeros(b),
                          backup_replaced=np.zeros(b, bool))
        return u, info

    def _paper_step(
        self, scene: Scene, model: BarrierModel, u_nom: np.ndarray, u0: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> StepOutcome:
        """The paper's formulation (eq. opt3), steps 3-6 of the module docstring."""
        cfg = self.config
        run = _PaperSearch(self, scene, model, u_nom, lo, hi)
        problem, h_k, delta_k, bb = run.linearise(u0)
        if cfg.nonlinear_solve:
            run.nonlinear = NonlinearSolver(
                TrueConstraint(model, scene, run.maps, run.samples, run.weights, np.asarray(h_k, dtype=float),
                               np.asarray(u_nom, dtype=float), lo, hi, cfg.nonlinear_grid),
                self.solve, cfg.nonlinear_refine, cfg.tol,
            )
        run.fixed_levels = run.policy.fixed_levels(run.weights)  # None: searched per step
        result, beta_k, levels, pool = run.search(problem, bb)
        if not result.feasible and cfg.linearization_restarts and run.nonlinear is None:
            restarted = run.restarts(problem, bb)
            if restarted is not None:
                problem, result, beta_k, levels, pool, bb = restarted
        u, problem, result = run.finish(problem, result, levels, h_k)
        levels = np.asarray(levels, dtype=float)
        families = (ConstraintFamily("barrier", cfg.barrier, 0.0, "endpoint", levels, problem.c),)
        return StepOutcome(
            u=u, feasible=bool(result.feasible), status=result.status, beta_k=float(beta_k),
            levels=np.asarray(levels, dtype=float), row_levels=np.asarray(levels, dtype=float), bb=bb,
            families=families, problem=problem, pool=pool, num_solves=run.num_solves, h_k=h_k, delta_k=delta_k,
            samples=run.samples, weights=run.weights,
            cvar_lin=result.extras.get("cvar") if result.feasible else None,
        )

    def _sound_step(
        self, scene: Scene, model: BarrierModel, u_nom: np.ndarray, u0: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> StepOutcome:
        """The sound formulation (:mod:`safety_filter.sound`)."""
        return SoundStep(self.config, self.dynamics, scene, model, u_nom, (lo, hi), self.solve).run(u0)

    # ------------------------------------------------------------------ main
    def filter(self, observation: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
        """Filter one nominal control: calibrate the observation (with ``calibration``), then :meth:`step`.

        Args and Returns: as :meth:`step`; ``info.calibration_radius`` and ``info.calibration_miss`` report
        the calibration (:mod:`safety_filter.calibration`; NaN without it).

        A unicycle (:attr:`robot_model`): ``u_nominal`` and the returned control are ``(v, omega)``; the step
        runs on :meth:`Unicycle.point_observation` with the nominal mapped to ``q_dot``
        (:meth:`Unicycle.to_point`), and the safe ``q_dot`` maps back exactly (:meth:`Unicycle.to_unicycle`:
        inside the unicycle's box, so the env executes it unclipped). ``info.u_nominal`` / ``info.u_safe``
        are then ``(v, omega)``; every other field, the certificate included, is the point model's.
        """
        if self.unicycle is not None:
            return self._unicycle_call(self._filter_model, observation, u_nominal)
        return self._filter_model(observation, u_nominal)

    def _unicycle_call(self, run: Any, observation: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, Any]:
        """``run`` (:meth:`_filter_model` or :meth:`_filter_batch_model`) through the unicycle's point transform."""
        uni = self.unicycle
        point = uni.point_observation(observation)
        heading = np.asarray(observation["robot_heading"], dtype=float)[..., 0]
        u_nom = np.asarray(u_nominal, dtype=float)
        if u_nom.shape[-1:] != (2,):
            raise ValueError(f"u_nominal has shape {u_nom.shape}; expected (..., 2) as (v, omega)")
        u_q, info = run(point, uni.to_point(heading, u_nom))
        u = uni.to_unicycle(heading, u_q)
        info.u_nominal = u_nom.copy()
        info.u_safe = u.copy()
        return u, info

    def _filter_model(self, observation: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
        """:meth:`filter` in the units of :attr:`dynamics`."""
        cal = self.calibrator()
        step = None
        if cal is not None:
            observation, step = calibrate_observation(cal, observation, batched=False)
        u, info = self.step(observation, u_nominal)
        rows = info.in_range.shape
        if step is not None and step.radius.shape[1:] == rows:
            info.calibration_radius, info.calibration_miss = step.radius[0], step.miss[0]
            info.calibration_scored = np.isfinite(info.calibration_miss)
        else:  # not calibrated: NaN (the two rows of one block), nothing scored
            info.calibration_radius, info.calibration_miss = np.full((2, *rows), np.nan)
            info.calibration_scored = np.zeros(rows, dtype=bool)
        if self.config.backup:
            u = backup.apply(self, observation, info)
        return u, info

    def step(self, observation: dict[str, Any], u_nominal: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
        """Filter one nominal control on the observation as given: :meth:`prepare`, then the step on its engine.

        In the units of :attr:`dynamics` (for a unicycle, its point model: the observation of
        :meth:`Unicycle.point_observation` and a ``q_dot``; :meth:`filter` maps them).

        Args:
            observation: a ``CrowdNav-CVaR-v0`` observation dict (keys ``robot``, ``obstacles``,
                ``obstacle_mask``, ``prediction_samples``, ``prediction_weights``, optionally
                ``predicted_positions``), world frame, metres and m/s.
            u_nominal: nominal control, shape (2,), physical units (acceleration or velocity); per axis
                it is clipped to ``+-NOMINAL_BOUND`` first (this leaves ``clip(u_nominal, box)`` unchanged).

        Returns:
            ``(u_safe, info)``: ``u_safe`` shape (2,) float64, always finite and within the box.

        Raises:
            ValueError: NaN/inf or malformed input (the message names the key).
            InfeasibleError: nothing is feasible and ``on_infeasible="raise"``.
        """
        engine = engines.select(self.config)
        if engine.decide is None:
            u, info = self.decide_reference(self.prepare(observation, u_nominal))
        else:  # a batch of one on the compiled engine
            u, info = engines.step(self, engine, observation, u_nominal)
        if self.liveness is not None:
            self.liveness.notify(info.feasible)
        return u, info

    def prepare(self, observation: dict[str, Any], u_nominal: np.ndarray) -> StepModel:
        """Steps 1-2 of the module docstring: parse and validate, the box, the liveness bias, the barrier geometry.

        The barrier geometry is that of the in-range obstacles. Updates the liveness monitor (one call per
        step).

        Args and Raises: as :meth:`filter`.
        """
        t0 = time.perf_counter()
        # huge values overflow the solvers' arithmetic
        u_nom = _clip(nominal_array(u_nominal, (2,)), -NOMINAL_BOUND, NOMINAL_BOUND)
        scene = Scene.from_observation(observation, self.config.max_obstacles,
                                       kernels.module("parse").check_batch if kernels.use_compiled() else None)
        lo, hi = step_box(self.control_box(scene.velocity), observation)  # a unicycle's: its heading's box
        bias = np.zeros(2)
        if self.liveness is not None:
            goal = np.asarray(observation["robot"], dtype=float)[4:6]
            bias = self.nominal_change(self.liveness, scene.position, scene.velocity, goal, u_nom)
        u_target = u_nom + bias
        barrier = self._barrier_model(scene) if scene.num_obstacles else None
        u_clipped = _clip(u_nom, lo, hi)
        u0 = u_clipped if self.liveness is None else _clip(u_target, lo, hi)
        return StepModel(scene=scene, barrier=barrier, u_nominal=u_nom, u_target=u_target, u_clipped=u_clipped,
                         u0=u0, lower=lo, upper=hi, liveness_bias=bias, started=t0)

    def decide_reference(self, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
        """Steps 3-8 of the module docstring on a prepared step, on the reference (Python) engine.

        The formulation's search, the fallback where nothing is feasible, and the certification of the
        returned control.

        Raises:
            InfeasibleError: nothing is feasible and ``on_infeasible="raise"``.
        """
        if model.barrier is None:
            return model.u0, self.info_without_obstacles(model)
        step_fn = self._sound_step if self.config.formulation == "sound" else self._paper_step
        step = step_fn(model.scene, model.barrier, model.u_target, model.u0, model.lower, model.upper)
        done = self.execute(model, step)
        return done.u, self.step_info(model, step, done)

    def execute(self, model: StepModel, step: StepOutcome) -> Executed:
        """The control to return (the solution, or the fallback), clipped to the box."""
        if step.feasible:
            return Executed(np.clip(step.u, model.lower, model.upper), 0.0, 0, step.status)
        if self.config.on_infeasible == "raise":
            raise InfeasibleError(
                f"no control satisfies the CVaR barrier constraints of {model.scene.num_obstacles} obstacle(s) at "
                f"risk levels up to {float(np.max(step.levels)):.4g} (status {step.status!r})"
            )
        if self.config.fallback == "first_order":
            u = self._first_order_control(model)
            if u is not None:
                violation = float(max(np.max(step.problem.violation(u, step.row_levels)), 0.0))
                return Executed(u, violation, 0, FIRST_ORDER_STATUS)
        u, violation, extra = self._fallback(step.problem, step.row_levels, step.pool, model.scene, model.barrier,
                                             step.levels)
        return Executed(np.clip(u, model.lower, model.upper), violation, extra, step.status)

    def _first_order_control(self, model: StepModel) -> np.ndarray | None:
        """The ``fallback="first_order"`` cascade: the first-order sound step's certified control, or None.

        The same config with ``second_order=False`` (no liveness of its own: ``model`` already carries this
        step's bias) decides the prepared step (obstacles in range), on the compiled path where enabled (as a batch
        of one, :func:`~safety_filter.engines.model_input`).
        """
        child = self._per_config("first_order", lambda: SafetyFilter(dataclasses.replace(
            self.config, second_order=False, fallback="min_risk", on_infeasible="raise", liveness=False,
            recovery_hold=0.0), self.dynamics))
        engine = engines.select(child.config)
        try:
            u, info = (child.decide_reference(model) if engine.decide is None
                       else engines.decide_single(child, engine, engines.model_input(model), model.started))
        except InfeasibleError:
            return None
        return np.clip(u, model.lower, model.upper) if info.certified else None

    def info_without_obstacles(self, model: StepModel) -> FilterInfo:
        """The :class:`FilterInfo` of a step with nothing in range (the clipped nominal is returned)."""
        return empty_step_info(
            model.scene.num_rows, beta_k=float(self.risk_policy.default_beta), beta_bar_u=float(self.config.beta_u),
            feasible=True, intervened=bool(np.abs(model.u0 - model.u_clipped).max() > 1e-9),
            u_nominal=model.u_nominal, u_safe=model.u0.copy(), status="no_obstacles", num_solves=0,
            solve_time=time.perf_counter() - model.started, num_in_range=0, liveness_bias=model.liveness_bias,
            certified=True,  # nothing in range: no contact to predict
        )

    def step_info(self, model: StepModel, step: StepOutcome, done: Executed) -> FilterInfo:
        """Certify the returned control ``done.u`` and pack the step's :class:`FilterInfo`."""
        scene, barrier = model.scene, model.barrier
        u = done.u
        n = scene.num_obstacles
        cv = step.cvar_lin
        if cv is None or not np.array_equal(step.u, u):
            cv = step.problem.cvar(u, step.row_levels)
        cert = certify(barrier, step.families, scene, self.dynamics, u, step.samples, step.weights, step.levels,
                       self.config.certify_tol)
        full = scene.rows
        return FilterInfo(
            beta_k=float(step.beta_k),
            beta_bar_u=float(np.max(step.bb)),
            feasible=bool(step.feasible),
            intervened=bool(np.max(np.abs(u - model.u_clipped)) > 1e-9),
            u_nominal=model.u_nominal,
            u_safe=u.copy(),
            status=done.status,
            num_solves=step.num_solves + done.solves,
            solve_time=time.perf_counter() - model.started,
            num_in_range=n,
            in_range=scene.in_range,
            h_k=full(step.h_k),
            cvar=full(cv[:n]),
            delta=full(step.delta_k),
            r_safe=full(barrier.r_safe),
            levels=full(step.levels),
            beta_bar_u_per_obstacle=full(step.bb),
            violation=float(done.violation),
            certified=bool(cert.certified),
            fallback=not step.feasible,
            rhs=full(step.families[0].rhs),
            cvar_dist=full(cert.cvar_dist),
            cvar_true=full(cert.cvar_true),
            margin=full(np.min(np.stack(cert.margins), axis=0)),
            liveness_bias=model.liveness_bias,
            problem=step.problem,
        )


class _PaperSearch:
    """Steps 3-6 of the paper formulation on one prepared step: what its linearisations and searches share.

    ``num_solves`` counts the backend calls; ``nonlinear`` (set by the caller with ``nonlinear_solve``) solves
    each level's problem on the true barrier; ``fixed_levels`` are the policy's levels (None: searched).
    """

    def __init__(self, sf: SafetyFilter, scene: Scene, model: BarrierModel, u_nom: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray) -> None:
        cfg = sf.config
        self.sf, self.cfg, self.scene, self.model = sf, cfg, scene, model
        self.u_nom, self.lo, self.hi = u_nom, lo, hi
        self.obst_k = sf._h_k_obstacle(scene)
        self.maps = sf.dynamics.next_maps(scene.position, scene.velocity)
        self.policy = sf.risk_policy
        self.samples, self.weights = self.policy.samples(scene.samples, scene.weights)  # "mean": one atom
        self.derive = derives_beta_bar(cfg)
        self.num_solves = 0
        self.nonlinear: NonlinearSolver | None = None
        self.fixed_levels: np.ndarray | None = None

    def linearise(self, u_lin: np.ndarray) -> tuple[LinearizedProblem, np.ndarray, np.ndarray, np.ndarray]:
        """Problem linearised about ``u_lin``, h_k, Delta_k and beta_bar_u per obstacle at ``u_lin``."""
        cfg, n = self.cfg, self.scene.num_obstacles
        step = build_step(self.model, self.scene, self.maps, self.samples, self.weights, self.u_nom,
                          (self.lo, self.hi), u_lin, self.obst_k)
        bb = np.full(n, cfg.beta_u)
        if self.derive:
            bb = beta_bar_caps(cfg, step.h_dist_next, step.delta_next, step.delta_k, self.weights, self.model.r_safe)
        return step.problem, step.h_k, step.delta_k, bb

    def solve(self, problem: LinearizedProblem, levels: np.ndarray, pool: CutPool) -> SolveResult:
        """One risk level's problem: linearised (default) or on the true barrier (``nonlinear_solve``)."""
        return self.sf.solve(problem, levels, pool) if self.nonlinear is None else self.nonlinear(levels)

    def search(self, problem: LinearizedProblem, bb: np.ndarray) -> tuple[SolveResult, float, np.ndarray, CutPool]:
        """Solve ``problem`` under the risk policy with the per-obstacle caps ``bb``.

        Returns (result, beta_k, per-obstacle levels, cut pool).
        """
        cfg, policy = self.cfg, self.policy
        pool = CutPool(problem)
        if self.fixed_levels is not None:
            self.num_solves += 1
            beta = float(policy.reported_beta(self.fixed_levels))
            return self.solve(problem, self.fixed_levels, pool), beta, self.fixed_levels, pool
        beta_hi = float(np.max(bb))

        def oracle(beta: float) -> SolveResult:
            self.num_solves += 1
            return self.solve(problem, np.minimum(beta, bb), pool)

        found = adaptive.search(oracle, beta_hi, cfg)
        beta = found.beta if found.beta is not None else beta_hi
        return found.result, beta, np.minimum(beta, bb), pool

    def restarts(self, problem: LinearizedProblem, bb: np.ndarray) -> tuple | None:
        """Step 6: search again about the grid's best controls.

        Returns ``(problem, result, beta_k, levels, pool, bb)`` of the first feasible search, or None.
        """
        most_relaxed = self.fixed_levels if self.fixed_levels is not None else bb
        for u_lin in self.sf._restart_points(self.model, self.scene, self.maps, self.samples, self.weights,
                                             problem.c, most_relaxed, self.lo, self.hi):
            p2, _, _, bb2 = self.linearise(u_lin)  # h_k and Delta_k do not depend on u_lin
            r2, b2, l2, pool2 = self.search(p2, bb2)
            if r2.feasible:
                return p2, r2, b2, l2, pool2, bb2
        return None

    def finish(self, problem: LinearizedProblem, result: SolveResult, levels: np.ndarray,
               h_k: np.ndarray) -> tuple[np.ndarray | None, LinearizedProblem, SolveResult]:
        """The solution and its problem, re-linearised at the solution.

        With ``nonlinear_solve`` once, exactly there; else ``relinearize_iters`` times, keeping the last feasible
        solution. Returns ``(u, problem, result)`` (u None when ``result`` is infeasible).
        """
        if not result.feasible:
            return None, problem, result
        model, scene, box = self.model, self.scene, (self.lo, self.hi)
        u = result.u
        if self.nonlinear is not None:
            return u, linearize(model, scene, self.maps, self.samples, self.weights, h_k, self.u_nom, box, u), result
        for _ in range(self.cfg.relinearize_iters):
            p2 = linearize(model, scene, self.maps, self.samples, self.weights, h_k, self.u_nom, box, u)
            r2 = self.sf.solve(p2, levels, CutPool(p2))
            self.num_solves += 1
            if not r2.feasible:
                break
            u, problem, result = r2.u, p2, r2
        return u, problem, result


def _clip(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    """``np.clip(x, lo, hi)`` for finite arrays (the same values, without ``np.clip``'s overhead)."""
    return np.minimum(np.maximum(x, lo), hi)
