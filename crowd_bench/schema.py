"""The names the harness reads from the env's and the safety filter's ``info`` dicts, in one place.

Every key the benchmark relies on is a constant here; other modules never spell these strings. A key
listed as optional may be missing from an info dict (an older filter, or a method without it): the
harness then records the quantity as unknown (NaN), never as zero.
"""

from __future__ import annotations

import enum


class Outcome(str, enum.Enum):
    """How an episode ended (exactly one per episode).

    ``SUCCESS``: the robot reached the goal without a collision (paper protocol: with every filter
    step feasible). ``COLLISION``: the robot touched an obstacle (the episode ends). ``INFEASIBLE``:
    paper protocol only, the filter reported an infeasible problem (the episode ends at that step).
    ``TIMEOUT``: the time limit was reached. ``FAILED``: the episode raised an exception; the record
    carries the traceback and is left out of every rate.
    """

    SUCCESS = "success"
    COLLISION = "collision"
    INFEASIBLE = "infeasible"
    TIMEOUT = "timeout"
    FAILED = "failed"


class Protocol(str, enum.Enum):
    """What an infeasible filter step does to an episode.

    ``PAPER``: the episode ends at the first infeasible step with outcome ``infeasible`` (the paper's
    Tables I and II: SR + CR = FR for CBF(Cone)). ``DEPLOY``: the episode continues through infeasible
    steps with the filter's fallback action; outcomes are success, collision or timeout.
    """

    PAPER = "paper"
    DEPLOY = "deploy"

    @classmethod
    def parse(cls, value: str | Protocol) -> Protocol:
        """The protocol named ``value``; raises ``ValueError`` naming the allowed values."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"protocol = {value!r} is not allowed; choose one of {[p.value for p in cls]}") from None


class FilterKey:
    """Keys of ``info[FILTER_INFO]`` (the safety filter wrapper's per-step report)."""

    FEASIBLE = "feasible"  # bool: the method's own constraint was satisfiable
    INTERVENED = "intervened"  # bool: the safe action differs from the nominal one
    SOLVE_TIME = "solve_time"  # float [s]: wall time of the filter step
    BETA_K = "beta_k"  # float: risk level used
    BETA_BAR_U = "beta_bar_u"  # float: upper bound of the risk level
    CERTIFIED = "certified"  # optional bool: independent check of the returned control passed
    FALLBACK = "fallback"  # optional bool or str: the step used the fallback action
    U_NOMINAL = "u_nominal"  # (2,) the policy's action
    U_SAFE = "u_safe"  # (2,) the filtered action
    H_K = "h_k"  # (N,) barrier values at the current state (NaN out of range)
    CALIBRATION_RADIUS = "calibration_radius"  # optional (N,) [m]: calibrated set radius (NaN where not used)
    CALIBRATION_MISS = "calibration_miss"  # optional (N,): 1.0 the last step's calibrated set missed, 0.0 covered, NaN
    CALIBRATION_SCORED = "calibration_scored"  # optional (N,) bool: where calibration_miss was scored
    IN_RANGE = "in_range"  # (N,) bool: the rows the filter used


OPTIONAL_FILTER_KEYS = (FilterKey.CERTIFIED, FilterKey.FALLBACK, FilterKey.CALIBRATION_RADIUS,
                        FilterKey.CALIBRATION_MISS, FilterKey.CALIBRATION_SCORED)
"""Keys that older filters do not report (treated as unknown when missing)."""


class EnvKey:
    """Keys of the env's ``info`` and observation dicts used by the runner."""

    FILTER_INFO = "safety_filter"  # the filter wrapper's report (absent without a filter)
    SUCCESS = "is_success"
    COLLISION = "collision"
    ELAPSED_TIME = "elapsed_time"  # [s]
    PATH_LENGTH = "path_length"  # [m]
    MIN_SEPARATION = "min_separation"  # [m], surface gap
    GOAL_DISTANCE = "goal_distance"  # [m], robot centre to goal
    REWARD_TERMS = "reward_terms"  # dict of the step's reward terms (their sum is the reward)
    OBS_ROBOT = "robot"  # observation row (px, py, vx, vy, gx, gy, radius), goal (gx, gy) absolute


ROBOT_VELOCITY = slice(2, 4)
"""Columns of ``observation[EnvKey.OBS_ROBOT]`` holding the robot velocity [m/s]."""

METRIC_NAMES = ("sr", "fr", "cr", "timeout", "atl", "att", "step_ms_mean", "step_ms_p95", "infeasible_steps",
                "certified_steps", "deadlock", "frozen_end", "fallback_contact", "passive_cr", "at_fault_cr", "freeze",
                "frozen_time", "miscoverage")
"""Names of :class:`crowd_bench.metrics.Metrics` fields that sweeps can tabulate and plot."""
