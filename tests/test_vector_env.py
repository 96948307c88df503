"""The native vector env: bit-identical per sub-env to single envs, Gymnasium's vector conventions,
batch-invariant simulation functions, and the SB3 adapter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from crowd_gym import ENV_ID, crowd
from crowd_gym.vector_env import CrowdNavVectorEnv

NATIVE = "vector_entry_point"


def assert_same(a, b, path="") -> None:
    """Equal structure, dtypes, shapes and values, bit for bit (dicts key by key)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}/{key}")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (path, a.dtype, b.dtype, a.shape, b.shape)
    np.testing.assert_array_equal(a, b, err_msg=path)


def _rollouts_match(num_envs: int, steps: int, seed: int, **overrides) -> tuple[int, int]:
    """Step SyncVectorEnv over single envs and the native vector env with the same random actions;
    assert every output matches; return the numbers of terminations and truncations seen."""
    sync = gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="sync", **overrides)
    native = gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode=NATIVE, **overrides)
    for x, y in zip(sync.reset(seed=seed), native.reset(seed=seed), strict=True):
        assert_same(x, y)
    rng = np.random.default_rng(seed)
    ends = np.zeros(2, int)
    for _ in range(steps):
        action = rng.uniform(-4.0, 4.0, (num_envs, 2))
        expected, got = sync.step(action), native.step(action)
        for x, y in zip(expected, got, strict=True):
            assert_same(x, y)
        ends += expected[2].sum(), expected[3].sum()
    return int(ends[0]), int(ends[1])


def test_native_vector_env_equals_single_envs_bit_for_bit_with_autoresets():
    # crowded and short episodes, so that collisions, successes and time limits all reset sub-envs
    terminations, truncations = _rollouts_match(6, 300, seed=3, num_obstacles=20, time_limit=4.0)
    assert terminations > 0 and truncations > 0


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"cooperative": True, "resample_predictions": True, "time_limit": 6.0},
        {"obstacle_policy": "linear", "robot": "holonomic", "scenario": "square_crossing", "num_samples": 7},
        {"noise_std": 0.0, "time_limit": 3.0},
        {"cost_mode": "near_contact", "terminate_on_collision": False, "time_limit": 5.0, "num_obstacles": 12},
    ],
)
def test_native_vector_env_equals_single_envs_for_every_option(overrides):
    _rollouts_match(3, 120, seed=11, **overrides)


def test_vector_env_follows_gymnasium_conventions():
    envs = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode=NATIVE, num_obstacles=3)
    assert isinstance(envs.unwrapped, CrowdNavVectorEnv)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    single = gym.make(ENV_ID, num_obstacles=3)
    assert envs.single_observation_space == single.observation_space
    assert envs.observation_space == batch_space(single.observation_space, 4)
    obs, info = envs.reset(seed=0)
    assert envs.observation_space.contains(obs)
    assert info["_is_success"].all() and info["reward_terms"]["_progress"].all()
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
    assert envs.observation_space.contains(obs)
    assert reward.shape == terminated.shape == truncated.shape == (4,) and info["cost"].dtype == np.float64


def test_per_env_seeds_and_partial_reset_match_sync_vector_env():
    sync = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="sync")
    native = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode=NATIVE)
    for x, y in zip(sync.reset(seed=[5, 8, 9]), native.reset(seed=[5, 8, 9]), strict=True):
        assert_same(x, y)
    action = np.full((3, 2), 0.5)
    sync.step(action)
    native.step(action)
    mask = np.array([True, False, True])
    for x, y in zip(sync.reset(options={"reset_mask": mask}), native.reset(options={"reset_mask": mask}), strict=True):
        assert_same(x, y)
    for x, y in zip(sync.step(action), native.step(action), strict=True):
        assert_same(x, y)


def test_make_vec_step_limit_truncates_with_timeout_info():
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode=NATIVE, max_episode_steps=3)
    envs.reset(seed=0)
    for _ in range(3):
        _, _, terminated, truncated, info = envs.step(np.zeros((2, 2)))
    assert truncated.all() and info["timeout"].all() and not terminated.any()
    np.testing.assert_allclose(info["elapsed_time"], 0.3)


def test_vector_env_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="orca"):
        CrowdNavVectorEnv(2, obstacle_policy="orca")
    with pytest.raises(ValueError, match="render"):
        CrowdNavVectorEnv(2, render_mode="rgb_array")
    with pytest.raises(ValueError, match="num_envs"):
        CrowdNavVectorEnv(0)
    with pytest.raises(ValueError, match="predictor"):
        CrowdNavVectorEnv(2, predictor=object())
    envs = CrowdNavVectorEnv(2)
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="first reset"):
        envs.reset(seed=0, options={"reset_mask": np.array([True, False])})
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros(2))
    with pytest.raises(ValueError, match=r"finite.*\[1\]"):
        envs.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))


@pytest.mark.parametrize("num_obstacles", [1, 5, 20])
def test_crowd_functions_do_not_depend_on_the_batch(num_obstacles):
    rng = np.random.default_rng(num_obstacles)
    b = 16
    pos = rng.uniform(-3, 3, (b, num_obstacles, 2))
    radii = rng.choice([0.3, 0.4, 0.5], (b, num_obstacles))
    vel = rng.uniform(-1, 1, (b, num_obstacles, 2))
    state = crowd.CrowdArrays(pos, vel, -pos, pos.copy(), radii, rng.uniform(0.3, 1.2, (b, num_obstacles)))
    batched = crowd.sfm_velocity(state, None, 0.38, 2.0, 0.5, 1.0, 0.1)
    moved = crowd.move(state, batched, rng.normal(0, 0.05, pos.shape), 0.1, 6.0, True)
    for i in range(b):
        row = crowd.CrowdArrays(*(np.asarray(getattr(state, f))[i : i + 1] for f in
                                  ("positions", "velocities", "goals", "starts", "radii", "max_speeds")))
        one = crowd.sfm_velocity(row, None, 0.38, 2.0, 0.5, 1.0, 0.1)
        np.testing.assert_array_equal(one[0], batched[i])
        np.testing.assert_array_equal(crowd.separate_overlaps(pos[i : i + 1], radii[i : i + 1])[0],
                                      crowd.separate_overlaps(pos, radii)[i])
    assert np.all(np.isfinite(moved.positions))


