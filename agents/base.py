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


@runtime_checkable
class BatchPolicy(Protocol):
    """A :class:`Policy` that also acts for a batch of scenes in one call.

    Row i of ``act_batch`` is, bit for bit, ``act`` of observation i alone, whatever the other rows are; the
    policy keeps no per-episode state (``reset`` clears nothing), so one object serves every scene of a batch.
    """

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The (2,) action in physical units for one unbatched observation."""
        ...

    def act_batch(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """The (B, 2) actions in physical units for B observations (each key with a leading axis B)."""
        ...

    def reset(self) -> None:
        """Nothing to clear (see the class docstring)."""
        ...
