"""One formulation step's data: what :meth:`SafetyFilter.prepare` builds and what an engine hands back.

:class:`StepModel` is the prepared step (steps 1-2 of :mod:`safety_filter.filter`), :class:`StepOutcome` what a
formulation's step decided (steps 3-6), :class:`Executed` the control returned (step 7). :class:`StepFilter` is
what an engine (:mod:`safety_filter.compiled`) reads and calls of a
:class:`~safety_filter.filter.SafetyFilter`, so the engines need not import the filter module.
:class:`EngineBatch` is what a compiled engine reads (a batch, a single step being a batch of one), :class:`Decided`
what it hands back to :mod:`safety_filter.engines`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .certify import ConstraintFamily
from .config import FilterConfig
from .dynamics import LinearDynamics
from .problem import BarrierModel, LinearizedProblem, ParsedBatch, Scene
from .solvers import CutPool, SolveResult

if TYPE_CHECKING:  # pragma: no cover
    from .info import BatchInfo, FilterInfo
    from .risk_policy import RiskPolicy

NOMINAL_BOUND = 1e4
"""Per-axis bound [physical units] the nominal control is clipped to before solving: 10 times the largest
control box (``dynamics.MAX_LIMIT``), so ``clip(u_nominal, box)`` is unchanged, and small enough for the solvers."""


@dataclass(frozen=True)
class StepModel:
    """One prepared filter step (:meth:`SafetyFilter.prepare`), the input of :meth:`SafetyFilter.decide_reference`.

    Attributes:
        scene: the parsed observation (N in-range obstacles).
        barrier: barrier geometry of the in-range obstacles (None when none is in range).
        u_nominal: the nominal control clipped to ``+-NOMINAL_BOUND``, shape (2,).
        u_target: ``u_nominal`` plus the liveness bias, shape (2,): what the filter stays close to.
        u_clipped: ``u_nominal`` clipped to the box, shape (2,) (``intervened`` compares with it).
        u0: ``u_target`` clipped to the box, shape (2,): the first linearisation point.
        lower, upper: the control box, shape (2,) each.
        liveness_bias: the deadlock bias, shape (2,) (zeros unless liveness is on).
        started: ``time.perf_counter()`` when the step began [s].
    """

    scene: Scene
    barrier: BarrierModel | None
    u_nominal: np.ndarray
    u_target: np.ndarray
    u_clipped: np.ndarray
    u0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    liveness_bias: np.ndarray
    started: float


def identity_cache(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn(obj, *args)`` memoised per object identity and hashable ``args`` (for frozen configs, filters).

    An entry keeps ``obj`` itself, so a new object that reuses a freed id never hits it; at most 256 entries (then
    the cache starts anew).
    """
    cache: dict[Any, tuple[Any, Any]] = {}

    @functools.wraps(fn)
    def cached(obj: Any, *args: Any) -> Any:
        key = (id(obj), *args) if args else id(obj)
        hit = cache.get(key)
        if hit is not None and hit[0] is obj:
            return hit[1]
        if len(cache) > 256:
            cache.clear()
        value = fn(obj, *args)
        cache[key] = (obj, value)
        return value

    return cached


def per_env(x: np.ndarray, b: int) -> np.ndarray:
    """``x`` as (B, 2): itself where it already is (no read-only broadcast view to copy), else broadcast."""
    return x if x.shape == (b, 2) else np.broadcast_to(x, (b, 2))


@dataclass(frozen=True)
class EngineBatch:
    """The input of a compiled engine: B steps parsed and vectorised once (:func:`safety_filter.engines.batch_input`).

    Attributes:
        parsed: the parsed observations (``u_nominal`` clipped to ``+-NOMINAL_BOUND``), R rows per env.
        u_target: (B, 2) ``u_nominal`` plus each env's liveness bias.
        bias: (B, 2) that bias (zeros without a liveness monitor).
        lower, upper: (B, 2) the control box.
        model: env i's prepared step (:class:`StepModel`, with the bias above) for the reference engine.
    """

    parsed: ParsedBatch
    u_target: np.ndarray
    bias: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    model: Callable[[int], StepModel]


