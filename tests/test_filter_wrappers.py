"""Test suite for safety_filter.wrappers: the Gymnasium wrapper and the SB3 policy wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym  # noqa: F401  (registers the env)
from safety_filter import FilteredPolicy, SafetyFilter, SafetyFilterWrapper
from safety_filter.synthetic import go_to_goal, random_observation

ENV_ID = "CrowdNav-CVaR-v0"
INFO_KEYS = {"beta_k", "beta_bar_u", "feasible", "intervened", "u_nominal", "u_safe", "solve_time", "h_k", "cvar",
             "delta", "status", "num_solves"}


def test_wrapper_steps_with_the_safe_action_and_reports_info():
    """reset/step work, info["safety_filter"] is present, and the env executes u_safe (in bounds)."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=8), "Proposed")
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    for _ in range(15):
        action = np.array([3.0, 3.0], np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        sf = info["safety_filter"]
        assert INFO_KEYS <= set(sf)
        assert env.action_space.contains(np.asarray(sf["u_safe"], np.float32))
        np.testing.assert_allclose(sf["u_nominal"], action)
        assert np.isfinite(reward) and isinstance(sf["feasible"], bool)
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()


def test_wrapper_matches_a_direct_filter_call():
    """The wrapper's safe action is exactly SafetyFilter.filter at the last observation."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=6), "CVaR(Dist) beta=0.99")
    obs, _ = env.reset(seed=0)
    direct = SafetyFilter("CVaR(Dist) beta=0.99", env.safety_filter.dynamics)
    for _ in range(5):
        u_nom = go_to_goal(obs)
        u_direct, _ = direct.filter(obs, u_nom)
        obs, _, terminated, truncated, info = env.step(u_nom)
        np.testing.assert_allclose(info["safety_filter"]["u_safe"], u_direct)
        if terminated or truncated:
            break


def test_wrapper_passes_gymnasium_passive_checks_and_is_deterministic():
    """Gymnasium's passive reset/step checks pass, and equal seeds give equal observations and actions.

    (``check_env`` itself compares infos with ``==``, which the NaN entries of out-of-range
    obstacles never satisfy, so its checks are run piecewise here.)
    """
    from gymnasium.utils.passive_env_checker import env_reset_passive_checker, env_step_passive_checker

    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=4).unwrapped, "Proposed", record_time=False)
    runs = []
    for _ in range(2):
        obs, _ = env_reset_passive_checker(env, seed=5)
        trace = [obs["robot"].copy()]
        for _ in range(4):
            obs, _, _, _, info = env_step_passive_checker(env, env.action_space.sample() * 0 + 1.0)
            trace += [obs["robot"].copy(), info["safety_filter"]["u_safe"]]
            assert info["safety_filter"]["solve_time"] == 0.0
        runs.append(np.concatenate(trace))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_wrapper_step_before_reset_raises():
    """Stepping before reset raises gymnasium's ResetNeeded."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=2).unwrapped, "Proposed")
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2, np.float32))


def test_wrapper_works_in_a_sync_vector_env():
    """gym.make_vec(..., vectorization_mode="sync") collates info["safety_filter"] into arrays."""
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync",
                        wrappers=[lambda e: SafetyFilterWrapper(e, "Proposed")], num_obstacles=5)
    obs, _ = envs.reset(seed=1)
    for _ in range(3):
        obs, rewards, terminated, truncated, infos = envs.step(np.zeros((2, 2), np.float32))
    sf = infos["safety_filter"]
    assert sf["beta_k"].shape == (2,) and sf["u_safe"].shape == (2, 2) and sf["h_k"].shape == (2, 5)
    assert sf["feasible"].dtype == bool
    envs.close()


