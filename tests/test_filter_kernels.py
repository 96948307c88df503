"""Test suite for safety_filter.kernels: the compiled path equals the numpy reference path."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety_filter import PRESETS, SafetyFilter, kernels, risk
from safety_filter.adaptive import grid_candidates, search_bisection, search_grid
from safety_filter.kernels import search as ksearch
from safety_filter.solvers import exact
from safety_filter.synthetic import go_to_goal, random_observation, random_problem

SETTINGS = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernels():
    kernels.warmup()
    assert kernels.NUMBA_AVAILABLE  # numba is a dependency: its absence must fail, not skip


def _problem(seed: int, uniform: bool):
    rng = np.random.default_rng(seed)
    n, L = int(rng.integers(1, 9)), int(rng.integers(1, 21))
    rhs = 8.0 if rng.uniform() < 0.4 else float(rng.uniform(0.1, 1.0))
    return random_problem(rng, n, L, rhs_scale=rhs, uniform_weights=uniform)


def _same(r_ref, r_new):
    assert r_new.status == r_ref.status
    assert r_new.feasible == r_ref.feasible
    np.testing.assert_allclose(r_new.u, r_ref.u, atol=1e-9, rtol=0)
    if r_ref.feasible:
        np.testing.assert_allclose(r_new.extras["cvar"], r_ref.extras["cvar"], atol=1e-9, rtol=0)


@SETTINGS
@given(seed=seeds, uniform=st.booleans(), betas=st.lists(st.floats(0.01, 1.0), min_size=1, max_size=4))
def test_compiled_exact_solver_equals_the_numpy_solver(seed, uniform, betas):
    """Same status, u and CVaR (1e-9) on random problems, also with a cut pool shared across levels."""
    problem = _problem(seed, uniform)
    pool_ref, pool_new = exact.CutPool(problem), exact.CutPool(problem)
    for beta in betas:
        _same(exact.solve(problem, beta, compiled=False), exact.solve(problem, beta, compiled=True))
        _same(exact.solve(problem, beta, pool=pool_ref, compiled=False),
              exact.solve(problem, beta, pool=pool_new, compiled=True))
    assert pool_new.count == pool_ref.count


@SETTINGS
@given(seed=seeds)
def test_compiled_iteration_limit_is_reported_like_the_reference(seed):
    """Cut off after one round, both paths report the same status (max_iterations proves nothing)."""
    problem = random_problem(np.random.default_rng(seed), num_obstacles=6, rhs_scale=3.0)
    _same(exact.solve(problem, 0.3, max_iter=1, compiled=False), exact.solve(problem, 0.3, max_iter=1, compiled=True))


@SETTINGS
@given(seed=seeds, beta=st.floats(0.01, 1.0), ties=st.booleans())
def test_compiled_cvar_equals_the_numpy_cvar(seed, beta, ties):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(3, 4, int(rng.integers(1, 15))))
    if ties:
        values = np.round(values, 1)
    weights = rng.dirichlet(np.ones(values.shape[-1]), size=(3, 4))
    levels = rng.uniform(0.01, 1.0, size=(3, 4)) if rng.uniform() < 0.5 else beta
    ref = risk.cvar(values, weights, levels, compiled=False)
    np.testing.assert_allclose(risk.cvar(values, weights, levels, compiled=True), ref, atol=1e-12, rtol=0)


@SETTINGS
@given(seed=seeds, uniform=st.booleans(), tail=st.sampled_from(["lower", "upper"]), beta_u=st.floats(0.05, 0.9))
def test_compiled_beta_bar_equals_the_numpy_beta_bar(seed, uniform, tail, beta_u):
    rng = np.random.default_rng(seed)
    n, L = int(rng.integers(1, 8)), int(rng.integers(1, 21))
    h = rng.normal(2.0, 1.5, size=(n, L))
    delta_next = rng.uniform(0.0, 1.0, size=(n, L))
    delta_now = rng.uniform(0.0, 1.0, size=n)
    w = np.full((n, L), 1.0 / L) if uniform else rng.dirichlet(np.ones(L), size=n)
    r = rng.uniform(0.5, 1.0, size=n)
    args = (h, delta_next, delta_now, w, r, beta_u, 0.1, 0.99, tail)
    bb_ref, d_ref = risk.beta_bar(*args, compiled=False)
    bb_new, d_new = risk.beta_bar(*args, compiled=True)
    np.testing.assert_allclose(d_new, d_ref, atol=1e-12, rtol=1e-12)
    np.testing.assert_allclose(bb_new, bb_ref, atol=1e-9, rtol=0)
    assert np.all(bb_new >= beta_u)


def _kernel_search(problem, bb, kind, tol=1e-3, num=10, beta_min=0.0):
    pool = exact.CutPool(problem)
    n, L = problem.a.shape
    out = ksearch.search(problem.a, pool.gx2, pool.gy2, pool._p.reshape(n, L), pool.uniform, problem.c,
                         problem.lower, problem.upper, problem.u_nominal, 1e-9, 50 + 4 * n, bb, kind, tol, num,
                         beta_min, pool._obstacle, pool._flat, pool.count)
    return out[0], out[1], out[5], out[6]


@SETTINGS
@given(seed=seeds, grid=st.booleans(), beta_min=st.sampled_from([0.0, 0.35, 0.95]))
def test_compiled_beta_search_equals_the_python_search(seed, grid, beta_min):
    """The compiled bisection / grid search selects the same beta_k and control as adaptive.search_*, with and
    without a floor ``beta_min`` (0.95: often above every cap, where the cap wins)."""
    problem = _problem(seed, True)
    rng = np.random.default_rng(seed)
    bb = rng.uniform(0.3, 0.99, problem.num_obstacles)
    pool = exact.CutPool(problem)

    def oracle(beta):
        return exact.solve(problem, np.minimum(beta, bb), pool=pool, compiled=False)

    if grid:
        ref = search_grid(oracle, grid_candidates(float(bb.max()), 10, beta_min))
    else:
        ref = search_bisection(oracle, float(bb.max()), 1e-3, beta_min)
    u, _, beta, found = _kernel_search(problem, bb, ksearch.GRID if grid else ksearch.BISECTION, beta_min=beta_min)
    assert found == (ref.beta is not None)
    if found:
        assert beta == pytest.approx(ref.beta, abs=1e-12)
        assert beta >= min(beta_min, float(bb.max()))
        np.testing.assert_allclose(u, ref.result.u, atol=1e-9, rtol=0)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_filter_steps_are_equal_on_both_paths(preset):
    """Whole filter steps agree between the compiled and the numpy path for every preset.

    One filter per path, so that the state a filter keeps between steps (calibration, liveness) is the same on both.
    """
    rng = np.random.default_rng(7)
    sf_ref, sf_new = SafetyFilter(preset), SafetyFilter(preset)
    try:
        for _ in range(15):
            obs = random_observation(rng, 6, int(rng.integers(1, 7)), min_distance=float(rng.uniform(-0.2, 1.0)))
            u_nom = go_to_goal(obs) + rng.normal(0.0, 1.0, 2)
            kernels.set_compiled(False)
            u_ref, i_ref = sf_ref.filter(obs, u_nom)
            kernels.set_compiled(True)
            u_new, i_new = sf_new.filter(obs, u_nom)
            assert i_new.feasible == i_ref.feasible and i_new.status == i_ref.status
            np.testing.assert_allclose(u_new, u_ref, atol=1e-9, rtol=0)
            for key, want in i_ref.as_dict().items():  # every field but the timing
                got = getattr(i_new, key)
                if key == "solve_time":
                    continue
                if isinstance(want, (float, np.ndarray)) and np.asarray(want).dtype.kind == "f":
                    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0, err_msg=key)
                else:
                    np.testing.assert_array_equal(got, want, err_msg=key)
    finally:
        kernels.set_compiled(kernels._default_from_env())


def test_the_path_switch(monkeypatch):
    """An explicit argument wins over the default; the environment variable selects the numpy path."""
    saved = kernels.use_compiled()
    try:
        kernels.set_compiled(False)
        assert kernels.use_compiled() is False and kernels.use_compiled(True) is True
        kernels.set_compiled(True)
        assert kernels.use_compiled() is True and kernels.use_compiled(False) is False
        monkeypatch.setenv(kernels.ENV_VAR, "1")
        assert kernels._default_from_env() is False
        monkeypatch.setenv(kernels.ENV_VAR, "0")
        assert kernels._default_from_env() is True
        with pytest.raises(TypeError, match="compiled"):
            kernels.use_compiled("yes")  # type: ignore[arg-type]
    finally:
        kernels.set_compiled(saved)


def _sorted_cvar_bits(x: np.ndarray, w: np.ndarray, beta: float, uniform: bool) -> bytes:
    """The CVaR of a row by the kernels' full stable sort and ``cvar_sorted_row``, as bytes."""
    from safety_filter.kernels import cvar as kcvar

    order = np.empty(x.shape[0], dtype=np.intp)
    kcvar.stable_argsort(x, order)
    return np.float64(kcvar.cvar_sorted_row(x[order].copy(), w[order].copy(), beta, uniform)).tobytes()


