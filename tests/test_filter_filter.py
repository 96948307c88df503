"""Test suite for safety_filter.filter.SafetyFilter, its configuration and presets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from safety_filter import (
    PRESETS,
    DoubleIntegrator,
    FilterConfig,
    InfeasibleError,
    SafetyFilter,
    SingleIntegrator,
    kernels,
    make_config,
    risk,
)
from safety_filter.synthetic import go_to_goal, random_observation

SETTINGS = settings(max_examples=30, deadline=None)
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(autouse=True)
def _numpy_path():
    """This module checks the formulation through ``FilterInfo.problem``, which only the numpy path keeps;
    the compiled path equals it field by field (tests/test_filter_kernels.py)."""
    saved = kernels.use_compiled()
    kernels.set_compiled(False)
    yield
    kernels.set_compiled(saved)

DYNAMICS = {"double_integrator": DoubleIntegrator(), "holonomic": SingleIntegrator()}


def _scene(seed: int, sigma: float | None = None):
    rng = np.random.default_rng(seed)
    n_rows = int(rng.integers(1, 7))
    n_in = int(rng.integers(0, n_rows + 1))
    s = float(rng.choice([0.0, 0.025, 0.05, 0.15])) if sigma is None else sigma
    obs = random_observation(rng, n_rows, n_in, num_samples=int(rng.integers(1, 21)), sigma=s,
                             min_distance=float(rng.uniform(-0.3, 1.5)))
    robot = "holonomic" if rng.uniform() < 0.3 else "double_integrator"
    u_nom = rng.uniform(-5, 5, 2) if robot == "double_integrator" else rng.uniform(-3, 3, 2)
    if robot == "double_integrator" and rng.uniform() < 0.5:
        u_nom = go_to_goal(obs)
    return obs, u_nom, DYNAMICS[robot]


def _true_distance_cvar(obs, u, dyn, levels, margin=0.0, h_k_obstacle="predicted"):
    """CVaR of the exact (nonlinear) h^D on the samples at control u, and (1 - gamma) h^D_k, per in-range row."""
    mask = obs["obstacle_mask"] > 0
    robot = obs["robot"].astype(float)
    o = obs["obstacles"].astype(float)[mask]
    p0, bp, _, _ = dyn.next_maps(robot[0:2], robot[2:4])
    r = robot[6] + o[:, 4] + margin
    samples = obs["prediction_samples"].astype(float)[mask]
    w = obs["prediction_weights"].astype(float)[mask]
    w = w / w.sum(axis=1, keepdims=True)
    hd_next = np.sum((p0 + bp @ u - samples) ** 2, axis=-1) - r[:, None] ** 2
    mean_prediction = np.einsum("nl,nlk->nk", w, samples)
    obstacle_k = mean_prediction if h_k_obstacle == "predicted" else o[:, 0:2]
    hd_now = np.sum((robot[0:2] - obstacle_k) ** 2, axis=-1) - r**2
    return risk.cvar(hd_next, w, levels[mask]), hd_now


@pytest.mark.parametrize("preset", list(PRESETS))
@SETTINGS
@given(seed=seeds)
def test_reported_feasible_means_constraints_hold_and_u_is_in_bounds(preset, seed):
    """Feasible => the linearised CVaR constraint holds at u (1e-6), and for the distance barrier the
    true h^D constraint too; u is always finite and within the control box."""
    obs, u_nom, dyn = _scene(seed)
    sf = SafetyFilter(preset, dyn)
    u, info = sf.filter(obs, u_nom)
    lo, hi = dyn.control_box(obs["robot"][2:4].astype(float))
    assert np.all(np.isfinite(u)) and np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    assert info.beta_bar_u >= sf.config.beta_u - 1e-12
    assert np.all(info.beta_bar_u_per_obstacle[info.in_range] >= sf.config.beta_u - 1e-12)
    if info.feasible and sf.config.formulation == "sound":
        assert info.certified  # sound: feasible is checked on the true barriers (tests/test_filter_sound.py)
    elif info.feasible and info.problem is not None:
        p = info.problem
        lev = info.levels[info.in_range]
        assert np.all(p.cvar(u, lev) >= p.c - 1e-6)
        if sf.config.barrier == "distance" and sf.config.risk != "mean":
            cv, hd_now = _true_distance_cvar(obs, u, dyn, info.levels, h_k_obstacle=sf.config.h_k_obstacle)
            assert np.all(cv >= (1 - sf.config.gamma) * hd_now - 1e-6)


@SETTINGS
@given(seed=seeds)
@example(seed=1)  # scenes whose feasibility switches between the tested levels
@example(seed=4)
@example(seed=13)
def test_feasibility_is_monotone_in_beta(seed):
    """With a fixed risk level, feasible at beta implies feasible at every larger beta."""
    obs, u_nom, dyn = _scene(seed)
    feas = [SafetyFilter("CVaR(Dist) beta=0.01", dyn, beta=b).filter(obs, u_nom)[1].feasible
            for b in (0.01, 0.05, 0.2, 0.5, 0.8, 1.0)]
    assert feas == sorted(feas)


@SETTINGS
@given(seed=seeds, search=st.sampled_from(["grid", "bisection"]))
@example(seed=4, search="bisection")  # scenes where beta_k is above the smallest level
@example(seed=9, search="grid")
@example(seed=13, search="bisection")
def test_adaptive_beta_is_the_smallest_feasible_level(seed, search):
    """beta_k is feasible and (grid) the next smaller candidate, (bisection) beta_k - tol, is not."""
    obs, u_nom, dyn = _scene(seed)
    # restarts re-linearise only when the nominal linearisation is infeasible at beta_bar_u; the
    # search itself is exact for one linearisation, which is what this property checks
    sf = SafetyFilter("w/o zone: Dist-based", dyn, adaptive_search=search, linearization_restarts=0)
    _, info = sf.filter(obs, u_nom)
    assert info.beta_k <= info.beta_bar_u + 1e-12
    if not info.feasible or info.num_in_range == 0:
        return
    step = info.beta_bar_u / sf.config.num_candidates if search == "grid" else sf.config.bisection_tol
    if info.beta_k - step > 1e-9:
        _, lower = SafetyFilter(sf.config, dyn, risk="fixed", beta=info.beta_k - step).filter(obs, u_nom)
        assert not lower.feasible


@SETTINGS
@given(seed=seeds)
def test_no_obstacle_in_range_returns_the_clipped_nominal(seed):
    """Without an in-range obstacle u is the nominal control clipped to the box, whatever the rows hold."""
    obs, u_nom, dyn = _scene(seed)
    obs["obstacle_mask"][:] = 0
    for preset in ("Proposed", "RCBF(Cone)"):
        u, info = SafetyFilter(preset, dyn).filter(obs, u_nom)
        lo, hi = dyn.control_box(obs["robot"][2:4].astype(float))
        np.testing.assert_array_equal(u, np.clip(u_nom, lo, hi))
        assert info.feasible and not info.intervened and info.num_in_range == 0


@pytest.mark.parametrize("barrier", ["distance", "cone", "zone"])
@settings(max_examples=20, deadline=None)
@given(seed=seeds)
@example(seed=2)  # scenes where the deterministic CBF is active (it changes the nominal control)
@example(seed=12)
@example(seed=16)
def test_zero_noise_makes_every_beta_the_deterministic_cbf(barrier, seed):
    """With sigma = 0 (identical samples) every fixed beta gives the deterministic CBF's answer."""
    obs, u_nom, dyn = _scene(seed, sigma=0.0)
    ref_u, ref = SafetyFilter(FilterConfig(barrier=barrier, risk="mean"), dyn).filter(obs, u_nom)
    for beta in (0.01, 0.3, 0.99):
        u, info = SafetyFilter(FilterConfig(barrier=barrier, risk="fixed", beta=beta), dyn).filter(obs, u_nom)
        assert info.feasible == ref.feasible
        if ref.feasible:
            np.testing.assert_allclose(u, ref_u, atol=1e-7)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_degenerate_input_gives_finite_results(preset):
    """Obstacle exactly at the robot, zero relative velocity, identical samples: finite output, no error."""
    obs = random_observation(np.random.default_rng(0), 3, 3, num_samples=5, sigma=0.0)
    obs["obstacles"][0, 0:2] = obs["robot"][0:2]
    obs["obstacles"][1, 2:4] = obs["robot"][2:4]
    obs["obstacles"][2, 2:4] = 0.0
    obs["robot"][2:4] = 0.0
    obs["prediction_samples"][0] = obs["robot"][0:2]
    obs["prediction_samples"][2] = obs["obstacles"][2, 0:2]
    u, info = SafetyFilter(preset).filter(obs, np.array([1.0, 0.0]))
    assert np.all(np.isfinite(u))
    for key in ("h_k", "cvar", "delta", "r_safe", "levels"):
        assert np.all(np.isfinite(getattr(info, key)[info.in_range])), key
    assert np.isfinite(info.beta_k) and np.isfinite(info.beta_bar_u)


