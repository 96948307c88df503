"""Exceptions of the safety filter (one hierarchy, so callers can catch ``SafetyFilterError``)."""

from __future__ import annotations


class SafetyFilterError(Exception):
    """Base class of every error raised on purpose by :mod:`safety_filter`."""


class InfeasibleError(SafetyFilterError):
    """No control satisfies the CVaR barrier constraints (raised only with ``on_infeasible="raise"``)."""


class SolverNotFound(SafetyFilterError, ValueError):
    """The requested backend is unknown or its package is not installed."""


class SolverError(SafetyFilterError, RuntimeError):
    """A solver backend raised an unexpected exception (the original is chained as ``__cause__``)."""
