"""The per-step problem with the TRUE (nonlinear) barrier, solved on a grid and refined locally.

The paper's formulation linearises ``h_{k+1}`` in the control (:mod:`safety_filter.problem`); the
authors' code hands the nonlinear problem to IPOPT, whose "solved" is a local solver's word. With
``FilterConfig.nonlinear_solve=True`` each risk level's problem

    min_u ||u - u_nominal||^2   s.t.   lower <= u <= upper,   CVaR_{level_i}(h_i(x_{k+1}(u))) >= c_i  for every i

is solved on the true barrier instead:

1. if the clipped nominal control satisfies every true constraint it is the solution;
2. otherwise the true margin ``min_i CVaR_{level_i}(h_i(u)) - c_i`` is evaluated on a ``grid x grid``
   lattice over the control box (the barrier samples are evaluated and sorted once per step; each
   level only re-weights them), and the feasible lattice point nearest the nominal is the start;
3. local refinement, every accepted point re-checked on the true constraint: bisection on the
   segment toward the nominal, then linearisations about the current point solved exactly
   (:mod:`safety_filter.solvers`), each candidate accepted only if it is truly feasible and closer
   to the nominal (halved toward the current point up to ``HALVINGS`` times otherwise).

What it certifies: ``feasible=True`` means the returned control satisfies the TRUE constraints (checked
by evaluation at that control, never taken from a solver). ``infeasible`` means no lattice point and no
refinement candidate was feasible: a resolution statement, not a proof (the zone barrier's gradient is
unbounded where the relative velocity vanishes, so no Lipschitz bound turns the lattice into one).
Between lattice points the optimum is approximated to within the refinement's progress.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import risk
from .certify import family_values
from .problem import BarrierModel, LinearizedProblem, Scene, control_grid, linearize
from .solvers import CutPool, SolveResult

HALVINGS = 4
"""Times a rejected refinement candidate is halved toward the current point before giving up."""
SEGMENT_STEPS = 12
"""Bisection steps on the segment from the start point toward the nominal control."""

Solve = Callable[[LinearizedProblem, np.ndarray, CutPool | None], SolveResult]


@dataclass(frozen=True)
class TrueConstraint:
    """The true CVaR barrier constraints of one step; its lattice is evaluated on first use only.

    Attributes:
        model: barrier geometry. scene: the in-range obstacles. maps: next-state map ``(p0, Bp, v0, Bv)``.
        samples: (N, L, 2) [m]; weights: (N, L). h_k: barrier at step k, shape (N,).
        u_nominal: shape (2,). lower, upper: the control box, (2,) each. grid: lattice points per axis.
    """

    model: BarrierModel
    scene: Scene
    maps: tuple[np.ndarray, ...]
    samples: np.ndarray
    weights: np.ndarray
    h_k: np.ndarray
    u_nominal: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    grid: int

    @property
    def c(self) -> np.ndarray:
        """Right-hand sides ``(1 - gamma) h_k``, shape (N,)."""
        return (1.0 - self.model.gamma) * np.asarray(self.h_k, dtype=float)

    @functools.cached_property
    def points(self) -> np.ndarray:
        """The lattice controls, shape (G, 2), G = grid^2."""
        return control_grid(self.lower, self.upper, self.grid)

    @functools.cached_property
    def _lattice(self) -> tuple[np.ndarray, np.ndarray]:
        """Barrier samples at every lattice point sorted per obstacle, and their weights: (G, N, L) each."""
        h = family_values(self.model, self.model.kind, 0.0, "closest", self.scene, self.maps, self.points, self.samples)
        return risk.sort_samples(h, np.broadcast_to(self.weights, h.shape))

    def lattice_margins(self, levels: np.ndarray) -> np.ndarray:
        """``min_i CVaR_{levels_i}(h_i(u)) - c_i`` at every lattice point, shape (G,)."""
        return np.min(risk.cvar_sorted(*self._lattice, levels) - self.c, axis=-1)

    def margin(self, u: np.ndarray, levels: np.ndarray) -> float:
        """``min_i CVaR_{levels_i}(h_i(u)) - c_i`` of the true barrier at control ``u`` (2,)."""
        h = family_values(self.model, self.model.kind, 0.0, "closest", self.scene, self.maps, u, self.samples)[0]
        return float(np.min(risk.cvar(h, self.weights, levels) - self.c))


@dataclass
class NonlinearSolver:
    """Solves each risk level's true-barrier problem (see the module docstring).

    Attributes:
        constraint: the step's :class:`TrueConstraint`.
        solve: the linearised problem's solver (``SafetyFilter._solve``), used by the refinement.
        refine_iters: linearisations about the current point.
        tol: feasibility tolerance on the true margin [units of h].
    """

    constraint: TrueConstraint
    solve: Solve
    refine_iters: int = 3
    tol: float = 1e-9

    def _feasible(self, u: np.ndarray, levels: np.ndarray) -> bool:
        return self.constraint.margin(u, levels) >= -self.tol

    def __call__(self, levels: np.ndarray) -> SolveResult:
        """The true-barrier solution at per-obstacle ``levels`` (N,), or an infeasible result."""
        tc = self.constraint
        u0 = np.clip(tc.u_nominal, tc.lower, tc.upper)
        if self._feasible(u0, levels):
            return SolveResult(u=u0, feasible=True, status="solved", solver="nonlinear")
        margins = tc.lattice_margins(levels)
        ok = margins >= -self.tol
        if not ok.any():
            return SolveResult(u=u0, feasible=False, status="infeasible", solver="nonlinear",
                               max_violation=float(-np.max(margins)))
        dist = np.sum((tc.points - tc.u_nominal) ** 2, axis=1)
        start = tc.points[np.flatnonzero(ok)[np.argmin(dist[ok])]]
        u = self._segment(start, u0, levels)
        u = self._refine(u, levels)
        return SolveResult(u=u, feasible=True, status="solved", solver="nonlinear",
                           max_violation=float(-self.constraint.margin(u, levels)))

    def _segment(self, start: np.ndarray, target: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """The feasible point nearest ``target`` found by bisection on the segment from feasible ``start``."""
        lo_t, hi_t = 0.0, 1.0  # lo_t feasible; target (t = 1) is infeasible
        best = start
        for _ in range(SEGMENT_STEPS):
            t = 0.5 * (lo_t + hi_t)
            u = start + t * (target - start)
            if self._feasible(u, levels):
                lo_t, best = t, u
            else:
                hi_t = t
        return best

    def _refine(self, u: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Linearise about ``u``, solve exactly, accept truly feasible candidates closer to the nominal."""
        tc = self.constraint
        best, best_d = u, float(np.sum((u - tc.u_nominal) ** 2))
        for _ in range(self.refine_iters):
            problem = linearize(tc.model, tc.scene, tc.maps, tc.samples, tc.weights, tc.h_k, tc.u_nominal,
                                (tc.lower, tc.upper), best)
            result = self.solve(problem, levels, CutPool(problem))
            if not result.feasible:
                break
            step = np.clip(result.u, tc.lower, tc.upper) - best
            for _ in range(HALVINGS + 1):
                cand = best + step
                d = float(np.sum((cand - tc.u_nominal) ** 2))
                if d < best_d - 1e-12 and self._feasible(cand, levels):
                    best, best_d = cand, d
                    break
                step = 0.5 * step
            else:
                break
        return best
