"""The sound formulation of the filter (``FilterConfig.formulation="sound"``, preset ``"Proposed (sound)"``).

Same idea as the paper -- the CVaR of a dynamic-zone barrier with the risk level ``beta_k`` adapted
per step and bounded by ``beta_bar_u`` -- with five changes that make ``feasible`` mean what it says,
and a sixth that keeps the robot moving in dense crowds.
The preset uses the closing-speed zone (``barrier="closing_zone"``, :mod:`safety_filter.barriers`):
the paper's zone inflation jumps with the direction of a vanishing relative velocity, which under a
chained constraint can freeze a robot at rest beside obstacles. Measured alternatives and their
numbers: docs/PROTOCOL.md, section 2b.

1. **Forward-invariant chain.** The right-hand side at step k is ``(1 - gamma) h(x_k, o_k)`` against
   the CURRENT observed obstacle ``o_k``: exactly the quantity step k-1 bounded (in distribution, at
   its level), so ``{h >= 0}`` is chained from step to step. ``h_k_obstacle`` must be "current".
2. **Reaction through a look-ahead.** The barrier and guarantee families are evaluated at the
   relative position reached within a look-ahead of ``T = FilterConfig.lookahead`` seconds at
   constant relative velocity from ``x_{k+1}`` (:func:`safety_filter.barriers.lookahead`;
   ``lookahead_mode="closest"``: the point of closest approach within T, ``"endpoint"``:
   ``p_rel + T v_rel``). Its gradient in the acceleration is up to ``dt (T + dt/2)`` instead of
   ``dt^2/2``, so the robot can react. ``T = 0`` is the plain next-state barrier.
3. **Explicit beta_u guarantee** (``explicit_guarantee``): the look-ahead DISTANCE barrier's
   condition ``CVaR_{beta_u}(h^D_T,k+1) >= (1 - gamma) h^D_T,k`` is imposed as its own constraint
   for every obstacle, not only derived through ``beta_bar_u``.
4. **Hard contact floor** (``contact_floor``): ``CVaR_{min(level_i, beta_u)}(h^D_{k+1}) >= 0``
   (no look-ahead), so a step whose own samples at the declared level predict contact is never
   accepted. The declared level of obstacle ``i`` is ``level_i = min(beta_k, beta_bar_u,i)``.
5. **Checked on the true barrier.** The zone family and the closest-approach look-ahead are not
   convex in u (the contact floor and the endpoint distance families are: their linearisation is a
   global lower bound). Every solution is checked on the true barriers of every family
   (:func:`safety_filter.certify.certify`); if the check fails, the problem is re-linearised about it
   and searched again (``refine_iters`` times), otherwise the step is reported infeasible. A
   certified solution is then re-linearised about ``relinearize_iters`` times (each kept only if
   certified again), since a linearisation far from the solution over-restricts the control.

6. **Second-order condition** (``second_order``, the preset's default with ``second_order_gamma`` =
   gamma_2 = 0.15): the barrier and guarantee families become a second-order (two-step) discrete CBF,
   ``psi(x) = h(f0(x)) - (1 - gamma) h(x)`` with ``f0`` one drift step at constant velocity, imposing
   ``CVaR(psi(x_{k+1})) >= (1 - gamma_2) psi(x_k)`` (``psi(x_k)`` against the current obstacle, so the
   chain of 1. holds for psi): one sample's offset enters both terms of ``psi``, so the sample spread
   consumes far less of the decay budget than in ``h_{k+1} >= (1 - gamma) h_k``, which held the robot
   far from every obstacle of a dense crowd. The contact floor is unchanged. ``second_order=False`` is
   the first-order formulation.

Opt-in alternative (measured in docs/PROTOCOL.md, section 2b): ``lookahead_mode="braking"`` evaluates
every look-ahead barrier at the relative position pulled toward the obstacle by the robot's stopping
distance along the closing direction (the safe radius grown by ``s^2 / (2 a_b)``).

All families are stacked into one :class:`~safety_filter.problem.LinearizedProblem` (3N rows), so
the exact 2-D solver and the adaptive search apply unchanged; feasibility stays monotone in
``beta_k`` (every level is non-decreasing in it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import adaptive, barriers
from .certify import (
    ConstraintFamily,
    certify,
    distance_cvar,
    family_cvar,
    relative_next,
    relative_now,
    tolerance,
)
from .config import FilterConfig
from .dynamics import LinearDynamics
from .problem import BarrierModel, LinearizedProblem, Scene, control_grid
from .risk_policy import beta_bar_caps, derives_beta_bar
from .solvers import CutPool, SolveResult
from .step_model import StepOutcome

Solver = Callable[[LinearizedProblem, np.ndarray, CutPool | None], SolveResult]


@dataclass(frozen=True)
class FamilySpec:
    """A constraint family before its levels are fixed.

    Attributes:
        name: "barrier" | "guarantee" | "contact".
        kind: barrier function.
        horizon: look-ahead T [s].
        mode: look-ahead mode ("closest" | "endpoint" | "braking").
        rhs: shape (N,).
        level_rule: how the family's levels follow beta_k: "adaptive" (``min(beta_k, bb_i)``),
            "beta_u" (fixed at beta_u) or "floor" (``min(adaptive level, beta_u)``).
        shift: drift step [s] before the look-ahead (second-order families: dt).
        base_weight: second-order families: ``1 - gamma``, the value is ``h(shift) - base_weight h(0)``.
    """

    name: str
    kind: str
    horizon: float
    mode: str
    rhs: np.ndarray
    level_rule: str
    shift: float = 0.0
    base_weight: float = 0.0


@dataclass(frozen=True)
class Attempt:
    """One linearise-search-check attempt.

    Holds the certified control ``u`` (shape (2,), None if none), its ``beta`` (beta_k), the
    ``beta_bar_u`` caps ``bb`` (shape (N,)), the last problem and the status.
    """

    u: np.ndarray | None
    beta: float
    bb: np.ndarray
    problem: LinearizedProblem
    status: str


def _linear_family(
    model: BarrierModel, spec: FamilySpec, p_la: np.ndarray, dpla_du: np.ndarray, v_rel: np.ndarray, bv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Barrier samples (N, L), their u-gradients (N, L, 2), and (zone kinds) h^D and Delta (N, L).

    Args:
        model: barrier geometry.
        spec: the family.
        p_la: relative positions after the family's look-ahead, shape (N, L, 2).
        dpla_du: their Jacobian in u, shape (N, L, 2, 2).
        v_rel: relative velocities at k+1, shape (N, L, 2).
        bv: ``d v_{k+1} / du``, shape (2, 2).
    """
    px, py = p_la[..., 0], p_la[..., 1]
    r2 = model.r_safe[:, None] ** 2
    if spec.kind == "distance":
        hpx, hpy = 2.0 * px, 2.0 * py
        h = px * px + py * py - r2
        hvx = hvy = None
        hd = delta = None
    else:
        scale = np.asarray(model.scale if barriers.is_zone(spec.kind) else 0.0, dtype=float)
        h, hpx, hpy, hvx, hvy, hd, delta = barriers.evaluate_xy(
            spec.kind, px, py, v_rel[..., 0], v_rel[..., 1], model.r_safe[:, None], model.kappa,
            scale[:, None] if scale.ndim else scale,
        )
    return h, barriers.chain_rule(hpx, hpy, hvx, hvy, dpla_du, bv), hd, delta


