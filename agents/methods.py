"""The methods compared in the benchmark: a robot policy, optionally behind a safety-filter preset.

Every row of the paper's Tables I and II is a :class:`Method`; ``build(method, settings)`` makes the
seeded env (wrapped in the filter when the method has one) and the policy's ``act`` function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from crowd_gym import ENV_ID

POLICIES = ("nominal", "orca", "crowdnav", "crowdnav++")


@dataclass(frozen=True)
class Method:
    """A benchmark method. ``policy`` is one of :data:`POLICIES` or the path of a trained model zip;
    ``filter`` is a preset name of :data:`safety_filter.PRESETS` or None; ``filter_options`` are
    ``FilterConfig`` overrides as (name, value) pairs."""

    name: str
    policy: str
    filter: str | None = None
    robot: str = "double_integrator"
    filter_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if self.policy not in POLICIES and not self.policy.endswith(".zip"):
            raise ValueError(
                f"Method.policy = {self.policy!r} is not allowed; choose one of {list(POLICIES)} or a model .zip path"
            )


def _filtered(preset: str) -> Method:
    return Method(preset, "nominal", preset)


METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        _filtered("Proposed"),
        _filtered("CVaR(Dist) beta=0.01"),
        _filtered("CVaR(Dist) beta=0.99"),
        _filtered("RCBF(Cone)"),
        _filtered("CBF(Cone)"),
        Method("ORCA", "orca", robot="holonomic"),
        Method("CrowdNav", "crowdnav"),
        Method("CrowdNav + filter", "crowdnav", "Proposed"),
        Method("CrowdNav++", "crowdnav++"),
        Method("CrowdNav++ + filter", "crowdnav++", "Proposed"),
        _filtered("w/o zone: Dist-based"),
        _filtered("w/o zone: Cone-based"),
        _filtered("w/o adaptation: beta=0.01"),
        _filtered("w/o adaptation: beta=0.99"),
        Method("Nominal (no filter)", "nominal"),
    ]
}
"""Every method by name: the filter presets on the nominal controller, ORCA, and the RL policies."""

TABLE1 = ["Proposed", "CVaR(Dist) beta=0.01", "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)", "ORCA",
          "CrowdNav", "CrowdNav++", "CrowdNav + filter", "CrowdNav++ + filter"]
TABLE2 = ["Proposed", "w/o zone: Dist-based", "w/o zone: Cone-based", "w/o adaptation: beta=0.01",
          "w/o adaptation: beta=0.99"]
FIGURE3 = ["Proposed", "CVaR(Dist) beta=0.01", "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)", "ORCA",
           "CrowdNav", "CrowdNav++", "CrowdNav + filter", "CrowdNav++ + filter"]


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid names: {list(METHODS)}")
    return METHODS[name]


def rl_available() -> bool:
    """True when torch and stable-baselines3 import and the shipped weights exist."""
    try:
        from agents import rl
    except ImportError:
        return False
    return all(rl.resolve(name)[0].is_file() for name in ("crowdnav", "crowdnav++"))


def make_policy(policy: str, env: gym.Env):
    """The :class:`agents.base.Policy` called ``policy`` for ``env``."""
    if policy == "nominal":
        from agents.nominal import GoToGoal

        return GoToGoal.for_env(env)
    if policy == "orca":
        from agents.orca import OrcaPolicy

        return OrcaPolicy.for_env(env)
    from agents.rl import load_policy

    return load_policy(policy, action_limit=float(env.action_space.high[0]))


def build(method: Method | str, settings: dict[str, Any]) -> tuple[gym.Env, Callable[[dict], np.ndarray]]:
    """The env for ``settings`` (CrowdNavConfig overrides) behind the method's filter, and its ``act``."""
    m = get_method(method) if isinstance(method, str) else method
    env = gym.make(ENV_ID, robot=m.robot, **settings)
    policy = make_policy(m.policy, env)
    if m.filter is not None:
        from safety_filter import SafetyFilterWrapper

        env = SafetyFilterWrapper(env, m.filter, **dict(m.filter_options))
    return env, policy.act
