"""Attention features extractors for the CrowdNav-CVaR-v0 Dict observation (stable-baselines3).

Two :class:`~stable_baselines3.common.torch_layers.BaseFeaturesExtractor` subclasses, passed to PPO as
``policy_kwargs=dict(features_extractor_class=..., features_extractor_kwargs=...)``:

* :class:`CrowdNavExtractor`, SARL-like (Chen et al., "Crowd-Robot Interaction: Crowd-aware Robot
  Navigation with Attention-based Deep Reinforcement Learning", ICRA 2019): per-obstacle joint state in
  the robot-centric goal frame, MLP embeddings, attention scores from each embedding joined with the
  mean embedding, masked softmax, weighted sum joined with the robot state.
* :class:`CrowdNavPPExtractor`, CrowdNav++-like (Liu et al., "Intention Aware Robot Crowd Navigation
  with Attention-Based Interaction Graph", ICRA 2023): per-obstacle features include the predicted
  future positions, obstacle-obstacle multi-head self-attention, then robot-obstacle attention with the
  robot embedding as the query. The paper's GRU memory is omitted: SB3's PPO has no recurrent policy
  (sb3-contrib's RecurrentPPO would be needed) and the double-integrator robot state already carries the
  velocity that the memory mostly supplies.

Both work on the world-frame observation as it comes from the env (no wrapper, no normalisation):
the rotation into the goal frame is computed in torch. Obstacles whose ``obstacle_mask`` entry is 0
never influence the output (their features are replaced by zeros before any layer, and their attention
weights are exactly 0); with no obstacle in range the crowd feature is the zero vector.

Shapes: B = batch, N = obstacles, H = prediction horizon, D = embedding size.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

TensorDict = dict[str, th.Tensor]

SELF_DIM = 4  # goal distance, velocity (2, goal frame), radius
OBSTACLE_DIM = 8  # relative position (2), velocity (2), radius, centre distance, radius sum, surface gap


# ---------------------------------------------------------------------------------------------- helpers
def mlp(dims: list[int], last_activation: bool = True, activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """Fully connected layers ``dims[0] -> dims[1] -> ... -> dims[-1]`` with ``activation`` between them.

    :param dims: layer sizes, input first (at least two entries).
    :param last_activation: also apply the activation after the last layer.
    """
    if len(dims) < 2:
        raise ValueError(f"mlp needs at least an input and an output size, got {dims}")
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out))
        if last_activation or i < len(dims) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def masked_softmax(scores: th.Tensor, mask: th.Tensor, dim: int = -1) -> th.Tensor:
    """Softmax of ``scores`` over ``dim`` restricted to the entries where ``mask`` is True.

    Masked entries get weight exactly 0 and do not change the other weights whatever their score; where
    every entry along ``dim`` is masked, all weights are 0 (never NaN).

    :param scores: any shape.
    :param mask: bool, broadcastable to ``scores``.
    """
    filled = scores.masked_fill(~mask, th.finfo(scores.dtype).min)
    shifted = filled - filled.amax(dim=dim, keepdim=True).detach()
    weights = th.exp(shifted) * mask
    return weights / weights.sum(dim=dim, keepdim=True).clamp_min(1e-12)


def masked_mean(x: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Mean of ``x`` (B, N, D) over the present entries of ``mask`` (B, N) -> (B, D); zeros if none is present."""
    m = mask.unsqueeze(-1).to(x.dtype)
    return (x * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)


def batched_product(a: th.Tensor, b: th.Tensor) -> th.Tensor:
    """``a @ b`` for batches of matrices (B, ..., M, K) @ (B, ..., K, P): the attention products.

    The extractors call the products through their ``product`` attribute (this function), which
    :func:`agents.batch_forward.rowwise_policy` replaces by a per-scene loop so that a scene's result does not
    depend on the batch it is computed in.
    """
    return a @ b


def rotate(vec: th.Tensor, cos: th.Tensor, sin: th.Tensor) -> th.Tensor:
    """Rotate world-frame vectors ``vec`` (..., 2) into the goal frame given cos/sin of the goal angle (broadcast)."""
    x, y = vec[..., 0], vec[..., 1]
    return th.stack((cos * x + sin * y, cos * y - sin * x), dim=-1)


class JointState(NamedTuple):
    """Robot-centric state in the goal frame (x axis from the robot towards its goal).

    :param robot: (B, SELF_DIM) goal distance, vx, vy, robot radius.
    :param obstacles: (B, N, OBSTACLE_DIM [+ 2 H]) per obstacle: relative position, velocity, radius,
        centre distance, radius sum, surface gap [, predicted relative positions at k+1..k+H];
        zeros where masked.
    :param mask: (B, N) bool, True where the obstacle is in sensor range.
    """

    robot: th.Tensor
    obstacles: th.Tensor
    mask: th.Tensor