def test_social_forces_match_the_pairwise_definition():
    rng = np.random.default_rng(0)
    pos, radii = rng.uniform(-2, 2, (1, 6, 2)), rng.uniform(0.3, 0.5, (1, 6))
    force = crowd.social_forces(pos, radii, 2.0, 0.5)[0]
    for i in range(6):
        expected = np.zeros(2)
        for j in range(6):
            if j != i:
                d = pos[0, i] - pos[0, j]
                dist = np.linalg.norm(d)
                expected += 2.0 * np.exp((radii[0, i] + radii[0, j] - dist) / 0.5) * d / dist
        np.testing.assert_allclose(force[i], expected, rtol=1e-12)


# ------------------------------------------------------------------------------------- SB3 adapter
def _sb3_env(num_envs: int, **overrides):
    pytest.importorskip("stable_baselines3")
    from agents.sb3_vec_env import Sb3VecEnv

    return Sb3VecEnv(gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode=NATIVE, **overrides))


def test_sb3_adapter_resets_finished_envs_at_once_with_terminal_observation():
    venv = _sb3_env(3, time_limit=0.3, num_obstacles=2)
    venv.seed(4)
    obs = venv.reset()
    start = obs["robot"][:, :2].copy()
    action = np.tile([3.0, 3.0], (3, 1))
    for _ in range(3):
        obs, reward, done, infos = venv.step(action)
        assert reward.dtype == np.float32 and len(infos) == 3
    assert done.all()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] and info["timeout"]
        final = info["terminal_observation"]["robot"]
        assert not np.allclose(final[:2], start[i])  # the robot moved during the episode
        assert np.allclose(obs["robot"][i, 2:4], 0.0)  # the returned observation is a fresh episode's
    assert all(r["goal_distance"] > 0 for r in venv.reset_infos)
    obs, _, done, _ = venv.step(action)
    assert not done.any()  # the reset happened already: no step is spent on it


def test_sb3_ppo_trains_on_the_native_vector_env():
    pytest.importorskip("torch")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec_env import Sb3VecEnv

    venv = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode=NATIVE, num_obstacles=3, time_limit=2.0)
    env = VecMonitor(Sb3VecEnv(gym.wrappers.vector.RescaleAction(venv, -1.0, 1.0)))
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=384)
    assert model.num_timesteps == 384
    assert len(model.ep_info_buffer) >= 4  # episodes of 20 steps ended and were counted
    action, _ = model.predict(env.reset(), deterministic=True)
    assert action.shape == (4, 2) and np.all(np.abs(action) <= 1.0)


class _InfoVectorEnv(gym.vector.VectorEnv):
    """Three sub-envs that never finish and return ``info`` from every step (the split's input)."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, info: dict) -> None:
        self.num_envs = 3
        self.single_observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, 3)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, 3)
        self.info = info

    def reset(self, *, seed=None, options=None):
        return np.zeros((3, 2), np.float32), {}

    def step(self, actions):
        return np.zeros((3, 2), np.float32), np.zeros(3), np.zeros(3, bool), np.zeros(3, bool), self.info


def test_sb3_adapter_splits_the_vector_info_into_python_scalars_and_rows_per_env():
    """Each sub-env's dict holds its entries where its mask is set: numpy scalars as Python scalars (the type of
    ``.item()``), rows of 2-D arrays, objects as they are; nested dicts split by their own masks; keys in order."""
    pytest.importorskip("stable_baselines3")
    from agents.sb3_vec_env import Sb3VecEnv

    rows = np.arange(6.0).reshape(3, 2)
    info = {"f": np.array([0.5, 1.5, 2.5], np.float32), "_f": np.array([True, False, True]),
            "n": np.array([1, 2, 3]), "s": np.array(["a", "bc", ""]), "rows": rows,
            "obj": np.array([None, {"k": 1}, "x"], dtype=object), "_obj": np.array([False, True, True]),
            "sub": {"b": np.array([True, False, True]), "_b": np.array([True, True, False])},
            "_sub": np.array([True, True, False])}
    venv = Sb3VecEnv(_InfoVectorEnv(info))
    venv.reset()
    venv.step_async(np.zeros((3, 2)))
    _, _, _, infos = venv.step_wait()
    assert [list(d) for d in infos] == [["f", "n", "s", "rows", "sub"], ["n", "s", "rows", "obj", "sub"],
                                        ["f", "n", "s", "rows", "obj"]]
    assert infos[0]["f"] == 0.5 and type(infos[0]["f"]) is float and infos[2]["f"] == 2.5
    assert [d["n"] for d in infos] == [1, 2, 3] and all(type(d["n"]) is int for d in infos)
    assert [d["s"] for d in infos] == ["a", "bc", ""] and all(type(d["s"]) is str for d in infos)
    for i, d in enumerate(infos):
        np.testing.assert_array_equal(d["rows"], rows[i])
    assert infos[1]["obj"] == {"k": 1} and infos[2]["obj"] == "x"
    assert infos[0]["sub"] == {"b": True} and infos[1]["sub"] == {"b": False}
    assert type(infos[0]["sub"]["b"]) is bool
