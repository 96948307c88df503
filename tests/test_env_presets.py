"""Named env presets (crowd_gym.presets) and the Gaussian-mixture noise option (CrowdNavConfig.noise_mixture)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym  # noqa: F401 - registers the env
from crowd_bench import runner
from crowd_bench.methods import get_method
from crowd_bench.sweep import load_sweep, parse_sweep, sweep_specs
from crowd_gym import CrowdNavConfig
from crowd_gym.prediction import draw_sample_set, mixture_modes, mixture_noise
from crowd_gym.presets import PRESETS

MIXTURE = ((0.5, 0.05), (0.3, 0.2), (0.2, 0.4))


def _mixture_cdf(r: np.ndarray, mixture) -> np.ndarray:
    """CDF of the radius |w| of 2-D draws w ~ sum_k weight_k N(0, std_k^2 I) (a mixture of Rayleighs)."""
    return sum(w * (1.0 - np.exp(-0.5 * r * r / (s * s))) for w, s in mixture)


def _ks(radii: np.ndarray, mixture) -> float:
    """Kolmogorov-Smirnov distance between the radii's empirical CDF and the mixture's."""
    r = np.sort(radii)
    cdf = _mixture_cdf(r, mixture)
    n = len(r)
    return float(max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n)))


@pytest.mark.parametrize("name", list(PRESETS))
def test_each_preset_builds_and_steps(name):
    env = gym.make("CrowdNav-CVaR-v0", preset=name)
    cfg = env.unwrapped.config
    for field, value in PRESETS[name].items():
        assert getattr(cfg, field) == value, field
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, _, terminated, truncated, _ = env.step(np.zeros(2))
        if terminated or truncated:
            break
    assert obs["obstacles"].shape == (cfg.num_obstacles, 5)
    assert env.observation_space.contains(obs)


def test_the_diffcvar_preset_is_the_published_protocol():
    cfg = CrowdNavConfig.from_kwargs(preset="diffcvar")
    assert cfg.num_obstacles == 20 and cfg.obstacle_radii == (0.4,)
    assert cfg.obstacle_speeds == (0.5, 1.5) and cfg.obstacle_speed_draw == "uniform"
    assert cfg.obstacle_speed_cap == "norm" and cfg.obstacle_spawn == "outer_circle"
    assert [w for w, _ in cfg.noise_mixture] == [0.6, 0.2, 0.2] and [s for _, s in cfg.noise_mixture] == [0.1, 0.2, 0.2]
    assert cfg.obstacle_noise == "velocity" and cfg.noise_mixture_rotations[1] == pytest.approx(0.2915, abs=1e-4)
    assert (cfg.sfm_strength, cfg.sfm_range, cfg.sfm_relaxation) == (8.0, 0.2, pytest.approx(1 / 3))
    assert cfg.robot == "holonomic" and cfg.max_speed == 1.5 and cfg.robot_radius == 0.3
    assert cfg.max_steps == 400 and cfg.goal_tolerance == 0.3 and cfg.robot_spawn == "circle_random"
    assert cfg.robot_goal_min_distance == 8.0 and cfg.sensor_range == 15.0
    uni = CrowdNavConfig.from_kwargs(preset="diffcvar-unicycle")
    assert uni == cfg.replace(robot="unicycle", max_turn_rate=1.57, goal_tolerance=0.6, robot_goal_min_distance=6.0)
    variants = {n: CrowdNavConfig.from_kwargs(preset=n) for n in ("diffcvar-orca", "diffcvar-30", "diffcvar-r0.5")}
    assert variants["diffcvar-orca"] == cfg.replace(obstacle_policy="orca")
    assert variants["diffcvar-30"] == cfg.replace(num_obstacles=30)
    assert variants["diffcvar-r0.5"] == cfg.replace(obstacle_radii=(0.5,))


def test_explicit_overrides_win_over_the_preset_and_unknown_names_list_the_valid_ones():
    env = gym.make("CrowdNav-CVaR-v0", preset="diffcvar-30", num_obstacles=12, robot="double_integrator")
    cfg = env.unwrapped.config
    assert cfg.num_obstacles == 12 and cfg.robot == "double_integrator" and cfg.obstacle_radii == (0.4,)
    base = CrowdNavConfig(cost_distance=0.5, time_limit=20.0)
    cfg = CrowdNavConfig.coerce(base, preset="diffcvar", max_speed=1.0)
    assert cfg.cost_distance == 0.5 and cfg.time_limit == 40.0 and cfg.max_speed == 1.0 and cfg.num_obstacles == 20
    cfg = env.unwrapped.configure(preset="diffcvar-r0.5", time_limit=10.0)
    assert cfg.obstacle_radii == (0.5,) and cfg.num_obstacles == 20 and cfg.time_limit == 10.0
    with pytest.raises(ValueError, match=r"preset = 'diffcvar-bicycle'.*diffcvar-orca"):
        gym.make("CrowdNav-CVaR-v0", preset="diffcvar-bicycle")


@pytest.mark.parametrize("value", ["0.1", 0.1, ((0.5, 0.1),), ((1.0, -0.1),), ((1.0, 0.1, 2.0),),
                                   ((0.0, 0.1), (1.0, 0.1)), ((True, 0.1),), ()])
def test_a_bad_mixture_names_the_field(value):
    with pytest.raises(ValueError, match="CrowdNavConfig.noise_mixture"):
        CrowdNavConfig(noise_mixture=value)


def test_mixture_lists_are_stored_as_tuples_and_the_default_keeps_the_record_keys():
    assert CrowdNavConfig(noise_mixture=[[0.5, 0.1], [0.5, 0.2]]).noise_mixture == ((0.5, 0.1), (0.5, 0.2))
    assert runner.KEY_NEUTRAL_ENV["noise_mixture"] is None and CrowdNavConfig().noise_mixture is None
    spec = runner.EpisodeSpec.make(get_method("Proposed"), {"num_obstacles": 5}, 30000)
    assert "noise_mixture" not in spec.env_config() or spec.env_config()["noise_mixture"] is None
    mixed = runner.EpisodeSpec.make(get_method("Proposed"), {"num_obstacles": 5, "noise_mixture": MIXTURE}, 30000)
    assert mixed.key != spec.key


def test_mixture_modes_have_the_configured_weights():
    """200k draws: each mode's frequency within 0.006 of its weight (about 6 binomial standard deviations)."""
    std = mixture_modes(np.random.default_rng(0), (200_000,), MIXTURE)
    for weight, s in MIXTURE:
        assert abs(np.mean(std == s) - weight) < 0.006
    skewed = ((0.45, 0.05), (0.35, 0.2), (0.2, 0.4))  # the check sees a 0.05 error in a weight
    assert any(abs(np.mean(std == s) - w) >= 0.006 for w, s in skewed)