@pytest.mark.parametrize(
    "key", ["robot", "obstacles", "obstacle_mask", "prediction_samples", "prediction_weights"]
)
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_input_raises_value_error_naming_the_key(key, bad):
    """NaN/inf in any observation entry or in u_nominal raises ValueError that names it."""
    obs = random_observation(np.random.default_rng(1), 3, 2)
    arr = np.array(obs[key], dtype=np.float32)
    arr.flat[0] = bad
    obs[key] = arr
    with pytest.raises(ValueError, match=key):
        SafetyFilter("Proposed").filter(obs, np.zeros(2))
    good = random_observation(np.random.default_rng(1), 3, 2)
    with pytest.raises(ValueError, match="u_nominal"):
        SafetyFilter("Proposed").filter(good, np.array([bad, 0.0]))


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("solver", ["exact", "piqp", "clarabel"])
def test_every_preset_constructs_and_runs(preset, solver):
    """Each preset runs with every required backend, reports its info, and backends agree on feasibility."""
    rng = np.random.default_rng(7)
    for k in range(3):
        obs = random_observation(rng, 6, 6 - k)
        u_nom = go_to_goal(obs)
        u, info = SafetyFilter(preset, solver=solver).filter(obs, u_nom)
        u_ref, ref = SafetyFilter(preset).filter(obs, u_nom)
        assert u.shape == (2,) and np.all(np.isfinite(u))
        assert info.solve_time > 0 and info.num_in_range == 6 - k
        assert isinstance(info.as_dict()["feasible"], bool)
        if solver != "exact":
            assert info.feasible == ref.feasible
            if ref.feasible:
                np.testing.assert_allclose(u, u_ref, atol=1e-4)


