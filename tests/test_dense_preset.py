"""The preset for dense crowds with wide prediction noise, ``"Proposed (dense)"`` (docs/PROTOCOL.md section 2d)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from crowd_bench.methods import get_method
from safety_filter import PRESETS, SafetyFilter


def test_preset_is_the_escape_preset_with_a_fixed_level():
    dense = PRESETS["Proposed (dense)"]
    assert dense == PRESETS["Proposed (backup, escape)"].replace(risk="fixed", beta=0.35)
    assert dense.beta_u == 0.5 and dense.explicit_guarantee and dense.contact_floor  # the beta_u guarantee stays
    assert get_method("Proposed (dense)").filter == "Proposed (dense)"


def test_wide_samples_hold_the_default_at_the_floor_and_the_dense_preset_at_its_level():
    """First step of a development configuration at 15 obstacles, sigma 0.15: the adaptive level sits at the search's
    floor (the worst samples) and moves the control farther from the nominal than the fixed level, both certified."""
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=15, noise_std=0.15)
    obs, _ = env.reset(seed=20000)
    u_nom = GoToGoal.for_env(env).act(obs)
    u_def, info_def = SafetyFilter.for_env(env, "Proposed (backup, escape)").filter(obs, u_nom)
    u_den, info_den = SafetyFilter.for_env(env, "Proposed (dense)").filter(obs, u_nom)
    assert info_def.num_in_range > 0 and info_def.beta_k <= 0.002
    assert info_den.beta_k == 0.35
    np.testing.assert_array_equal(info_den.levels[info_den.in_range], 0.35)
    assert info_def.certified and info_den.certified and info_den.feasible
    assert np.linalg.norm(u_den - u_nom) < np.linalg.norm(u_def - u_nom) - 0.5