def test_mixture_noise_has_the_configured_distribution():
    """The radius of 100k noise draws fits the mixture (KS < 0.01); a Gaussian of the same variance does not."""
    noise = np.concatenate([mixture_noise(np.random.default_rng(i), 1000, MIXTURE) for i in range(100)])
    radii = np.linalg.norm(noise, axis=1)
    assert _ks(radii, MIXTURE) < 0.01
    std = np.sqrt(sum(w * s * s for w, s in MIXTURE))
    assert np.std(noise, axis=0) == pytest.approx([std, std], rel=0.02)
    assert _ks(radii, ((1.0, std),)) > 0.05


def test_the_env_moves_obstacles_with_the_mixture_noise():
    """Linear obstacles: position change minus dt x commanded velocity is the step noise; it fits the mixture."""
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=3, obstacle_policy="linear", noise_mixture=MIXTURE,
                   sensor_range=100.0, robot="holonomic", terminate_on_collision=False)
    residuals = []
    for episode in range(40):
        obs, _ = env.reset(seed=episode)
        for _ in range(60):
            nxt, *_ = env.step(np.zeros(2))
            residuals.append(nxt["obstacles"][:, :2] - obs["obstacles"][:, :2] - 0.1 * nxt["obstacles"][:, 2:4])
            obs = nxt
    radii = np.linalg.norm(np.concatenate(residuals).astype(float), axis=1)
    assert len(radii) == 7200
    assert _ks(radii, MIXTURE) < 0.03  # 7200 draws: the 1e-6 KS quantile is about 0.031 / sqrt(2)
    std = np.sqrt(sum(w * s * s for w, s in MIXTURE))
    assert _ks(radii, ((1.0, std),)) > 0.06


