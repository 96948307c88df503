"""Bad input to the filter: every entry point, on both engines, rejects it with a ValueError naming the key, or
returns a finite answer whose ``feasible`` implies ``certified`` for the sound preset."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from safety_filter import SafetyFilter, kernels
from safety_filter.problem import MAX_MAGNITUDE, OBS_KEYS
from safety_filter.synthetic import go_to_goal, random_observation

SOUND = "Proposed (sound)"
PRESETS = ("Proposed", SOUND)
ENGINES = ("numpy", "compiled")
ENTRIES = ("filter", "filter_batch")
KEYS = ("robot", "obstacles", "prediction_samples", "prediction_weights")
"""The observation keys holding physical values (the mask is 0/1, checked on its own)."""
SETTINGS = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
"""The ``engine`` fixture sets the path once per test (not per example), as intended."""
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(params=ENGINES)
def engine(request):
    """Run the test on the numpy reference path and on the compiled path (the module default restored after)."""
    saved = kernels.use_compiled()
    if request.param == "compiled":
        assert kernels.NUMBA_AVAILABLE
        kernels.warmup()
    kernels.set_compiled(request.param == "compiled")
    yield request.param
    kernels.set_compiled(saved)


def _scene(seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A random observation with obstacles in range (float64 arrays) and its go-to-goal nominal control."""
    rng = np.random.default_rng(seed)
    obs = random_observation(rng, 4, int(rng.integers(1, 5)), num_samples=5, min_distance=float(rng.uniform(-0.3, 1.0)))
    obs = {key: np.asarray(value, dtype=float) for key, value in obs.items()}
    return obs, go_to_goal(obs)


def _run(entry: str, sf: SafetyFilter, obs: dict[str, np.ndarray], u_nom: np.ndarray, size: int = 3):
    """``(u_safe (2,), info dict)`` of ``obs`` through ``filter``, or through ``filter_batch`` as env 1 of a batch
    whose other envs are random scenes."""
    if entry == "filter":
        u, info = sf.filter(obs, u_nom)
        return u, info.as_dict()
    scenes = [_scene(1000 + i) for i in range(size)]
    scenes[1] = (obs, u_nom)
    batch = {key: np.stack([o[key] for o, _ in scenes]) for key in OBS_KEYS}
    u, info = sf.filter_batch(batch, np.stack([u for _, u in scenes]))
    return u[1], info.env(1)


def _key_error(key: str, entry: str) -> str:
    """The pattern a ValueError about ``key`` matches (a batch also names the env)."""
    pattern = re.escape(f"observation[{key!r}]")
    return pattern + (r".*env 1" if entry == "filter_batch" else "")


def _assert_finite_and_sound(sf: SafetyFilter, u: np.ndarray, info: dict) -> None:
    """``u`` and every info field finite (per-obstacle fields on the in-range rows); sound: feasible => certified."""
    assert np.all(np.isfinite(u))
    in_range = np.asarray(info["in_range"], dtype=bool)
    for key, value in info.items():
        arr = np.asarray(value)
        if arr.dtype.kind != "f":
            continue
        if key == "calibration_radius" and not sf.config.calibration:
            continue  # NaN without calibration
        if arr.shape == in_range.shape:
            arr = arr[np.asarray(info["calibration_scored"], bool) if key == "calibration_miss" else in_range]
        assert np.all(np.isfinite(arr)), key
    if sf.config.formulation == "sound":
        assert info["certified"] or not info["feasible"]


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("key", KEYS)
@SETTINGS
@given(seed=seeds, exponent=st.floats(np.log10(MAX_MAGNITUDE) + 1e-6, 308.0), negative=st.booleans(),
       where=st.integers(0, 10**6))
def test_magnitudes_beyond_the_bound_are_rejected_naming_the_key(engine, entry, key, seed, exponent, negative, where):
    """|value| > 1e6 anywhere (an in-range sample, a masked row, the robot state) is a ValueError naming the key:
    never a NaN margin, an uncertified feasible step or an error from deep inside the step."""
    obs, u_nom = _scene(seed)
    flat = obs[key].reshape(-1)
    flat[where % flat.size] = (-1.0 if negative else 1.0) * 10.0**exponent
    for preset in PRESETS:
        with pytest.raises(ValueError, match=_key_error(key, entry)):
            _run(entry, SafetyFilter(preset), obs, u_nom)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("key", KEYS)
@SETTINGS
@given(seed=seeds, exponent=st.floats(1.0, np.log10(MAX_MAGNITUDE)), negative=st.booleans(),
       where=st.integers(0, 10**6))
