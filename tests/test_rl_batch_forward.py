"""The row-independent batched forward (agents/batch_forward.py): ``act_batch`` row i == ``act`` of scene i, bitwise."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

th = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import crowd_gym  # noqa: E402
from agents.base import BatchPolicy  # noqa: E402
from agents.batch_forward import RowwiseLinear, rowwise_policy, rowwise_product  # noqa: E402
from agents.rl import SHIPPED, load_policy, read_metadata, resolve, training_env  # noqa: E402

th.set_num_threads(1)  # as the benchmark runs the policies (crowd_bench.runner.one_torch_thread)


def _rollout(policy, env_kwargs: dict, scenes: int = 12, steps: int = 30, seed: int = 0) -> dict[str, np.ndarray]:
    """Observations of ``scenes`` scenes driven by ``policy`` for ``steps`` steps, stacked (scenes * steps, ...)."""
    envs = gym.make_vec(crowd_gym.ENV_ID, num_envs=scenes, vectorization_mode="vector_entry_point", **env_kwargs)
    obs, _ = envs.reset(seed=list(range(seed, seed + scenes)))
    rows = []
    for _ in range(steps):
        rows.append({k: v.copy() for k, v in obs.items()})
        obs, *_ = envs.step(policy.act_batch(obs))
    envs.close()
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def _assert_rows_equal_act(policy, data: dict[str, np.ndarray], sizes: tuple[int, ...], seed: int = 0) -> None:
    """``act_batch`` on shuffled batches of each size equals ``act`` row by row, bit for bit."""
    count = len(data["robot"])
    single = np.stack([policy.act({k: v[i] for k, v in data.items()}) for i in range(count)])
    rng = np.random.default_rng(seed)
    for size in sizes:
        order = rng.permutation(count)
        got = np.empty_like(single)
        for start in range(0, count, size):
            rows = order[start:start + size]
            got[rows] = policy.act_batch({k: v[rows] for k, v in data.items()})
        mismatch = np.flatnonzero((got != single).any(axis=1))
        assert mismatch.size == 0, (size, mismatch[:5], np.abs(got - single).max())


def _policy_and_env(name: str, **overrides):
    env_kwargs = {**training_env(read_metadata(resolve(name)[0])), **overrides}
    return load_policy(name, env=gym.make(crowd_gym.ENV_ID, **env_kwargs)), env_kwargs


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_policy_acts_in_a_batch_as_scene_by_scene(name):
    policy, env_kwargs = _policy_and_env(name)
    assert isinstance(policy, BatchPolicy)
    data = _rollout(policy, env_kwargs)
    assert 0 < data["obstacle_mask"].mean() < 1  # some obstacles out of sensor range
    _assert_rows_equal_act(policy, data, (1, 5, 16, 64))


@pytest.mark.parametrize("name", ["crowdnav", "crowdnav++-holonomic"])
@pytest.mark.parametrize(
    "overrides",
    [
        {"num_obstacles": 20, "noise_std": 0.15},
        {"num_obstacles": 10, "sensor_range": 1000.0},  # every obstacle present
        {"num_obstacles": 5, "sensor_range": 0.01},  # none present: the crowd feature is zero
        {"num_obstacles": 1},
    ],
)
def test_batched_actions_hold_for_crowd_sizes_and_masks(name, overrides):
    policy, env_kwargs = _policy_and_env(name, **overrides)
    data = _rollout(policy, env_kwargs, scenes=8, steps=20, seed=7)
    _assert_rows_equal_act(policy, data, (3, 32, 160))


def test_a_scene_gets_the_same_action_whatever_shares_its_batch():
    """One observation padded with copies of itself, with other scenes, or alone: the same bits."""
    policy, env_kwargs = _policy_and_env("crowdnav++", num_obstacles=10)
    data = _rollout(policy, env_kwargs, scenes=6, steps=10)
    one = {k: v[17:18] for k, v in data.items()}
    alone = policy.act_batch(one)
    assert np.array_equal(alone[0], policy.act({k: v[0] for k, v in one.items()}))
    for pad in (1, 7, 31):
        padded = {k: np.concatenate([v[17:18], np.repeat(v[17:18], pad, axis=0)]) for k, v in data.items()}
        mixed = {k: np.concatenate([v[:pad], v[17:18], v[-pad:]]) for k, v in data.items()}
        assert np.array_equal(policy.act_batch(padded), np.repeat(alone, pad + 1, axis=0))
        assert np.array_equal(policy.act_batch(mixed)[pad], alone[0])


@pytest.mark.parametrize("rows", [0, 1, 2, 5, 20])
@pytest.mark.parametrize(("k", "p"), [(4, 64), (12, 64), (64, 1), (64, 2), (64, 3), (64, 64), (68, 64), (128, 32)])
def test_rowwise_linear_gives_each_scene_its_own_product(rows, k, p):
    gen = th.Generator().manual_seed(rows * 1000 + k + p)
    layer = th.nn.Linear(k, p)
    x = th.randn((9, k) if rows == 0 else (9, rows, k), generator=gen)
    with th.no_grad():
        got = RowwiseLinear(layer)(x)
        want = th.cat([layer(x[i:i + 1]) for i in range(len(x))])
    assert got.shape == want.shape and th.equal(got, want)


def test_rowwise_product_is_the_per_scene_product():
    gen = th.Generator().manual_seed(0)
    a, b = th.randn(6, 4, 10, 16, generator=gen), th.randn(6, 4, 16, 10, generator=gen)
    assert th.equal(rowwise_product(a, b), th.cat([a[i:i + 1] @ b[i:i + 1] for i in range(6)]))


def test_rowwise_copy_shares_the_parameters_and_unknown_networks_act_row_by_row():
    policy = load_policy("crowdnav")
    rowwise = rowwise_policy(policy.model.policy)
    assert {id(p) for p in rowwise.parameters()} == {id(p) for p in policy.model.policy.parameters()}
    assert any(isinstance(m, RowwiseLinear) for m in rowwise.modules())
    assert not any(type(m) is th.nn.Linear and not isinstance(m, RowwiseLinear) for m in rowwise.children())

    from stable_baselines3 import PPO

    env = gym.make(crowd_gym.ENV_ID, num_obstacles=3)
    plain = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, seed=0)  # SB3's own CombinedExtractor
    with pytest.raises(ValueError, match="extractors"):
        rowwise_policy(plain.policy)
    from agents.rl import SB3Policy

    fallback = SB3Policy(plain, action_limit=3.0)
    data = _rollout(fallback, {"num_obstacles": 3}, scenes=4, steps=3)
    _assert_rows_equal_act(fallback, data, (4,))


@pytest.mark.parametrize("name", ["crowdnav", "crowdnav++"])
def test_the_gaussian_mean_is_the_distribution_mode_bit_for_bit(name):
    from agents.rl import gaussian_mean

    policy, env_kwargs = _policy_and_env(name, num_obstacles=10)
    data = _rollout(policy, env_kwargs, scenes=6, steps=10)
    batch = {k: th.as_tensor(v) for k, v in data.items()}
    model = policy.model.policy
    with th.no_grad():
        want = model.get_distribution(batch).mode()
        got = gaussian_mean(model, batch)
    assert got.shape == (60, 2) and th.equal(got, want)
    for i in (0, 17, 59):  # act (one scene) is the clipped, scaled mode of the scene alone
        with th.no_grad():
            mode = model.get_distribution({k: v[i:i + 1] for k, v in batch.items()}).mode()[0]
        want_i = np.clip(mode.numpy().astype(np.float64), -1.0, 1.0) * policy.action_limit
        assert np.array_equal(policy.act({k: v[i] for k, v in data.items()}), want_i)
