"""Risk-adaptive CVaR barrier-function safety filter for crowd navigation.

Implements "Safe Navigation in Uncertain Crowded Environments Using Risk Adaptive CVaR Barrier
Functions" (Wang et al.): distance / collision-cone / dynamic-zone barriers, empirical CVaR of the
predicted obstacle samples, the adaptive risk level beta_k with its upper bound beta_bar_u, an exact
2-D solver and qpsolvers backends, the paper's baselines as presets, and Gymnasium / SB3 wrappers.

Quick start (an env, any policy; every wrapper defaults to :data:`DEFAULT_PRESET`)::

    import gymnasium as gym, crowd_gym
    from safety_filter import SafetyFilterWrapper
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0"))   # info["safety_filter"]

A trained model outside an env wrapper (its metadata json is checked against the env)::

    from agents.rl import load_policy
    from safety_filter import FilteredPolicy
    policy = FilteredPolicy(load_policy("crowdnav", env=env), env_config=env)
    action, _ = policy.predict(obs, deterministic=True)

One step by hand: ``u_safe, info = SafetyFilter.for_env(env, DEFAULT_PRESET).filter(obs, u_nominal)``.
"""

from __future__ import annotations

from typing import Any

from . import barriers, certify, kernels, risk
from .barriers import Barrier
from .config import DEFAULT_PRESET, PRESETS, FilterConfig, make_config
from .dynamics import DoubleIntegrator, LinearDynamics, NextStateMap, SingleIntegrator, make_dynamics
from .errors import InfeasibleError, SafetyFilterError, SolverError, SolverNotFound
from .filter import FilterInfo, SafetyFilter
from .info import BatchInfo
from .problem import LinearizedProblem, Scene
from .solvers import CutPool, SolveResult, available_solvers, solve

__version__ = "0.1.0"
"""The package version (the ``version`` of pyproject.toml)."""

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "RiskActionVectorWrapper",
    "RiskActionWrapper",
    "Barrier",
    "BatchInfo",
    "CutPool",
    "DoubleIntegrator",
    "FilterConfig",
    "FilterInfo",
    "FilteredPolicy",
    "InfeasibleError",
    "LinearDynamics",
    "LinearizedProblem",
    "NextStateMap",
    "SafetyFilter",
    "SafetyFilterError",
    "SafetyFilterVectorWrapper",
    "SafetyFilterWrapper",
    "Scene",
    "SingleIntegrator",
    "SolveResult",
    "SolverError",
    "SolverNotFound",
    "available_solvers",
    "barriers",
    "certify",
    "kernels",
    "make_config",
    "make_dynamics",
    "risk",
    "solve",
]


def __getattr__(name: str) -> Any:
    # the wrappers import gymnasium; keep ``import safety_filter`` light
    if name in ("SafetyFilterWrapper", "FilteredPolicy"):
        from . import wrappers

        return getattr(wrappers, name)
    if name in ("RiskActionWrapper", "RiskActionVectorWrapper"):
        from . import risk_action

        return getattr(risk_action, name)
    if name == "SafetyFilterVectorWrapper":
        from . import vector

        return vector.SafetyFilterVectorWrapper
    raise AttributeError(f"module 'safety_filter' has no attribute {name!r}")
