"""The compiled loops of the crowd equal the numpy code they replaced, bit for bit.

The committed result records depend on the obstacles' exact motion and predictions, so the social forces,
the contact resolution and the constant-velocity predictions must be the same floating-point numbers as the
numpy reference (:mod:`crowd_reference`), on random inputs and on whole vector-env trajectories.
"""

from __future__ import annotations

import crowd_reference as reference
import gymnasium as gym
import numpy as np
import pytest

from crowd_gym import ENV_ID, crowd, prediction, vector_env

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


def _rollout(steps: int, seed: int, **overrides) -> list:
    """Every output of a native vector env under seeded random actions, step by step."""
    envs = gym.make_vec(ENV_ID, num_envs=8, vectorization_mode=NATIVE, **overrides)
    out = [envs.reset(seed=seed)[0]]
    rng = np.random.default_rng(seed)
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
])
def test_vector_env_trajectories_equal_those_of_the_numpy_reference(monkeypatch, overrides):
    fused = _rollout(150, 7, **overrides)
    contacts = []

    def counted(pos, radii):
        out = reference.separate_overlaps(pos, radii)
        contacts.append(out is not pos)
        return out

    monkeypatch.setattr(crowd, "social_forces", reference.social_forces)
    monkeypatch.setattr(crowd, "separate_overlaps", counted)
    monkeypatch.setattr(vector_env, "constant_velocity", reference.constant_velocity)
    ref = _rollout(150, 7, **overrides)
    assert len(contacts) == 150 and any(contacts)  # the reference ran, contacts included
    for k, (a, b) in enumerate(zip(fused, ref, strict=True)):
        for x, y in zip(_flatten(a), _flatten(b), strict=True):
            assert same_bits(x, y), f"step {k}"
