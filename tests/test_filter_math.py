"""Test suite for safety_filter.risk, safety_filter.barriers and safety_filter.dynamics."""

from __future__ import annotations

import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety_filter import barriers, risk
from safety_filter.certify import family_values
from safety_filter.dynamics import DoubleIntegrator, SingleIntegrator, make_dynamics
from safety_filter.problem import BarrierModel, next_barrier

SETTINGS = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**32 - 1)
levels = st.floats(0.01, 1.0)


def _weighted(seed: int, n: int = 3, L: int = 7, integer: bool = False):
    rng = np.random.default_rng(seed)
    values = np.round(rng.normal(size=(n, L)), 2)  # rounding creates ties
    counts = rng.integers(0, 4, size=(n, L))
    counts[:, 0] += 1
    weights = counts / counts.sum(axis=1, keepdims=True) if integer else rng.dirichlet(np.ones(L), size=n)
    return values, weights, counts


def _cvar_rockafellar_uryasev(values: np.ndarray, weights: np.ndarray, beta: float) -> float:
    """max over zeta of zeta - E[(zeta - h)_+] / beta; the maximum is attained at a sample value."""
    zeta = values[:, None]
    objective = zeta[:, 0] - (weights[None, :] * np.maximum(zeta - values[None, :], 0.0)).sum(axis=1) / beta
    return float(objective.max())


@SETTINGS
@given(seed=seeds, beta=levels)
def test_cvar_matches_rockafellar_uryasev_minimisation(seed, beta):
    """CVaR of weighted samples equals the brute-force Rockafellar-Uryasev optimum (fractional atoms)."""
    values, weights, _ = _weighted(seed)
    got = risk.cvar(values, weights, beta)
    want = [_cvar_rockafellar_uryasev(v, w, beta) for v, w in zip(values, weights, strict=True)]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


@SETTINGS
@given(seed=seeds, k=st.integers(1, 30))
def test_cvar_matches_expanded_samples(seed, k):
    """With integer weights, CVaR is the mean of the k smallest values of the expanded sample list."""
    values, weights, counts = _weighted(seed, integer=True)
    for v, w, c in zip(values, weights, counts, strict=True):
        expanded = np.sort(np.repeat(v, c))
        kk = min(k, expanded.size)
        beta = kk / expanded.size
        assert risk.cvar(v, w, beta) == pytest.approx(expanded[:kk].mean(), abs=1e-12)


@SETTINGS
@given(seed=seeds, beta=levels)
def test_var_matches_definition(seed, beta):
    """VaR_beta = sup{zeta : P(h >= zeta) >= 1 - beta}, checked over all sample values."""
    values, weights, _ = _weighted(seed)
    got = risk.var(values, weights, beta)
    for v, w, g in zip(values, weights, got, strict=True):
        ok = [z for z in v if w[v >= z].sum() >= 1.0 - beta - 1e-12]
        assert g == pytest.approx(max(ok))


@SETTINGS
@given(seed=seeds, beta=levels)
def test_cvar_weights_are_in_the_risk_envelope(seed, beta):
    """The minimising weights sum to 1, respect w_j <= p_j / beta and reproduce the CVaR."""
    values, weights, _ = _weighted(seed)
    cv, w = risk.cvar_weights(values, weights, beta)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(w >= 0) and np.all(w <= weights / beta + 1e-12)
    np.testing.assert_allclose((w * values).sum(axis=1), cv, atol=1e-12)


@SETTINGS
@given(seed=seeds, b1=levels, b2=levels)
def test_cvar_is_non_decreasing_in_beta_from_min_to_mean(seed, b1, b2):
    """Smaller beta is more cautious: CVaR goes from the minimum (beta -> 0) to the mean (beta = 1)."""
    values, weights, _ = _weighted(seed)
    lo, hi = min(b1, b2), max(b1, b2)
    assert np.all(risk.cvar(values, weights, lo) <= risk.cvar(values, weights, hi) + 1e-12)
    np.testing.assert_allclose(risk.cvar(values, weights, 1.0), (values * weights).sum(axis=1), atol=1e-12)
    tiny = weights[weights > 0].min() * 0.5
    positive_min = np.where(weights > 0, values, np.inf).min(axis=1)
    np.testing.assert_allclose(risk.cvar(values, weights, tiny), positive_min, atol=1e-12)


def _inverse_by_bisection(values, weights, target, lo, hi):
    if risk.cvar(values, weights, hi) <= target:
        return hi
    if risk.cvar(values, weights, lo) > target:
        return lo
    a, b = lo, hi
    for _ in range(60):
        m = 0.5 * (a + b)
        a, b = (m, b) if risk.cvar(values, weights, m) <= target else (a, m)
    return a


