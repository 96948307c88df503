"""The shipped weights (agents/weights): loading, bounds, metadata, and running behind the safety filter."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

th = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import crowd_gym  # noqa: E402
from agents.extractors import CrowdNavExtractor, CrowdNavPPExtractor  # noqa: E402
from agents.rl import SHIPPED, load_policy, weights_dir  # noqa: E402

th.set_num_threads(1)
NAMES = ["crowdnav", "crowdnav++"]  # the double-integrator weights; the holonomic ones: test_rl_holonomic.py
EXPECTED_EXTRACTOR = {"crowdnav": CrowdNavExtractor, "crowdnav++": CrowdNavPPExtractor}


@pytest.mark.parametrize("name", NAMES)
def test_shipped_files_are_small_and_documented(name):
    stem = weights_dir() / SHIPPED[name]
    zip_path, meta_path = stem.with_suffix(".zip"), stem.with_suffix(".json")
    assert zip_path.stat().st_size < 2_000_000
    meta = json.loads(meta_path.read_text())
    assert meta["policy"] == name
    assert meta["command"].startswith("python scripts/train.py")
    assert f"--policy {name}" in meta["command"]
    for key in ("seed", "timesteps", "wall_time_s", "steps_per_s", "final_eval"):
        assert key in meta, key
    assert meta["env"]["robot"] == "double_integrator" and meta["env"]["action_limit"] == 3.0


@pytest.mark.parametrize("name", NAMES)
def test_load_policy_on_shipped_weights_acts_within_bounds(name):
    from agents.base import Policy

    policy = load_policy(name)
    assert isinstance(policy, Policy)
    assert isinstance(policy.model.policy.features_extractor, EXPECTED_EXTRACTOR[name])
    assert policy.action_limit == 3.0
    env = gym.make(crowd_gym.ENV_ID)
    obs, _ = env.reset(seed=0)
    policy.reset()
    actions = []
    for _ in range(40):
        action = policy.act(obs)
        assert action.shape == (2,) and np.all(np.isfinite(action))
        assert np.all(np.abs(action) <= 3.0)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert np.ptp(np.asarray(actions), axis=0).max() > 0, "the policy ignores its observation"
    assert load_policy(name.upper()).name == name


@pytest.mark.parametrize("name", NAMES)
def test_shipped_policy_reaches_the_goal_on_an_easy_seed(name):
    """Some seeds of the test range are solved; a broken or untrained model times out or collides."""
    policy = load_policy(name)
    env = gym.make(crowd_gym.ENV_ID, noise_std=0.0)
    successes = 0
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            done = terminated or truncated
        successes += bool(info["is_success"])
    assert successes >= 2


@pytest.mark.parametrize("name", NAMES)
def test_filtered_shipped_policy_acts_within_bounds(name):
    from safety_filter import wrappers
    env = wrappers.SafetyFilterWrapper(gym.make(crowd_gym.ENV_ID), "Proposed")
    policy = load_policy(name)
    filtered = wrappers.FilteredPolicy(policy, "Proposed", env.unwrapped.config)
    obs, _ = env.reset(seed=1)
    for _ in range(30):
        action = policy.act(obs)
        assert np.all(np.abs(action) <= 3.0)
        safe, _ = filtered.predict(obs, deterministic=True)
        assert safe.shape == (2,) and np.all(np.isfinite(safe)) and np.all(np.abs(safe) <= 3.0 + 1e-6)
        obs, _, terminated, truncated, info = env.step(action)
        assert np.all(np.abs(info["safety_filter"]["u_safe"]) <= 3.0 + 1e-6)
        if terminated or truncated:
            break