def test_wrapper_builds_holonomic_dynamics_from_the_env_config():
    """A holonomic env gets the single-integrator model and velocity bounds."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, robot="holonomic", num_obstacles=3), "Proposed")
    assert env.safety_filter.dynamics.control == "velocity"
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([5.0, -5.0], np.float32))
    assert np.all(np.abs(info["safety_filter"]["u_safe"]) <= 2.0 + 1e-9)


def test_render_hook_draws_zones_and_beta():
    """The render hook is registered and changes the rendered frame (dynamic zones, beta_k text)."""
    base = gym.make(ENV_ID, num_obstacles=6, render_mode="rgb_array")
    env = SafetyFilterWrapper(base, "Proposed")
    assert env.draw in base.unwrapped.render_hooks
    env.reset(seed=2)
    env.step(np.zeros(2, np.float32))
    with_hook = env.render()
    base.unwrapped.render_hooks.remove(env.draw)
    without = env.render()
    assert with_hook.shape == without.shape and with_hook.dtype == np.uint8
    assert np.any(with_hook != without)


class _DummyModel:
    """An SB3-like model acting in [-1, 1]."""

    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        batched = np.ndim(obs["robot"]) == 2
        n = obs["robot"].shape[0] if batched else 1
        act = np.tile(np.array([1.0, 0.5], np.float32), (n, 1))
        return (act if batched else act[0]), state


def test_filtered_policy_filters_in_physical_units_and_returns_model_units():
    """predict() maps [-1, 1] actions to physical units, filters them, returns the model's units, and
    handles VecEnv batches; last_infos keep the physical controls."""
    rng = np.random.default_rng(0)
    single = random_observation(rng, 4, 4)
    batch = {k: np.stack([v, random_observation(rng, 4, 4)[k]]) for k, v in single.items()}
    policy = FilteredPolicy(_DummyModel(), "Proposed", {"robot": "double_integrator", "max_accel": 3.0})
    np.testing.assert_allclose(policy.action_map.scale, [3.0, 3.0])
    a, _ = policy.predict(single)
    u_ref, _ = SafetyFilter("Proposed").filter(single, np.array([3.0, 1.5]))
    assert a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
    np.testing.assert_allclose(a * 3.0, u_ref, atol=1e-6)
    np.testing.assert_allclose(policy.last_infos[0].u_safe, u_ref)
    b, _ = policy.predict(batch, deterministic=True)
    assert b.shape == (2, 2) and len(policy.last_infos) == 2
    np.testing.assert_allclose(b[0] * 3.0, u_ref, atol=1e-6)


@pytest.mark.parametrize("preset", ["Proposed", "Proposed (sound)"])
def test_filtered_policy_filters_a_vecenv_batch_in_one_call_equal_to_single_steps(preset, monkeypatch):
    """A VecEnv batch goes through one ``filter_batch`` call; each env's control and FilterInfo equal a
    single step of a fresh filter on that env alone."""
    rng = np.random.default_rng(3)
    obs = [random_observation(rng, 5, int(rng.integers(0, 6))) for _ in range(6)]
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    config = {"robot": "double_integrator", "max_accel": 3.0}
    policy = FilteredPolicy(_DummyModel(), preset, config)
    calls = []
    original = SafetyFilter.filter_batch
    monkeypatch.setattr(SafetyFilter, "filter_batch", lambda self, *a: calls.append(1) or original(self, *a))
    actions, _ = policy.predict(batch)
    assert len(calls) == 1 and actions.shape == (6, 2) and len(policy.last_infos) == 6
    for i, o in enumerate(obs):
        u, info = SafetyFilter(preset).filter(o, np.array([3.0, 1.5]))
        np.testing.assert_allclose(actions[i] * 3.0, u, atol=1e-6)
        got = policy.last_infos[i]
        assert (got.feasible, got.certified, got.status) == (info.feasible, info.certified, info.status)
        np.testing.assert_allclose(got.levels, info.levels, atol=1e-9)


def test_filtered_policy_needs_the_robot_model():
    """Without the env (or its config) the robot model is unknown: a clear error, not a silent default."""
    with pytest.raises(ValueError, match="robot model"):
        FilteredPolicy(_DummyModel(), "Proposed")
    holonomic = {"robot": "holonomic", "max_speed": 2.0}
    policy = FilteredPolicy(_DummyModel(), "Proposed", holonomic)
    assert policy.safety_filter.dynamics.control == "velocity"
    np.testing.assert_allclose(policy.action_map.scale, [2.0, 2.0])


def test_filtered_policy_refuses_a_flattened_observation_by_name():
    """A flat array (e.g. from FlattenObservation) is refused before the model sees it, naming the Dict keys."""
    policy = FilteredPolicy(_DummyModel(), "Proposed", {"robot": "double_integrator"})
    with pytest.raises(ValueError, match="must be a mapping with keys.*'robot'"):
        policy.predict(np.zeros(40, np.float32))
