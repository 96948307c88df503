"""The env options of the DiffCVaR protocol: velocity noise with rotated modes, speed-norm caps, uniform speed
draws, the outer-circle spawn with goal renewal and the random robot start and goal (crowd_gym/presets.py)."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from test_vector_env import _rollouts_match

import crowd_gym  # noqa: F401 - registers the env
from crowd_bench import runner
from crowd_gym import CrowdNavConfig, crowd, scenarios
from crowd_gym.crowd import CrowdArrays, VelocityNoise
from crowd_gym.prediction import draw_velocity_set, velocity_noise, velocity_offsets
from crowd_gym.presets import DIFFCVAR_MIXTURE, DIFFCVAR_ROTATIONS

SMALL = {"arena_size": 6.0, "circle_radius": 2.5, "robot_start_distance": 6.0, "robot_goal_min_distance": 4.0,
         "num_obstacles": 8}
"""A small arena (outer circle 4.2 m), so that obstacles reach their goals within a short test."""


def _mixture_cdf_1d(x: np.ndarray, modes) -> np.ndarray:
    """CDF at ``x`` of sum_k weight_k N(mean_k, std_k^2) for ``modes`` of (weight, mean, std)."""
    return sum(w * 0.5 * (1.0 + np.vectorize(math.erf)((x - m) / (s * math.sqrt(2.0)))) for w, m, s in modes)


def _ks_1d(values: np.ndarray, modes) -> float:
    """Kolmogorov-Smirnov distance between ``values``' empirical CDF and the 1-D mixture's."""
    x = np.sort(values)
    cdf = _mixture_cdf_1d(x, modes)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n)))


def _expected_modes(v0: float):
    """The velocity noise of a velocity (v0, 0) per axis: (weight, mean, std) of x and of y."""
    x = [(w, v0 * math.cos(a), s) for (w, s), a in zip(DIFFCVAR_MIXTURE, DIFFCVAR_ROTATIONS, strict=True)]
    y = [(w, v0 * math.sin(a), s) for (w, s), a in zip(DIFFCVAR_MIXTURE, DIFFCVAR_ROTATIONS, strict=True)]
    return x, y


def test_the_defaults_and_the_key_neutral_values_agree():
    defaults = {f.name: f.default for f in dataclasses.fields(CrowdNavConfig)}
    for name, neutral in runner.KEY_NEUTRAL_ENV.items():
        assert defaults[name] == neutral, name
    new = ("obstacle_noise", "noise_mixture_rotations", "obstacle_speed_draw", "obstacle_speed_cap", "obstacle_spawn",
           "robot_spawn", "robot_goal_min_distance")
    assert set(new) <= set(runner.KEY_NEUTRAL_ENV)
    cfg = CrowdNavConfig().replace(**{name: runner.KEY_NEUTRAL_ENV[name] for name in new})
    assert cfg == CrowdNavConfig()


def test_the_velocity_noise_has_the_stated_modes():
    """100k obstacles moving at (1, 0) m/s: the noisy velocities' x and y fit the rotated 3-mode mixture (KS < 0.01);
    without the rotations, or with the position noise's zero means, they do not."""
    n, v0 = 100_000, 1.0
    rotation, offset = velocity_noise(np.random.default_rng(0), n, DIFFCVAR_MIXTURE, DIFFCVAR_ROTATIONS)
    state = CrowdArrays(np.zeros((1, n, 2)), np.zeros((1, n, 2)), np.full((1, n, 2), 100.0), np.zeros((1, n, 2)),
                        np.full((1, n), 0.4), np.full((1, n), 10.0))
    commanded = np.zeros((1, n, 2))
    commanded[..., 0] = v0
    moved = crowd.move(state, commanded, VelocityNoise(rotation[None], offset[None]), 0.1, 6.0, False, True, 50.0)
    v = moved.velocities[0]
    np.testing.assert_array_equal(moved.positions[0], 0.1 * v)  # the obstacle moves with the noisy velocity
    modes_x, modes_y = _expected_modes(v0)
    assert _ks_1d(v[:, 0], modes_x) < 0.01 and _ks_1d(v[:, 1], modes_y) < 0.01
    unrotated = [(w, v0 if i == 0 else 0.0, s) for i, (w, _, s) in enumerate(modes_x)]
    assert _ks_1d(v[:, 1], [(w, 0.0, s) for w, _, s in modes_y]) > 0.03  # the modes' lateral means are seen
    assert _ks_1d(v[:, 0], unrotated) > 0.1
    for k, (weight, _) in enumerate(DIFFCVAR_MIXTURE[:2]):
        assert abs(np.mean(rotation == DIFFCVAR_ROTATIONS[k]) - weight) < 0.006


