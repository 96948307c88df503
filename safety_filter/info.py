"""One result table: the record of a filter step (:class:`FilterInfo`) and of a batch (:class:`BatchInfo`).

Every engine (:mod:`safety_filter.filter`'s reference step, :mod:`safety_filter.batch`,
:mod:`safety_filter.sound_compiled`) packs its answer into these two classes, with the helpers below.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .calibration import INFO_FIELDS as CALIBRATION_INFO
from .problem import LinearizedProblem

PER_OBSTACLE_INFO = ("in_range", "h_k", "cvar", "delta", "r_safe", "levels", "beta_bar_u_per_obstacle", "rhs",
                     "cvar_dist", "cvar_true", "margin", *CALIBRATION_INFO)
"""The per-obstacle fields of :class:`FilterInfo` (one entry per observation row, NaN out of range)."""


@dataclass
class FilterInfo:
    """What one filter step did.

    Per-obstacle arrays have one entry per observation row (N rows), NaN where the obstacle is not in
    range (or not used).

    Contract (field names other modules and scripts rely on; also the keys of :meth:`as_dict`):

    * ``feasible`` (bool): the method's OWN constraint set was satisfiable and the returned control is
      its solution. For the paper's presets this is the linearised constraint of eq. opt3 (it does
      not say that the true constraint holds, nor that no contact is predicted); for
      ``formulation="sound"`` it means every constraint family holds on the TRUE barriers at
      ``u_safe`` (see :mod:`safety_filter.sound`).
    * ``certified`` (bool): the independent check of :func:`safety_filter.certify.certify` at the
      RETURNED control (after clipping) passed: (a) the true nonlinear constraint(s) the preset
      imposes hold for every in-range obstacle, ``CVaR_{level_i}(h_i(x_{k+1}(u_safe))) >= rhs_i``
      within ``certify_tol (1 + |rhs_i|)``, and (b) the filter's own samples at each obstacle's
      declared level predict no contact, ``cvar_dist_i >= -certify_tol``. Computed on every step
      (fallback steps included); True without obstacles in range.
    * ``fallback`` (bool): the fallback action was executed (nothing was feasible).
    * ``levels`` (N,): each obstacle's declared risk level.
    * ``u_safe`` (2,): the returned control.
    * ``rhs`` (N,): right-hand side ``c_i`` of the preset's (first) barrier constraint,
      ``(1 - gamma) h_k``.
    * ``cvar_dist`` (N,): ``CVaR_{levels_i}(h^D_{k+1}(u_safe))`` of the true distance barrier on the
      filter's samples [m^2]; negative means predicted contact.

    Attributes:
        beta_k: risk level used (adaptive: the selected beta_k; fixed: beta; mean: 1; worst: the
            smallest sample probability); on infeasible steps the largest level tried.
        beta_bar_u: ``max_i beta_bar_u,i`` (``beta_u`` for non-adaptive policies and non-zone barriers).
        feasible: a control satisfying every CVaR constraint (within tolerance) was found.
        intervened: ``u_safe`` differs from the clipped nominal (by more than 1e-9).
        u_nominal, u_safe: shape (2,).
        status: solver status ("solved", "infeasible", "inconclusive", "no_obstacles", ...;
            "first_order": the first-order cascade of ``fallback="first_order"`` chose ``u_safe``).
        num_solves: backend calls (search, re-linearisation and fallback).
        solve_time: wall time of the whole filter step [s].
        num_in_range: obstacles used.
        in_range: shape (N,), bool.
        h_k: barrier at the current state, shape (N,).
        cvar: ``CVaR_{level_i}`` of the linearised barrier samples at ``u_safe`` (the quantity the
            constraint ``cvar >= (1 - gamma) h_k`` is imposed on), shape (N,).
        delta: dynamic-zone inflation ``Delta_k`` at the current state (0 for non-zone barriers), shape (N,).
        r_safe: safe radius [m], shape (N,).
        levels: per-obstacle risk level ``min(beta_k, beta_bar_u,i)``, shape (N,).
        beta_bar_u_per_obstacle: shape (N,).
        violation: uniform relaxation used by the "least_violating" fallback (0 when feasible).
        certified: see the contract above.
        fallback: see the contract above.
        rhs: see the contract above, shape (N,).
        cvar_dist: see the contract above, shape (N,) [m^2].
        cvar_true: ``CVaR_{level_i}`` of the TRUE (nonlinear) barrier at ``u_safe``, shape (N,).
        margin: smallest true margin ``CVaR - rhs`` over the step's constraint families, shape (N,).
        liveness_bias: what the nominal rules of :mod:`safety_filter.liveness` added to the nominal before
            filtering, shape (2,): the deadlock bias, or while recovering from an infeasible step the change
            to maximal braking (zeros when neither acts).
        calibration_radius: the calibrated radius added to each obstacle this step [m], shape (N,)
            (:mod:`safety_filter.calibration`; NaN out of range and without ``calibration``).
        calibration_miss: 1.0 where the last step's calibrated prediction set missed the obstacle's observed
            position, 0.0 where it covered it, NaN where not scored (and without ``calibration``), shape (N,).
        calibration_scored: where ``calibration_miss`` was scored (bool, shape (N,); a wrapper's ``fill_value``
            replaces the NaN entries, this mask does not change).
        problem: the last linearised problem (None without obstacles, and for steps the compiled
            kernel decided: :func:`safety_filter.batch.compiled_step` builds none).
    """

    beta_k: float
    beta_bar_u: float
    feasible: bool
    intervened: bool
    u_nominal: np.ndarray
    u_safe: np.ndarray
    status: str
    num_solves: int
    solve_time: float
    num_in_range: int
    in_range: np.ndarray
    h_k: np.ndarray
    cvar: np.ndarray
    delta: np.ndarray
    r_safe: np.ndarray
    levels: np.ndarray
    beta_bar_u_per_obstacle: np.ndarray
    violation: float = 0.0
    certified: bool = False
    fallback: bool = False
    rhs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cvar_dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cvar_true: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin: np.ndarray = field(default_factory=lambda: np.zeros(0))
    liveness_bias: np.ndarray = field(default_factory=lambda: np.zeros(2))
    calibration_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    calibration_miss: np.ndarray = field(default_factory=lambda: np.zeros(0))
    calibration_scored: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    problem: LinearizedProblem | None = field(default=None, repr=False)

    def as_dict(self) -> dict[str, Any]:
        """Flat dict of Python scalars and numpy arrays (fixed shapes), for ``info["safety_filter"]``."""
        out: dict[str, Any] = {}
        for key in self.__dataclass_fields__:
            if key == "problem":
                continue
            value = getattr(self, key)
            if isinstance(value, np.ndarray):
                out[key] = value.copy()
            elif isinstance(value, (bool, np.bool_)):
                out[key] = bool(value)
            elif isinstance(value, (int, np.integer)):
                out[key] = int(value)
            elif isinstance(value, (float, np.floating)):
                out[key] = float(value)
            else:
                out[key] = value
        return out


@dataclass
class BatchInfo:
    """What one batched filter step did, per env (leading axis B; R observation rows per env).

    Same meaning as the fields of :class:`~safety_filter.filter.FilterInfo`, stacked:

    Attributes:
        beta_k, beta_bar_u, violation, solve_time: float arrays (B,); ``solve_time`` [s] is the
            wall time of the whole batch divided by B (the reference path's own time for envs it served).
        feasible, intervened: bool arrays (B,).
        u_nominal, u_safe: (B, 2).
        status: str array (B,).
        num_solves, num_in_range: int arrays (B,).
        in_range: bool (B, R); h_k, cvar, delta, r_safe, levels, beta_bar_u_per_obstacle: (B, R), NaN
            where a row is not in range.
        reference: bool (B,): the env took the reference path (``SafetyFilter.filter``).
        extra: the further per-env fields of ``FilterInfo`` (``certified``, ``fallback``, ``rhs``,
            ``cvar_dist``, ``cvar_true``, ``margin``, ``liveness_bias``), stacked (B, ...), for every env.
        phase_time: wall time of the whole batch per phase [s]: "parse", "linearize" (vectorised
            numpy), "decide" (compiled loop), "pack" (the info arrays), "reference" (envs on the
            reference path).
    """

    beta_k: np.ndarray
    beta_bar_u: np.ndarray
    feasible: np.ndarray
    intervened: np.ndarray
    u_nominal: np.ndarray
    u_safe: np.ndarray
    status: np.ndarray
    num_solves: np.ndarray
    solve_time: np.ndarray
    num_in_range: np.ndarray
    in_range: np.ndarray
    h_k: np.ndarray
    cvar: np.ndarray
    delta: np.ndarray
    r_safe: np.ndarray
    levels: np.ndarray
    beta_bar_u_per_obstacle: np.ndarray
    violation: np.ndarray
    reference: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    phase_time: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.beta_k.shape[0])

    def as_dict(self) -> dict[str, np.ndarray]:
        """Dict of the (B, ...) arrays (``extra`` merged in), for a vector env's ``info``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("extra", "phase_time")}
        out.update(self.extra)
        return out

    def env(self, i: int) -> dict[str, Any]:
        """Env ``i``'s entries as Python scalars and arrays (the layout of ``FilterInfo.as_dict``)."""
        out: dict[str, Any] = {}
        for key, value in self.as_dict().items():
            item = value[i]
            out[key] = item.copy() if isinstance(item, np.ndarray) else item.item() if hasattr(item, "item") else item
        return out

ENGINE_INFO = (
    "beta_k", "beta_bar_u", "feasible", "intervened", "u_nominal", "u_safe", "status", "num_solves", "solve_time",
    "num_in_range", "in_range", "h_k", "cvar", "delta", "r_safe", "levels", "beta_bar_u_per_obstacle", "violation",
    "problem",
)
"""``FilterInfo`` fields the compiled batch path decides (its ``BatchInfo`` attributes, and ``problem``)."""

CERTIFICATE_INFO = ("certified", "fallback", "rhs", "cvar_dist", "cvar_true", "margin", "liveness_bias")
"""``FilterInfo`` fields the compiled path adds after its decision (as :meth:`SafetyFilter.filter` reports them):
every env of a batch reports them, in ``BatchInfo.extra``."""


def empty_batch(b: int, rows: int) -> BatchInfo:
    """A :class:`BatchInfo` of ``b`` envs and ``rows`` observation rows, every entry at its fill value."""
    nan1, nan2 = np.full(b, np.nan), np.full((b, rows), np.nan)
    return BatchInfo(
        beta_k=nan1.copy(), beta_bar_u=nan1.copy(), feasible=np.zeros(b, bool), intervened=np.zeros(b, bool),
        u_nominal=np.zeros((b, 2)), u_safe=np.zeros((b, 2)), status=np.full(b, "", dtype="<U32"),
        num_solves=np.zeros(b, np.int64), solve_time=np.zeros(b), num_in_range=np.zeros(b, np.int64),
        in_range=np.zeros((b, rows), bool), h_k=nan2.copy(), cvar=nan2.copy(), delta=nan2.copy(),
        r_safe=nan2.copy(), levels=nan2.copy(), beta_bar_u_per_obstacle=nan2.copy(), violation=np.zeros(b),
        reference=np.zeros(b, bool),
    )


def write_env(info: BatchInfo, i: int, finfo: FilterInfo) -> None:
    """Store one reference-path ``FilterInfo`` as env ``i``."""
    for name in ENGINE_INFO:
        if name != "problem":
            getattr(info, name)[i] = getattr(finfo, name)
    info.reference[i] = True


def engine_info_fields() -> tuple[str, ...]:
    """The ``FilterInfo`` fields a step engine fills (the calibration layer's are filled above it)."""
    return tuple(name for name in FilterInfo.__dataclass_fields__ if name not in CALIBRATION_INFO)


def extra_array(info: BatchInfo, name: str, value: Any) -> np.ndarray:
    """The (B, ...) array of ``info.extra[name]``, allocated (NaN / False) from one env's ``value``."""
    if name not in info.extra:
        b = info.u_safe.shape[0]
        sample = np.asarray(value)
        fill = False if sample.dtype == bool else np.nan
        info.extra[name] = np.full((b, *sample.shape), fill, dtype=bool if sample.dtype == bool else float)
    return info.extra[name]


def certificate_arrays(info: BatchInfo) -> dict[str, np.ndarray]:
    """``info.extra``'s certification arrays (:data:`CERTIFICATE_INFO`), allocated where missing."""
    b, rows = info.in_range.shape
    extra = info.extra
    for name, shape, fill in (("certified", (), False), ("fallback", (), False), ("rhs", (rows,), np.nan),
                              ("cvar_dist", (rows,), np.nan), ("cvar_true", (rows,), np.nan),
                              ("margin", (rows,), np.nan), ("liveness_bias", (2,), np.nan)):
        if name not in extra:
            extra[name] = np.full((b, *shape), fill, dtype=bool if shape == () else float)
    return extra