def test_presets_are_the_papers_methods():
    """The presets carry the barrier and risk policy of the paper's Tables I and II."""
    table = {
        "Proposed": ("zone", "adaptive"), "CVaR(Dist) beta=0.01": ("distance", "fixed"),
        "CVaR(Dist) beta=0.99": ("distance", "fixed"), "CBF(Cone)": ("cone", "mean"),
        "RCBF(Cone)": ("cone", "worst"), "w/o zone: Dist-based": ("distance", "adaptive"),
        "w/o zone: Cone-based": ("cone", "adaptive"), "w/o adaptation: beta=0.01": ("zone", "fixed"),
        "w/o adaptation: beta=0.99": ("zone", "fixed"), "Proposed (sound)": ("closing_zone", "adaptive"),
        "Proposed (calibrated)": ("closing_zone", "adaptive"), "Proposed (backup)": ("closing_zone", "adaptive"),
        "Proposed (backup, escape)": ("closing_zone", "adaptive"), "Proposed (dense)": ("closing_zone", "fixed"),
        "Proposed (backup, near-clear escape)": ("closing_zone", "adaptive"),
    }
    assert set(table) == set(PRESETS)
    for name, (barrier, policy) in table.items():
        cfg = make_config(name)
        assert (cfg.barrier, cfg.risk) == (barrier, policy)
    assert make_config("CVaR(Dist) beta=0.01").beta == 0.01
    assert make_config("Proposed").beta_u == 0.5