def test_the_velocity_noise_is_capped_and_off_near_the_goal():
    n = 2000
    rotation, offset = velocity_noise(np.random.default_rng(1), n, DIFFCVAR_MIXTURE, DIFFCVAR_ROTATIONS)
    goals = np.full((1, n, 2), 100.0)
    goals[0, : n // 2] = 0.5  # within 2 radii (0.8 m) of the start (0, 0)
    state = CrowdArrays(np.zeros((1, n, 2)), np.zeros((1, n, 2)), goals, np.zeros((1, n, 2)), np.full((1, n), 0.4),
                        np.full((1, n), 1.0))
    commanded = np.full((1, n, 2), 2.0)
    moved = crowd.move(state, commanded, VelocityNoise(rotation[None], offset[None]), 0.1, 6.0, False, True, 50.0)
    speed = np.linalg.norm(moved.velocities[0], axis=1)
    assert speed.max() <= 1.0 + 1e-9 and np.mean(speed < 1.0 - 1e-9) > 0.2  # capped in norm, some slowed by noise
    np.testing.assert_allclose(moved.velocities[0, : n // 2], np.sqrt(0.5))  # capped, no noise
    assert np.ptp(moved.velocities[0, n // 2 :, 0]) > 0.1


def test_the_prediction_samples_come_from_the_velocity_mixture():
    n, dt = 5000, 0.1
    offsets, weights, angles = draw_velocity_set(np.random.default_rng(2), n, 20, DIFFCVAR_MIXTURE,
                                                 DIFFCVAR_ROTATIONS, dt)
    np.testing.assert_allclose(weights, 1 / 20)
    velocities = np.tile([1.0, 0.0], (n, 1))
    step = (velocity_offsets(velocities, angles, offsets, dt) + dt * velocities[:, None, :]) / dt
    modes_x, modes_y = _expected_modes(1.0)
    first = step[:, :10].reshape(-1, 2)  # one member of each antithetic pair: independent draws
    assert _ks_1d(first[:, 0], modes_x) < 0.012 and _ks_1d(first[:, 1], modes_y) < 0.012  # truncation < 0.006
    np.testing.assert_allclose(offsets[:, :10], -offsets[:, 10:])
    np.testing.assert_array_equal(angles[:, :10], angles[:, 10:])


def test_the_env_observes_the_velocity_the_obstacles_moved_with():
    env = gym.make("CrowdNav-CVaR-v0", preset="diffcvar", num_obstacles=6, terminate_on_collision=False)
    obs, _ = env.reset(seed=4)
    caps = env.unwrapped.crowd.max_speeds.copy()
    assert caps.min() >= 0.5 and caps.max() <= 1.5 and len(set(caps)) == 6  # uniform draws, not a set
    for _ in range(50):
        nxt, *_ = env.step(np.zeros(2))
        pos, vel = env.unwrapped.crowd.positions, env.unwrapped.crowd.velocities
        np.testing.assert_allclose(nxt["obstacles"][:, :2], pos, atol=1e-5)
        np.testing.assert_allclose(nxt["obstacles"][:, 2:4], vel, atol=1e-6)
        np.testing.assert_allclose(pos - obs["obstacles"][:, :2], 0.1 * vel, atol=2e-5)
        assert (np.linalg.norm(vel, axis=1) <= caps + 1e-9).all()
        obs = nxt


def test_the_outer_circle_and_the_random_robot():
    cfg = CrowdNavConfig.from_kwargs(preset="diffcvar")
    radius = 6.0 * math.sqrt(2.0)
    for seed in range(20):
        sc = scenarios.generate(cfg, np.random.default_rng(seed))
        assert np.linalg.norm(sc.robot_start) == pytest.approx(6.0)
        assert np.linalg.norm(sc.robot_goal - sc.robot_start) >= 8.0 and np.abs(sc.robot_goal).max() <= 6.0
        r = np.linalg.norm(sc.starts, axis=1)
        assert (r >= radius - math.sqrt(2.0)).all() and (r <= radius + math.sqrt(2.0)).all()
        np.testing.assert_array_equal(sc.goals, -sc.starts)
        for point in (sc.robot_start, sc.robot_goal):
            assert (np.linalg.norm(sc.starts - point, axis=1) >= radius / 2).all()
        d = np.linalg.norm(sc.starts[:, None] - sc.starts[None], axis=-1) + 10 * np.eye(20)
        assert d.min() >= 0.8 + 0.25
    uni = CrowdNavConfig.from_kwargs(preset="diffcvar-unicycle")
    sc = scenarios.generate(uni, np.random.default_rng(0))
    assert np.linalg.norm(sc.robot_goal - sc.robot_start) >= 6.0


def test_outer_circle_obstacles_renew_their_goals_and_stay_in_bounds():
    env = gym.make("CrowdNav-CVaR-v0", preset="diffcvar", **SMALL, terminate_on_collision=False, time_limit=60.0)
    env.reset(seed=0)
    radius, bound = 6.0 / math.sqrt(2.0), 6.0 / math.sqrt(2.0) + 2.0
    first = env.unwrapped.crowd.goals.copy()
    for _ in range(250):
        env.step(np.zeros(2))
        assert np.abs(env.unwrapped.crowd.positions).max() <= bound
    goals = env.unwrapped.crowd.goals
    renewed = np.any(goals != first, axis=1)
    assert renewed.sum() >= 4
    r = np.linalg.norm(goals[renewed], axis=1)
    assert (np.abs(r - radius) <= 0.5 * 1.5 * math.sqrt(2.0) + 1e-9).all()


@pytest.mark.parametrize("overrides", [
    {"preset": "diffcvar", **SMALL, "time_limit": 8.0},
    {"preset": "diffcvar-unicycle", **SMALL, "time_limit": 6.0,
     "resample_predictions": True},
])
def test_the_vector_env_equals_single_envs_on_the_protocol(overrides):
    terminations, truncations = _rollouts_match(3, 200, seed=5, **overrides)
    assert terminations + truncations > 0


@pytest.mark.parametrize(("overrides", "field"), [
    ({"obstacle_noise": "rotation"}, "obstacle_noise"),
    ({"obstacle_noise": "velocity"}, "obstacle_noise"),
    ({"noise_mixture": DIFFCVAR_MIXTURE, "noise_mixture_rotations": DIFFCVAR_ROTATIONS}, "noise_mixture_rotations"),
    ({"noise_mixture": DIFFCVAR_MIXTURE, "obstacle_noise": "velocity", "noise_mixture_rotations": (0.0, 0.1)},
     "noise_mixture_rotations"),
    ({"noise_mixture": DIFFCVAR_MIXTURE, "obstacle_noise": "velocity", "noise_mixture_rotations": (0.0, 0.1, 4.0)},
     "noise_mixture_rotations"),
    ({"noise_mixture": DIFFCVAR_MIXTURE, "obstacle_noise": "velocity", "prediction_sampling": "pdf_weighted"},
     "prediction_sampling"),
    ({"obstacle_speed_cap": "disc"}, "obstacle_speed_cap"),
    ({"obstacle_speed_draw": "normal"}, "obstacle_speed_draw"),
    ({"obstacle_spawn": "ring"}, "obstacle_spawn"),
    ({"robot_spawn": "random"}, "robot_spawn"),
    ({"robot_goal_min_distance": -1.0}, "robot_goal_min_distance"),
])
def test_a_bad_protocol_option_names_the_field(overrides, field):
    with pytest.raises(ValueError, match=f"CrowdNavConfig.{field}"):
        CrowdNavConfig(**overrides)