@given(seeds, st.sampled_from(["random", "ties", "zeros", "signed zeros", "non-finite"]),
       st.sampled_from([1, 2, 7, 20, 40]), st.booleans(), st.booleans())
@SETTINGS
def test_partial_selection_cvar_is_bit_identical_to_the_sorted_cvar(seed, values, L, uniform, equal_weights):
    from safety_filter.kernels import cvar as kcvar

    rng = np.random.default_rng(seed)
    x = {"random": lambda: rng.normal(size=L), "ties": lambda: rng.integers(-2, 3, size=L).astype(float),
         "zeros": lambda: np.zeros(L), "signed zeros": lambda: rng.choice([0.0, -0.0, 1e-300], size=L),
         "non-finite": lambda: np.where(rng.uniform(size=L) < 0.3, rng.choice([np.inf, -np.inf, np.nan], size=L),
                                        rng.normal(size=L))}[values]()
    w = np.full(L, 1.0 / L) if equal_weights else rng.dirichlet(np.ones(L))
    uniform = uniform and equal_weights  # the uniform branch is only taken on equal weights
    betas = [float(rng.uniform(1e-3, 1.0)), 1e-3, 1.0, 1.0 / L, 3.0 / L if L >= 3 else 0.5, 0.999]
    scratch = np.empty(L), np.empty(L), np.empty(L, dtype=np.intp)
    for beta in betas:
        got = np.float64(kcvar.cvar_row(x, w, beta, uniform, *scratch))
        want = np.frombuffer(_sorted_cvar_bits(x, w, beta, uniform))[0]
        if np.isnan(want):  # a NaN's sign and payload depend on the operand order the compiler picks, not on the sums
            assert np.isnan(got), (x, beta)
        else:
            assert got.tobytes() == want.tobytes(), (x, beta)
    if np.all(np.isfinite(x)):
        for k in range(L + 1):
            order = np.empty(L, dtype=np.intp)
            assert kcvar._smallest(x, k, order)
            np.testing.assert_array_equal(order[:k], np.argsort(x, kind="stable")[:k])
