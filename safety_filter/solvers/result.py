"""The result every backend returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class SolveResult:
    """Outcome of one solve of a :class:`~safety_filter.problem.LinearizedProblem` at given risk levels.

    Attributes:
        u: the control, shape (2,); within the box; the clipped nominal where infeasible.
        feasible: True only where the backend established feasibility (the CVaR constraints of the
            linearised problem hold at ``u`` within the tolerance).
        status: "solved" | "infeasible" (proved, e.g. an empty cut polygon or a solver certificate)
            | "inconclusive" (the backend stopped without a proof either way) | "max_iterations".
        solver: backend name.
        iterations: cutting-plane rounds (exact) or solver iterations where known.
        num_cuts: cuts used (exact backend).
        max_violation: ``max_i (c_i - CVaR_i(u))`` of the linearised problem at ``u`` (<= tol if feasible).
        solve_time: wall time of the call [s].
        extras: backend-specific data.
    """

    u: np.ndarray
    feasible: bool
    status: str
    solver: str
    iterations: int = 0
    num_cuts: int = 0
    max_violation: float = 0.0
    solve_time: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)
