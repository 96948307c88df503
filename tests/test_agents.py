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


def _scalar_go_to_goal(ctrl: GoToGoal, r: np.ndarray) -> np.ndarray:
    """The controller's formula on one robot row, scalar by scalar (the double integrator)."""
    def clip(x: np.ndarray, limit: float) -> np.ndarray:
        n = float(np.hypot(x[0], x[1]))
        return x if n <= limit else x * (limit / n)

    r = np.asarray(r, np.float64)
    e = r[4:6] - r[0:2]
    e = np.sign(e) * np.maximum(np.abs(e) - ctrl.dead_band, 0.0)
    return clip(ctrl.k_a * (clip(ctrl.k_v * e, ctrl.v_lim) - r[2:4]), ctrl.a_lim)


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic", "unicycle"])
def test_go_to_goal_act_batch_rows_are_act_of_each_scene_alone(robot):
    rng = np.random.default_rng(3)
    count = 64
    robots = rng.normal(0.0, 4.0, (count, 7)).astype(np.float32)
    robots[:8, 4:6] = robots[:8, 0:2] + rng.uniform(-0.04, 0.04, (8, 2)).astype(np.float32)  # in the dead band
    robots[8:16, 4:6] = robots[8:16, 0:2] + rng.uniform(-1.0, 1.0, (8, 2)).astype(np.float32)  # no norm clip
    obs = {"robot": robots, "robot_heading": rng.uniform(-np.pi, np.pi, (count, 1)).astype(np.float32)}
    env = gym.make(ENV_ID, robot=robot, num_obstacles=1)
    ctrl = GoToGoal.for_env(env)
    single = np.stack([ctrl.act({k: v[i] for k, v in obs.items()}) for i in range(count)])
    for size in (1, 5, 64):
        order = rng.permutation(count)
        got = np.empty_like(single)
        for start in range(0, count, size):
            rows = order[start:start + size]
            got[rows] = ctrl.act_batch({k: v[rows] for k, v in obs.items()})
        assert np.array_equal(got, single)
    if robot == "double_integrator":
        plain = GoToGoal()
        want = np.stack([_scalar_go_to_goal(plain, r) for r in robots])
        assert np.array_equal(plain.act_batch(obs), want)
        assert (np.hypot(*want.T) < plain.a_lim).any() and np.isclose(np.hypot(*want.T), plain.a_lim).any()
