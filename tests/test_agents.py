"""The nominal controller and ORCA policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from agents import GoToGoal, OrcaPolicy, Policy
from crowd_gym import ENV_ID


def test_go_to_goal_points_at_goal_and_respects_norm_limits():
    ctrl = GoToGoal()
    obs = {"robot": np.array([0.0, -6.0, 0.0, 0.0, 0.0, 6.0, 0.38], np.float32)}
    a = ctrl.act(obs)
    assert a[0] == pytest.approx(0.0) and a[1] > 0
    assert np.hypot(*a) <= np.sqrt(2) * 3.0 + 1e-9
    at_goal = {"robot": np.array([0.0, 6.0, 0.0, 0.0, 0.0, 6.0, 0.38], np.float32)}
    np.testing.assert_allclose(ctrl.act(at_goal), 0.0)


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic"])
def test_go_to_goal_reaches_goal_without_obstacles_in_range(robot):
    env = gym.make(ENV_ID, robot=robot, num_obstacles=1, sensor_range=0.1, obstacle_radii=(0.3,))
    env.unwrapped.config  # noqa: B018 - the env exposes its config
    ctrl = GoToGoal.for_env(env)
    assert isinstance(ctrl, Policy)
    obs, _ = env.reset(seed=0)
    env.unwrapped.crowd.positions[:] = 50.0  # move the only obstacle far away
    env.unwrapped.crowd.goals[:] = 50.0
    for _ in range(500):
        obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
        if terminated or truncated:
            break
    assert info["is_success"]


def test_go_to_goal_rejects_unknown_robot():
    with pytest.raises(ValueError, match="robot"):
        GoToGoal(robot="bicycle")


def test_orca_avoids_a_head_on_obstacle():
    pytest.importorskip("pyrvo")
    env = gym.make(ENV_ID, robot="holonomic", num_obstacles=1, noise_std=0.0, obstacle_policy="linear",
                   obstacle_speeds=(0.6,), obstacle_radii=(0.3,))
    policy = OrcaPolicy.for_env(env)
    obs, _ = env.reset(seed=0)
    crowd = env.unwrapped.crowd
    crowd.positions[0] = [0.05, 2.0]
    crowd.goals[0] = [0.05, -6.0]
    min_sep = np.inf
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        min_sep = min(min_sep, info["min_separation"])
        if terminated or truncated:
            break
    assert not info["collision"] and min_sep > 0
    assert info["is_success"] and min_sep < 0.5  # it passed the obstacle closely rather than waiting


def test_orca_needs_holonomic_robot():
    pytest.importorskip("pyrvo")
    with pytest.raises(ValueError, match="holonomic"):
        OrcaPolicy.for_env(gym.make(ENV_ID))