@dataclass
class Decided:
    """What a compiled engine hands back: the envs it finished, and how the others finish on the reference.

    Attributes:
        pending: (B,) bool, the envs the kernel did not finish (nothing found, or an inconclusive solve).
        finish: env i's step on the reference engine from its prepared step (the dispatcher calls it for every
            pending env).
        problem: env i's last linearised problem, for a single step's ``FilterInfo.problem`` (None: none built).
        build: builds the batch's record, :attr:`info` (on first read).
        env: env i's record as one step's ``FilterInfo``, built from the engine's outputs without the batch's record
            (the same entries as env i of :attr:`info` while nothing was written into it).
    """

    pending: np.ndarray
    finish: Callable[[int, StepModel], tuple[np.ndarray, FilterInfo]]
    problem: Callable[[int], LinearizedProblem | None]
    build: Callable[[], BatchInfo]
    env: Callable[[int], FilterInfo]

    @functools.cached_property
    def info(self) -> BatchInfo:
        """The batch's record; rows of the envs in ``pending`` are written by the dispatcher."""
        return self.build()


@dataclass(frozen=True)
class Executed:
    """The control a step returns and how it was chosen (:meth:`SafetyFilter.execute`).

    Attributes:
        u: the control, shape (2,), within the box.
        violation: relaxation of the step's constraints at ``u`` (0 when feasible).
        solves: backend calls the fallback added.
        status: the step's status, or :data:`FIRST_ORDER_STATUS` where the first-order cascade chose ``u``.
    """

    u: np.ndarray
    violation: float
    solves: int
    status: str


@dataclass(frozen=True)
class StepOutcome:
    """What a formulation's step hands to :meth:`SafetyFilter.filter` (N in-range obstacles).

    Attributes:
        u: the solution, shape (2,), or None when nothing was feasible.
        feasible: the formulation's own constraints were satisfiable (see :class:`FilterInfo`).
        status: solver status.
        beta_k: selected (or largest tried) risk level.
        levels: declared per-obstacle levels, shape (N,).
        row_levels: levels of ``problem``'s rows, shape (rows,).
        bb: beta_bar_u per obstacle, shape (N,).
        families: the constraints imposed (the barrier family first), for certification.
        problem: the last linearised problem.
        pool: its cut pool (None where not kept).
        num_solves: backend calls.
        h_k, delta_k: barrier family at step k and its Delta_k, shape (N,).
        samples, weights: the samples the constraints used, shapes (N, L, 2) and (N, L).
        cvar_lin: linearised CVaR per row at ``u`` from the solver, or None.
    """

    u: np.ndarray | None
    feasible: bool
    status: str
    beta_k: float
    levels: np.ndarray
    row_levels: np.ndarray
    bb: np.ndarray
    families: tuple[ConstraintFamily, ...]
    problem: LinearizedProblem
    pool: CutPool | None
    num_solves: int
    h_k: np.ndarray
    delta_k: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    cvar_lin: np.ndarray | None


class StepFilter(Protocol):
    """What an engine uses of a :class:`~safety_filter.filter.SafetyFilter` (its public members only)."""

    config: FilterConfig
    dynamics: LinearDynamics
    liveness: Any

    @property
    def risk_policy(self) -> RiskPolicy:
        """The config's risk policy."""

    def prepare(self, observation: dict[str, Any], u_nominal: np.ndarray) -> StepModel:
        """Steps 1-2: the prepared step."""

    def decide_reference(self, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
        """Steps 3-8 on the reference formulation step."""

    def execute(self, model: StepModel, step: StepOutcome) -> Executed:
        """The control to return: the solution or the fallback."""

    def step_info(self, model: StepModel, step: StepOutcome, done: Executed) -> FilterInfo:
        """Certify ``done.u`` and pack the step's info."""

    def solve(self, problem: LinearizedProblem, levels: np.ndarray, pool: CutPool | None) -> SolveResult:
        """One risk level's linearised problem with the config's solver."""

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The control box ``(lower, upper)`` at ``velocity`` (2,) or (B, 2): the model's, or the velocity DCBF's."""

    def nominal_change(self, monitor: Any, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray,
                       u_nominal: np.ndarray) -> np.ndarray:
        """Advance a liveness monitor one step; what it adds to the nominal."""

    def env_liveness(self, index: int) -> Any:
        """The liveness monitor of env ``index`` of a batch."""