def joint_state(obs: TensorDict, with_predictions: bool = False) -> JointState:
    """Build the :class:`JointState` from a batch of world-frame observations (the env's Dict keys).

    The goal frame is SARL's rotation: angle atan2(g_y - p_y, g_x - p_x). Predicted positions (from
    ``predicted_positions``, (B, N, H, 2)) are taken relative to the robot's current position, as in
    CrowdNav++'s spatial edges, and rotated the same way.
    """
    robot = obs["robot"]
    pos, vel, goal, radius = robot[:, 0:2], robot[:, 2:4], robot[:, 4:6], robot[:, 6:7]
    to_goal = goal - pos
    goal_dist = th.linalg.vector_norm(to_goal, dim=-1, keepdim=True)
    heading = th.atan2(to_goal[:, 1], to_goal[:, 0])
    cos, sin = th.cos(heading), th.sin(heading)
    self_state = th.cat((goal_dist, rotate(vel, cos, sin), radius), dim=-1)

    mask = obs["obstacle_mask"] > 0.5
    obst = obs["obstacles"]
    c, s = cos[:, None], sin[:, None]
    rel = obst[..., 0:2] - pos[:, None, :]
    dist = th.linalg.vector_norm(rel, dim=-1, keepdim=True)
    r_i = obst[..., 4:5]
    r_sum = r_i + radius[:, None, :]
    parts = [rotate(rel, c, s), rotate(obst[..., 2:4], c, s), r_i, dist, r_sum, dist - r_sum]
    if with_predictions:
        future = obs["predicted_positions"] - pos[:, None, None, :]  # (B, N, H, 2)
        parts.append(rotate(future, c[..., None], s[..., None]).flatten(start_dim=2))
    features = th.cat(parts, dim=-1)
    features = th.where(mask.unsqueeze(-1), features, th.zeros_like(features))
    return JointState(self_state, features, mask)


