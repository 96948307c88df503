"""crowd_gym: the CrowdNav-CVaR-v0 Gymnasium environment and its native vector env.

    import gymnasium as gym
    import crowd_gym  # registers the environment
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=5, noise_std=0.05)
    envs = gym.make_vec("CrowdNav-CVaR-v0", num_envs=64, vectorization_mode="vector_entry_point")

The registration sets no ``max_episode_steps``: the env truncates itself at ``time_limit`` (see
:class:`crowd_gym.env.CrowdNavEnv`, "Episode end").
"""

from gymnasium.envs.registration import register

from crowd_gym.config import CrowdNavConfig, RewardConfig
from crowd_gym.env import CrowdNavEnv
from crowd_gym.scenarios import Scenario
from crowd_gym.vector_env import CrowdNavVectorEnv

__version__ = "0.1.0"
"""The package version (the ``version`` of pyproject.toml)."""

ENV_ID = "CrowdNav-CVaR-v0"

register(
    id=ENV_ID,
    entry_point="crowd_gym.env:CrowdNavEnv",
    vector_entry_point="crowd_gym.vector_env:CrowdNavVectorEnv",
    max_episode_steps=None,
)

__all__ = ["ENV_ID", "CrowdNavConfig", "CrowdNavEnv", "CrowdNavVectorEnv", "RewardConfig", "Scenario"]