@SETTINGS
@given(seed=seeds, frac=st.floats(0.0, 1.5), lo=st.floats(0.05, 0.9))
def test_cvar_profile_inverse_matches_bisection(seed, frac, lo):
    """The exact segment-wise inverse of beta -> CVaR_beta agrees with bisection."""
    values, weights, _ = _weighted(seed)
    c_lo = risk.cvar(values, weights, lo)
    c_hi = values.max(axis=1)
    target = c_lo + frac * (c_hi - c_lo) - 0.1 * (frac < 0.05)
    got = risk.cvar_profile_inverse(values, weights, target, lo, 0.99)
    want = [_inverse_by_bisection(v, w, t, lo, 0.99) for v, w, t in zip(values, weights, target, strict=True)]
    np.testing.assert_allclose(got, want, atol=1e-9)


@SETTINGS
@given(seed=seeds, beta_u=st.floats(0.05, 0.9), gamma=st.floats(0.05, 1.0), uniform=st.booleans())
def test_beta_bar_solves_cvar_relation_and_is_at_least_beta_u(seed, beta_u, gamma, uniform):
    """beta_bar_u >= beta_u, = beta_u where delta <= 0, and solves eq. cvar_relation where not capped."""
    rng = np.random.default_rng(seed)
    n, L = 6, 20
    hd = rng.normal(2.0, 1.0, size=(n, L))
    dn = rng.uniform(0.0, 1.0, size=(n, L))
    dk = rng.uniform(0.0, 1.0, size=n)
    w = np.full((n, L), 1.0 / L) if uniform else rng.dirichlet(np.ones(L), size=n)
    r = rng.uniform(0.6, 1.0, size=n)
    bb, delta = risk.beta_bar(hd, dn, dk, w, r, beta_u, gamma, beta_max=0.99)
    assert np.all(bb >= beta_u - 1e-15) and np.all(bb <= 0.99 + 1e-15)
    np.testing.assert_allclose(delta, (risk.cvar(dn, w, beta_u) - (1 - gamma) * dk) * r**2)
    assert np.all(bb[delta <= 0] == beta_u)
    target = risk.cvar(hd, w, beta_u) + delta
    solved = (delta > 0) & (bb < 0.99 - 1e-9)
    if solved.any():
        np.testing.assert_allclose(risk.cvar(hd[solved], w[solved], bb[solved]), target[solved], atol=1e-9)


@pytest.mark.parametrize("kind", ["distance", "cone", "zone", "closing_zone"])
@SETTINGS
@given(seed=seeds)
def test_next_barrier_gradient_matches_finite_differences_and_the_values(kind, seed):
    """The u-gradient of every barrier on the samples matches central differences, and its values those of
    ``certify.family_values`` (the next-state barrier without gradients)."""
    rng = np.random.default_rng(seed)
    dyn = DoubleIntegrator() if seed % 2 else SingleIntegrator()
    maps = dyn.next_maps(rng.normal(size=2), rng.normal(size=2))
    samples = rng.normal(size=(3, 4, 2)) * 2.0 + 3.0
    scene = types.SimpleNamespace(obstacle_velocity=rng.normal(size=(3, 2)))
    model = BarrierModel(kind, np.full(3, 0.5), 0.2, 10.0, np.ones(3))
    u = rng.normal(size=2)
    h, grad, _, _ = next_barrier(model, scene, maps, samples, u)
    np.testing.assert_allclose(family_values(model, kind, 0.0, "closest", scene, maps, u, samples)[0], h,
                               rtol=1e-12, atol=1e-12)
    eps = 1e-6
    for k in range(2):
        du = np.zeros(2)
        du[k] = eps
        hp = next_barrier(model, scene, maps, samples, u + du)[0]
        hm = next_barrier(model, scene, maps, samples, u - du)[0]
        np.testing.assert_allclose(grad[..., k], (hp - hm) / (2 * eps), rtol=1e-4, atol=1e-5)


