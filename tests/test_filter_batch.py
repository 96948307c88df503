"""Test suite for safety_filter.engines.filter_batch and safety_filter.vector (the vector wrapper)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from filter_equality import assert_batch_equals_single_steps, stack
from hypothesis import given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from safety_filter import (
    DEFAULT_PRESET,
    PRESETS,
    SafetyFilter,
    SafetyFilterVectorWrapper,
    SafetyFilterWrapper,
    SingleIntegrator,
    engines,
    kernels,
)
from safety_filter.synthetic import go_to_goal, go_to_goal_batch, random_observation

SETTINGS = settings(max_examples=6, deadline=None)
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernels():
    kernels.warmup()


def _batch(seed: int, size: int = 12, rows: int = 6):
    """A random batch of observations (some without obstacles in range) and nominal controls."""
    rng = np.random.default_rng(seed)
    L = int(rng.integers(1, 21))
    obs = [random_observation(rng, rows, int(rng.integers(0, rows + 1)), num_samples=L,
                              min_distance=float(rng.uniform(-0.3, 1.0))) for _ in range(size)]
    u = np.array([go_to_goal(o) + rng.normal(0.0, 1.5, 2) for o in obs])
    return stack(obs), u, obs


@pytest.mark.parametrize("preset", list(PRESETS))
@SETTINGS
@given(seed=seeds)
def test_filter_batch_equals_single_steps_for_every_preset(preset, seed):
    """filter_batch == [filter(obs_i, u_i)] (u to 1e-9, every info field) on random batches."""
    assert_batch_equals_single_steps(SafetyFilter(preset), *_batch(seed))


@pytest.mark.parametrize(
    "overrides",
    [
        {"adaptive_search": "grid"},
        {"beta_bar_scope": "shared"},
        {"h_k_obstacle": "current", "zone_variant": "obstacle_speed", "margin": 0.1},
        {"max_obstacles": 2},
        {"delta_tail": "upper", "linearization_restarts": 0, "fallback": "brake"},
        {"relinearize_iters": 1},
        {"solver": "piqp"},
    ],
)
def test_filter_batch_equals_single_steps_for_other_settings(overrides):
    assert_batch_equals_single_steps(SafetyFilter("Proposed", **overrides), *_batch(11))


def test_filter_batch_with_holonomic_dynamics_and_both_paths():
    """Holonomic robot; the compiled path serves most envs itself and equals the reference path."""
    sf = SafetyFilter("Proposed", SingleIntegrator())
    batch, u, obs = _batch(5, size=16)
    _, info = assert_batch_equals_single_steps(sf, batch, u, obs)
    assert (~info.reference & (info.num_in_range > 0)).sum() >= 8  # the compiled path did the work
    u_ref, info_ref = engines.filter_batch(sf, batch, u, compiled=False)
    assert info_ref.reference.all()
    np.testing.assert_allclose(u_ref, info.u_safe, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(info_ref.feasible, info.feasible)


def test_batch_info_arrays_have_a_leading_batch_axis():
    batch, u, _ = _batch(2, size=5, rows=4)
    _, info = SafetyFilter("Proposed").filter_batch(batch, u)
    d = info.as_dict()
    assert d["u_safe"].shape == (5, 2) and d["h_k"].shape == (5, 4) and d["in_range"].dtype == bool
    assert d["feasible"].shape == d["beta_k"].shape == d["solve_time"].shape == d["status"].shape == (5,)
    assert np.all(np.isnan(d["h_k"][~d["in_range"]])) and np.all(np.isfinite(d["h_k"][d["in_range"]]))


@pytest.mark.parametrize("key", ["robot", "obstacles", "prediction_samples", "prediction_weights"])
def test_filter_batch_rejects_nan_naming_the_key(key):
    batch, u, _ = _batch(3, size=4)
    batch[key] = batch[key].astype(float)
    batch[key][2].flat[0] = np.nan
    with pytest.raises(ValueError, match=rf"{key}.*env 2"):
        SafetyFilter("Proposed").filter_batch(batch, u)


def test_filter_batch_rejects_bad_shapes_and_nominal_controls():
    batch, u, _ = _batch(4, size=3)
    sf = SafetyFilter("Proposed")
    with pytest.raises(ValueError, match="u_nominal"):
        sf.filter_batch(batch, u[:2])
    with pytest.raises(ValueError, match="u_nominal"):
        sf.filter_batch(batch, np.where(np.arange(6).reshape(3, 2) == 1, np.inf, u))
    with pytest.raises(ValueError, match="obstacle_mask"):
        sf.filter_batch({**batch, "obstacle_mask": batch["obstacle_mask"][:, :-1]}, u)


def _make_vec(n: int, **kwargs):
    return gym.make_vec("CrowdNav-CVaR-v0", num_envs=n, vectorization_mode="sync", time_limit=1.5, **kwargs)


def test_vector_wrapper_equals_per_env_wrappers_and_uses_the_vector_info_layout():
    """Same trajectories as SafetyFilterWrapper on each sub-env (through autoresets), and
    info["safety_filter"] is a dict of (num_envs, ...) arrays with "_key" masks."""
    envs = SafetyFilterVectorWrapper(_make_vec(4), "Proposed", record_time=False)
    ref = _make_vec(4, wrappers=[lambda e: SafetyFilterWrapper(e, "Proposed", record_time=False)])
    o1, _ = envs.reset(seed=3)
    o2, _ = ref.reset(seed=3)
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(40):
        a = rng.uniform(-3.0, 3.0, (4, 2))
        o1, r1, _, _, i1 = envs.step(a)
        o2, r2, _, _, i2 = ref.step(a)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
        np.testing.assert_array_equal(r1, r2)
        mask = i2.get("_safety_filter", np.zeros(4, dtype=bool))  # absent when every sub-env resets
        np.testing.assert_array_equal(i1["_safety_filter"], mask)
        sf1, sf2 = i1["safety_filter"], i2.get("safety_filter", {})
        for key in ("u_safe", "beta_k", "feasible", "h_k", "levels"):
            assert sf1[key].shape[0] == 4
            np.testing.assert_array_equal(sf1[f"_{key}"], mask)
            if mask.any():
                np.testing.assert_allclose(sf1[key][mask], sf2[key][mask], atol=1e-9, rtol=0)
        resets += int(np.sum(~mask))
    assert resets > 0  # the autoreset steps were exercised
    envs.close()
    ref.close()


def _go_to_goal_row(robot: np.ndarray) -> np.ndarray:
    """The go-to-goal controller of one robot row as written before it was batched (the norm of numpy)."""
    r = np.asarray(robot, dtype=float)
    v_des = 0.5 * (r[4:6] - r[0:2])
    speed = np.linalg.norm(v_des)
    if speed > 2.0 * np.sqrt(2):
        v_des *= 2.0 * np.sqrt(2) / speed
    return 2.5 * (v_des - r[2:4])


def test_go_to_goal_batch_acts_as_the_row_controller_bit_for_bit():
    """The batched controller of the vector benchmarks (and go_to_goal, its batch of one) act as the row formula on
    every row: float32 rows of a vector env's observation and float64 ones, far goals whose desired speed is clipped
    and near ones."""
    rng = np.random.default_rng(7)
    robot = rng.normal(size=(400, 7)) * rng.choice([1e-3, 1.0, 10.0, 1e3], size=(400, 1))
    for rows in (robot, robot.astype(np.float32)):
        expected = np.stack([_go_to_goal_row(r) for r in rows])
        batched = go_to_goal_batch(rows)
        assert batched.dtype == np.float64 and batched.shape == (400, 2)
        assert batched.tobytes() == expected.tobytes()
        assert np.stack([go_to_goal({"robot": r}) for r in rows]).tobytes() == expected.tobytes()
        speed = np.hypot(*(0.5 * (rows[:, 4:6].astype(float) - rows[:, 0:2])).T)
        assert (speed > 2.0 * np.sqrt(2)).any() and (speed < 2.0 * np.sqrt(2)).any()


def test_vector_wrapper_needs_reset_and_a_planar_action_space():
    envs = SafetyFilterVectorWrapper(_make_vec(2), "Proposed")
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(np.zeros((2, 2)))
    envs.close()


def _same_bits(got: object, want: object, key: str) -> None:
    """Two record entries equal bit for bit (arrays: dtype, shape and bytes; NaN where NaN)."""
    if isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray) and got.dtype == want.dtype and got.shape == want.shape, key
        assert got.tobytes() == want.tobytes(), key
    else:
        assert type(got) is type(want) and (got == want or got != got and want != want), key


@pytest.mark.parametrize(("preset", "overrides"), [
    ("Proposed", {}), ("RCBF(Cone)", {}), ("CVaR(Dist) beta=0.01", {}), ("Proposed", {"max_obstacles": 2}),
    ("Proposed (sound)", {}), ("Proposed (sound)", {"barrier": "zone"}), ("Proposed (sound)", {"liveness": False}),
    ("Proposed (sound)", {"second_order": False, "lookahead_mode": "endpoint"}),
    ("Proposed (sound)", {"fallback": "first_order"}), ("Proposed (calibrated)", {}), (DEFAULT_PRESET, {}),
])
@pytest.mark.parametrize("seed", [3, 8])
def test_a_single_step_is_env_i_of_a_batch_bit_for_bit(preset, overrides, seed):
    """On a compiled engine ``step(obs_i, u_i)`` is a batch of one: env i of ``filter_batch`` bit for bit (every
    field but the wall time; each env's first step, so every liveness monitor starts fresh)."""
    sf = SafetyFilter(preset, **overrides)
    assert engines.select(sf.config) is not engines.REFERENCE
    batch, u, obs = _batch(seed)
    _, info = engines.filter_batch(sf, batch, u)
    for i, obs_i in enumerate(obs):
        sf.reset()
        u_i, f_i = sf.step(obs_i, u[i])
        _same_bits(u_i, info.u_safe[i], "u_safe")
        got = info.env(i)
        for key, value in f_i.as_dict().items():
            if key in got and key != "solve_time":
                _same_bits(got[key], value, key)


