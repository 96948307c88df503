"""Any qpsolvers backend on the epigraph form of the problem (paper eq. opt3).

Variables ``x = [u (2), zeta (N), eta (N L)]`` (``zeta_i``, ``eta_ij`` as in the paper)::

    min  ||u - u_nominal||^2  =  1/2 x^T P x + q^T x + const,   P = diag(2, 2, 0, ..., 0),  q = [-2 u_nominal, 0]
    s.t. -g_ij . u - zeta_i - eta_ij <= a_ij                     (eta_ij >= -h_ij(u) - zeta_i)
         zeta_i + (1 / b_i) sum_j p_ij eta_ij <= -c_i            (CVaR_{b_i}(h_i) >= c_i)
         lower <= u <= upper,  eta >= 0,  zeta free.

The Hessian is singular (zero on zeta and eta), which rules out quadprog. Matrices are built as
``scipy.sparse`` CSC. **Feasibility** is reported only when the backend returns a solution whose
exact CVaR constraints hold within ``accept_tol``; "infeasible" only with the backend's own primal
infeasibility certificate. Anything else (iteration limit, "solved inaccurate", a solution that
violates the constraints) is "inconclusive" and is never taken as a proof of infeasibility: the
dispatcher (:func:`safety_filter.solvers.solve`) then takes the decision from a certifying backend.

OSQP defaults are tightened (``eps_abs = eps_rel = 1e-7``, ``polishing=True``,
``max_iter=20000``) because at its own defaults it violates the CVaR constraint by up to 3e-2;
its C-level "Polishing not needed" message is silenced.
**Warm start:** not used (each call builds a new problem).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import time
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..problem import LinearizedProblem
from .result import SolveResult

DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-7, "eps_rel": 1e-7, "polishing": True, "max_iter": 20000},
    "piqp": {"backend": "sparse"},
}


@contextlib.contextmanager
def _quiet_c_stdout() -> Iterator[None]:
    """Silence C-level stdout (OSQP prints "Polishing not needed ..." even with verbose=False)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):  # pragma: no cover - no real fd 1
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def available_qp_solvers() -> list[str]:
    """Names of the installed qpsolvers backends."""
    try:
        import qpsolvers
    except ImportError:  # pragma: no cover - qpsolvers is a dependency
        return []
    return list(qpsolvers.available_solvers)


def build_qp(problem: LinearizedProblem, levels: np.ndarray) -> dict[str, Any]:
    """The epigraph QP in qpsolvers form: dict with P, q, G, h, lb, ub (sparse CSC matrices)."""
    import scipy.sparse as sp

    n, L = problem.a.shape
    nx = 2 + n + n * L
    P = sp.csc_matrix((np.array([2.0, 2.0]), (np.array([0, 1]), np.array([0, 1]))), shape=(nx, nx))
    q = np.zeros(nx)
    q[:2] = -2.0 * problem.u_nominal
    rows1 = np.arange(n * L)
    obst = np.repeat(np.arange(n), L)
    g = problem.g.reshape(n * L, 2)
    r_u = np.concatenate([rows1, rows1])
    c_u = np.concatenate([np.zeros(n * L, dtype=int), np.ones(n * L, dtype=int)])
    v_u = np.concatenate([-g[:, 0], -g[:, 1]])
    r = [r_u, rows1, rows1]
    c = [c_u, 2 + obst, 2 + n + rows1]
    v = [v_u, -np.ones(n * L), -np.ones(n * L)]
    rows2 = n * L + np.arange(n)
    r += [rows2, n * L + obst]
    c += [2 + np.arange(n), 2 + n + rows1]
    v += [np.ones(n), (problem.weights / levels[:, None]).reshape(-1)]
    G = sp.csc_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))), shape=(n * L + n, nx))
    h = np.concatenate([problem.a.reshape(-1), -problem.c])
    lb = np.concatenate([problem.lower, np.full(n, -np.inf), np.zeros(n * L)])
    ub = np.concatenate([problem.upper, np.full(n, np.inf), np.full(n * L, np.inf)])
    return {"P": P, "q": q, "G": G, "h": h, "lb": lb, "ub": ub}


def _status_text(extras: dict[str, Any]) -> str:
    status = extras.get("status")
    if status is None and "info" in extras:
        info = extras["info"]
        status = getattr(info, "status", info)
    return re.sub(r"[^a-z]", "", str(status).lower())


def _certified_infeasible(extras: dict[str, Any]) -> bool:
    text = _status_text(extras)
    return "primalinfeasible" in text and "almost" not in text and "inaccurate" not in text


def solve(
    problem: LinearizedProblem,
    beta: np.ndarray | float,
    *,
    solver: str = "piqp",
    accept_tol: float = 1e-6,
    **options: Any,
) -> SolveResult:
    """Solve with qpsolvers backend ``solver`` (see the module docstring for the decision rule).

    Args:
        problem: the linearised problem.
        beta: risk level per obstacle (or one for all), in (0, 1].
        solver: a name in ``qpsolvers.available_solvers`` (checked by the dispatcher's registry).
        accept_tol: largest exact CVaR violation accepted from the backend's solution.
        options: backend options (override :data:`DEFAULT_OPTIONS`).

    Returns:
        status "solved", "infeasible" (certificate) or "inconclusive".
    """
    from qpsolvers import Problem, solve_problem

    t0 = time.perf_counter()
    levels = np.broadcast_to(np.asarray(beta, dtype=float), (problem.num_obstacles,))
    data = build_qp(problem, levels)
    opts = {**DEFAULT_OPTIONS.get(solver, {}), **options}
    quiet = _quiet_c_stdout() if solver == "osqp" else contextlib.nullcontext()
    with warnings.catch_warnings(), quiet:
        warnings.simplefilter("ignore")
        sol = solve_problem(Problem(**data), solver=solver, **opts)
    extras = dict(sol.extras or {})
    status = "inconclusive"
    u = np.clip(problem.u_nominal, problem.lower, problem.upper)
    viol = float("inf")
    if sol.found and sol.x is not None and np.all(np.isfinite(sol.x[:2])):
        u_qp = np.clip(sol.x[:2], problem.lower, problem.upper)
        viol = float(np.max(problem.violation(u_qp, levels)))
        if viol <= accept_tol * (1.0 + float(np.max(np.abs(problem.c)))):
            u, status = u_qp, "solved"
    elif _certified_infeasible(extras):
        status = "infeasible"
    extras["backend_status"] = _status_text(extras)
    return SolveResult(
        u=u, feasible=status == "solved", status=status, solver=solver,
        max_violation=viol, solve_time=time.perf_counter() - t0, extras=extras,
    )


class QPBackend:
    """One qpsolvers backend behind the :class:`~safety_filter.solvers.base.Backend` interface.

    Args:
        name: a name in ``qpsolvers.available_solvers``.
    """

    def __init__(self, name: str) -> None:
        self.name = name

    def solve(
        self, problem: LinearizedProblem, levels: np.ndarray, pool: Any, tol: float, **options: Any
    ) -> SolveResult:
        """:func:`solve` (``pool`` and ``tol`` are not used: acceptance is ``accept_tol``)."""
        return solve(problem, levels, solver=self.name, **options)