def test_magnitudes_within_the_bound_give_a_finite_answer_or_name_the_key(engine, entry, key, seed, exponent,
                                                                          negative, where):
    """|value| <= 1e6 anywhere: a finite answer (the sound preset's ``feasible`` implies ``certified``), or a
    ValueError naming the changed key (a negative radius or weight)."""
    obs, u_nom = _scene(seed)
    flat = obs[key].reshape(-1)
    flat[where % flat.size] = (-1.0 if negative else 1.0) * 10.0**exponent
    for preset in PRESETS:
        sf = SafetyFilter(preset)
        try:
            u, info = _run(entry, sf, obs, u_nom)
        except ValueError as error:
            assert re.search(_key_error(key, entry), str(error)), error
            continue
        _assert_finite_and_sound(sf, u, info)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("bad", ["complex", "column", "row", "text"])
def test_malformed_nominal_controls_are_rejected(engine, entry, bad):
    """A complex, (2, 1)- or (1, 2)-shaped or non-numeric nominal control is a ValueError naming ``u_nominal``
    (never a silently dropped imaginary part or a reshaped control)."""
    obs, u_nom = _scene(7)
    size = 3
    batch = {key: np.stack([obs[key]] * size) for key in OBS_KEYS}
    u_batch = np.stack([u_nom] * size)
    values = {
        "complex": (u_nom + 1j, u_batch + 1j),
        "column": (u_nom[:, None], u_batch[..., None]),
        "row": (u_nom[None], u_batch[None]),
        "text": (np.array(["1", "x"]), np.full((size, 2), "x")),
    }
    single, batched = values[bad]
    for preset in PRESETS:
        sf = SafetyFilter(preset)
        with pytest.raises(ValueError, match="u_nominal"):
            if entry == "filter":
                sf.filter(obs, single)
            else:
                sf.filter_batch(batch, batched)


@pytest.mark.parametrize("entry", ENTRIES)
def test_masked_rows_are_validated_like_in_range_rows(engine, entry):
    """A negative radius on a masked row is a ValueError naming ``obstacles``; a zero radius there (the env's
    padding) is accepted and the row is ignored, as is a complex entry anywhere rejected."""
    obs, u_nom = _scene(3)
    masked = np.flatnonzero(obs["obstacle_mask"] == 0)
    if masked.size == 0:
        obs["obstacle_mask"][-1] = 0
        masked = np.array([obs["obstacle_mask"].size - 1])
    row = int(masked[0])
    for preset in PRESETS:
        padded = {key: value.copy() for key, value in obs.items()}
        padded["obstacles"][row] = 0.0
        padded["prediction_samples"][row] = 0.0
        u, info = _run(entry, SafetyFilter(preset), padded, u_nom)
        assert not info["in_range"][row] and np.isnan(info["h_k"][row])
        negative = {key: value.copy() for key, value in padded.items()}
        negative["obstacles"][row, 4] = -0.5
        with pytest.raises(ValueError, match=_key_error("obstacles", entry)):
            _run(entry, SafetyFilter(preset), negative, u_nom)
        complex_obs = {**padded, "prediction_samples": padded["prediction_samples"] + 0j}
        complex_obs["prediction_samples"][row, 0, 0] += 1j
        with pytest.raises(ValueError, match=re.escape("observation['prediction_samples']")):
            _run(entry, SafetyFilter(preset), complex_obs, u_nom)


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic"])
def test_the_env_never_produces_values_beyond_the_bound(robot):
    """The env's observation space bounds every key the filter reads within MAX_MAGNITUDE, and its masked rows
    are zeros (radius 0: accepted), along a rollout."""
    env = gym.make("CrowdNav-CVaR-v0", robot=robot, num_obstacles=20)
    for key in OBS_KEYS:
        space = env.observation_space[key]
        low, high = (space.low, space.high) if hasattr(space, "low") else (0, 1)
        assert np.max(np.abs(low)) <= MAX_MAGNITUDE and np.max(np.abs(high)) <= MAX_MAGNITUDE, key
    obs, _ = env.reset(seed=4)
    sf = SafetyFilter(SOUND)
    masked_rows = 0
    for _ in range(20):
        masked = obs["obstacle_mask"] == 0
        masked_rows += int(masked.sum())
        assert np.all(obs["obstacles"][masked] == 0.0)
        u, info = sf.filter(obs, np.zeros(2))
        assert info.certified or not info.feasible
        obs, *_ = env.step(u.astype(np.float32))
    assert masked_rows > 0
    env.close()
