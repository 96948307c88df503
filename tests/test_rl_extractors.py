"""The attention features extractors: shapes, masking, invariances (agents/extractors.py)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

th = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import crowd_gym  # noqa: E402
from agents.extractors import (  # noqa: E402
    CrowdNavExtractor,
    CrowdNavPPExtractor,
    joint_state,
    masked_mean,
    masked_softmax,
)

EXTRACTORS = [CrowdNavExtractor, CrowdNavPPExtractor]
th.set_num_threads(1)


def _batch(num_obstacles: int = 5, steps: int = 60, seed: int = 0) -> tuple[gym.spaces.Dict, dict[str, th.Tensor]]:
    """Observations of a short random-action rollout, stacked as SB3 would preprocess them (float)."""
    env = gym.make(crowd_gym.ENV_ID, num_obstacles=num_obstacles)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = [obs]
    for _ in range(steps - 1):
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
        rows.append(obs)
    space = env.observation_space
    env.close()
    batch = {k: th.as_tensor(np.stack([r[k] for r in rows])).float() for k in space.spaces}
    return space, batch


@pytest.fixture(scope="module")
def data():
    return _batch()


def _clone(batch):
    return {k: v.clone() for k, v in batch.items()}


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_output_shape_is_batch_by_features_dim(cls, data):
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    out = ex(batch)
    assert out.shape == (batch["robot"].shape[0], ex.features_dim)
    assert th.isfinite(out).all()
    assert ex.attention_weights.shape == batch["obstacle_mask"].shape


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_no_obstacle_in_range_gives_finite_output_and_gradients(cls, data):
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    empty = _clone(batch)
    empty["obstacle_mask"].zero_()
    empty["obstacles"].zero_()
    empty["predicted_positions"].zero_()
    out = ex(empty)
    assert th.isfinite(out).all()
    out.square().sum().backward()
    assert all(th.isfinite(p.grad).all() for p in ex.parameters() if p.grad is not None)
    assert th.count_nonzero(ex.attention_weights) == 0


def test_sarl_crowd_feature_is_zero_without_obstacles(data):
    space, batch = data
    ex = CrowdNavExtractor(space)
    empty = _clone(batch)
    empty["obstacle_mask"].zero_()
    out = ex(empty)
    assert th.equal(out[:, 4:], th.zeros_like(out[:, 4:]))


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_masked_obstacles_do_not_influence_the_output(cls, data):
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    masked = batch["obstacle_mask"] < 0.5
    assert masked.any() and (~masked).any(), "the rollout must contain both present and masked obstacles"
    other = _clone(batch)
    noise = th.randn_like(other["obstacles"]) * 10.0
    other["obstacles"] = th.where(masked[..., None], noise, other["obstacles"])
    pred_noise = th.randn_like(other["predicted_positions"]) * 10.0
    other["predicted_positions"] = th.where(masked[..., None, None], pred_noise, other["predicted_positions"])
    assert th.equal(ex(batch), ex(other))


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_present_obstacles_do_influence_the_output(cls, data):
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    present = batch["obstacle_mask"] > 0.5
    other = _clone(batch)
    other["obstacles"][..., :2] += present[..., None] * 0.5
    rows = present.any(dim=1)
    assert not th.allclose(ex(batch)[rows], ex(other)[rows])


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_output_is_invariant_to_obstacle_order(cls, data):
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    perm = th.tensor([3, 0, 4, 1, 2])
    permuted = _clone(batch)
    for key in ("obstacles", "obstacle_mask", "prediction_samples", "prediction_weights", "predicted_positions"):
        permuted[key] = batch[key][:, perm]
    assert th.allclose(ex(batch), ex(permuted), atol=1e-5)


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_output_is_invariant_to_a_rotation_and_shift_of_the_world(cls, data):
    """The features live in the robot-centric goal frame, so a rigid motion of the whole scene changes nothing."""
    space, batch = data
    th.manual_seed(0)
    ex = cls(space)
    angle, shift = 0.7, th.tensor([1.5, -2.0])
    rot = th.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def move(p):
        return p @ rot.T + shift

    moved = _clone(batch)
    r = batch["robot"]
    moved["robot"] = th.cat((move(r[:, 0:2]), r[:, 2:4] @ rot.T, move(r[:, 4:6]), r[:, 6:]), dim=1)
    o = batch["obstacles"]
    present = batch["obstacle_mask"][..., None] > 0.5
    moved["obstacles"] = th.where(present, th.cat((move(o[..., 0:2]), o[..., 2:4] @ rot.T, o[..., 4:]), dim=-1), o)
    pred = batch["predicted_positions"]
    moved["predicted_positions"] = th.where(present[..., None], move(pred), pred)
    assert th.allclose(ex(batch), ex(moved), atol=1e-4)


@pytest.mark.parametrize("cls", EXTRACTORS)
def test_extractor_accepts_another_number_of_obstacles(cls, data):
    space, _ = data
    _, small = _batch(num_obstacles=3, steps=5)
    ex = cls(space)
    assert ex(small).shape == (5, ex.features_dim)


def test_joint_state_goal_frame_points_x_at_the_goal():
    robot = th.tensor([[1.0, 1.0, 0.0, 2.0, 1.0, 4.0, 0.38]])  # goal straight "up", velocity up
    obs = {
        "robot": robot,
        "obstacles": th.tensor([[[1.0, 3.0, 0.0, -1.0, 0.5]]]),  # 2 m ahead, walking towards the robot
        "obstacle_mask": th.tensor([[1.0]]),
        "predicted_positions": th.tensor([[[[1.0, 2.9]]]]),
    }
    js = joint_state(obs, with_predictions=True)
    assert th.allclose(js.robot, th.tensor([[3.0, 2.0, 0.0, 0.38]]), atol=1e-6)
    expected = th.tensor([[[2.0, 0.0, -1.0, 0.0, 0.5, 2.0, 0.88, 1.12, 1.9, 0.0]]])
    assert th.allclose(js.obstacles, expected, atol=1e-6)


def test_masked_softmax_and_mean():
    scores = th.tensor([[1.0, 2.0, 50.0], [3.0, 4.0, 5.0]])
    mask = th.tensor([[True, True, False], [False, False, False]])
    w = masked_softmax(scores, mask)
    assert th.allclose(w[0], th.cat((th.softmax(th.tensor([1.0, 2.0]), 0), th.zeros(1))))
    assert th.equal(w[1], th.zeros(3))
    x = th.arange(6.0).view(2, 3, 1)
    assert th.allclose(masked_mean(x, mask), th.tensor([[0.5], [0.0]]))
