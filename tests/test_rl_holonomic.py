"""The shipped holonomic weights (the paper's RL baselines): env config on record, loading, acting."""

from __future__ import annotations

import json
import re

import gymnasium as gym
import numpy as np
import pytest

th = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import crowd_gym  # noqa: E402
from agents.extractors import CrowdNavExtractor, CrowdNavPPExtractor  # noqa: E402
from agents.rl import SHIPPED, load_policy, weights_dir  # noqa: E402

th.set_num_threads(1)
EXTRACTOR = {"crowdnav-holonomic": CrowdNavExtractor, "crowdnav++-holonomic": CrowdNavPPExtractor}
TRAINED_AS = {"crowdnav-holonomic": "crowdnav", "crowdnav++-holonomic": "crowdnav++"}
NAMES = sorted(EXTRACTOR)


def metadata(name: str) -> dict:
    """The training metadata json of the shipped weights ``name``."""
    return json.loads((weights_dir() / SHIPPED[name]).with_suffix(".json").read_text())


def holonomic_env(name: str, **overrides) -> gym.Env:
    """The env the weights were trained in (robot, max_speed from the json), with ``overrides``."""
    env_cfg = metadata(name)["env"]
    return gym.make(crowd_gym.ENV_ID, robot=env_cfg["robot"], max_speed=env_cfg["max_speed"], **overrides)


@pytest.mark.parametrize("name", NAMES)
def test_json_records_the_holonomic_deterministic_training_env(name):
    """The json says holonomic, sigma 0, the max_speed the command set, and holds no machine path."""
    stem = weights_dir() / SHIPPED[name]
    assert stem.with_suffix(".zip").stat().st_size < 2_000_000
    text = stem.with_suffix(".json").read_text()
    meta = json.loads(text)
    env_cfg = meta["env"]
    assert env_cfg["robot"] == "holonomic"
    assert env_cfg["noise_std"] == 0
    assert env_cfg["action_limit"] == env_cfg["max_speed"] > 0
    assert meta["policy"] == TRAINED_AS[name] and meta["filter"] is None
    command = meta["command"]
    assert command.startswith("python scripts/train.py")
    for flag in (f"--policy {TRAINED_AS[name]}", "--robot holonomic", "--noise-std 0 ",
                 f"--env max_speed={env_cfg['max_speed']:g}", f"--seed {meta['seed']}"):
        assert flag in command + " ", flag
    assert not re.search(r"(/work|/tmp|/home|/Users|[A-Za-z]:\\)", text), "a machine path in the json"
    assert meta["final_eval"]["sigma=0"]["episodes"] > 0


@pytest.mark.parametrize("name", NAMES)
def test_model_spaces_match_the_recorded_env(name):
    """The model was trained on the env its json describes (observation space, action limit)."""
    policy = load_policy(name)
    assert isinstance(policy.model.policy.features_extractor, EXTRACTOR[name])
    env = holonomic_env(name, noise_std=0.0)
    assert policy.model.observation_space == env.observation_space
    assert policy.action_limit == pytest.approx(float(env.action_space.high[0]))
    other = gym.make(crowd_gym.ENV_ID)  # double integrator: another action space
    assert policy.action_limit != pytest.approx(float(other.action_space.high[0]))


@pytest.mark.parametrize("name", NAMES)
def test_shipped_holonomic_policy_acts_in_the_action_space_and_reaches_goals(name):
    """Actions lie in the holonomic env's velocity box, depend on the observation and reach goals."""
    policy = load_policy(name)
    env = holonomic_env(name, noise_std=0.0)
    successes, actions = 0, []
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        policy.reset()
        done = False
        while not done:
            action = policy.act(obs)
            assert action.shape == (2,) and np.all(np.isfinite(action))
            assert env.action_space.contains(action.astype(np.float32))
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes += bool(info["is_success"])
    assert np.ptp(np.asarray(actions), axis=0).max() > 0, "the policy ignores its observation"
    assert successes >= 2
    assert load_policy(name.upper()).name == name
