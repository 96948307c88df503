"""The compiled loops of the crowd and the step equal the numpy code they replaced, bit for bit.

The committed result records depend on the obstacles' exact motion and predictions, so the social forces,
the contact resolution, the Social Force Model's commands, the crowd's move, the step's outcome and the
observation's predictions must be the same floating-point numbers as the numpy reference
(:mod:`crowd_reference`), on random inputs and on whole single-env and vector-env trajectories.
"""

from __future__ import annotations

import dataclasses

import crowd_reference as reference
import gymnasium as gym
import numpy as np
import pytest

from crowd_gym import ENV_ID, crowd, prediction, simulation, vector_env
from crowd_gym.crowd import CrowdArrays, VelocityNoise

NATIVE = "vector_entry_point"


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Same shape, dtype and bytes (so +0.0 and -0.0 differ, and NaNs compare by their bits)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def crowd_sample(rng: np.random.Generator, batch: int, n: int, spread: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (B, N, 2) in a square of half-width ``spread`` [m] and radii (B, N) of the env's kind."""
    return rng.uniform(-spread, spread, (batch, n, 2)), rng.choice([0.3, 0.35, 0.4, 0.5], (batch, n))


@pytest.mark.parametrize(("batch", "n", "spread"), [(1, 1, 2.0), (1, 2, 0.3), (7, 5, 1.0), (64, 20, 3.0),
                                                    (16, 21, 0.8), (3, 40, 6.0)])
def test_social_forces_equal_the_numpy_reference(batch, n, spread):
    rng = np.random.default_rng(n * 100 + batch)
    for _ in range(5):
        pos, radii = crowd_sample(rng, batch, n, spread)
        for strength, force_range in ((2.0, 0.5), (1.3, 0.27)):
            assert same_bits(crowd.social_forces(pos, radii, strength, force_range),
                             reference.social_forces(pos, radii, strength, force_range))


def test_social_forces_of_coincident_agents_equal_the_reference():
    pos = np.zeros((2, 3, 2))
    pos[1, 2] = (0.1, -0.2)
    radii = np.full((2, 3), 0.3)
    assert same_bits(crowd.social_forces(pos, radii, 2.0, 0.5), reference.social_forces(pos, radii, 2.0, 0.5))


@pytest.mark.parametrize(("batch", "n", "spread"), [(1, 2, 0.3), (7, 5, 1.0), (64, 20, 3.0), (16, 20, 0.8),
                                                    (3, 40, 6.0)])
def test_contact_pass_equals_the_numpy_reference(batch, n, spread):
    rng = np.random.default_rng(n * 10 + batch)
    touched = 0
    for _ in range(5):
        pos, radii = crowd_sample(rng, batch, n, spread)
        expected = reference.separate_overlaps(pos, radii)
        touched += expected is not pos
        assert same_bits(crowd.separate_overlaps(pos, radii), expected)
    assert touched  # every setting has overlapping pairs in some draw


def test_contact_pass_without_contacts_returns_the_positions_unchanged():
    pos = np.array([[[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]])
    radii = np.full((1, 3), 0.3)
    assert same_bits(crowd.separate_overlaps(pos, radii), pos)


@pytest.mark.parametrize("lead", [(1, 5), (64, 20), (7,), (3, 4, 2)])
def test_constant_velocity_predictions_equal_the_numpy_reference(lead):
    rng = np.random.default_rng(len(lead) * 7 + lead[0])
    pos, vel = rng.uniform(-5, 5, lead + (2,)), rng.uniform(-1.5, 1.5, lead + (2,))
    offsets = rng.normal(0.0, 0.05, lead + (20, 2))
    steps = prediction.horizon_times(0.1, 5)
    for a, b in zip(prediction.constant_velocity(pos, vel, offsets, 0.1, steps),
                    reference.constant_velocity(pos, vel, offsets, 0.1, steps), strict=True):
        assert same_bits(a, b)


def _random_crowd(rng: np.random.Generator, batch: int, n: int, spread: float) -> CrowdArrays:
    """A crowd of B scenes with velocities, goals near some obstacles (turns) and speeds of the env's kind."""
    pos, radii = crowd_sample(rng, batch, n, spread)
    goals = np.where(rng.random((batch, n, 1)) < 0.3, pos + rng.normal(0, 0.2, pos.shape), -pos)
    return CrowdArrays(pos, rng.uniform(-1.5, 1.5, pos.shape), goals, rng.uniform(-spread, spread, pos.shape), radii,
                       rng.uniform(0.5, 1.5, (batch, n)))


@pytest.mark.parametrize(("batch", "n", "spread"), [(1, 1, 2.0), (1, 3, 0.5), (8, 5, 1.5), (64, 20, 3.0)])
@pytest.mark.parametrize("robot", [False, True])
def test_sfm_commands_equal_the_numpy_reference(batch, n, spread, robot):
    rng = np.random.default_rng(n * 31 + batch + robot)
    for _ in range(3):
        c = _random_crowd(rng, batch, n, spread)
        robot_pos = rng.uniform(-spread, spread, (batch, 2)) if robot else None
        for args in ((0.3, 2.0, 0.5, 1.0, 0.25), (0.3, 8.0, 0.2, 1.0 / 3.0, 0.1)):
            assert same_bits(crowd.sfm_velocity(c, robot_pos, *args), reference.sfm_velocity(c, robot_pos, *args))


@pytest.mark.parametrize(("batch", "n", "spread"), [(1, 2, 0.4), (8, 5, 1.5), (64, 20, 3.0)])
@pytest.mark.parametrize("noise", ["none", "position", "velocity"])
@pytest.mark.parametrize(("speed_norm", "outer_bound", "resolve"), [(False, None, True), (True, None, False),
                                                                    (True, 2.0, True), (False, 1.0, False)])
def test_crowd_moves_equal_the_numpy_reference(batch, n, spread, noise, speed_norm, outer_bound, resolve):
    rng = np.random.default_rng(batch * 7 + n)
    turned = 0
    for _ in range(10):
        c = _random_crowd(rng, batch, n, spread)
        commanded = rng.uniform(-3.0, 3.0, (batch, n, 2)) * np.where(rng.random((batch, n, 1)) < 0.4, 0.05, 1.0)
        drawn = {"none": None, "position": rng.normal(0, 0.1, (batch, n, 2)),
                 "velocity": VelocityNoise(rng.choice([0.0, 0.3, -0.3], (batch, n)), rng.normal(0, 0.2, (batch, n, 2)))}
        args = (commanded, drawn[noise], 0.25, 2.5, resolve, speed_norm, outer_bound)
        got, expected = crowd.move(c, *args), reference.move(c, *args)
        turned += got.goals is not c.goals
        for name in ("positions", "velocities", "goals", "starts", "radii", "max_speeds"):
            assert same_bits(getattr(got, name), getattr(expected, name)), name
    assert turned or outer_bound is not None  # goals switched in some draw (never with the outer circle)


@pytest.mark.parametrize("cost_mode", ["collision", "near_contact"])
@pytest.mark.parametrize("terminate", [True, False])
def test_step_outcomes_equal_the_numpy_reference(cost_mode, terminate):
    from crowd_gym.config import CrowdNavConfig

    config = CrowdNavConfig(num_obstacles=6, cost_mode=cost_mode, terminate_on_collision=terminate)
    params = dataclasses.replace(simulation.SimParams.from_config(config), max_steps=40)
    rng = np.random.default_rng(5 + terminate)
    flags = np.zeros(4, int)
    for _ in range(20):
        ours = simulation.SimState.empty(16, 6)
        ours.crowd = _random_crowd(rng, 16, 6, 1.5)
        ours.robot = rng.uniform(-1.5, 1.5, (16, 4))
        ours.robot_goal = ours.robot[:, :2] + rng.normal(0, 0.3, (16, 2))
        ours.steps = rng.integers(30, 45, 16)
        ours.path_length, ours.goal_distance = rng.uniform(0, 5, 16), rng.uniform(0, 3, 16)
        ours.min_separation = rng.uniform(-0.5, 1.0, 16)
        theirs = simulation.SimState(**vars(ours))
        old_pos = ours.robot[:, :2] + rng.normal(0, 0.1, (16, 2))
        (got, dist2), (expected, dist2_ref) = simulation._outcome(params, ours, old_pos), \
            reference.outcome(params, theirs, old_pos)
        assert same_bits(dist2, dist2_ref)
        for name in ("reward", "cost", "collision", "success", "terminated", "timeout"):
            assert same_bits(getattr(got, name), getattr(expected, name)), name
        assert got.terms.keys() == expected.terms.keys()
        assert all(same_bits(got.terms[k], expected.terms[k]) for k in got.terms)
        for name in ("path_length", "goal_distance", "min_separation"):
            assert same_bits(getattr(ours, name), getattr(theirs, name)), name
        flags += [got.collision.sum(), got.success.sum(), got.terminated.sum(), got.timeout.sum()]
    assert flags.all()  # collisions, successes, terminations and timeouts all occurred


@pytest.mark.parametrize("kind", ["double_integrator", "holonomic"])
def test_robot_steps_equal_the_numpy_reference(kind):
    from crowd_gym.config import CrowdNavConfig
    from crowd_gym.robot import RobotModel, robot_step

    model = RobotModel.from_config(CrowdNavConfig(robot=kind))
    rng = np.random.default_rng(len(kind))
    for batch in (1, 7, 64):
        state, action = rng.uniform(-3.0, 3.0, (batch, 4)), rng.uniform(-6.0, 6.0, (batch, 2))
        assert same_bits(robot_step(model, state, action), reference.robot_step(model, state, action))


def _rollout(steps: int, seed: int, single: bool = False, **overrides) -> list:
    """Every output of a native vector env (or one single env) under seeded random actions, step by step."""
    rng = np.random.default_rng(seed)
    if single:
        env = gym.make(ENV_ID, **overrides)
        out = [env.reset(seed=seed)[0]]
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-4.0, 4.0, 2))
            out.append((obs, np.float64(reward), terminated, truncated, info["min_separation"], info["path_length"]))
            if terminated or truncated:
                out.append(env.reset(seed=seed + len(out))[0])
        env.close()
        return out
    envs = gym.make_vec(ENV_ID, num_envs=8, vectorization_mode=NATIVE, **overrides)
    out = [envs.reset(seed=seed)[0]]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = envs.step(rng.uniform(-4.0, 4.0, (8, 2)))
        out.append((obs, reward, terminated, truncated, info["min_separation"], info["path_length"]))
    envs.close()
    return out


