"""One outcome definition and its aggregation, every rate with its 95% Wilson interval.

Paper metrics ("Performance Metrics"): SR = successes / episodes, FR = episodes with every filter step
feasible / episodes, CR = collisions / episodes, ATL / ATT = mean path length [m] / time [s] over
successes; plus the timeout rate and the per-step compute time (policy + filter) in ms: the
step-weighted mean and the median over episodes of each episode's 95th percentile. FR is None for
methods without a filter. Deploy-protocol metrics add the infeasible-step and certified-step rates
(over filter steps), the deadlock rate (episodes with at least one stall), the frozen-end rate and the
fallback-contact rate (episodes whose collision came within 10 steps after a fallback). Failed
episodes (exceptions) are counted apart and left out of every rate.

Collision, freeze and coverage accounting (docs/PROTOCOL.md, "Collision, freeze and coverage accounting"):
the passive CR (collisions with the robot at rest, below 0.05 m/s: it was hit) and the at-fault CR (the
other collisions; passive + at-fault = CR), the freeze rate (episodes with at least one freeze event of
:mod:`crowd_bench.freeze`) and the mean frozen time [s] per episode, each None (shown as ``-``) when a
record predates its accounting; the miscoverage (calibration misses / scored obstacle-steps pooled over
the episodes, a :class:`Fraction` without an interval: the scores of one episode are not independent),
None when nothing was scored (every filter without calibrated predictions).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from crowd_bench.records import EpisodeRecord
from crowd_bench.schema import METRIC_NAMES, Outcome

__all__ = ["METRIC_NAMES", "Estimate", "Fraction", "Metrics", "Rate", "aggregate", "metric_value", "wilson_interval"]

Z_95 = 1.959963984540054


def wilson_interval(successes: float, trials: float, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Args:
        successes: number of successes k (0 <= k <= n).
        trials: number of trials n (>= 0).
        z: normal quantile (1.96 for 95%).

    Returns:
        (low, high) in [0, 1]; (nan, nan) when ``trials`` is 0.
    """
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"wilson_interval needs 0 <= successes <= trials, got successes={successes}, trials={trials}")
    if trials == 0:
        return (math.nan, math.nan)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class Fraction:
    """A pooled proportion ``count / total`` reported without an interval (its trials are not independent)."""

    count: float
    total: float

    @property
    def value(self) -> float:
        """The proportion (NaN when ``total`` is 0)."""
        return self.count / self.total if self.total else math.nan


@dataclass(frozen=True)
class Rate(Fraction):
    """A proportion ``count / total`` of independent trials, with its 95% Wilson interval [low, high]."""

    @property
    def interval(self) -> tuple[float, float]:
        """95% Wilson interval (low, high)."""
        return wilson_interval(self.count, self.total)


@dataclass(frozen=True)
class Metrics:
    """Aggregate of the records of one method at one setting; rates in [0, 1].

    Attributes:
        episodes: episodes aggregated (failed ones excluded).
        failed: episodes that raised an exception.
        sr, cr, timeout: success, collision and timeout rates over episodes.
        fr: episodes with every filter step feasible (None without a filter).
        atl, att: mean path length [m] and time [s] over successes (NaN without any).
        step_ms_mean, step_ms_p95: compute time per step [ms].
        infeasible_steps, certified_steps: over filter steps (None without a filter; certified None
            when the filter does not report it).
        deadlock, frozen_end, fallback_contact: over episodes.
        passive_cr, at_fault_cr: collisions with the robot at rest / moving, over episodes (None when a
            record predates the collision accounting).
        freeze: episodes with at least one freeze event (None when a record predates the freeze accounting).
        frozen_time: mean time frozen per episode [s] (None when a record predates it).
        miscoverage: calibration misses over scored obstacle-steps, pooled (None when nothing was scored).
    """

    episodes: int
    failed: int
    sr: Rate
    fr: Rate | None
    cr: Rate
    timeout: Rate
    atl: float
    att: float
    step_ms_mean: float
    step_ms_p95: float
    infeasible_steps: Rate | None
    certified_steps: Rate | None
    deadlock: Rate
    frozen_end: Rate
    fallback_contact: Rate
    passive_cr: Rate | None = None
    at_fault_cr: Rate | None = None
    freeze: Rate | None = None
    frozen_time: float | None = None
    miscoverage: Fraction | None = None


def aggregate(records: Iterable[EpisodeRecord]) -> Metrics:
    """Aggregate ``records`` (one method, one setting, one protocol) into :class:`Metrics`.

    Raises:
        ValueError: no record at all.
    """
    every = list(records)
    if not every:
        raise ValueError("aggregate() needs at least one episode record")
    recs = [r for r in every if not r.failed]
    return Metrics(episodes=len(recs), failed=len(every) - len(recs), **_outcome_rates(recs), **_step_rates(recs),
                   **_accounting(recs))