def test_make_config_and_validation_errors_are_explicit():
    """Unknown presets list the valid names; bad fields name the field, the value and what is allowed."""
    with pytest.raises(ValueError, match="valid names"):
        make_config("Nope")
    with pytest.raises(ValueError, match="unknown FilterConfig field"):
        make_config("Proposed", betta=0.2)
    with pytest.raises(ValueError, match=r"FilterConfig\.gamma = 1\.5"):
        FilterConfig(gamma=1.5)
    with pytest.raises(ValueError, match=r"FilterConfig\.barrier = 'box'.*distance"):
        FilterConfig(barrier="box")
    with pytest.raises(ValueError, match="solver"):
        SafetyFilter("Proposed", solver="no-such-solver")
    assert make_config("Proposed", gamma=0.2).gamma == 0.2


def test_on_infeasible_raise_and_fallbacks():
    """An impossible step raises with on_infeasible='raise' and otherwise returns the chosen fallback."""
    obs = random_observation(np.random.default_rng(2), 1, 1, sigma=0.05)
    obs["robot"][2:4] = [2.0, 0.0]
    obs["obstacles"][0] = [obs["robot"][0] + 1.0, obs["robot"][1], -1.2, 0.0, 0.5]
    obs["prediction_samples"][0] = obs["obstacles"][0, 0:2] + 0.1 * obs["obstacles"][0, 2:4]
    with pytest.raises(InfeasibleError):
        SafetyFilter("Proposed", on_infeasible="raise").filter(obs, np.array([3.0, 0.0]))
    dyn = DoubleIntegrator()
    u_brake, info = SafetyFilter("Proposed", fallback="brake").filter(obs, np.array([3.0, 0.0]))
    assert not info.feasible and info.status == "infeasible"
    np.testing.assert_allclose(u_brake, dyn.brake(obs["robot"][2:4].astype(float)))
    u_lv, info_lv = SafetyFilter("Proposed").filter(obs, np.array([3.0, 0.0]))
    assert not info_lv.feasible and info_lv.violation > 0
    p = info_lv.problem
    lev = info_lv.levels[info_lv.in_range]
    v_brake = np.max(p.violation(u_brake, lev))
    assert np.max(p.violation(u_lv, lev)) <= v_brake + 1e-6 * (1.0 + abs(v_brake))


def test_authors_variants_are_options():
    """h_k against the current or the predicted obstacle position, and the obstacle-speed zone
    scaling, are options that change exactly what they say."""
    obs = random_observation(np.random.default_rng(4), 4, 4)
    u_nom = go_to_goal(obs)
    dyn = DYNAMICS["double_integrator"]
    mask = obs["obstacle_mask"] > 0
    robot = obs["robot"].astype(float)
    o = obs["obstacles"].astype(float)[mask]
    r = robot[6] + o[:, 4]
    w = obs["prediction_weights"].astype(float)[mask]
    mean_prediction = np.einsum("nl,nlk->nk", w / w.sum(axis=1, keepdims=True), obs["prediction_samples"][mask])
    for where, centre in (("current", o[:, 0:2]), ("predicted", mean_prediction)):
        _, info = SafetyFilter("w/o zone: Dist-based", dyn, h_k_obstacle=where).filter(obs, u_nom)
        np.testing.assert_allclose(info.h_k[info.in_range], np.sum((robot[0:2] - centre) ** 2, axis=1) - r**2,
                                   rtol=1e-9, atol=1e-9)
    _, paper = SafetyFilter("Proposed", dyn).filter(obs, u_nom)
    _, authors = SafetyFilter("Proposed", dyn, zone_variant="obstacle_speed").filter(obs, u_nom)
    assert not np.allclose(paper.delta[paper.in_range], authors.delta[authors.in_range])


