"""The exact-barrier diagnosis of infeasible steps (crowd_bench.fixed_beta, scripts/fixed_beta_diagnosis.py)."""

from __future__ import annotations

import independent_check as ic
import numpy as np
import pytest

from crowd_bench import fixed_beta as fb
from crowd_bench.methods import build
from crowd_bench.runner import run_episode
from safety_filter import SafetyFilter, make_config
from scripts import fixed_beta_diagnosis as script

FIXED = "w/o adaptation: beta=0.01"


def test_lower_cvar_matches_a_brute_force_walk_over_sorted_atoms():
    rng = np.random.default_rng(3)
    for _ in range(200):
        L = int(rng.integers(1, 12))
        values = rng.normal(size=L)
        weights = rng.random(L) + 1e-3
        weights /= weights.sum()
        beta = float(rng.choice([1e-3, 0.01, 0.3, 0.77, 1.0]))
        expected = ic.cvar_by_sorting(values, weights, beta)
        assert fb.lower_cvar(values, weights, beta) == pytest.approx(expected, abs=1e-12)
    assert fb.lower_cvar(np.array([3.0, -1.0, 2.0]), np.full(3, 1 / 3), 1.0) == pytest.approx(4 / 3)
    with pytest.raises(ValueError, match="risk level"):
        fb.lower_cvar(np.zeros(3), np.full(3, 1 / 3), 0.0)


def test_zone_and_distance_barriers_match_the_independent_definitions():
    rng = np.random.default_rng(4)
    p_rel = rng.normal(size=(3, 4, 7, 2)) * 2.0
    v_rel = rng.normal(size=(3, 4, 1, 2))
    r_safe, scale = np.array([0.7, 0.8, 0.9, 1.0]), np.array([1.0, 0.5, 2.0, 1.3])
    zone = fb.Geometry("zone", r_safe, 1.0, 10.0, scale, 0.1)
    expected = ic.barrier_zone(p_rel, v_rel, r_safe[:, None], 10.0, scale[:, None])
    np.testing.assert_allclose(zone.value(p_rel, v_rel), expected, atol=1e-12)
    dist = fb.Geometry("distance", r_safe, 1.05, 10.0, scale, 0.1)
    np.testing.assert_allclose(dist.value(p_rel, v_rel), ic.barrier_distance(p_rel, np.sqrt(1.05) * r_safe[:, None]),
                               atol=1e-12)


def _observation(robot_speed: float, spread: float, distance: float = 4.9) -> dict[str, np.ndarray]:
    """A robot at the origin driving along +y toward one obstacle ``distance`` ahead that walks toward it.

    20 samples of the obstacle's next position: the mean prediction, two of them moved by ``spread`` [m] along y.
    """
    robot = np.array([0.0, 0.0, 0.0, robot_speed, 0.0, 10.0, 0.38])
    obstacle = np.array([[0.0, distance, 0.0, -0.3, 0.4]])
    samples = np.repeat((obstacle[:, 0:2] + 0.1 * obstacle[:, 2:4])[:, None, :], 20, axis=1)
    samples[0, 0, 1] -= spread
    samples[0, 1, 1] += spread
    return {"robot": robot, "obstacles": obstacle, "obstacle_mask": np.ones(1),
            "prediction_samples": samples, "prediction_weights": np.full((1, 20), 1 / 20)}


def _diagnose(obs: dict[str, np.ndarray], preset: str = FIXED) -> fb.StepDiagnosis:
    cfg = make_config(preset)
    box = SafetyFilter(cfg).control_box(obs["robot"][2:4])
    return fb.diagnose_step(obs, cfg, box, np.array([cfg.beta]), 0.1, 0, np.zeros(1, dtype=int), points=81)


def test_a_fast_approach_on_sensing_is_infeasible_only_because_of_the_sample_spread():
    # decay budget gamma h_k ~ 0.1 * 4.87^2 = 2.4 m^2; the robot's 0.2 m closes 2 d 0.2 ~ 1.9 m^2 of it and the
    # worst sample, 0.15 m nearer, another 2 d 0.15 ~ 1.4 m^2: infeasible with the spread, feasible without it
    fast = _diagnose(_observation(robot_speed=2.0, spread=0.15))
    assert not fast.lattice_feasible and fast.infeasible_alone == 1 and fast.lattice_feasible_mean
    assert fast.worst.best_margin < 0.0 <= fast.worst.best_margin_mean
    assert fast.worst.h_k > 0 and fast.worst.cos_k == pytest.approx(-1.0)
    assert fast.worst.delta_k == pytest.approx(1.0, abs=1e-4)
    assert fast.speed == pytest.approx(2.0) and fast.worst.closing_speed == pytest.approx(2.3)
    assert fast.worst.gap == pytest.approx(4.9 - 0.78)
    # the split of the margin: budget 0.1 h_k; the best control (full braking) leaves the robot 0.185 m nearer
    # the mean prediction (4.87 m ahead), the worst sample is 0.15 m nearer still
    r2 = 0.78**2
    assert fast.worst.budget == pytest.approx(0.1 * (4.87**2 - r2 * (1 + fast.worst.delta_k)))
    assert fast.worst.approach_cost == pytest.approx(4.87**2 - 4.685**2, rel=0.02)
    assert fast.worst.spread_cost == pytest.approx(4.685**2 - 4.535**2, rel=0.03)
    assert fast.worst.robot_closing_speed == pytest.approx(2.0)
    # the same approach at 0.5 m/s, or without the spread, is feasible
    assert _diagnose(_observation(robot_speed=0.5, spread=0.15)).lattice_feasible
    assert _diagnose(_observation(robot_speed=2.0, spread=0.0)).lattice_feasible
    # at the expectation (beta = 0.99) the two antithetic samples cancel to first order: feasible
    assert _diagnose(_observation(robot_speed=2.0, spread=0.15), "w/o adaptation: beta=0.99").lattice_feasible