def _outcome_rates(recs: list[EpisodeRecord]) -> dict[str, Rate | float | None]:
    """SR, FR, CR, timeout, ATL / ATT and the per-episode event rates of ``recs`` (no failed records)."""
    n = len(recs)
    outcome = np.array([r.outcome for r in recs])
    success = outcome == Outcome.SUCCESS.value
    uses_filter = any(r.uses_filter for r in recs)
    infeasible = np.array([r.infeasible_steps for r in recs], int)
    return {
        "sr": Rate(int(success.sum()), n),
        # every step feasible: in the paper protocol the episode ends at its first infeasible step, in
        # the deploy protocol it continues through it, so the step count decides
        "fr": Rate(int(((outcome != Outcome.INFEASIBLE.value) & (infeasible == 0)).sum()), n) if uses_filter else None,
        "cr": Rate(int((outcome == Outcome.COLLISION.value).sum()), n),
        "timeout": Rate(int((outcome == Outcome.TIMEOUT.value).sum()), n),
        "atl": _mean([r.path_length for r, s in zip(recs, success, strict=True) if s]),
        "att": _mean([r.time for r, s in zip(recs, success, strict=True) if s]),
        "deadlock": Rate(sum(r.deadlocks > 0 for r in recs), n),
        "frozen_end": Rate(sum(bool(r.ended_frozen) for r in recs), n),
        "fallback_contact": Rate(sum(r.fallback_contact > 0 for r in recs), n),
    }


def _step_rates(recs: list[EpisodeRecord]) -> dict[str, Rate | float | None]:
    """Compute time per step and the rates over filter steps of ``recs`` (no failed records)."""
    n = len(recs)
    uses_filter = any(r.uses_filter for r in recs)
    steps = np.array([r.steps for r in recs], float)
    filter_steps = float(steps.sum()) if uses_filter else 0.0
    certified = np.array([r.certified_steps for r in recs], float)
    weighted = float(np.sum(steps * [r.step_ms_mean for r in recs]))
    return {
        "step_ms_mean": weighted / float(steps.sum()) if steps.sum() else math.nan,
        "step_ms_p95": float(np.median([r.step_ms_p95 for r in recs])) if n else math.nan,
        "infeasible_steps": Rate(sum(r.infeasible_steps for r in recs), filter_steps) if uses_filter else None,
        "certified_steps": (Rate(float(certified.sum()), filter_steps)
                            if uses_filter and n and np.isfinite(certified).all() else None),
    }


def _accounting(recs: list[EpisodeRecord]) -> dict[str, Rate | Fraction | float | None]:
    """Passive and at-fault CR, freeze rate and frozen time, miscoverage (None where not recorded)."""
    n = len(recs)
    collided = np.array([r.outcome == Outcome.COLLISION.value for r in recs], bool)
    passive = np.array([r.passive_collision for r in recs], float)
    freezes = np.array([r.freezes for r in recs], float)
    frozen = np.array([r.frozen_time for r in recs], float)
    scored = sum(r.coverage_scored for r in recs)
    known = bool(n) and np.isfinite(passive).all()
    return {
        "passive_cr": Rate(int((collided & (passive == 1.0)).sum()), n) if known else None,
        "at_fault_cr": Rate(int((collided & (passive == 0.0)).sum()), n) if known else None,
        "freeze": Rate(int((freezes > 0).sum()), n) if n and np.isfinite(freezes).all() else None,
        "frozen_time": float(frozen.mean()) if n and np.isfinite(frozen).all() else None,
        "miscoverage": Fraction(sum(r.coverage_misses for r in recs), scored) if scored else None,
    }


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


@dataclass(frozen=True)
class Estimate:
    """A metric's value with its 95% interval [low, high] (NaN bounds for non-rates, NaN value if unknown)."""

    value: float
    low: float
    high: float


def metric_value(metrics: Metrics, name: str) -> Estimate:
    """The metric called ``name`` with its interval (NaN bounds for non-rates).

    Raises:
        ValueError: ``name`` is not one of :data:`METRIC_NAMES`.
    """
    if name not in METRIC_NAMES:
        raise ValueError(f"metric = {name!r} is not allowed; choose one of {list(METRIC_NAMES)}")
    value = getattr(metrics, name)
    if value is None:
        return Estimate(math.nan, math.nan, math.nan)
    if isinstance(value, Rate):
        low, high = value.interval
        return Estimate(value.value, low, high)
    if isinstance(value, Fraction):
        return Estimate(value.value, math.nan, math.nan)
    return Estimate(float(value), math.nan, math.nan)
