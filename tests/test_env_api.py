"""CrowdNav-CVaR-v0 as a new user meets it: crowded scenes, configuration, episode end, cost, validation."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from crowd_gym import ENV_ID, CrowdNavConfig, scenarios
from crowd_gym.scenarios import (
    MIN_SPAWN_CLEARANCE,
    ROBOT_CLEARANCE,
    SPAWN_CLEARANCE,
    capacity,
)


# ----------------------------------------------------------------------------------- crowded scenes
class CountingGenerator:
    """Delegates to a numpy Generator and counts the calls made to it."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self.calls = 0

    def __getattr__(self, name):
        method = getattr(self._rng, name)

        def counted(*args, **kwargs):
            self.calls += 1
            return method(*args, **kwargs)

        return counted


def _assert_valid_scene(scene: scenarios.Scenario, config: CrowdNavConfig) -> None:
    r = scene.radii
    for points in (scene.starts, scene.goals):
        gaps = np.linalg.norm(points[:, None] - points[None], axis=2) - r[:, None] - r[None]
        np.fill_diagonal(gaps, np.inf)
        assert gaps.min() > MIN_SPAWN_CLEARANCE
        assert np.all(np.abs(points) <= config.arena_size / 2 - r[:, None] + 1e-9)
    for points, anchor in ((scene.starts, scene.robot_start), (scene.goals, scene.robot_goal)):
        robot_gap = np.linalg.norm(points - anchor, axis=1) - r - config.robot_radius
        assert robot_gap.min() > ROBOT_CLEARANCE - SPAWN_CLEARANCE


@pytest.mark.parametrize("scenario", ["circle_crossing", "square_crossing"])
def test_every_accepted_obstacle_count_gives_a_valid_scene(scenario):
    config = CrowdNavConfig(scenario=scenario)
    largest = capacity(config, scenario)
    assert largest >= 40  # well beyond the protocol's 20 obstacles
    for n in range(1, largest + 1):
        cfg = config.replace(num_obstacles=n)
        for seed in range(2):
            _assert_valid_scene(scenarios.generate(cfg, np.random.default_rng(seed)), cfg)
    with pytest.raises(ValueError, match=rf"num_obstacles.*at most {largest}"):
        config.replace(num_obstacles=largest + 1)


@pytest.mark.parametrize("scenario", ["circle_crossing", "square_crossing"])
def test_two_hundred_small_obstacles_fit_and_env_starts_clear(scenario):
    env = gym.make(ENV_ID, num_obstacles=200, obstacle_radii=(0.1, 0.12), scenario=scenario).unwrapped
    for seed in range(3):
        env.reset(seed=seed)
        _assert_valid_scene(env.scenario, env.config)
        assert env.min_separation > ROBOT_CLEARANCE - SPAWN_CLEARANCE


def test_crowded_scenes_are_drawn_in_a_few_vectorised_calls():
    config = CrowdNavConfig(num_obstacles=200, obstacle_radii=(0.1,))
    rng = CountingGenerator(0)
    _assert_valid_scene(scenarios.generate(config, rng), config)
    assert rng.calls <= 5  # radii, speeds, slots, jitter: not a draw per obstacle and attempt


def test_protocol_scenes_keep_the_crowdnav_draws():
    # Up to 20 obstacles the scene is still drawn obstacle by obstacle as CrowdNav does: the first
    # obstacle's start is the first candidate drawn after the radii and speeds.
    config = CrowdNavConfig(num_obstacles=5)
    scene = scenarios.generate(config, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    radii = rng.choice(np.asarray(config.obstacle_radii), size=5)
    rng.choice(np.asarray(config.obstacle_speeds), size=5)
    angle = rng.uniform(0.0, 2 * np.pi)
    start = config.circle_radius * np.array([np.cos(angle), np.sin(angle)]) + rng.uniform(-1.0, 1.0, 2)
    np.testing.assert_array_equal(scene.radii, radii)
    np.testing.assert_array_equal(scene.starts[0], np.clip(start, -6 + radii[0], 6 - radii[0]))
    np.testing.assert_array_equal(scene.goals[0], -scene.starts[0])


def test_pinned_scenario_type_that_does_not_fit_is_refused_at_reset():
    fits_square = capacity(CrowdNavConfig(), "square_crossing")
    assert capacity(CrowdNavConfig(), "circle_crossing") > fits_square  # the default layouts differ
    env = gym.make(ENV_ID, num_obstacles=fits_square + 1, scenario="circle_crossing")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"square_crossing.*at most {fits_square}"):
        env.reset(seed=0, options={"scenario": "square_crossing"})


# ------------------------------------------------------------------------------------ configuration
def test_config_is_read_only_with_a_pointer_to_configure():
    env = gym.make(ENV_ID).unwrapped
    with pytest.raises(AttributeError, match="configure"):
        env.config = CrowdNavConfig(num_obstacles=8)
    assert env.config.num_obstacles == 5


def test_configure_rebuilds_spaces_robot_crowd_and_predictor():
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    core = env.unwrapped
    core.configure(num_obstacles=8, num_samples=6, robot="holonomic", noise_std=0.1)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=1)
    assert core.observation_space["prediction_samples"].shape == (8, 6, 2)
    assert obs["prediction_samples"].shape == (8, 6, 2) and core.crowd.positions.shape == (8, 2)
    assert core.observation_space.contains(obs)
    assert core.action_space.high[0] == pytest.approx(core.config.max_speed)  # holonomic: velocity
    assert core.predictor.std == 0.1 and core.predictor.num_samples == 6
    env.step(np.array([1.0, 0.5]))
    np.testing.assert_allclose(core.robot.velocity, [1.0, 0.5])  # the holonomic model is in use


