"""Test suite for safety_filter.solvers: the exact 2-D solver and the qpsolvers backends."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from safety_filter import solvers
from safety_filter.errors import SolverNotFound
from safety_filter.problem import LinearizedProblem
from safety_filter.solvers import exact, qp
from safety_filter.synthetic import random_problem

SETTINGS = settings(max_examples=25, deadline=None)
seeds = st.integers(0, 2**32 - 1)
BACKENDS = ["piqp", "clarabel"]  # core dependencies: a missing one must fail, not skip


def _problem(seed: int, n: int | None = None, infeasible_share: float = 0.4, uniform: bool = True) -> LinearizedProblem:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 8)) if n is None else n
    rhs = 8.0 if rng.uniform() < infeasible_share else 0.3
    return random_problem(rng, n, int(rng.integers(1, 21)), rhs_scale=rhs, uniform_weights=uniform)


def _margin(problem: LinearizedProblem, beta) -> float:
    """Signed distance from the feasibility boundary: -s* (s* = least uniform violation), or the
    largest uniform slack (found by shifting the right-hand side up)."""
    _, s = exact.least_violating(problem, beta)
    if s > 0:
        return -s
    lo, hi = 0.0, 100.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if exact.solve(problem, beta, shift=-mid).feasible:
            lo = mid
        else:
            hi = mid
    return lo


@SETTINGS
@given(seed=seeds, beta=st.floats(0.02, 1.0), uniform=st.booleans())
def test_exact_feasible_means_constraints_hold_within_bounds(seed, beta, uniform):
    """Whenever the exact solver reports feasible, every CVaR constraint holds at u (1e-6) and u is in the box."""
    problem = _problem(seed, uniform=uniform)
    r = exact.solve(problem, beta)
    assert np.all(r.u >= problem.lower) and np.all(r.u <= problem.upper)
    assert np.all(np.isfinite(r.u))
    if r.feasible:
        assert np.all(problem.cvar(r.u, beta) >= problem.c - 1e-6)
    else:
        assert r.status == "infeasible"


@SETTINGS
@given(seed=seeds, beta=st.floats(0.02, 1.0))
def test_exact_solution_is_the_projection(seed, beta):
    """No feasible point of a fine grid (nor any random feasible point) is closer to u_nominal."""
    problem = _problem(seed, infeasible_share=0.0)
    r = exact.solve(problem, beta)
    assume(r.feasible)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(problem.lower, problem.upper, size=(4000, 2))
    ok = np.array([np.all(problem.cvar(p, beta) >= problem.c) for p in pts])
    d_best = np.linalg.norm(r.u - problem.u_nominal)
    if ok.any():
        assert d_best <= np.linalg.norm(pts[ok] - problem.u_nominal, axis=1).min() + 1e-9


@SETTINGS
@given(seed=seeds, b1=st.floats(0.02, 1.0), b2=st.floats(0.02, 1.0))
def test_feasibility_is_monotone_in_beta_and_cuts_are_reusable(seed, b1, b2):
    """Feasible at beta implies feasible at every larger beta; a shared CutPool does not change answers."""
    problem = _problem(seed, infeasible_share=0.6)
    lo, hi = min(b1, b2), max(b1, b2)
    r_lo, r_hi = exact.solve(problem, lo), exact.solve(problem, hi)
    if r_lo.feasible:
        assert r_hi.feasible
    pool = exact.CutPool(problem)
    for beta, fresh in ((hi, r_hi), (lo, r_lo), (hi, r_hi)):
        shared = exact.solve(problem, beta, pool=pool)
        assert shared.feasible == fresh.feasible
        if fresh.feasible:
            np.testing.assert_allclose(shared.u, fresh.u, atol=1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(seed=seeds, beta=st.floats(0.05, 1.0))
def test_exact_and_qp_backends_agree(backend, seed, beta):
    """Exact and qpsolvers backends agree on feasibility and on u (1e-4), feasible and infeasible cases."""
    problem = _problem(seed)
    assume(abs(_margin(problem, beta)) > 1e-3)  # away from the feasibility boundary
    r = exact.solve(problem, beta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = qp.solve(problem, beta, solver=backend)
    assert q.status in ("solved", "infeasible")
    assert q.feasible == r.feasible
    if r.feasible:
        np.testing.assert_allclose(q.u, r.u, atol=1e-4)


def test_qp_epigraph_encodes_the_cvar_constraint():
    """At the exact solution, the epigraph QP is feasible with zeta = -VaR and eta = (-h - zeta)_+."""
    problem = _problem(3, n=4, infeasible_share=0.0)
    levels = np.full(4, 0.3)
    r = exact.solve(problem, levels)
    assert r.feasible
    from safety_filter import risk

    data = qp.build_qp(problem, levels)
    h = problem.h(r.u)
    zeta = -risk.var(h, problem.weights, levels)
    eta = np.maximum(-h - zeta[:, None], 0.0)
    x = np.concatenate([r.u, zeta, eta.ravel()])
    assert np.all(data["G"] @ x <= data["h"] + 1e-9)
    assert np.all(x >= data["lb"] - 1e-12) and np.all(x <= data["ub"] + 1e-12)


def test_osqp_iteration_limit_is_not_a_proof_of_infeasibility():
    """An OSQP stop without a certificate is 'inconclusive'; the dispatcher escalates it to the exact solver."""
    if "osqp" not in qp.available_qp_solvers():
        pytest.skip("osqp not installed")
    problem = _problem(11, n=6, infeasible_share=0.0)
    r = exact.solve(problem, 0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = solvers.solve(problem, 0.2, "osqp", escalate=False, max_iter=3, polishing=False)
        checked = solvers.solve(problem, 0.2, "osqp", max_iter=3, polishing=False)
    assert raw.status == "inconclusive" and not raw.feasible
    assert checked.feasible == r.feasible and checked.solver == "exact"
    assert checked.extras["escalated_from"] == "osqp" and checked.extras["backend_outcome"] == "inconclusive"
    if r.feasible:
        np.testing.assert_allclose(checked.u, r.u, atol=1e-9)


def test_unknown_backend_is_rejected():
    """solve() names the available backends when the solver is unknown."""
    with pytest.raises(SolverNotFound, match="available"):
        solvers.solve(_problem(0, n=2), 0.5, solver="no-such-solver")


class _Broken:
    name = "broken"

    def solve(self, problem, levels, pool, tol, **options):
        raise ZeroDivisionError("boom")


class _Unsure:
    name = "unsure"

    def solve(self, problem, levels, pool, tol, **options):
        return solvers.SolveResult(u=np.zeros(2), feasible=False, status="inconclusive", solver="unsure")


def test_registry_backends_errors_and_escalation():
    """Registered backends are dispatched by name; a backend's exception becomes SolverError; an
    inconclusive answer is escalated to the exact solver (same decision as calling it directly)."""

    solvers.register(_Broken())
    solvers.register(_Unsure())
    try:
        _check_registered_backends()
    finally:
        solvers.unregister("broken")
        solvers.unregister("unsure")
    assert "broken" not in solvers.available_solvers()


def _check_registered_backends():
    from safety_filter.errors import SolverError

    assert {"exact", "broken", "unsure"} <= set(solvers.available_solvers())
    assert isinstance(solvers.get_backend("piqp"), solvers.Backend)
    problem = _problem(5, n=3, infeasible_share=0.0)
    with pytest.raises(SolverError, match="broken.*ZeroDivisionError") as err:
        solvers.solve(problem, 0.4, "broken")
    assert isinstance(err.value.__cause__, ZeroDivisionError)
    direct = exact.solve(problem, 0.4)
    escalated = solvers.solve(problem, 0.4, "unsure")
    assert escalated.solver == "exact" and escalated.extras["escalated_from"] == "unsure"
    assert escalated.status == direct.status
    np.testing.assert_allclose(escalated.u, direct.u, atol=1e-12)
    assert solvers.solve(problem, 0.4, "unsure", escalate=False).status == "inconclusive"
    with pytest.raises(ValueError, match="reserved"):
        solvers.register(type("Fake", (), {"name": "exact", "solve": _Unsure.solve})())


@SETTINGS
@given(seed=seeds)
def test_project_polygon_matches_brute_force(seed):
    """The exact 2-D projection equals a brute-force search over a dense grid (or reports emptiness)."""
    rng = np.random.default_rng(seed)
    m = int(rng.integers(0, 8))
    th = rng.uniform(0, 2 * np.pi, m)
    normals = np.stack([np.cos(th), np.sin(th)], axis=1)
    rhs = rng.uniform(-1.5, 2.0, m)
    lo, hi = np.array([-2.0, -1.0]), np.array([2.0, 1.5])
    target = rng.uniform(-4, 4, 2)
    u, ok = exact.project_polygon(target, lo, hi, normals, rhs)
    g = np.linspace(0, 1, 241)
    pts = np.stack(np.meshgrid(lo[0] + g * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1])), -1).reshape(-1, 2)
    inside = np.all(pts @ normals.T <= rhs + 1e-12, axis=1) if m else np.ones(len(pts), bool)
    if ok:
        assert np.all(normals @ u <= rhs + 1e-9) and np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        if inside.any():
            assert np.linalg.norm(u - target) <= np.linalg.norm(pts[inside] - target, axis=1).min() + 1e-9
    else:
        assert not inside.any()


@SETTINGS
@given(seed=seeds, beta=st.floats(0.05, 1.0))
def test_least_violating_minimises_the_largest_violation(seed, beta):
    """The fallback's relaxation s* is the minimum over the box of max_i (c_i - CVaR_i(u))."""
    problem = _problem(seed, n=3, infeasible_share=1.0)
    r, s = exact.least_violating(problem, beta)
    assert np.all(np.isfinite(r.u)) and np.all(r.u >= problem.lower) and np.all(r.u <= problem.upper)
    assert np.max(problem.violation(r.u, beta)) <= s + 1e-6
    rng = np.random.default_rng(seed)
    pts = rng.uniform(problem.lower, problem.upper, size=(3000, 2))
    best = min(np.max(problem.violation(p, beta)) for p in pts)
    assert s <= max(best, 0.0) + 1e-6


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.3, 3.0, 30.0]))
def test_an_iteration_limit_is_never_taken_as_infeasibility(seed, scale):
    """Cut off after one round, the exact solver reports "max_iterations" (no proof); the dispatcher
    hands the decision to a certified QP backend, which reaches the same verdict and control as the
    full cutting-plane run."""
    rng = np.random.default_rng(seed)
    problem = random_problem(rng, num_obstacles=5, rhs_scale=scale)
    full = exact.solve(problem, 0.3)
    raw = exact.solve(problem, 0.3, max_iter=1)
    assert raw.status in ("solved", "infeasible", "max_iterations")
    assert raw.status != "max_iterations" or not raw.feasible
    cut_off = solvers.solve(problem, 0.3, max_iter=1)
    assert cut_off.status != "max_iterations"
    assert cut_off.feasible == full.feasible
    if raw.status == "max_iterations":
        assert cut_off.extras["escalated_from"] == "exact"
    if full.feasible:
        np.testing.assert_allclose(cut_off.u, full.u, atol=1e-4)