def _compose(jac: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """``jac @ mat`` for a stack of 2 x 2 Jacobians (..., 2, 2) and one 2 x 2 matrix, by components."""
    out = np.empty_like(jac)
    for i in range(2):
        for j in range(2):
            out[..., i, j] = jac[..., i, 0] * mat[0, j] + jac[..., i, 1] * mat[1, j]
    return out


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
        T, mode = config.lookahead, config.lookahead_mode
        p_rel, v_rel = relative_now(scene, scene.obstacle_position, T, mode)
        scale = model.scale if barriers.is_zone(config.barrier) else 0.0
        ev = barriers.evaluate(config.barrier, p_rel, v_rel, model.r_safe, model.kappa, scale)
        self.h_k = np.asarray(ev.h, dtype=float)
        self.delta_k = np.zeros(n) if ev.delta is None else np.asarray(ev.delta, dtype=float)
        g1 = 1.0 - config.gamma
        hd_T = np.sum(p_rel**2, axis=-1) - model.r_safe**2
        if config.second_order:
            specs = self._second_order_specs(hd_T)
        else:
            specs = [FamilySpec("barrier", config.barrier, T, mode, g1 * self.h_k, "adaptive")]
            if config.explicit_guarantee:
                specs.append(FamilySpec("guarantee", "distance", T, mode, g1 * hd_T, "beta_u"))
        if config.contact_floor:
            specs.append(FamilySpec("contact", "distance", 0.0, mode, np.zeros(n), "floor"))
        self.specs = tuple(specs)
        self.derive = derives_beta_bar(config)

    def _second_order_specs(self, hd_now: np.ndarray) -> list[FamilySpec]:
        """Second-order barrier (and guarantee) families: ``psi`` at step k as right-hand side.

        Args:
            hd_now: the look-ahead distance barrier at step k, shape (N,) [m^2].
        """
        cfg, scene, model = self.cfg, self.scene, self.model
        dt, T, mode = float(self.dyn.dt), cfg.lookahead, cfg.lookahead_mode
        w, g2 = 1.0 - cfg.gamma, 1.0 - cfg.second_order_gamma
        v_rel = scene.velocity - scene.obstacle_velocity
        p_drift = barriers.lookahead_position(scene.position - scene.obstacle_position + dt * v_rel, v_rel, T, mode)
        scale = model.scale if barriers.is_zone(cfg.barrier) else 0.0
        h_drift = np.asarray(barriers.evaluate(cfg.barrier, p_drift, v_rel, model.r_safe, model.kappa, scale).h)
        specs = [FamilySpec("barrier", cfg.barrier, T, mode, g2 * (h_drift - w * self.h_k), "adaptive", dt, w)]
        if cfg.explicit_guarantee:
            hd_drift = np.sum(p_drift**2, axis=-1) - model.r_safe**2
            specs.append(FamilySpec("guarantee", "distance", T, mode, g2 * (hd_drift - w * hd_now), "beta_u", dt, w))
        return specs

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
            out.append(ConstraintFamily(s.name, s.kind, s.horizon, s.mode, lev, s.rhs, s.shift, s.base_weight))
        return tuple(out)

    # ---------------------------------------------------------------- linearisation
    def linearise(self, u_lin: np.ndarray, with_bb: bool = True) -> tuple[LinearizedProblem, np.ndarray]:
        """The stacked problem about ``u_lin`` and ``beta_bar_u`` per obstacle there, shape (N,).

        ``beta_bar_u`` is ``beta_u`` for every obstacle when ``with_bb`` is False (the caller does
        not need it).
        """
        a_rows, g_rows = [], []
        bb = np.full(self.scene.num_obstacles, self.cfg.beta_u)
        maps = self.dyn.next_maps(self.scene.position, self.scene.velocity)
        _, bp, _, bv = maps
        p_rel, v_rel = relative_next(self.scene, maps, u_lin[None, :], self.samples)
        p_rel, v_rel = p_rel[0], np.broadcast_to(v_rel[0], p_rel[0].shape)
        cache: dict[tuple[float, str, float], tuple[np.ndarray, np.ndarray]] = {}

        def ahead(horizon: float, mode: str, shift: float) -> tuple[np.ndarray, np.ndarray]:
            """The relative position after a drift of ``shift`` s and the look-ahead, and its u-Jacobian."""
            key = (horizon, mode, shift)
            if key not in cache:
                p_la, jp, jv = barriers.lookahead(p_rel + shift * v_rel, v_rel, horizon, mode)
                cache[key] = (p_la, _compose(jp, bp + shift * bv) + _compose(jv, bv))
            return cache[key]

        for s in self.specs:
            h, grad, hd, delta = _linear_family(self.model, s, *ahead(s.horizon, s.mode, s.shift), v_rel, bv)
            if s.base_weight:  # second order: h(shift) - w h(0); beta_bar from the barrier at x_{k+1}
                h0, grad0, hd, delta = _linear_family(self.model, s, *ahead(s.horizon, s.mode, 0.0), v_rel, bv)
                h, grad = h - s.base_weight * h0, grad - s.base_weight * grad0
            a_rows.append(h - grad[..., 0] * u_lin[0] - grad[..., 1] * u_lin[1])
            g_rows.append(grad)
            if s.name == "barrier" and self.derive and with_bb:
                bb = beta_bar_caps(self.cfg, hd, delta, self.delta_k, self.weights, self.model.r_safe)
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
        found = adaptive.search(oracle, beta_hi, self.cfg)
        return found.result, (found.beta if found.beta is not None else beta_hi)

    def _certified(self, u: np.ndarray, beta: float, bb: np.ndarray) -> bool:
        fams = self.families(beta, bb)
        return certify(self.model, fams, self.scene, self.dyn, u, self.samples, self.weights,
                       fams[0].levels, self.cfg.certify_tol).certified

    def _holds(self, problem: LinearizedProblem, u: np.ndarray, levels: np.ndarray, declared: np.ndarray) -> bool:
        """The true check at ``u`` from ``problem`` linearised ABOUT ``u``.

        There its samples equal the true barrier values: every stacked row holds, and no contact
        at the declared levels.
        """
        ok = bool(np.all(problem.cvar(u, levels) >= problem.c - tolerance(problem.c, self.cfg.certify_tol)))
        if ok and not self.cfg.contact_floor:  # else implied by the contact rows (at levels <= declared)
            cd = distance_cvar(self.model, self.scene, self.dyn, u[None, :], self.samples, self.weights, declared)
            ok = bool(np.all(cd >= -self.cfg.certify_tol))
        return ok

    def refine(self, u_lin: np.ndarray) -> Attempt:
        """Search about ``u_lin``; while the solution fails the true check, re-linearise about it."""
        problem, bb = self.linearise(u_lin)
        result, beta = self.search(problem, bb)
        for it in range(self.cfg.refine_iters + 1):
            if not result.feasible:
                return Attempt(None, beta, bb, problem, result.status)
            u = np.clip(result.u, self.lo, self.hi)
            fams = self.families(beta, bb)
            levels = self.stacked_levels(fams)
            p_at, _ = self.linearise(u, with_bb=False)
            if self._holds(p_at, u, levels, fams[0].levels):
                return self.polish(u, beta, bb, levels, fams[0].levels, p_at, result.status)
            if it == self.cfg.refine_iters:
                break
            problem, bb = self.linearise(u) if self.derive else (p_at, bb)
            result, beta = self.search(problem, bb)
        return Attempt(None, beta, bb, problem, "uncertified")

    def polish(
        self, u: np.ndarray, beta: float, bb: np.ndarray, levels: np.ndarray, declared: np.ndarray,
        p_at: LinearizedProblem, status: str,
    ) -> Attempt:
        """Re-solve about a certified solution ``relinearize_iters`` times at its levels.

        A linearisation far from the solution under-estimates the convex families and
        over-restricts the control; keep the last solution that passes the true check. ``p_at`` is
        linearised about ``u``.
        """
        target = np.clip(self.u_nom, self.lo, self.hi)
        for _ in range(self.cfg.relinearize_iters):
            if float(np.max(np.abs(u - target))) < 1e-9:
                break  # the nominal itself: nothing to gain
            self.num_solves += 1
            r2 = self._solve(p_at, levels, CutPool(p_at))
            if not r2.feasible:
                break
            u2 = np.clip(r2.u, self.lo, self.hi)
            p2, _ = self.linearise(u2, with_bb=False)
            if not self._holds(p2, u2, levels, declared):
                break
            moved = float(np.max(np.abs(u2 - u)))
            u, p_at = u2, p2
            if moved < 1e-6:
                break
        return Attempt(u, beta, bb, p_at, status)

    def grid_margins(self, bb: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """True margins of a ``restart_grid`` x ``restart_grid`` grid of controls over the box.

        Returns the controls, their margin ``min`` over families and obstacles of
        ``CVaR - rhs - tol`` at the most relaxed levels, and that level: shapes (G, 2), (G,),
        scalar.
        """
        grid = control_grid(self.lo, self.hi, self.cfg.restart_grid)
        beta_hi = self.cfg.beta if self.cfg.risk == "fixed" else float(np.max(bb))
        fams = self.families(beta_hi, bb)
        margin = np.full(grid.shape[0], np.inf)
        for fam in fams:
            cv = family_cvar(self.model, fam, self.scene, self.dyn, grid, self.samples, self.weights)
            margin = np.minimum(margin, np.min(cv - fam.rhs + tolerance(fam.rhs, self.cfg.certify_tol), axis=1))
        declared = fams[0].levels
        contact = distance_cvar(self.model, self.scene, self.dyn, grid, self.samples, self.weights, declared)
        margin = np.minimum(margin, np.min(contact + self.cfg.certify_tol, axis=1))
        return grid, margin, beta_hi

    def run(self, u0: np.ndarray) -> StepOutcome:
        """Search about ``u0``, then about the restart points; the first certified solution wins.

        If no linearisation yields a certified solution, the grid control closest to the nominal
        whose true margin is non-negative at the most relaxed levels is returned (status "grid"):
        the zone barrier's Delta changes abruptly with the direction of a small relative velocity,
        where a linearisation can miss a control as simple as "keep still".
        """
        att = self.refine(u0)
        if att.u is None:
            grid, margin, beta_hi = self.grid_margins(att.bb)
            order = np.argsort(-margin, kind="stable")[: self.cfg.linearization_restarts]
            for u_lin in grid[order]:
                att2 = self.refine(u_lin)
                if att2.u is not None:
                    att = att2
                    break
            if att.u is None and np.any(margin >= 0.0):
                good = np.flatnonzero(margin >= 0.0)
                target = np.clip(self.u_nom, self.lo, self.hi)
                pick = grid[good[np.argmin(np.sum((grid[good] - target) ** 2, axis=1))]]
                if self._certified(pick, beta_hi, att.bb):
                    att = Attempt(pick, beta_hi, att.bb, att.problem, "grid")
        return self.outcome(att.u, att.status, att.beta, att.bb, att.problem, self.num_solves)

    def outcome(self, u: np.ndarray | None, status: str, beta: float, bb: np.ndarray, problem: LinearizedProblem,
                num_solves: int) -> StepOutcome:
        """The step's :class:`~safety_filter.step_model.StepOutcome` at level ``beta`` and caps ``bb`` (N,).

        ``u``: the control (None: nothing feasible and certified); the families at those levels; ``problem``: the
        last stacked problem.
        """
        fams = self.families(beta, bb)
        return StepOutcome(
            u=u, feasible=u is not None, status=status, beta_k=float(beta), levels=fams[0].levels.copy(),
            row_levels=self.stacked_levels(fams), bb=bb, families=fams, problem=problem, pool=None,
            num_solves=num_solves, h_k=self.h_k, delta_k=self.delta_k, samples=self.scene.samples,
            weights=self.scene.weights, cvar_lin=None,
        )