@settings(max_examples=20, deadline=None)
@given(seed=seeds)
def test_relinearisation_keeps_the_reported_guarantee(seed):
    """With re-linearisation, a feasible step satisfies the constraints of its last linearisation."""
    obs, u_nom, dyn = _scene(seed)
    u, info = SafetyFilter("Proposed", dyn, relinearize_iters=2).filter(obs, u_nom)
    _, once = SafetyFilter("Proposed", dyn, relinearize_iters=0).filter(obs, u_nom)
    if info.feasible and info.problem is not None:
        p = info.problem
        assert np.all(p.cvar(u, info.levels[info.in_range]) >= p.c - 1e-6)
    if once.feasible and once.intervened:  # an active constraint is re-linearised at least once more
        assert info.num_solves > once.num_solves


@pytest.mark.parametrize("preset", ["Proposed", "CVaR(Dist) beta=0.99", "RCBF(Cone)"])
@SETTINGS
@given(seed=seeds)
@example(seed=255)  # a scene where only the restarts find a feasible control
def test_linearization_restarts_only_add_feasibility(preset, seed):
    """A step feasible without restarts gives the same control with them; restarts can only turn an
    infeasible step feasible, and then the reported constraints hold at the returned control."""
    obs, u_nom, dyn = _scene(seed)
    u0, info0 = SafetyFilter(preset, dyn, linearization_restarts=0).filter(obs, u_nom)
    u2, info2 = SafetyFilter(preset, dyn, linearization_restarts=3).filter(obs, u_nom)
    if info0.feasible:
        assert info2.feasible and info2.beta_k == info0.beta_k
        np.testing.assert_allclose(u2, u0, atol=1e-12)
    if info2.feasible and info2.problem is not None:
        lev = info2.levels[info2.in_range]
        assert np.all(info2.problem.cvar(u2, lev) >= info2.problem.c - 1e-6)


def test_linearization_restarts_rescue_a_badly_linearised_step():
    obs, u_nom, dyn = _scene(255)
    _, without = SafetyFilter("Proposed", dyn, linearization_restarts=0).filter(obs, u_nom)
    u, with_restarts = SafetyFilter("Proposed", dyn).filter(obs, u_nom)
    assert not without.feasible and with_restarts.feasible
    lev = with_restarts.levels[with_restarts.in_range]
    assert np.all(with_restarts.problem.cvar(u, lev) >= with_restarts.problem.c - 1e-6)


def test_the_property_examples_exercise_the_properties():
    """The pinned examples above are scenes where each property has something to check."""
    feas = [SafetyFilter("CVaR(Dist) beta=0.01", _scene(1)[2], beta=b).filter(*_scene(1)[:2])[1].feasible
            for b in (0.01, 0.05, 0.2, 0.5, 0.8, 1.0)]
    assert len(set(feas)) == 2
    obs, u_nom, dyn = _scene(4)
    _, info = SafetyFilter("w/o zone: Dist-based", dyn, linearization_restarts=0).filter(obs, u_nom)
    assert info.feasible and info.beta_k > 2e-3
    obs, u_nom, dyn = _scene(2, sigma=0.0)
    _, ref = SafetyFilter(FilterConfig(barrier="distance", risk="mean"), dyn).filter(obs, u_nom)
    assert ref.feasible and ref.intervened


@SETTINGS
@given(seed=seeds)
def test_shared_beta_bar_scope_uses_one_level_for_every_obstacle(seed):
    """``beta_bar_scope="shared"``: every in-range obstacle gets the same level beta_k, bounded by the
    largest per-obstacle beta_bar_u; the default scope caps each obstacle at its own beta_bar_u."""
    obs, u_nom, dyn = _scene(seed)
    # without restarts both scopes evaluate beta_bar_u at the same linearisation point (a restart
    # re-evaluates it at its own point, which may differ between the two runs)
    _, own = SafetyFilter("Proposed", dyn, linearization_restarts=0).filter(obs, u_nom)
    _, shared = SafetyFilter("Proposed", dyn, linearization_restarts=0, beta_bar_scope="shared").filter(obs, u_nom)
    if own.num_in_range == 0:
        return
    m = own.in_range
    assert np.all(own.levels[m] <= own.beta_bar_u_per_obstacle[m] + 1e-12)
    assert np.allclose(shared.levels[m], shared.levels[m][0])
    assert shared.beta_k <= shared.beta_bar_u + 1e-12
    assert shared.beta_bar_u == pytest.approx(own.beta_bar_u)
