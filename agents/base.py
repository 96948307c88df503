"""The policy interface every agent implements (nominal controller, ORCA, trained RL policies)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    """Maps one (unbatched) CrowdNav-CVaR-v0 observation to an action in physical units.

    For the double-integrator robot the action is an acceleration [m/s^2], for the holonomic robot a
    velocity [m/s]; both are (2,) arrays in the world frame.
    """

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Return the (2,) action in physical units for one unbatched observation (the env's Dict keys)."""
        ...

    def reset(self) -> None:
        """Clear any per-episode state; called before the first step of every episode."""
        ...
