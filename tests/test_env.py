"""Behaviour of CrowdNav-CVaR-v0: API conformance, determinism, physics and observation content."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym
from crowd_gym import ENV_ID, CrowdNavConfig
from crowd_gym.crowd import GOAL_REACHED
from crowd_gym.prediction import TRUNCATION
from crowd_gym.scenarios import ROBOT_CLEARANCE, SPAWN_CLEARANCE

# The one checker warning we accept, and why: actions are physical units (m/s^2 or m/s) so that a
# safety filter and a controller act on the same input; learning agents use RescaleAction([-1, 1]).
# check_env also renders in "human" mode, which on a machine without a display warns (once) that
# nothing can be shown.
ACCEPTED_WARNINGS = ("we recommend using a symmetric and normalized space", "render_mode='human' without a display")
# Largest overlap [m] between two SFM obstacles in the noiseless case (documented in docs/PROTOCOL.md).
OVERLAP_TOLERANCE = 0.05


def rollout(env, actions, seed):
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        frames.append(obs)
        if terminated or truncated:
            break
    return frames


def test_gymnasium_check_env_has_no_unexplained_warning():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID).unwrapped)
    unexplained = [str(w.message) for w in caught if not any(a in str(w.message) for a in ACCEPTED_WARNINGS)]
    assert unexplained == []


def test_stable_baselines3_check_env():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.wrappers.RescaleAction(gym.make(ENV_ID), -1.0, 1.0)
        sb3_checker.check_env(env, warn=True)
    # SB3 only knows 1-D and image Box observations, so it calls the (N, 5), (N, L) arrays
    # "unconventional" and the (N, L, 2), (N, H, 2) arrays "images"; they are meant for the attention
    # extractors in agents/extractors.py, which is SB3's own advice for such spaces. RescaleAction
    # builds its float32 Box from float64 bounds, hence the precision notes.
    explained = ("unconventional shape", "is an image", "resolution for an image", "precision lowered")
    unexplained = [str(w.message) for w in caught if not any(e in str(w.message) for e in explained)]
    assert unexplained == []


def test_same_seed_same_actions_identical_rollout():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-3, 3, size=(80, 2))
    a = rollout(gym.make(ENV_ID), actions, seed=11)
    b = rollout(gym.make(ENV_ID), actions, seed=11)
    assert len(a) == len(b)
    for oa, ob in zip(a, b, strict=True):
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])


def test_different_seeds_different_scenarios():
    starts = set()
    env = gym.make(ENV_ID).unwrapped
    for seed in range(5):
        env.reset(seed=seed)
        starts.add(tuple(np.round(env.scenario.starts.ravel(), 6)))
    assert len(starts) == 5


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_envs(mode):
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode)
    obs, _ = envs.reset(seed=3)
    assert obs["prediction_samples"].shape == (2, 5, 20, 2)
    for _ in range(5):
        obs, reward, term, trunc, info = envs.step(envs.action_space.sample())
    assert reward.shape == (2,) and "cost" in info
    envs.close()


def test_nan_action_raises_clear_error():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))


def test_out_of_bounds_action_is_clipped():
    big, edge = gym.make(ENV_ID).unwrapped, gym.make(ENV_ID).unwrapped
    big.reset(seed=1)
    edge.reset(seed=1)
    big.step(np.array([100.0, -100.0]))
    edge.step(np.array([3.0, -3.0]))
    np.testing.assert_allclose(big.robot.state, edge.robot.state)
    assert np.all(np.abs(big.robot.velocity) <= big.config.max_speed)


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic"])
def test_state_stays_finite_and_within_speed_limits(robot):
    env = gym.make(ENV_ID, robot=robot).unwrapped
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(300):
        _, reward, terminated, truncated, _ = env.step(rng.uniform(-50, 50, size=2))
        assert np.all(np.isfinite(env.robot.state)) and np.isfinite(reward)
        assert np.all(np.abs(env.robot.velocity) <= env.config.max_speed + 1e-12)
        if terminated or truncated:
            env.reset()


def test_double_integrator_matches_kinematics_below_speed_limit():
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    p, v = env.robot.position.copy(), env.robot.velocity.copy()
    a = np.array([1.0, 2.0])
    env.step(a)
    np.testing.assert_allclose(env.robot.position, p + 0.1 * v + 0.5 * 0.01 * a)
    np.testing.assert_allclose(env.robot.velocity, v + 0.1 * a)


@pytest.mark.parametrize("num_obstacles", [5, 20])
def test_sfm_obstacles_stay_in_arena_and_do_not_overlap(num_obstacles):
    env = gym.make(ENV_ID, num_obstacles=num_obstacles, noise_std=0.0).unwrapped
    half = env.config.arena_size / 2
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(200):
            env.step(np.zeros(2))
            p, r = env.crowd.positions, env.crowd.radii
            assert np.all(np.abs(p) <= half - r[:, None] + 1e-9)
            gaps = np.linalg.norm(p[:, None] - p[None], axis=2) - r[:, None] - r[None]
            np.fill_diagonal(gaps, np.inf)
            assert gaps.min() > -OVERLAP_TOLERANCE


def _obstacle_paths(cooperative: bool, robot_action: np.ndarray) -> np.ndarray:
    # a collision must not end the 60 steps: the obstacles are what is compared
    env = gym.make(ENV_ID, cooperative=cooperative, noise_std=0.05, terminate_on_collision=False).unwrapped
    env.reset(seed=5)
    path = []
    for _ in range(60):
        env.step(robot_action)
        path.append(env.crowd.positions.copy())
    return np.array(path)


def test_uncooperative_obstacles_ignore_the_robot():
    still = _obstacle_paths(False, np.zeros(2))
    moving = _obstacle_paths(False, np.array([0.0, 3.0]))
    np.testing.assert_array_equal(still, moving)


def test_cooperative_obstacles_react_to_the_robot():
    still = _obstacle_paths(True, np.zeros(2))
    moving = _obstacle_paths(True, np.array([0.0, 3.0]))
    assert not np.allclose(still, moving)


def test_obstacles_turn_around_at_their_goal():
    env = gym.make(ENV_ID, num_obstacles=1, noise_std=0.0, obstacle_policy="linear").unwrapped
    env.reset(seed=0)
    start, goal = env.scenario.starts[0].copy(), env.scenario.goals[0].copy()
    for _ in range(400):
        env.step(np.zeros(2))
        if np.allclose(env.crowd.goals[0], start):
            break
    np.testing.assert_allclose(env.crowd.goals[0], start)
    assert np.linalg.norm(env.crowd.positions[0] - goal) < GOAL_REACHED + 0.2


def test_prediction_samples_centred_on_constant_velocity_within_three_sigma():
    sigma = 0.1
    env = gym.make(ENV_ID, noise_std=sigma, num_samples=400, sensor_range=100.0).unwrapped
    obs, _ = env.reset(seed=4)
    for _ in range(3):
        obs, *_ = env.step(np.zeros(2))
    cv = obs["obstacles"][:, :2] + env.config.dt * obs["obstacles"][:, 2:4]
    offsets = obs["prediction_samples"] - cv[:, None, :]
    assert np.all(np.abs(offsets) <= TRUNCATION * sigma + 1e-5)
    np.testing.assert_allclose(offsets.mean(axis=1), 0.0, atol=1e-5)  # antithetic pairs: exact centre
    assert 0.8 * sigma < offsets.std() < 1.0 * sigma
    np.testing.assert_allclose(obs["prediction_weights"].sum(axis=1), 1.0, rtol=1e-6)


@pytest.mark.parametrize("num_samples", [1, 7, 20])
def test_samples_average_to_the_prediction_for_any_sample_count(num_samples):
    env = gym.make(ENV_ID, noise_std=0.1, num_samples=num_samples, sensor_range=100.0).unwrapped
    obs, _ = env.reset(seed=2)
    cv = obs["obstacles"][:, :2] + 0.1 * obs["obstacles"][:, 2:4]
    np.testing.assert_allclose(obs["prediction_samples"].mean(axis=1), cv, atol=1e-5)


def test_horizon_predictions_follow_constant_velocity():
    env = gym.make(ENV_ID, sensor_range=100.0, prediction_horizon=4).unwrapped
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.zeros(2))
    o = obs["obstacles"]
    for k in range(4):
        np.testing.assert_allclose(obs["predicted_positions"][:, k], o[:, :2] + (k + 1) * 0.1 * o[:, 2:4], atol=1e-5)


def test_sensor_range_masks_and_zeroes_far_obstacles():
    env = gym.make(ENV_ID, num_obstacles=10, sensor_range=3.0).unwrapped
    obs, _ = env.reset(seed=1)
    truth = env.ground_truth()
    dist = np.linalg.norm(truth["obstacle_positions"] - truth["robot_state"][:2], axis=1)
    np.testing.assert_array_equal(obs["obstacle_mask"], (dist <= 3.0).astype(np.int8))
    far = dist > 3.0
    assert far.any(), "the scenario should have obstacles out of range"
    assert np.all(obs["obstacles"][far] == 0) and np.all(obs["prediction_samples"][far] == 0)


def test_collision_ends_episode_with_cost_and_penalty():
    env = gym.make(ENV_ID, num_obstacles=1, noise_std=0.0).unwrapped
    env.reset(seed=0)
    env.crowd.positions[0] = env.robot.position + np.array([0.5, 0.0])
    _, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert terminated and not truncated and info["collision"] and info["cost"] == 1.0
    assert info["reward_terms"]["collision"] == env.config.reward.collision_penalty
    assert reward == pytest.approx(sum(info["reward_terms"].values()))


def test_success_and_timeout():
    env = gym.make(ENV_ID, num_obstacles=1, time_limit=0.5).unwrapped
    env.reset(seed=0)
    env.robot.state[:2] = env.scenario.robot_goal + np.array([0.0, -0.01])
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["is_success"] and info["reward_terms"]["success"] > 0
    env.reset(seed=0)
    truncated = False
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert truncated and info["timeout"] and not terminated
    assert info["elapsed_time"] == pytest.approx(0.5)


def test_info_tracks_path_length_and_min_separation():
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    positions = [env.robot.position.copy()]
    seps = [float(np.min(env._gaps()))]
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.0, 3.0]))
        positions.append(env.robot.position.copy())
        seps.append(np.min(np.linalg.norm(env.crowd.positions - env.robot.position, axis=1) - env.crowd.radii) - 0.38)
    assert info["path_length"] == pytest.approx(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1)))
    assert info["min_separation"] == pytest.approx(min(seps))


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="num_obstacle_count"):
        gym.make(ENV_ID, num_obstacle_count=3)
    with pytest.raises(ValueError, match=r"noise_std.*\[0.0, 1.0\]"):
        gym.make(ENV_ID, noise_std=-0.1)
    with pytest.raises(ValueError, match="robot"):
        CrowdNavConfig(robot="bicycle")
    with pytest.raises(ValueError, match="reward.discomfort_dist"):
        CrowdNavConfig.from_kwargs(reward={"discomfort_dist": -1.0})
    with pytest.raises(ValueError, match="unknown reset option"):
        gym.make(ENV_ID).reset(seed=0, options={"bogus": 1})


def test_options_pin_the_scenario():
    env = gym.make(ENV_ID, scenario="circle_crossing").unwrapped
    env.reset(seed=0, options={"scenario": "square_crossing"})
    assert env.scenario.name == "square_crossing"
    pinned = env.scenario
    env.reset(seed=99, options={"scenario": pinned})
    np.testing.assert_array_equal(env.crowd.positions, pinned.starts)


def test_scenario_starts_do_not_overlap():
    for scenario in ("circle_crossing", "square_crossing"):
        env = gym.make(ENV_ID, num_obstacles=20, scenario=scenario).unwrapped
        for seed in range(5):
            env.reset(seed=seed)
            s, r = env.scenario.starts, env.scenario.radii
            gaps = np.linalg.norm(s[:, None] - s[None], axis=2) - r[:, None] - r[None]
            np.fill_diagonal(gaps, np.inf)
            assert gaps.min() > 0
            assert env.ground_truth()["obstacle_positions"].shape == (20, 2)
            robot_gap = np.linalg.norm(s - env.scenario.robot_start, axis=1) - r - env.config.robot_radius
            assert robot_gap.min() > ROBOT_CLEARANCE - SPAWN_CLEARANCE


def test_rgb_render_and_hooks():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    calls = []
    env.unwrapped.render_hooks.append(lambda canvas: calls.append(canvas.to_px((0.0, 0.0))))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert calls == [(300.0, 300.0)]
    assert frame.std() > 0


def test_human_render_mode_runs_headless(monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    env = gym.make(ENV_ID, render_mode="human")
    env.reset(seed=0)
    env.step(np.zeros(2))
    assert env.unwrapped._window is not None
    env.close()
    assert env.unwrapped._window is None


def test_record_video_wrapper_accepts_the_env(tmp_path):
    pytest.importorskip("moviepy")
    env = gym.wrappers.RecordVideo(
        gym.make(ENV_ID, render_mode="rgb_array"), str(tmp_path / "videos"), disable_logger=True
    )
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.close()
    assert list((tmp_path / "videos").glob("*.mp4"))


def test_orca_obstacles():
    pytest.importorskip("pyrvo")
    env = gym.make(ENV_ID, obstacle_policy="orca", noise_std=0.0).unwrapped
    env.reset(seed=0)
    start = env.crowd.positions.copy()
    for _ in range(20):
        env.step(np.zeros(2))
    assert np.all(np.isfinite(env.crowd.positions))
    assert np.linalg.norm(env.crowd.positions - start, axis=1).min() > 0.1


def test_package_exports_registered_id():
    assert crowd_gym.ENV_ID in gym.registry


@pytest.mark.parametrize("resample", [False, True])
def test_uncertainty_set_is_fixed_per_episode_unless_resampled(resample):
    env = gym.make(ENV_ID, sensor_range=100.0, resample_predictions=resample).unwrapped
    offsets = []
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        cv = obs["obstacles"][:, :2] + 0.1 * obs["obstacles"][:, 2:4]
        offsets.append(obs["prediction_samples"] - cv[:, None, :])
        obs, *_ = env.step(np.zeros(2))
    same = all(np.allclose(offsets[0], o, atol=1e-5) for o in offsets[1:])
    assert same != resample
    env.reset(seed=1)
    cv = env.last_observation["obstacles"][:, :2] + 0.1 * env.last_observation["obstacles"][:, 2:4]
    assert not np.allclose(env.last_observation["prediction_samples"] - cv[:, None, :], offsets[0], atol=1e-5)
