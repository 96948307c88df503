"""Registry of the solver backends: name -> :class:`~safety_filter.solvers.base.Backend`.

"exact" is always present; every installed qpsolvers backend is available under its qpsolvers
name. :data:`CERTIFIERS` lists, in order, the backends the dispatcher may escalate an inconclusive
answer to (those whose "solved" and "infeasible" are proofs: the exact solver, and interior-point
solvers whose infeasibility is reported only with a certificate).
"""

from __future__ import annotations

from ..errors import SolverNotFound
from . import exact, qp
from .base import Backend

CERTIFIERS: tuple[str, ...] = ("exact", "piqp", "clarabel")
"""Escalation order for inconclusive answers (a backend never escalates to itself)."""

_custom: dict[str, Backend] = {}
_qp_cache: dict[str, Backend] = {}
_EXACT = exact.ExactBackend()


def available_solvers() -> list[str]:
    """``["exact", *installed qpsolvers backends, *registered backends]``."""
    return ["exact", *qp.available_qp_solvers(), *(n for n in _custom if n not in ("exact",))]


def register(backend: Backend) -> None:
    """Add a backend (any object with ``name`` and ``solve``, see :class:`Backend`) under its name.

    Raises:
        ValueError: ``backend`` does not implement the interface or its name is "exact".
    """
    if not isinstance(backend, Backend) or not isinstance(backend.name, str) or not backend.name:
        raise ValueError(f"backend = {backend!r} is not allowed; it needs a non-empty str name and solve()")
    if backend.name == "exact":
        raise ValueError("backend name 'exact' is reserved for the built-in exact solver")
    _custom[backend.name] = backend


def unregister(name: str) -> None:
    """Remove a backend added by :func:`register` (unknown names are ignored)."""
    _custom.pop(name, None)


def get_backend(name: str) -> Backend:
    """The backend registered as ``name``.

    Raises:
        SolverNotFound: unknown name or its package is not installed (the message lists the available ones).
    """
    if name == "exact":
        return _EXACT
    if name in _custom:
        return _custom[name]
    if isinstance(name, str) and name in qp.available_qp_solvers():
        if name not in _qp_cache:
            _qp_cache[name] = qp.QPBackend(name)
        return _qp_cache[name]
    raise SolverNotFound(f"solver = {name!r} is not available; choose one of {available_solvers()}")


def certifiers_for(name: str) -> list[str]:
    """The installed :data:`CERTIFIERS` other than ``name``, in escalation order."""
    installed = set(available_solvers())
    return [c for c in CERTIFIERS if c != name and c in installed]
