"""The interface every solver backend implements (see :mod:`safety_filter.solvers`).

A backend solves one :class:`~safety_filter.problem.LinearizedProblem` at given per-obstacle risk
levels and says whether its answer is conclusive: ``status`` "solved" (feasible, the CVaR
constraints hold at ``u``) or "infeasible" (proved), or one of :data:`INCONCLUSIVE` (the backend
stopped without a proof either way). Backends never call each other; escalation from an
inconclusive answer to a certifying backend is the dispatcher's job (:func:`safety_filter.solvers.solve`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..problem import LinearizedProblem
from .result import SolveResult

INCONCLUSIVE: frozenset[str] = frozenset({"inconclusive", "max_iterations"})
"""Statuses that prove nothing: the dispatcher escalates them to a certifying backend."""


@runtime_checkable
class Backend(Protocol):
    """One solver backend.

    Attributes:
        name: the name under which it is registered (``FilterConfig.solver``).
    """

    name: str

    def solve(
        self, problem: LinearizedProblem, levels: np.ndarray, pool: Any, tol: float, **options: Any
    ) -> SolveResult:
        """Solve ``problem`` at ``levels`` (shape (N,), each in (0, 1]).

        Args:
            problem: the linearised per-step problem.
            levels: risk level per obstacle, shape (N,).
            pool: backend-specific reusable state for this problem (the exact backend's
                :class:`~safety_filter.solvers.exact.CutPool`), or None.
            tol: constraint tolerance, scaled by ``1 + |c_i|``.
            **options: backend-specific options.
        """
        ...