@pytest.mark.parametrize("sampling", ["truncated", "pdf_weighted"])
def test_prediction_samples_are_drawn_from_the_mixture(sampling):
    rng = np.random.default_rng(1)
    offsets, weights = draw_sample_set(rng, 2000, 20, 0.05, sampling, MIXTURE)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    radii = np.linalg.norm(offsets[:, :10] if sampling == "truncated" else offsets, axis=-1).ravel()
    if sampling == "truncated":  # truncation at 3 std per axis moves the CDF by < 0.006
        np.testing.assert_allclose(offsets[:, :10], -offsets[:, 10:])
        assert _ks(radii, MIXTURE) < 0.012
    else:
        assert _ks(radii, MIXTURE) < 0.01
        assert weights.std() > 0  # density weights, not uniform


def test_the_env_draws_prediction_samples_from_the_mixture_unless_prediction_std_is_set():
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=20, noise_mixture=MIXTURE, sensor_range=100.0)
    pairs = []
    for episode in range(60):
        obs, _ = env.reset(seed=episode)
        samples = obs["prediction_samples"].astype(float)
        pairs.append(samples[:, :10] - samples.mean(axis=1, keepdims=True))
    radii = np.linalg.norm(np.concatenate(pairs), axis=-1).ravel()
    assert _ks(radii, MIXTURE) < 0.025  # 12000 draws
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=20, noise_mixture=MIXTURE, prediction_std=0.01)
    obs, _ = env.reset(seed=0)
    spread = obs["prediction_samples"] - obs["prediction_samples"].mean(axis=1, keepdims=True)
    assert np.abs(spread).max() <= 0.03 + 1e-5  # the Gaussian of prediction_std, truncated at 3 std


def test_the_vector_env_gives_each_scene_the_single_env_mixture_episode():
    kwargs = {"preset": "diffcvar", "time_limit": 3.0}
    envs = gym.make_vec("CrowdNav-CVaR-v0", num_envs=3, vectorization_mode="vector_entry_point", **kwargs)
    singles = [gym.make("CrowdNav-CVaR-v0", **kwargs) for _ in range(3)]
    seeds = [5, 6, 7]
    obs, _ = envs.reset(seed=seeds)
    single_obs = [e.reset(seed=s)[0] for e, s in zip(singles, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(20):
        for i in range(3):
            for key in ("obstacles", "prediction_samples", "prediction_weights"):
                np.testing.assert_array_equal(obs[key][i], single_obs[i][key])
        actions = rng.uniform(-1.5, 1.5, (3, 2))
        obs, *_ = envs.step(actions)
        single_obs = [e.step(a)[0] for e, a in zip(singles, actions, strict=True)]
    with pytest.raises(ValueError, match="obstacle_policy='orca'"):
        gym.make_vec("CrowdNav-CVaR-v0", num_envs=2, vectorization_mode="vector_entry_point", preset="diffcvar-orca")


def test_the_sweep_key_selects_the_preset():
    sweep = load_sweep("sweeps/diffcvar.toml")
    assert sweep.swept == ["env.preset", "env.noise_mixture", "env.noise_mixture_rotations"]
    specs = [s for _, s in sweep_specs(sweep, [get_method(m) for m in sweep.methods], [30000])]
    configs = {dict(s.env)["preset"]: s.env_config() for s in specs if "noise_mixture" not in dict(s.env)}
    assert set(configs) == set(PRESETS) - {"diffcvar-unicycle"} and len(specs) == 5  # the unicycle: its own sweep
    (diagnosis,) = [s.env_config() for s in specs if "noise_mixture" in dict(s.env)]
    assert diagnosis["noise_mixture"] == ((1.0, 0.1),) and diagnosis["noise_mixture_rotations"] == (0.0,)
    assert diagnosis["num_obstacles"] == 20 and diagnosis["obstacle_noise"] == "velocity"
    assert configs["diffcvar-30"]["num_obstacles"] == 30 and configs["diffcvar-r0.5"]["obstacle_radii"] == (0.5,)
    assert all(c["robot"] == "holonomic" and c["noise_mixture"] is not None for c in configs.values())
    assert len({s.key for s in specs}) == 5
    data = {"methods": ["Proposed"], "grid": [{"env": {"preset": ["diffcvar", "nope"]}}]}
    with pytest.raises(ValueError, match=r"grid\[0\].env.preset = 'nope'.*choose one of"):
        parse_sweep(data)
