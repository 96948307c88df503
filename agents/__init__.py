"""Robot policies for CrowdNav-CVaR-v0: the nominal go-to-goal controller, ORCA and trained RL policies.

Every policy implements :class:`agents.base.Policy` (``act(observation) -> action`` in physical units); the
trained ones also :class:`agents.base.BatchPolicy` (``act_batch``: many scenes in one forward pass, each row
as ``act`` gives it).
The RL policies need the ``rl`` extra (torch, stable-baselines3): ``agents.rl.load_policy("crowdnav++")``.
"""

from agents.base import BatchPolicy, Policy
from agents.nominal import GoToGoal
from agents.orca import OrcaPolicy

__version__ = "0.1.0"
"""The package version (the ``version`` of pyproject.toml)."""

__all__ = ["BatchPolicy", "GoToGoal", "OrcaPolicy", "Policy"]