def _flatten(value) -> list[np.ndarray]:
    if isinstance(value, dict):
        return [a for key in sorted(value) for a in _flatten(value[key])]
    if isinstance(value, tuple):
        return [a for item in value for a in _flatten(item)]
    return [np.asarray(value)]


@pytest.mark.parametrize("overrides", [
    {"num_obstacles": 20},
    {"num_obstacles": 20, "cooperative": True},
    {"num_obstacles": 5, "noise_std": 0.0},
    {"num_obstacles": 10, "obstacle_policy": "linear", "cost_mode": "near_contact", "sensor_range": 3.0},
    {"preset": "diffcvar", "time_limit": 8.0},
    {"single": True, "num_obstacles": 10, "obstacle_policy": "mixed"},
    {"single": True, "num_obstacles": 20, "noise_std": 0.1},
])
def test_trajectories_equal_those_of_the_numpy_reference(monkeypatch, overrides):
    fused = _rollout(150, 7, **overrides)
    contacts = []

    def counted(pos, radii):
        out = reference.separate_overlaps(pos, radii)
        contacts.append(out is not pos)
        return out

    def moved(*args):
        return reference.move(*args, separate=counted)

    monkeypatch.setattr(crowd, "sfm_velocity", reference.sfm_velocity)
    monkeypatch.setattr(crowd, "move", moved)
    monkeypatch.setattr(simulation, "_outcome", reference.outcome)
    monkeypatch.setattr(simulation, "robot_step", reference.robot_step)
    monkeypatch.setattr(simulation, "masked_float32", reference.masked_float32)
    monkeypatch.setattr(simulation, "masked_observation", reference.masked_observation)
    monkeypatch.setattr(vector_env, "constant_velocity", reference.observed_predictions)
    ref = _rollout(150, 7, **overrides)
    linear = overrides.get("obstacle_policy") == "linear"
    assert len(contacts) == (0 if linear else 150) and (linear or any(contacts))  # the reference ran
    assert len(fused) == len(ref)
    for k, (a, b) in enumerate(zip(fused, ref, strict=True)):
        for x, y in zip(_flatten(a), _flatten(b), strict=True):
            assert same_bits(x, y), f"step {k}"
