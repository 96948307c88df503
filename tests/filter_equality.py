"""Shared helpers of the filter's tests: two steps' infos, a batch against its single steps, a seeded rollout."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from safety_filter import BatchInfo, SafetyFilter, kernels


def info_dict(info: Any) -> dict[str, Any]:
    """A ``FilterInfo``'s :meth:`as_dict`, or a batch env's entries (``BatchInfo.env``) without ``reference``."""
    if hasattr(info, "as_dict"):
        return info.as_dict()
    return {key: value for key, value in info.items() if key != "reference"}


def assert_same_info(got: Any, want: Any) -> None:
    """Every field (but the wall time) of two step infos equal to 1e-9: ``FilterInfo`` or ``BatchInfo.env(i)``."""
    g, w = info_dict(got), info_dict(want)
    assert set(g) == set(w)
    for key, value in w.items():
        if key == "solve_time":
            continue
        if isinstance(value, np.ndarray):
            np.testing.assert_allclose(g[key], value, atol=1e-9, rtol=0, err_msg=key)
        elif isinstance(value, float):
            assert g[key] == pytest.approx(value, abs=1e-9), key
        else:
            assert g[key] == value, key


def stack(observations: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Observations of the same layout as one batch (leading axis B)."""
    return {key: np.stack([o[key] for o in observations]) for key in observations[0]}


def assert_batch_equals_single_steps(sf: SafetyFilter, batch: dict[str, np.ndarray], u: np.ndarray,
                                     observations: list[dict[str, np.ndarray]]) -> tuple[np.ndarray, BatchInfo]:
    """``sf.filter_batch(batch, u)`` equals ``sf.filter(observations[i], u[i])`` for every env i.

    ``u_safe`` to 1e-9 and every ``FilterInfo`` field the batch carries; each scene is a new episode for the single
    step (``sf.reset()``: no stall or recovery history), as it is for env i of the batch's first call.

    Returns:
        The batch's ``(u_safe (B, 2), BatchInfo)``.
    """
    u_b, info = sf.filter_batch(batch, u)
    assert u_b.shape == (len(observations), 2) and len(info) == len(observations)
    for i, obs in enumerate(observations):
        sf.reset()
        u_i, f_i = sf.filter(obs, u[i])
        np.testing.assert_allclose(u_b[i], u_i, atol=1e-9, rtol=0)
        assert_same_info(info.env(i), f_i)
    return u_b, info


@contextmanager
def compiled_path(enabled: bool) -> Iterator[None]:
    """Run the block on the compiled path (True) or the numpy reference path (False); the default is restored."""
    saved = kernels.compiled_default()
    kernels.set_compiled(enabled)
    try:
        yield
    finally:
        kernels.set_compiled(saved)


def go_to_goal(obs: dict[str, Any]) -> np.ndarray:
    """A go-to-goal acceleration of the double integrator, (2,) [m/s^2], from the observation's robot row."""
    r = obs["robot"]
    return np.clip(1.5 * (r[4:6] - r[0:2]) - 2.0 * r[2:4], -3.0, 3.0)


def rollout(sf: SafetyFilter, seed: int, steps: int, **env_kw: Any) -> list[tuple[dict[str, Any], np.ndarray, Any]]:
    """(observation, executed control, info) of each step of one seeded go-to-goal episode behind ``sf``.

    ``sf`` is reset first; the episode stops after ``steps`` steps or when the env ends it.
    """
    env = gym.make("CrowdNav-CVaR-v0", **env_kw)
    obs, _ = env.reset(seed=seed)
    sf.reset()
    out = []
    for _ in range(steps):
        u, info = sf.filter(obs, go_to_goal(obs))
        out.append((obs, u, info))
        obs, _, term, trunc, _ = env.step(u)
        if term or trunc:
            break
    return out
