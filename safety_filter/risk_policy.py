"""Risk policies: how a filter step chooses each obstacle's risk level (``FilterConfig.risk``).

One class per policy, so the single step (:mod:`safety_filter.filter`) and the batch
(:data:`safety_filter.compiled.PAPER`) ask the same object instead of dispatching on the policy's name:

==============  =====================================================  =========================
policy          levels                                                 samples
==============  =====================================================  =========================
``"fixed"``     ``beta`` for every obstacle                            the observation's L
``"mean"``      1 (the expectation of one atom: a deterministic CBF)    one atom at their mean
``"worst"``     the smallest sample mass (CVaR = min over the samples)  the observation's L
``"adaptive"``  searched per step (eq. beta_k), capped by beta_bar_u    the observation's L
==============  =====================================================  =========================

Every method works on arrays with any leading axes: a single step's (N, L) weights or a batch's
(B, N, L).

Example:
    >>> policy = risk_policy(FilterConfig(risk="fixed", beta=0.1))
    >>> policy.fixed_levels(np.full((3, 20), 0.05))
    array([0.1, 0.1, 0.1])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from . import risk
from .barriers import is_zone
from .config import FilterConfig


@dataclass(frozen=True)
class RiskPolicy:
    """Base class: the observation's samples, levels searched per step (override what differs).

    Attributes:
        beta_u: the user's risk bound (``FilterConfig.beta_u``).
    """

    beta_u: float
    name: ClassVar[str] = ""
    adaptive: ClassVar[bool] = False
    """Levels are searched per step (True) or fixed by the policy (False)."""

    def samples(self, samples: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The samples (..., N, L', 2) and weights (..., N, L') the constraints use; default: as given."""
        return samples, weights

    def fixed_levels(self, weights: np.ndarray) -> np.ndarray | None:
        """Per-obstacle levels (...,N) of a non-adaptive policy from the weights it uses; None if searched."""
        return None

    def reported_beta(self, levels: np.ndarray) -> np.ndarray:
        """``FilterInfo.beta_k`` of a non-adaptive policy, shape (...).

        Args:
            levels: the policy's levels (..., N), NaN on rows not in range.
        """
        raise NotImplementedError(f"the {self.name!r} policy searches its level")

    @property
    def default_beta(self) -> float:
        """``FilterInfo.beta_k`` of a step without obstacles in range."""
        return float(self.beta_u)


@dataclass(frozen=True)
class FixedRisk(RiskPolicy):
    """A given level for every obstacle.

    Attributes:
        beta: the level, in (0, 1].
    """

    beta: float = 0.5
    name: ClassVar[str] = "fixed"

    def fixed_levels(self, weights: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.full(np.shape(weights)[:-1], float(self.beta))

    def reported_beta(self, levels: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.full(np.shape(levels)[:-1], float(self.beta))

    @property
    def default_beta(self) -> float:  # noqa: D102
        return float(self.beta)


@dataclass(frozen=True)
class MeanRisk(RiskPolicy):
    """Risk-neutral: the barrier at the mean predicted position, one atom at level 1."""

    name: ClassVar[str] = "mean"

    def samples(self, samples: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: D102
        mean = np.einsum("...l,...lk->...k", weights, samples)[..., None, :]
        return mean, np.ones(mean.shape[:-1])

    def fixed_levels(self, weights: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.ones(np.shape(weights)[:-1])

    def reported_beta(self, levels: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.ones(np.shape(levels)[:-1])

    @property
    def default_beta(self) -> float:  # noqa: D102
        return 1.0


@dataclass(frozen=True)
class WorstRisk(RiskPolicy):
    """Robust over every sample: the level is the smallest atom mass, at which CVaR is the minimum."""

    name: ClassVar[str] = "worst"

    def fixed_levels(self, weights: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.min(np.where(weights > 0, weights, np.inf), axis=-1)

    def reported_beta(self, levels: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.min(np.where(np.isnan(levels), np.inf, levels), axis=-1)

    @property
    def default_beta(self) -> float:  # noqa: D102
        return 1.0


@dataclass(frozen=True)
class AdaptiveRisk(RiskPolicy):
    """The paper's beta_k: the smallest feasible level per step, each obstacle capped by its beta_bar_u."""

    name: ClassVar[str] = "adaptive"
    adaptive: ClassVar[bool] = True


POLICIES: dict[str, type[RiskPolicy]] = {cls.name: cls for cls in (FixedRisk, MeanRisk, WorstRisk, AdaptiveRisk)}
"""Policy classes by ``FilterConfig.risk`` (the names of ``config.RISK_POLICIES``)."""


def risk_policy(config: FilterConfig) -> RiskPolicy:
    """The :class:`RiskPolicy` of ``config.risk`` (validated by :class:`FilterConfig`)."""
    cls = POLICIES[config.risk]
    if cls is FixedRisk:
        return FixedRisk(beta_u=float(config.beta_u), beta=float(config.beta))
    return cls(beta_u=float(config.beta_u))


def derives_beta_bar(config: FilterConfig) -> bool:
    """Whether a step derives the caps ``beta_bar_u,i`` (eq. cvar_relation; else every cap is ``beta_u``).

    An adaptive policy, a zone barrier and ``derive_beta_bar``.
    """
    return POLICIES[config.risk].adaptive and is_zone(config.barrier) and config.derive_beta_bar


def beta_bar_caps(config: FilterConfig, h_dist_next: np.ndarray, delta_next: np.ndarray, delta_k: np.ndarray,
                  weights: np.ndarray, r_safe: np.ndarray) -> np.ndarray:
    """The caps ``beta_bar_u,i`` (N,) of ``config``: :func:`safety_filter.risk.beta_bar`, shared as their maximum.

    From the samples' ``h^D_{k+1}`` and ``Delta_{k+1}`` (N, L), ``Delta_k`` (N,), the weights (N, L) and the safe
    radii (N,) [m]; with ``beta_bar_scope="shared"`` every obstacle gets the largest cap.
    """
    bb, _ = risk.beta_bar(h_dist_next, delta_next, delta_k, weights, r_safe, config.beta_u, config.gamma,
                          config.beta_max, config.delta_tail)
    if config.beta_bar_scope == "shared":
        bb = np.full(bb.shape, np.max(bb))
    return bb
