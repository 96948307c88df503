"""The per-episode record: a frozen dataclass with a schema, written as one row of a results table."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from crowd_bench.schema import Outcome, Protocol

_NAN = float("nan")
PASSIVE_SPEED = 0.05
"""A robot slower than this [m/s] at contact was hit at rest: a passive collision, counted apart."""


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode of one method under one protocol.

    Times in seconds, lengths in metres, step compute time in milliseconds. Counts are over the
    episode's steps; a count that the filter cannot report (an optional info key it lacks) is NaN.

    Attributes:
        method: method name (a row of the tables).
        seed: ``reset`` seed of the configuration.
        outcome: one of :class:`~crowd_bench.schema.Outcome`'s values.
        steps: env steps taken.
        time: simulated time [s].
        path_length: robot path length [m].
        min_separation: smallest surface gap to any obstacle [m].
        step_ms_mean, step_ms_p95: policy + filter compute time per step [ms] (mean, 95th percentile).
        uses_filter: the method runs behind a safety filter.
        intervention_rate: fraction of filter steps whose safe action differs from the nominal one.
        infeasible_steps: filter steps reported infeasible.
        certified_steps: filter steps whose returned control passed the independent check (NaN when
            the filter does not report ``certified``).
        fallback_steps: filter steps that used the fallback action (NaN when not reported).
        fallback_contact: 1 if the episode's collision came within 10 steps after a fallback step.
        deadlocks: stalls (speed < 0.05 m/s for more than 2 s away from the goal).
        ended_frozen: the episode ended inside a stall longer than 2 s.
        beta_k_mean, beta_k_max, beta_bar_u_mean: risk-level statistics over the filter steps.
        collision_speed: robot speed at contact [m/s] (the observation of the colliding step; NaN without
            a collision).
        passive_collision: 1.0 for a collision with the robot at rest (``collision_speed`` below
            :data:`PASSIVE_SPEED`: it was hit), 0.0 for an at-fault collision or none.
        collision_feasible, collision_certified, collision_fallback: 1.0 / 0.0, what the filter reported
            for the step whose action was executed when the contact happened (its ``feasible``,
            ``certified`` and ``fallback``); NaN without a collision, a filter or the key.
        freezes: freeze events (see :mod:`crowd_bench.freeze`: progress toward the goal below 0.05 m/s
            averaged over 2 s, farther than 0.5 m from the goal).
        frozen_time: time spent frozen [s] (from each detection to its end).
        coverage_scored: per-obstacle calibration scores over the episode (non-NaN entries of the filter's
            ``calibration_miss``; 0 when the filter reports none).
        coverage_misses: scores that missed (the observed position outside the calibrated prediction set).
        calibration_radius_mean: mean ``calibration_radius`` over the scored obstacle-steps [m] (NaN if none).
        protocol: :class:`~crowd_bench.schema.Protocol` value.
        settings: canonical text of the env overrides (e.g. ``"noise_std=0.05;num_obstacles=5"``).
        key: content hash of everything that can change the outcome (see
            :meth:`crowd_bench.runner.EpisodeSpec.key`); empty for rows of older files.
        wall_s: wall time of the bare episode [s] (for the harness-overhead figure).
        error: the traceback of a failed episode ("" otherwise).

    Records written before the collision and freeze accounting lack those columns: their
    ``collision_*``, ``passive_collision``, ``freezes`` and ``frozen_time`` are NaN (unknown), never 0.
    """

    method: str
    seed: int
    outcome: str
    steps: int
    time: float
    path_length: float
    min_separation: float
    step_ms_mean: float
    step_ms_p95: float
    uses_filter: bool
    intervention_rate: float = _NAN
    infeasible_steps: int = 0
    certified_steps: float = _NAN
    fallback_steps: float = _NAN
    fallback_contact: int = 0
    deadlocks: int = 0
    ended_frozen: bool = False
    beta_k_mean: float = _NAN
    beta_k_max: float = _NAN
    beta_bar_u_mean: float = _NAN
    collision_speed: float = _NAN
    passive_collision: float = _NAN
    collision_feasible: float = _NAN
    collision_certified: float = _NAN
    collision_fallback: float = _NAN
    freezes: float = _NAN
    frozen_time: float = _NAN
    coverage_scored: int = 0
    coverage_misses: int = 0
    calibration_radius_mean: float = _NAN
    protocol: str = Protocol.PAPER.value
    settings: str = ""
    key: str = ""
    wall_s: float = _NAN
    error: str = ""

    def __post_init__(self) -> None:
        """Validate the outcome and protocol names."""
        allowed = [o.value for o in Outcome]
        if self.outcome not in allowed:
            raise ValueError(f"EpisodeRecord.outcome = {self.outcome!r} is not allowed; choose one of {allowed}")
        Protocol.parse(self.protocol)

    @property
    def failed(self) -> bool:
        """True for an episode that raised an exception."""
        return self.outcome == Outcome.FAILED.value

    def as_row(self) -> dict[str, Any]:
        """The record as a flat dict (one table row)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> EpisodeRecord:
        """Parse a row written by :meth:`as_row` (CSV text or typed values).

        Rows of older files lack some columns (``protocol``, ``key``, the step counts): those take the
        field defaults; columns this schema does not know are ignored.
        """
        values = {}
        for f in dataclasses.fields(cls):
            if f.name in row and row[f.name] is not None:
                values[f.name] = _parse(FIELD_TYPES[f.name], row[f.name])
        return cls(**values)

    @classmethod
    def failure(cls, method: str, seed: int, protocol: str, settings: str, key: str, error: str) -> EpisodeRecord:
        """The record of an episode that raised ``error`` (a traceback text)."""
        return cls(method=method, seed=seed, outcome=Outcome.FAILED.value, steps=0, time=_NAN, path_length=_NAN,
                   min_separation=_NAN, step_ms_mean=_NAN, step_ms_p95=_NAN, uses_filter=False, protocol=protocol,
                   settings=settings, key=key, error=error)


FIELD_TYPES: dict[str, str] = {f.name: str(f.type) for f in dataclasses.fields(EpisodeRecord)}
"""Record schema: field name -> type name ("str", "int", "float", "bool")."""
FIELDS: tuple[str, ...] = tuple(FIELD_TYPES)
"""Column order of a results table."""


def _parse(type_name: str, value: Any) -> Any:
    if type_name == "bool":
        return value if isinstance(value, bool) else str(value) in ("True", "true", "1")
    if type_name == "int":
        return int(float(value)) if value != "" else 0
    if type_name == "float":
        return float(value) if value != "" else _NAN
    if isinstance(value, float) and math.isnan(value):
        return ""
    return str(value)
