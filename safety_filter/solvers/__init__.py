"""Backends for the linearised per-step problem, all behind one signature.

``solve(problem, beta, solver="exact", **kwargs) -> SolveResult``:

* ``"exact"`` (default, :mod:`.exact`): cutting planes + exact 2-D projection on u alone; exact
  feasibility decisions, cuts reusable across risk levels through a :class:`CutPool`.
* any qpsolvers name (``"piqp"``, ``"clarabel"``, ``"osqp"``, ...; :mod:`.qp`): the epigraph QP with
  the paper's zeta and eta variables.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SolverNotFound
from ..problem import LinearizedProblem
from . import exact, qp
from .exact import CutPool, least_violating, project_polygon
from .result import SolveResult


def available_solvers() -> list[str]:
    """``["exact", *installed qpsolvers backends]``."""
    return ["exact", *qp.available_qp_solvers()]


def solve(problem: LinearizedProblem, beta: np.ndarray | float, solver: str = "exact", **kwargs: Any) -> SolveResult:
    """Solve ``problem`` at risk level(s) ``beta`` with backend ``solver`` (see the module docstring)."""
    if solver == "exact":
        return exact.solve(problem, beta, **kwargs)
    if solver not in qp.available_qp_solvers():
        raise SolverNotFound(f"solver = {solver!r} is not available; choose one of {available_solvers()}")
    return qp.solve(problem, beta, solver=solver, **kwargs)


__all__ = ["CutPool", "SolveResult", "available_solvers", "least_violating", "project_polygon", "solve"]
