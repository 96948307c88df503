"""The sound formulation of the filter (``FilterConfig.formulation="sound"``, preset ``"Proposed (sound)"``).

Same idea as the paper -- the CVaR of a dynamic-zone barrier with the risk level ``beta_k`` adapted
per step and bounded by ``beta_bar_u`` -- with five changes that make ``feasible`` mean what it says:

1. **Forward-invariant chain.** The right-hand side at step k is ``(1 - gamma) h(x_k, o_k)`` against
   the CURRENT observed obstacle ``o_k``: exactly the quantity step k-1 bounded (in distribution, at
   its level), so ``{h >= 0}`` is chained from step to step. ``h_k_obstacle`` must be "current".
2. **Reaction through a look-ahead.** Every barrier is evaluated at the relative state after a
   look-ahead of ``T = FilterConfig.lookahead`` seconds at constant velocity from ``x_{k+1}``:
   ``p_rel^T = p_rel,k+1 + T v_rel,k+1`` (:mod:`safety_filter.certify`). Its gradient in the
   acceleration is ``dt (T + dt/2)`` instead of ``dt^2/2``, so the robot can react. ``T = 0`` is
   the plain next-state barrier.
3. **Explicit beta_u guarantee** (``explicit_guarantee``): the look-ahead DISTANCE barrier's
   condition ``CVaR_{beta_u}(h^D_T,k+1) >= (1 - gamma) h^D_T,k`` is imposed as its own constraint
   for every obstacle, not only derived through ``beta_bar_u``.
4. **Hard contact floor** (``contact_floor``): ``CVaR_{min(level_i, beta_u)}(h^D_{k+1}) >= 0``
   (no look-ahead), so a step whose own samples at the declared level predict contact is never
   accepted. The declared level of obstacle ``i`` is ``level_i = min(beta_k, beta_bar_u,i)``.
5. **Checked on the true barrier.** The distance families are convex in u (a convex quadratic of an
   affine map), so their linearisation is a global lower bound and the solution satisfies them
   exactly. The zone family is not convex: the returned control is checked on the true barrier
   (:func:`safety_filter.certify.certify`); if it fails, the problem is re-linearised about it and
   searched again (``refine_iters`` times), otherwise the step is reported infeasible.

All families are stacked into one :class:`~safety_filter.problem.LinearizedProblem` (3N rows), so
the exact 2-D solver and the adaptive search apply unchanged; feasibility stays monotone in
``beta_k`` (every level is non-decreasing in it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import adaptive, barriers, risk
from .certify import ConstraintFamily, certify, family_cvar, relative_next, relative_now
from .config import FilterConfig
from .dynamics import LinearDynamics
from .problem import BarrierModel, LinearizedProblem, Scene
from .solvers import CutPool, SolveResult

Solver = Callable[[LinearizedProblem, np.ndarray, CutPool | None], SolveResult]


@dataclass(frozen=True)
class FamilySpec:
    """A constraint family before its levels are fixed.

    Attributes:
        name: "barrier" | "guarantee" | "contact".
        kind: barrier function.
        horizon: look-ahead T [s].
        rhs: shape (N,).
        level_rule: how the family's levels follow beta_k: "adaptive" (``min(beta_k, bb_i)``),
            "beta_u" (fixed at beta_u) or "floor" (``min(adaptive level, beta_u)``).
    """

    name: str
    kind: str
    horizon: float
    rhs: np.ndarray
    level_rule: str


@dataclass(frozen=True)
class SoundOutcome:
    """Result of :func:`sound_step` (N in-range obstacles).

    Attributes:
        u: the control, shape (2,) (the solution, or None when nothing was feasible and certified).
        feasible: a control satisfying every family on the true barriers was found.
        status: solver status, "uncertified" when the zone family failed its true check after refinement.
        beta_k: selected (or largest tried) risk level.
        levels: declared per-obstacle level ``min(beta_k, bb_i)``, shape (N,).
        bb: ``beta_bar_u`` per obstacle at the last linearisation point, shape (N,).
        families: the constraints at the returned levels (the barrier family first).
        problem: the last stacked linearised problem.
        num_solves: backend calls.
        h_k: the barrier family at step k, shape (N,).
        delta_k: Delta_k of the barrier family (zeros for non-zone barriers), shape (N,).
    """

    u: np.ndarray | None
    feasible: bool
    status: str
    beta_k: float
    levels: np.ndarray
    bb: np.ndarray
    families: tuple[ConstraintFamily, ...]
    problem: LinearizedProblem
    num_solves: int
    h_k: np.ndarray
    delta_k: np.ndarray


def _linear_family(
    model: BarrierModel, kind: str, horizon: float, scene: Scene, dynamics: LinearDynamics,
    u_lin: np.ndarray, samples: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, barriers.BarrierEval]:
    """Barrier samples (N, L), their u-gradients (N, L, 2) and the raw evaluation at ``u_lin``."""
    _, bp, _, bv = dynamics.next_maps(scene.position, scene.velocity)
    p_rel, v_rel = relative_next(scene, dynamics, u_lin[None, :], samples, horizon)
    scale = np.asarray(model.scale if kind == "zone" else 0.0, dtype=float)
    ev = barriers.evaluate(kind, p_rel[0], v_rel[0], model.r_safe[:, None], model.kappa,
                           scale[:, None] if scale.ndim else scale)
    dp = bp + horizon * bv  # d p_rel^T / du
    grad = ev.dh_dp @ dp + ev.dh_dv @ bv
    return ev.h, grad, ev


class SoundStep:
    """One step of the sound formulation (see the module docstring).

    Args:
        config: the filter configuration (``formulation="sound"``).
        dynamics: the robot model.
        scene: the parsed observation (N >= 1 in-range obstacles).
        model: barrier geometry.
        u_nominal: nominal control, shape (2,).
        box: ``(lower, upper)`` control bounds, each shape (2,).
        solve: backend call ``solve(problem, levels, pool)``.
    """

    def __init__(
        self, config: FilterConfig, dynamics: LinearDynamics, scene: Scene, model: BarrierModel,
        u_nominal: np.ndarray, box: tuple[np.ndarray, np.ndarray], solve: Solver,
    ) -> None:
        self.cfg, self.dyn, self.scene, self.model = config, dynamics, scene, model
        self.u_nom, self.lo, self.hi, self._solve = u_nominal, box[0], box[1], solve
        self.samples, self.weights = scene.samples, scene.weights
        self.num_solves = 0
        n = scene.num_obstacles
        T = config.lookahead
        p_rel, v_rel = relative_now(scene, scene.obstacle_position, T)
        scale = model.scale if config.barrier == "zone" else 0.0
        ev = barriers.evaluate(config.barrier, p_rel, v_rel, model.r_safe, model.kappa, scale)
        self.h_k = np.asarray(ev.h, dtype=float)
        self.delta_k = np.zeros(n) if ev.delta is None else np.asarray(ev.delta, dtype=float)
        g1 = 1.0 - config.gamma
        specs = [FamilySpec("barrier", config.barrier, T, g1 * self.h_k, "adaptive")]
        if config.explicit_guarantee:
            hd_T = np.sum(p_rel**2, axis=-1) - model.r_safe**2
            specs.append(FamilySpec("guarantee", "distance", T, g1 * hd_T, "beta_u"))
        if config.contact_floor:
            specs.append(FamilySpec("contact", "distance", 0.0, np.zeros(n), "floor"))
        self.specs = tuple(specs)
        self.derive = config.risk == "adaptive" and config.barrier == "zone" and config.derive_beta_bar

    # ---------------------------------------------------------------- levels
    def _declared(self, beta: float, bb: np.ndarray) -> np.ndarray:
        if self.cfg.risk == "fixed":
            return np.full(self.scene.num_obstacles, self.cfg.beta)
        return np.minimum(beta, bb)

    def families(self, beta: float, bb: np.ndarray) -> tuple[ConstraintFamily, ...]:
        """The constraints at shared level ``beta`` with per-obstacle caps ``bb``."""
        declared = self._declared(beta, bb)
        out = []
        for s in self.specs:
            if s.level_rule == "adaptive":
                lev = declared
            elif s.level_rule == "beta_u":
                lev = np.full_like(declared, self.cfg.beta_u)
            else:
                lev = np.minimum(declared, self.cfg.beta_u)
            out.append(ConstraintFamily(s.name, s.kind, s.horizon, lev, s.rhs))
        return tuple(out)

    # ---------------------------------------------------------------- linearisation
    def linearise(self, u_lin: np.ndarray) -> tuple[LinearizedProblem, np.ndarray]:
        """The stacked problem about ``u_lin`` and ``beta_bar_u`` per obstacle there."""
        a_rows, g_rows = [], []
        bb = np.full(self.scene.num_obstacles, self.cfg.beta_u)
        for s in self.specs:
            h, grad, ev = _linear_family(self.model, s.kind, s.horizon, self.scene, self.dyn, u_lin, self.samples)
            a_rows.append(h - grad[..., 0] * u_lin[0] - grad[..., 1] * u_lin[1])
            g_rows.append(grad)
            if s.name == "barrier" and self.derive:
                bb, _ = risk.beta_bar(ev.h_dist, ev.delta, self.delta_k, self.weights, self.model.r_safe,
                                      self.cfg.beta_u, self.cfg.gamma, self.cfg.beta_max, self.cfg.delta_tail)
                if self.cfg.beta_bar_scope == "shared":
                    bb = np.full_like(bb, np.max(bb))
        k = len(self.specs)
        problem = LinearizedProblem(
            u_nominal=np.asarray(self.u_nom, dtype=float), lower=self.lo, upper=self.hi,
            a=np.concatenate(a_rows), g=np.concatenate(g_rows), weights=np.tile(self.weights, (k, 1)),
            c=np.concatenate([s.rhs for s in self.specs]), u_lin=np.asarray(u_lin, dtype=float).copy(),
        )
        return problem, bb

    @staticmethod
    def stacked_levels(families: tuple[ConstraintFamily, ...]) -> np.ndarray:
        """Levels of the stacked problem's rows, shape (k N,)."""
        return np.concatenate([f.levels for f in families])

    # ---------------------------------------------------------------- search
    def search(self, problem: LinearizedProblem, bb: np.ndarray) -> tuple[SolveResult, float]:
        """Adaptive (or fixed) search on one linearisation: (result, beta_k)."""
        pool = CutPool(problem)

        def oracle(beta: float) -> SolveResult:
            self.num_solves += 1
            return self._solve(problem, self.stacked_levels(self.families(beta, bb)), pool)

        if self.cfg.risk == "fixed":
            return oracle(self.cfg.beta), self.cfg.beta
        beta_hi = float(np.max(bb))
        if self.cfg.adaptive_search == "grid":
            found = adaptive.search_grid(oracle, adaptive.grid_candidates(beta_hi, self.cfg.num_candidates))
        else:
            found = adaptive.search_bisection(oracle, beta_hi, self.cfg.bisection_tol)
        return found.result, (found.beta if found.beta is not None else beta_hi)

    def _certified(self, u: np.ndarray, beta: float, bb: np.ndarray) -> bool:
        fams = self.families(beta, bb)
        return certify(self.model, fams, self.scene, self.dyn, u, self.samples, self.weights,
                       fams[0].levels, self.cfg.certify_tol).certified

    def refine(self, u_lin: np.ndarray) -> tuple[SolveResult, float, np.ndarray, LinearizedProblem, bool]:
        """Search about ``u_lin``; while the solution fails the true check, re-linearise about it.

        Returns ``(result, beta_k, bb, problem, certified)`` of the last attempt.
        """
        problem, bb = self.linearise(u_lin)
        result, beta = self.search(problem, bb)
        for it in range(self.cfg.refine_iters + 1):
            if not result.feasible:
                return result, beta, bb, problem, False
            u = np.clip(result.u, self.lo, self.hi)
            if self._certified(u, beta, bb):
                return result, beta, bb, problem, True
            if it == self.cfg.refine_iters:
                break
            problem, bb = self.linearise(u)
            result, beta = self.search(problem, bb)
        return result, beta, bb, problem, False

    def restart_points(self, bb: np.ndarray) -> list[np.ndarray]:
        """Grid controls ranked by their true margin at the most relaxed levels, best first."""
        k = self.cfg.restart_grid
        gx, gy = np.meshgrid(np.linspace(self.lo[0], self.hi[0], k), np.linspace(self.lo[1], self.hi[1], k))
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        beta_hi = 1.0 if self.cfg.risk == "fixed" else float(np.max(bb))
        margin = np.full(grid.shape[0], np.inf)
        for fam in self.families(beta_hi, bb):
            cv = family_cvar(self.model, fam, self.scene, self.dyn, grid, self.samples, self.weights)
            margin = np.minimum(margin, np.min(cv - fam.rhs, axis=1))
        order = np.argsort(-margin, kind="stable")[: self.cfg.linearization_restarts]
        return [grid[i] for i in order]

    def run(self, u0: np.ndarray) -> SoundOutcome:
        """Search about ``u0``, then about the restart points; the first certified solution wins."""
        result, beta, bb, problem, ok = self.refine(u0)
        status = result.status if not result.feasible else "uncertified"
        if not ok and self.cfg.linearization_restarts:
            for u_lin in self.restart_points(bb):
                r2, b2, bb2, p2, ok2 = self.refine(u_lin)
                if ok2:
                    result, beta, bb, problem, ok = r2, b2, bb2, p2, True
                    break
        if ok:
            status = result.status
        fams = self.families(beta, bb)
        u = np.clip(result.u, self.lo, self.hi) if ok else None
        return SoundOutcome(
            u=u, feasible=ok, status=status, beta_k=float(beta), levels=fams[0].levels.copy(), bb=bb,
            families=fams, problem=problem, num_solves=self.num_solves, h_k=self.h_k, delta_k=self.delta_k,
        )