def test_a_fast_close_approach_is_infeasible_even_on_the_noise_free_prediction():
    # 2 m ahead: budget 0.1 (1.97^2 - 2 R^2) ~ 0.27 m^2 against an approach of 1.97^2 - 1.785^2 ~ 0.69 m^2
    close = _diagnose(_observation(robot_speed=2.0, spread=0.0, distance=2.0), "w/o adaptation: beta=0.99")
    assert not close.lattice_feasible and not close.lattice_feasible_mean and close.infeasible_alone == 1
    assert close.worst.spread_cost == pytest.approx(0.0, abs=1e-9)
    assert close.worst.approach_cost > close.worst.budget > 0


def test_the_lattice_agrees_with_the_filter_on_a_feasible_step():
    obs = _observation(robot_speed=0.5, spread=0.15)
    sf = SafetyFilter(FIXED)
    u, info = sf.filter(obs, np.array([0.0, 3.0]))
    assert info.feasible
    diag = _diagnose(obs)
    assert diag.lattice_feasible and diag.best_joint_margin >= 0.0
    geom = fb.geometry_for(sf.config, fb.StepScene.from_observation(obs, np.array([0])))
    assert geom.kind == "zone" and geom.r_safe[0] == pytest.approx(0.78)


def test_unsupported_configurations_are_refused_by_name():
    obs = _observation(robot_speed=0.5, spread=0.15)
    cone = make_config("CBF(Cone)")
    with pytest.raises(ValueError, match="risk = 'mean'"):
        fb.diagnose_step(obs, cone, (np.full(2, -3.0), np.full(2, 3.0)), np.array([1.0]), 0.1, 0, np.zeros(1, int))
    with pytest.raises(ValueError, match="no obstacle in range"):
        fb.diagnose_step(obs, make_config(FIXED), (np.full(2, -3.0), np.full(2, 3.0)), np.array([np.nan]), 0.1, 0,
                         np.zeros(1, int))


def test_the_recorder_leaves_the_episode_unchanged_and_every_infeasible_episode_is_diagnosed():
    seeds = [10009, 10004]
    results = script.run_variant(script.VARIANTS["beta=0.01"], seeds, points=41)
    for seed, result in zip(seeds, results, strict=True):
        built = build(script.VARIANTS["beta=0.01"].method(), dict(script.TABLE2_SETTINGS))
        plain = run_episode(built.env, built.policy, seed)
        assert (result.record.outcome, result.record.steps) == (plain.outcome, plain.steps)
        assert (result.diagnosis is not None) == (plain.outcome == "infeasible")
        if result.diagnosis is not None:
            assert result.diagnosis.step == plain.steps - 1
    assert "| beta=0.01 | 2 |" in script.outcome_row("beta=0.01", results)


def test_variants_apply_the_profile_then_their_own_overrides():
    method = script.VARIANTS["beta=0.99 authors' code"].method()
    assert dict(method.env_options)["obstacle_speeds"] == (2.0,)
    assert method.filter == "w/o adaptation: beta=0.99" and dict(method.filter_options)["velocity_bound"] == "dcbf"
    without = script.VARIANTS["beta=0.99 authors' code without obstacle_speed"].method()
    assert "obstacle_speeds" not in dict(without.env_options) and dict(without.env_options)["num_samples"] == 15
    sensed = script.VARIANTS["beta=0.01 sensor 10 m"].method()
    assert dict(sensed.env_options) == {"sensor_range": 10.0}
    with pytest.raises(SystemExit):
        script.main(["--variants", "no such variant"])


def test_episode_totals_find_the_denominators_a_row_of_rates_fits():
    # 92/135, 93/135, 1/135 print as 0.681, 0.689, 0.007; no k/120 prints as 0.681
    assert 135 in fb.episode_totals((0.681, 0.689, 0.007), 100, 300)
    assert 120 not in fb.episode_totals((0.681, 0.689, 0.007), 100, 300)
    assert fb.episode_totals((0.5, 0.25), 1, 8) == [4, 8]
    brute = [n for n in range(100, 131) if any(round(k / n, 3) == 0.917 for k in range(n + 1))]
    assert fb.episode_totals((0.917,), 100, 130) == brute


def test_the_paper_totals_command_prints_every_published_row(capsys):
    script.main(["--paper-totals"])
    out = capsys.readouterr().out
    assert out.count("| Table I:") == 8 and out.count("| Table II") == 4
    assert "| Table II: fix beta=0.01 | 0.681 / 0.689 / 0.007 | 135, 270, 273 | no |" in out
