"""Solvers of the linearised per-step problem: one interface, one registry, one dispatcher.

``solve(problem, beta, solver="exact", **options) -> SolveResult`` is the only entry point the
filter uses:

* ``"exact"`` (default, :mod:`.exact`): cutting planes + exact 2-D projection on u alone; exact
  feasibility decisions, cuts reusable across risk levels through a :class:`CutPool`; compiled with
  numba unless disabled (:mod:`safety_filter.kernels`).
* any qpsolvers name (``"piqp"``, ``"clarabel"``, ``"osqp"``, ...; :mod:`.qp`): the epigraph QP with
  the paper's zeta and eta variables.

Every backend implements :class:`~.base.Backend` and is looked up in :mod:`.registry`; backends never
import each other. The dispatcher owns escalation: an inconclusive answer (:data:`~.base.INCONCLUSIVE`:
an iteration limit, an inaccurate QP solution) is handed to the next certifying backend
(:data:`~.registry.CERTIFIERS`), whose result carries ``extras["escalated_from"]``. It raises the only
:class:`~safety_filter.errors.SolverNotFound`, and re-raises any unexpected backend exception as
:class:`~safety_filter.errors.SolverError`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SafetyFilterError, SolverError
from ..problem import LinearizedProblem
from .base import INCONCLUSIVE, Backend
from .exact import CutPool, least_violating, project_polygon
from .registry import (
    CERTIFIERS,
    available_solvers,
    certifiers_for,
    get_backend,
    register,
    unregister,
)
from .result import SolveResult


def _levels(problem: LinearizedProblem, beta: np.ndarray | float) -> np.ndarray:
    levels = np.asarray(beta, dtype=float)
    if levels.shape != (problem.num_obstacles,):
        levels = np.broadcast_to(levels, (problem.num_obstacles,))
    if not ((levels > 0).all() and (levels <= 1).all()):
        raise ValueError(f"beta = {beta!r} is not allowed; risk levels must lie in (0, 1]")
    return levels


def _run(backend: Backend, problem: LinearizedProblem, levels: np.ndarray, pool: Any, tol: float,
         options: dict[str, Any]) -> SolveResult:
    try:
        return backend.solve(problem, levels, pool, tol, **options)
    except SafetyFilterError:
        raise
    except Exception as err:  # a backend's own failure becomes a project error
        raise SolverError(f"solver backend {backend.name!r} failed: {type(err).__name__}: {err}") from err


def solve(
    problem: LinearizedProblem,
    beta: np.ndarray | float,
    solver: str = "exact",
    *,
    pool: CutPool | None = None,
    tol: float = 1e-9,
    escalate: bool = True,
    **options: Any,
) -> SolveResult:
    """Solve ``problem`` at risk level(s) ``beta`` with backend ``solver`` (see the module docstring).

    Args:
        problem: the linearised problem.
        beta: risk level per obstacle (shape (N,)) or one for all, each in (0, 1].
        solver: a name of :func:`available_solvers`.
        pool: the exact backend's cut pool for ``problem`` (shared across calls), or None.
        tol: constraint tolerance of the exact backend.
        escalate: hand an inconclusive answer to the next certifying backend.
        **options: options of ``solver`` only (not passed on when escalating).

    Raises:
        SolverNotFound: unknown or uninstalled ``solver``.
        SolverError: the backend raised an unexpected exception.
        ValueError: a risk level outside (0, 1].
    """
    backend = get_backend(solver)
    levels = _levels(problem, beta)
    result = _run(backend, problem, levels, pool, tol, options)
    if not escalate or result.status not in INCONCLUSIVE:
        return result
    for name in certifiers_for(solver):
        other = _run(get_backend(name), problem, levels, pool if name == "exact" else None, tol, {})
        if other.status not in INCONCLUSIVE:
            other.extras = {**other.extras, "escalated_from": solver, "backend_outcome": result.status}
            other.solve_time += result.solve_time
            return other
    return result


__all__ = [
    "CERTIFIERS",
    "INCONCLUSIVE",
    "Backend",
    "CutPool",
    "SolveResult",
    "available_solvers",
    "get_backend",
    "least_violating",
    "project_polygon",
    "register",
    "solve",
    "unregister",
]