def test_zone_barrier_is_distance_minus_inflation():
    """h^Z = h^D - R^2 Delta with Delta in (0, 1]: ~1 head-on, ln2/kappa sideways, ~0 receding."""
    p_rel = np.array([[2.0, 0.0], [2.0, 0.0], [2.0, 0.0]])
    v_rel = np.array([[-1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    z = barriers.evaluate("zone", p_rel, v_rel, 0.8, kappa=10.0)
    np.testing.assert_allclose(z.h, z.h_dist - 0.64 * z.delta)
    np.testing.assert_allclose(z.delta, [1.0, np.log(2) / 10, 0.0], atol=1e-4)
    np.testing.assert_allclose(z.h_dist, 4.0 - 0.64)


def test_authors_zone_variant_scales_by_obstacle_speed():
    """zone_variant "obstacle_speed" multiplies Delta by ||v_o|| / v_est."""
    scale = barriers.zone_scale(np.array([[2.0, 0.0], [0.0, 0.5]]), "obstacle_speed", v_est=1.0)
    np.testing.assert_allclose(scale, [2.0, 0.5])
    with pytest.raises(ValueError, match="zone variant"):
        barriers.zone_scale(np.zeros((1, 2)), "nope")


@pytest.mark.parametrize("kind", ["distance", "cone", "zone"])
def test_barriers_are_finite_on_degenerate_input(kind):
    """Obstacle at the robot's position, zero relative velocity, inside the safe radius: finite."""
    p_rel = np.array([[0.0, 0.0], [0.0, 0.0], [0.1, 0.0], [3.0, 0.0]])
    v_rel = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    ev = barriers.evaluate(kind, p_rel, v_rel, 0.8)
    assert np.all(np.isfinite(ev.h)) and np.all(np.isfinite(ev.dh_dp)) and np.all(np.isfinite(ev.dh_dv))


def test_cone_barrier_matches_the_paper_formula():
    """h^C = <p, v> + ||p|| ||v|| cos(phi) with cos(phi) = sqrt(||p||^2 - R^2) / ||p||."""
    p, v, R = np.array([3.0, 1.0]), np.array([-1.0, 0.2]), 0.9
    cos_phi = np.sqrt(p @ p - R**2) / np.linalg.norm(p)
    want = p @ v + np.linalg.norm(p) * np.linalg.norm(v) * cos_phi
    assert barriers.evaluate("cone", p, v, R).h == pytest.approx(want)


@SETTINGS
@given(vx=st.floats(-3, 3), vy=st.floats(-3, 3))
def test_double_integrator_box_keeps_next_velocity_in_bounds(vx, vy):
    """The control box implies |u_i| <= 3 and, when reachable, |v_i + dt u_i| <= 2."""
    dyn = DoubleIntegrator(dt=0.1, max_accel=3.0, max_speed=2.0)
    v = np.array([vx, vy])
    lo, hi = dyn.control_box(v)
    assert np.all(lo <= hi) and np.all(lo >= -3.0) and np.all(hi <= 3.0)
    reachable = np.abs(v) <= 2.0 + 0.3
    for u in (lo, hi, 0.5 * (lo + hi)):
        nxt = v + 0.1 * u
        assert np.all(np.abs(nxt[reachable]) <= 2.0 + 1e-9)
    b = dyn.brake(v)
    assert np.all(b >= lo) and np.all(b <= hi)


def test_dynamics_matrices_and_factory():
    """x+ = A x + B u agrees with next_maps, and make_dynamics reads the env config."""
    dyn = DoubleIntegrator()
    x = np.array([1.0, 2.0, 0.5, -0.5])
    u = np.array([1.0, -2.0])
    p0, bp, v0, bv = dyn.next_maps(x[:2], x[2:])
    np.testing.assert_allclose(dyn.step(x, u), np.concatenate([p0 + bp @ u, v0 + bv @ u]))
    hol = make_dynamics({"robot": "holonomic", "dt": 0.1, "max_speed": 1.5})
    assert isinstance(hol, SingleIntegrator) and hol.max_speed == 1.5
    np.testing.assert_allclose(hol.control_box(np.zeros(2))[1], [1.5, 1.5])
    with pytest.raises(ValueError, match="max_accel"):
        DoubleIntegrator(max_accel=-1.0)
    with pytest.raises(ValueError, match="robot"):
        make_dynamics({"robot": "bicycle"})


def test_risk_policies_cover_every_configured_name_and_report_their_levels():
    """One RiskPolicy class per ``FilterConfig.risk`` value; fixed levels and reported beta per policy."""
    from safety_filter.config import RISK_POLICIES, FilterConfig
    from safety_filter.risk_policy import POLICIES, risk_policy

    assert set(POLICIES) == set(RISK_POLICIES)
    weights = np.array([[0.5, 0.25, 0.25], [0.1, 0.6, 0.3]])
    samples = np.arange(12, dtype=float).reshape(2, 3, 2)
    fixed = risk_policy(FilterConfig(risk="fixed", beta=0.2))
    np.testing.assert_array_equal(fixed.fixed_levels(weights), [0.2, 0.2])
    assert fixed.default_beta == 0.2
    worst = risk_policy(FilterConfig(risk="worst"))
    np.testing.assert_array_equal(worst.fixed_levels(weights), [0.25, 0.1])
    np.testing.assert_array_equal(worst.reported_beta(np.array([[0.25, np.nan, 0.1]])), [0.1])
    mean = risk_policy(FilterConfig(risk="mean"))
    atoms, atom_weights = mean.samples(samples, weights)
    assert atoms.shape == (2, 1, 2) and np.all(atom_weights == 1.0)
    np.testing.assert_allclose(atoms[:, 0], np.einsum("nl,nlk->nk", weights, samples))
    adaptive = risk_policy(FilterConfig(risk="adaptive", beta_u=0.3))
    assert adaptive.adaptive and adaptive.fixed_levels(weights) is None and adaptive.default_beta == 0.3