def test_config_dict_is_accepted_and_other_types_refused():
    env = gym.make(ENV_ID, config={"num_obstacles": 3, "noise_std": 0.0})
    assert env.unwrapped.config.num_obstacles == 3
    with pytest.raises(ValueError, match="config"):
        gym.make(ENV_ID, config=42)
    with pytest.raises(ValueError, match="num_obstacle_count"):
        gym.make(ENV_ID, config={"num_obstacle_count": 3})


# ------------------------------------------------------------------------------------- episode end
def test_stepping_a_finished_episode_raises_reset_needed():
    env = gym.make(ENV_ID, time_limit=0.2)
    env.reset(seed=0)
    env.step(np.zeros(2))
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert truncated and info["timeout"] and not terminated
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2))
    env.reset()
    env.step(np.zeros(2))  # a new episode steps again


def test_registration_leaves_the_time_limit_to_the_env():
    assert gym.spec(ENV_ID).max_episode_steps is None
    env = gym.make(ENV_ID)
    assert not any(isinstance(w, gym.wrappers.TimeLimit) for w in _wrappers(env))


def _wrappers(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_headless_human_render_warns_once_and_never_pauses(monkeypatch):
    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")
    paused = []
    monkeypatch.setattr(plt, "pause", lambda interval: paused.append(interval))
    env = gym.make(ENV_ID, render_mode="human")
    env.reset(seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            env.step(np.zeros(2))
    display_warnings = [w for w in caught if "without a display" in str(w.message)]
    assert len(display_warnings) == 1 and paused == []
    assert env.unwrapped._window.last_frame.shape[2] == 3
    env.close()


# ---------------------------------------------------------------------------------------- the cost
def _one_obstacle_env(**overrides):
    env = gym.make(ENV_ID, num_obstacles=1, noise_std=0.0, **overrides).unwrapped
    env.reset(seed=0)
    return env


def _place_obstacle_at_gap(env, gap: float) -> None:
    env.robot.state[:2] = 0.0  # the arena centre: no wall moves the obstacle
    env.crowd.positions[0] = env.robot.position + np.array([env.config.robot_radius + env.crowd.radii[0] + gap, 0])
    env.crowd.goals[0] = env.crowd.positions[0]  # it stays (slows to a stop on its goal)
    env.crowd.max_speeds[0] = 1e-6


def test_near_contact_cost_counts_zone_intrusions():
    env = _one_obstacle_env(cost_mode="near_contact", cost_distance=0.3)
    _place_obstacle_at_gap(env, 0.2)
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert info["cost"] == 1.0 and not info["collision"] and not terminated
    plain = _one_obstacle_env()
    _place_obstacle_at_gap(plain, 0.2)
    assert plain.step(np.zeros(2))[4]["cost"] == 0.0  # collision mode: no contact, no cost


def test_non_terminating_collisions_continue_with_cost_and_penalty():
    env = _one_obstacle_env(terminate_on_collision=False)
    _place_obstacle_at_gap(env, -0.1)
    for _ in range(3):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert info["collision"] and info["cost"] == 1.0 and not terminated and not truncated
        assert info["reward_terms"]["collision"] == env.config.reward.collision_penalty
    assert env.steps == 3


# -------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cooperative", "no", "cooperative.*True or False"),
        ("resample_predictions", 1, "resample_predictions.*True or False"),
        ("terminate_on_collision", "yes", "terminate_on_collision"),
        ("obstacle_radii", (np.inf,), "obstacle_radii.*finite"),
        ("obstacle_radii", (0.3, np.nan), "obstacle_radii.*finite"),
        ("obstacle_speeds", (-1.0,), "obstacle_speeds"),
        ("obstacle_radii", 0.3, "obstacle_radii.*tuple"),
        ("obstacle_speeds", "fast", "obstacle_speeds.*tuple"),
        ("num_obstacles", 5.0, "num_obstacles.*int"),
        ("num_obstacles", True, "num_obstacles.*int"),
        ("num_samples", 0, "num_samples"),
        ("noise_std", "0.1", "noise_std.*real number"),
        ("dt", np.inf, "dt"),
        ("cost_mode", "hazard", "cost_mode.*near_contact"),
        ("reward", 3, "reward"),
    ],
)
def test_bad_field_values_raise_value_error_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        CrowdNavConfig.from_kwargs(**{field: value})


def test_numpy_scalars_are_accepted_as_python_numbers():
    cfg = CrowdNavConfig(num_obstacles=np.int64(7), noise_std=np.float32(0.5), cooperative=np.bool_(True),
                         obstacle_radii=np.array([0.3, 0.4]))
    assert cfg.num_obstacles == 7 and type(cfg.num_obstacles) is int
    assert type(cfg.noise_std) is float and cfg.cooperative is True
    assert cfg.obstacle_radii == (0.3, 0.4)
    env = gym.make(ENV_ID, num_obstacles=np.int64(7))
    assert env.reset(seed=0)[0]["obstacles"].shape == (7, 5)