# ---------------------------------------------------------------------------------------------- SARL
class SarlPooling(nn.Module):
    """SARL's crowd pooling: joint states (B, N, J) + mask (B, N) -> crowd feature (B, D_h).

    e_i = psi_e(s, w_i); h_i = psi_h(e_i); alpha_i = psi_a([e_i, mean_present(e)]);
    w = masked_softmax(alpha); c = sum_i w_i h_i (zero when no obstacle is present).
    """

    def __init__(
        self,
        joint_dim: int,
        embed_dims: tuple[int, ...],
        feature_dims: tuple[int, ...],
        attention_dims: tuple[int, ...],
    ) -> None:
        super().__init__()
        self.embed = mlp([joint_dim, *embed_dims])
        self.feature = mlp([embed_dims[-1], *feature_dims])
        self.score = mlp([2 * embed_dims[-1], *attention_dims, 1], last_activation=False)
        self.out_dim = feature_dims[-1]

    def forward(self, joint: th.Tensor, mask: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: crowd feature (B, D_h) and attention weights (B, N)."""
        e = self.embed(joint)  # (B, N, De)
        e_mean = masked_mean(e, mask).unsqueeze(1).expand_as(e)
        alpha = self.score(th.cat((e, e_mean), dim=-1)).squeeze(-1)  # (B, N)
        weights = masked_softmax(alpha, mask)
        h = self.feature(e)  # (B, N, Dh)
        return (weights.unsqueeze(-1) * h).sum(dim=1), weights


class CrowdNavExtractor(BaseFeaturesExtractor):
    """SARL-like extractor ("CrowdNav"): Dict observation -> (B, SELF_DIM + feature_dims[-1]).

    The joint state of each obstacle is the robot's self state (SELF_DIM) joined with the obstacle's
    state (OBSTACLE_DIM), both in the robot-centric goal frame (:func:`joint_state`). The output is
    the self state joined with SARL's attention-pooled crowd feature (:class:`SarlPooling`); the value
    and action heads (SB3's ``net_arch``) play the role of SARL's mlp3.

    :param observation_space: the env's Dict observation space.
    :param embed_dims: psi_e hidden/output sizes (SARL: 150, 100).
    :param feature_dims: psi_h sizes (SARL: 100, 50).
    :param attention_dims: psi_a hidden sizes (SARL: 100, 100).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        embed_dims: tuple[int, ...] = (64, 64),
        feature_dims: tuple[int, ...] = (64,),
        attention_dims: tuple[int, ...] = (64,),
    ) -> None:
        pooling = SarlPooling(SELF_DIM + OBSTACLE_DIM, tuple(embed_dims), tuple(feature_dims), tuple(attention_dims))
        super().__init__(observation_space, SELF_DIM + pooling.out_dim)
        self.pooling = pooling
        self.attention_weights: th.Tensor | None = None  # (B, N) of the last forward, for rendering

    def forward(self, observations: TensorDict) -> th.Tensor:
        """Batch of the env's Dict observations -> features (B, SELF_DIM + feature_dims[-1])."""
        state = joint_state(observations)
        n = state.obstacles.shape[1]
        self_tiled = state.robot.unsqueeze(1).expand(-1, n, -1)
        joint = th.cat((self_tiled, state.obstacles), dim=-1)
        crowd, weights = self.pooling(joint, state.mask)
        self.attention_weights = weights.detach()
        return th.cat((state.robot, crowd), dim=-1)


# ---------------------------------------------------------------------------------------------- CrowdNav++
class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention among present obstacles, with a residual connection.

    (B, N, D) embeddings + (B, N) mask -> (B, N, D); rows of masked obstacles are zeros, and masked
    obstacles are never attended to. Unlike ``nn.MultiheadAttention`` it stays finite when every key
    is masked.
    """

    product = staticmethod(batched_product)

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embedding size {dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: th.Tensor, mask: th.Tensor) -> th.Tensor:
        """Embeddings ``x`` (B, N, D) and bool ``mask`` (B, N) -> attended embeddings (B, N, D), zero where masked."""
        b, n, d = x.shape
        h = self.num_heads
        q, k, v = self.qkv(x).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)  # each (B, h, N, d/h)
        scores = self.product(q, k.transpose(-1, -2)) / (d // h) ** 0.5  # (B, h, N, N)
        weights = masked_softmax(scores, mask[:, None, None, :])
        mixed = self.product(weights, v).transpose(1, 2).reshape(b, n, d)
        y = th.relu(x + self.out(mixed))
        return y * mask.unsqueeze(-1).to(y.dtype)


class RobotCrowdAttention(nn.Module):
    """Single-head attention with the robot embedding as query and the obstacle embeddings as keys.

    robot (B, Dr) + obstacles (B, N, D) + mask (B, N) -> crowd feature (B, D), attention weights (B, N);
    the feature is zero when no obstacle is present.
    """

    product = staticmethod(batched_product)

    def __init__(self, robot_dim: int, dim: int, key_dim: int) -> None:
        super().__init__()
        self.query = nn.Linear(robot_dim, key_dim)
        self.key = nn.Linear(dim, key_dim)
        self.value = nn.Linear(dim, dim)
        self.scale = key_dim**-0.5

    def forward(self, robot: th.Tensor, obstacles: th.Tensor, mask: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Robot (B, Dr), obstacles (B, N, D), bool mask (B, N) -> crowd feature (B, D), weights (B, N)."""
        scores = self.product(self.key(obstacles), self.query(robot).unsqueeze(-1)).squeeze(-1) * self.scale  # (B, N)
        weights = masked_softmax(scores, mask)
        return (weights.unsqueeze(-1) * self.value(obstacles)).sum(dim=1), weights


class CrowdNavPPExtractor(BaseFeaturesExtractor):
    """CrowdNav++-like extractor: Dict observation -> (B, robot_dims[-1] + embed_dims[-1]).

    1. robot embedding: MLP of the self state (SELF_DIM);
    2. obstacle embedding: MLP of the obstacle state joined with its H predicted positions relative to
       the robot (OBSTACLE_DIM + 2 H, goal frame, :func:`joint_state`);
    3. obstacle-obstacle self-attention (:class:`MaskedSelfAttention`);
    4. robot-obstacle attention (:class:`RobotCrowdAttention`);
    5. output: robot embedding joined with the attended crowd feature.

    No recurrent memory (see the module docstring).

    :param observation_space: the env's Dict observation space (needs ``predicted_positions``).
    :param robot_dims: robot MLP sizes (CrowdNav++: 256).
    :param embed_dims: obstacle MLP sizes (CrowdNav++: 128, 512 then 256).
    :param num_heads: heads of the self-attention (CrowdNav++: 8).
    :param key_dim: query/key size of the robot-obstacle attention (CrowdNav++: 64).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        robot_dims: tuple[int, ...] = (64,),
        embed_dims: tuple[int, ...] = (64, 64),
        num_heads: int = 4,
        key_dim: int = 32,
    ) -> None:
        horizon = observation_space["predicted_positions"].shape[1]
        super().__init__(observation_space, robot_dims[-1] + embed_dims[-1])
        self.robot_embed = mlp([SELF_DIM, *robot_dims])
        self.obstacle_embed = mlp([OBSTACLE_DIM + 2 * horizon, *embed_dims])
        self.self_attention = MaskedSelfAttention(embed_dims[-1], num_heads)
        self.robot_attention = RobotCrowdAttention(robot_dims[-1], embed_dims[-1], key_dim)
        self.attention_weights: th.Tensor | None = None  # (B, N) robot-obstacle weights of the last forward

    def forward(self, observations: TensorDict) -> th.Tensor:
        """Batch of the env's Dict observations -> features (B, robot_dims[-1] + embed_dims[-1])."""
        state = joint_state(observations, with_predictions=True)
        robot = self.robot_embed(state.robot)
        obstacles = self.self_attention(self.obstacle_embed(state.obstacles), state.mask)
        crowd, weights = self.robot_attention(robot, obstacles, state.mask)
        self.attention_weights = weights.detach()
        return th.cat((robot, crowd), dim=-1)


EXTRACTORS: dict[str, type[BaseFeaturesExtractor]] = {
    "crowdnav": CrowdNavExtractor,
    "crowdnav++": CrowdNavPPExtractor,
}
