"""Search for the adaptive risk level (paper eq. beta_k).

``beta_k = min{beta in [beta_min, beta_bar_u] : the problem at beta is feasible}`` (``FilterConfig.beta_min``,
default 0: the paper's interval ``(0, beta_bar_u]``). Feasibility is monotone
in beta (CVaR is non-decreasing in beta, so a larger beta relaxes every constraint), which both
searches exploit; the oracle is called with one shared ``beta_k`` and maps it to per-obstacle levels
(see :mod:`safety_filter.filter`).

* :func:`search_grid` (the paper): the candidates ``beta_bar_u * j / B``, ``j = 1..B``. It tests the
  smallest candidate first (far from obstacles this is the answer, usually at the clipped nominal
  with no cut at all), then the largest (if that is infeasible, nothing is), then bisects the
  indices. Same answer as a linear scan, in at most ``2 + ceil(log2 B)`` solves.
* :func:`search_bisection`: the continuous version, to an absolute tolerance on beta.

The floor ``beta_min`` never overrides the cap: the search starts at ``min(beta_min, beta_hi)`` (``beta_hi =
max_i beta_bar_u,i``), so when every cap is below ``beta_min`` the search tests ``beta_hi`` alone, and an obstacle
whose ``beta_bar_u,i < beta_min`` keeps its cap (its level is ``min(beta_k, beta_bar_u,i)``).

With the exact backend the oracle shares one :class:`~safety_filter.solvers.CutPool`, so cuts
found at a feasible larger beta are reused at every smaller beta.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .solvers.result import SolveResult

if TYPE_CHECKING:
    from .config import FilterConfig

Oracle = Callable[[float], SolveResult]


@dataclass
class SearchResult:
    """Outcome of a search.

    Attributes:
        beta: the selected beta_k, or None when nothing up to the upper bound is feasible.
        result: the solve at ``beta`` (or the last infeasible one).
        num_solves: oracle calls.
    """

    beta: float | None
    result: SolveResult
    num_solves: int


def grid_candidates(beta_hi: float, num: int, beta_min: float = 0.0) -> np.ndarray:
    """``max(min(beta_min, beta_hi), beta_hi * j / num)``, ``j = 1..num``, ascending (``beta_min = 0``: the paper's)."""
    return np.maximum(min(beta_min, beta_hi), beta_hi * np.arange(1, num + 1) / num)


def search_grid(oracle: Oracle, candidates: np.ndarray) -> SearchResult:
    """Smallest feasible candidate (``candidates`` ascending)."""
    r = oracle(float(candidates[0]))
    if r.feasible:
        return SearchResult(float(candidates[0]), r, 1)
    if len(candidates) == 1:
        return SearchResult(None, r, 1)
    best = oracle(float(candidates[-1]))
    n = 2
    if not best.feasible:
        return SearchResult(None, best, n)
    lo, hi = 0, len(candidates) - 1  # lo infeasible, hi feasible
    while hi - lo > 1:
        mid = (lo + hi) // 2
        r = oracle(float(candidates[mid]))
        n += 1
        if r.feasible:
            hi, best = mid, r
        else:
            lo = mid
    return SearchResult(float(candidates[hi]), best, n)


def search_bisection(oracle: Oracle, beta_hi: float, tol: float, beta_min: float = 0.0) -> SearchResult:
    """Smallest feasible beta in ``[max(beta_min, tol), beta_hi]`` to within ``tol`` (the returned beta is feasible).

    The first level tried is ``min(max(beta_min, tol), beta_hi)``: ``beta_min = 0`` is the paper's ``(0, beta_hi]``.
    """
    first = min(max(beta_min, tol), beta_hi)
    r = oracle(first)
    if r.feasible:
        return SearchResult(first, r, 1)
    if first == beta_hi:
        return SearchResult(None, r, 1)
    best = oracle(beta_hi)
    n = 2
    if not best.feasible:
        return SearchResult(None, best, n)
    lo, hi = first, beta_hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        r = oracle(mid)
        n += 1
        if r.feasible:
            hi, best = mid, r
        else:
            lo = mid
    return SearchResult(hi, best, n)


def search(oracle: Oracle, beta_hi: float, cfg: FilterConfig) -> SearchResult:
    """The search of ``cfg.adaptive_search`` over ``[beta_min, beta_hi]`` (its grid or its bisection tolerance)."""
    if cfg.adaptive_search == "grid":
        return search_grid(oracle, grid_candidates(beta_hi, cfg.num_candidates, cfg.beta_min))
    return search_bisection(oracle, beta_hi, cfg.bisection_tol, cfg.beta_min)
