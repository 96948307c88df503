"""crowd_gym: the CrowdNav-CVaR-v0 Gymnasium environment.

    import gymnasium as gym
    import crowd_gym  # registers the environment
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=5, noise_std=0.05)
"""

from gymnasium.envs.registration import register

from crowd_gym.config import CrowdNavConfig, RewardConfig
from crowd_gym.env import CrowdNavEnv
from crowd_gym.scenarios import Scenario

ENV_ID = "CrowdNav-CVaR-v0"

register(id=ENV_ID, entry_point="crowd_gym.env:CrowdNavEnv")

__all__ = ["ENV_ID", "CrowdNavConfig", "CrowdNavEnv", "RewardConfig", "Scenario"]
