"""One result table: the record of a filter step (:class:`FilterInfo`) and of a batch (:class:`BatchInfo`).

The fields are declared once, in the body of :class:`FilterInfo`: each with :func:`info_field`, which states its
shape (:data:`SCALAR`, :data:`OBSTACLE` -- one entry per observation row --, :data:`CONTROL` (2,), or
:data:`OBJECT`, not stacked), the dtype and fill value of its batch column, and its layer:

* :data:`DECISION`: what an engine decides (the attributes of :class:`BatchInfo`);
* :data:`CERTIFICATE`: what an engine adds after its decision, the certification and the liveness bias
  (``BatchInfo.extra``);
* :data:`ABOVE`: filled above the engines by :meth:`SafetyFilter.filter` / :meth:`SafetyFilter.filter_batch`
  (the calibration and backup layers' fields, ``BatchInfo.extra``); no engine needs to know them.

:data:`FIELDS` is that declaration as a table; everything else is derived from it: :data:`PER_OBSTACLE_INFO`, the
batch's columns (:func:`empty_batch`, :func:`column`), the copy of one step into a batch (:func:`write_env`),
``BatchInfo.env(i)``, and the fields an engine must fill (:func:`engine_info_fields`, :func:`layer_fields`).
A new record field is one :func:`info_field` line in :class:`FilterInfo` (a new :data:`DECISION` field also one
attribute of :class:`BatchInfo`; the import checks that the two agree).

Every engine (:mod:`safety_filter.filter`'s reference step, the compiled engines of
:mod:`safety_filter.compiled`) packs its answer into these two classes, with the helpers below; a single
step of a compiled engine is env 0 of its batch (:func:`group_record`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import kernels
from .problem import LinearizedProblem

SCALAR, OBSTACLE, CONTROL, OBJECT = "scalar", "obstacle", "control", "object"
"""Shapes of a field: one value, one entry per observation row (R,), a control (2,), an object (not stacked)."""

DECISION, CERTIFICATE, ABOVE = "decision", "certificate", "above"
"""Layers of a field (see the module docstring)."""

_SHAPES = (SCALAR, OBSTACLE, CONTROL, OBJECT)
_LAYERS = (DECISION, CERTIFICATE, ABOVE)


@dataclass(frozen=True)
class InfoField:
    """One declared field of the result table.

    Attributes:
        name: the :class:`FilterInfo` attribute (and ``as_dict`` / ``BatchInfo.env`` key).
        shape: :data:`SCALAR`, :data:`OBSTACLE`, :data:`CONTROL` or :data:`OBJECT`.
        dtype: the numpy dtype of its batch column.
        fill: the batch column's entry before an env is written.
        layer: :data:`DECISION`, :data:`CERTIFICATE` or :data:`ABOVE`.
    """

    name: str
    shape: str
    dtype: str
    fill: Any
    layer: str

    @property
    def stacked(self) -> bool:
        """Whether a batch carries the field (every shape but :data:`OBJECT`)."""
        return self.shape != OBJECT

    def column(self, b: int, rows: int) -> np.ndarray:
        """The field's batch column for ``b`` envs of ``rows`` observation rows, at its fill value."""
        tail = {SCALAR: (), OBSTACLE: (rows,), CONTROL: (2,)}[self.shape]
        return np.full((b, *tail), self.fill, dtype=self.dtype)


_REQUIRED = object()


def info_field(shape: str, dtype: str, fill: Any, layer: str, default: Any = _REQUIRED, optional: bool = False) -> Any:
    """A :class:`FilterInfo` field with its table entry (see :class:`InfoField`).

    Args:
        shape: as :class:`InfoField`.
        dtype: as :class:`InfoField`.
        fill: as :class:`InfoField`.
        layer: as :class:`InfoField`.
        default: the :class:`FilterInfo` default of a scalar or object field (none given: required).
        optional: an array field that has a default: empty (:data:`OBSTACLE`, shape (0,)) or zeros
            (:data:`CONTROL`, shape (2,)), of ``dtype``.

    Raises:
        ValueError: an unknown ``shape`` or ``layer``.
    """
    if shape not in _SHAPES:
        raise ValueError(f"info_field shape {shape!r} is not one of {_SHAPES}")
    if layer not in _LAYERS:
        raise ValueError(f"info_field layer {layer!r} is not one of {_LAYERS}")
    metadata = {"info": (shape, dtype, fill, layer)}
    if optional and shape in (OBSTACLE, CONTROL):
        size = 0 if shape == OBSTACLE else 2
        return field(default_factory=lambda: np.zeros(size, dtype=dtype), metadata=metadata)
    if default is _REQUIRED:
        return field(metadata=metadata)
    return field(default=default, repr=shape != OBJECT, metadata=metadata)


_F, _B, _I, _S = "float64", "bool", "int64", "<U32"
STATUS_DTYPE = _S
"""The dtype of a batch's ``status`` column."""
_NAN = float("nan")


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
        backup_policy: the backup policy that keeps the executed control's horizon clear (index into
            ``FilterConfig.backup_policies``; -1 where none does, without obstacles in range and without
            ``backup``; :mod:`safety_filter.backup`).
        backup_margin: the executed control's horizon margin [m] (inf without obstacles in range; 0.0 without
            ``backup``, so that infos compare equal).
        backup_replaced: the backup layer replaced the engine's control.
        problem: the last linearised problem (None without obstacles, and for steps the compiled paper
            engine decided: :data:`safety_filter.compiled.PAPER` builds none).
    """

    beta_k: float = info_field(SCALAR, _F, _NAN, DECISION)
    beta_bar_u: float = info_field(SCALAR, _F, _NAN, DECISION)
    feasible: bool = info_field(SCALAR, _B, False, DECISION)
    intervened: bool = info_field(SCALAR, _B, False, DECISION)
    u_nominal: np.ndarray = info_field(CONTROL, _F, 0.0, DECISION)
    u_safe: np.ndarray = info_field(CONTROL, _F, 0.0, DECISION)
    status: str = info_field(SCALAR, _S, "", DECISION)
    num_solves: int = info_field(SCALAR, _I, 0, DECISION)
    solve_time: float = info_field(SCALAR, _F, 0.0, DECISION)
    num_in_range: int = info_field(SCALAR, _I, 0, DECISION)
    in_range: np.ndarray = info_field(OBSTACLE, _B, False, DECISION)
    h_k: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    cvar: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    delta: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    r_safe: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    levels: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    beta_bar_u_per_obstacle: np.ndarray = info_field(OBSTACLE, _F, _NAN, DECISION)
    violation: float = info_field(SCALAR, _F, 0.0, DECISION, default=0.0)
    certified: bool = info_field(SCALAR, _B, False, CERTIFICATE, default=False)
    fallback: bool = info_field(SCALAR, _B, False, CERTIFICATE, default=False)
    rhs: np.ndarray = info_field(OBSTACLE, _F, _NAN, CERTIFICATE, optional=True)
    cvar_dist: np.ndarray = info_field(OBSTACLE, _F, _NAN, CERTIFICATE, optional=True)
    cvar_true: np.ndarray = info_field(OBSTACLE, _F, _NAN, CERTIFICATE, optional=True)
    margin: np.ndarray = info_field(OBSTACLE, _F, _NAN, CERTIFICATE, optional=True)
    liveness_bias: np.ndarray = info_field(CONTROL, _F, _NAN, CERTIFICATE, optional=True)
    calibration_radius: np.ndarray = info_field(OBSTACLE, _F, _NAN, ABOVE, optional=True)
    calibration_miss: np.ndarray = info_field(OBSTACLE, _F, _NAN, ABOVE, optional=True)
    calibration_scored: np.ndarray = info_field(OBSTACLE, _B, False, ABOVE, optional=True)
    backup_policy: int = info_field(SCALAR, _I, -1, ABOVE, default=-1)
    backup_margin: float = info_field(SCALAR, _F, 0.0, ABOVE, default=0.0)
    backup_replaced: bool = info_field(SCALAR, _B, False, ABOVE, default=False)
    problem: LinearizedProblem | None = info_field(OBJECT, "object", None, DECISION, default=None)

    def __getstate__(self) -> dict[str, Any]:
        """The fields for pickling and copying (a deferred ``problem`` and the rows not read yet are built first)."""
        values = self.__dict__
        if "_build_problem" in values:
            _ = self.problem
        for _, names, _ in values.get("_packed", ()):  # the packed rows not read yet
            for name in names:
                if name not in values:
                    getattr(self, name)
        return dict(values)

    def as_dict(self, fill_value: float | None = None) -> dict[str, Any]:
        """Flat dict of Python scalars and numpy arrays (fixed shapes), for ``info["safety_filter"]``.

        Args:
            fill_value: if given, the entry that replaces NaN in the float per-obstacle arrays (:data:`OBSTACLE`
                fields but ``in_range``); None keeps them as they are. The arrays are copies either way.
        """
        values = self.__dict__
        copies = _packed_copies(self, fill_value)
        out: dict[str, Any] = {}
        fill: list[str] = []  # the float arrays to fill, copied by groups
        for name in _STACKED_NAMES:
            if name in copies:
                out[name] = copies[name]
                continue
            value = out[name] = values[name] if name in values else getattr(self, name)
            kind = type(value)
            if kind in _PLAIN_KINDS:  # most fields: reported as they are
                continue
            if not isinstance(value, np.ndarray):
                out[name] = _plain(value)
            elif fill_value is not None and name in _FILLABLE and value.dtype.kind == "f":
                fill.append(name)
            else:
                out[name] = value.copy()
        if fill:
            _filled_copies(out, fill, fill_value)
        return out


def _filled_copies(out: dict[str, Any], names: list[str], fill_value: float) -> None:
    """Replace the float arrays ``out[name]`` of ``names`` by copies with NaN filled: one copy per shape and dtype."""
    groups: dict[tuple, list[str]] = {}
    for name in names:
        value = out[name]
        if type(value) is np.ndarray:
            groups.setdefault((value.shape, value.dtype), []).append(name)
        else:  # an ndarray subclass: on its own
            value = value.copy()
            value[np.isnan(value)] = fill_value
            out[name] = value
    for group in groups.values():
        block = np.array([out[name] for name in group])  # one copy of the group
        np.copyto(block, fill_value, where=np.isnan(block))
        out.update(zip(group, block, strict=True))


class _DeferredProblem:
    """``FilterInfo.problem`` of a record whose problem is built on first read (:func:`defer_problem`).

    A non-data descriptor: a record with its problem set (the dataclass's ``__init__`` sets it) reads its own
    attribute and never reaches it.
    """

    def __get__(self, info: FilterInfo | None, kind: type | None = None) -> LinearizedProblem | None:
        if info is None:
            return None  # the field's default
        build = info.__dict__.pop("_build_problem", None)
        value = build() if build is not None else None
        info.__dict__["problem"] = value
        return value


FilterInfo.problem = _DeferredProblem()  # type: ignore[assignment]


class _PackedRow:
    """A float per-obstacle field of a record whose packed rows are made when first read (:func:`step_record`).

    A non-data descriptor, as :class:`_DeferredProblem`: a record that holds the field reads its own attribute and
    never reaches it; one that does not gets the field's row of its packed block (:func:`add_packed`), kept as the
    field from then on.
    """

    def __init__(self, name: str) -> None:
        self.name = name

    def __get__(self, info: FilterInfo | None, kind: type | None = None) -> Any:
        if info is None:
            return self
        values, name = info.__dict__, self.name
        for block, names, rows in values.get("_packed", ()):
            if name in names and name not in rows:
                row = rows[name] = values[name] = block[names.index(name)]
                return row
        raise AttributeError(f"{type(info).__name__!r} object has no attribute {name!r}")


def defer_problem(info: FilterInfo, build: Callable[[], LinearizedProblem | None]) -> None:
    """Build ``info.problem`` with ``build()`` when it is first read (it is the same object from then on).

    An engine's last linearised problem is seldom read; a single step defers it. Pickling and copying build it
    first (:meth:`FilterInfo.__getstate__`).
    """
    info.__dict__.pop("problem", None)
    info.__dict__["_build_problem"] = build


def packed_info(block: np.ndarray, names: tuple[str, ...], **fields: Any) -> FilterInfo:
    """A :class:`FilterInfo` whose per-obstacle fields ``names`` are the rows of one array ``block`` (K, R).

    An engine packs its per-obstacle outputs into one array; :meth:`FilterInfo.as_dict` then copies (and fills) the
    block in one operation while every field of ``names`` is still that row (a field set anew later is copied on
    its own). The record is the same as ``FilterInfo(**fields, **{names[k]: block[k]})``.

    Args:
        block: float64 array (K, R), row k the field ``names[k]`` (NaN where a row is not in range).
        names: K distinct float per-obstacle fields other than ``in_range``.
        **fields: the other fields.

    Raises:
        ValueError: ``names`` does not match ``block`` or holds a field that is not a float per-obstacle one.
    """
    if block.ndim != 2 or block.shape[0] != len(names) or block.dtype != np.float64 or not _FILLABLE.issuperset(names):
        raise ValueError(f"packed_info needs a float64 (K, R) block of K float per-obstacle fields, got {names!r} "
                         f"and a block of shape {block.shape}")
    return _packed_record(block, names, fields)


def _packed_record(block: np.ndarray, names: tuple[str, ...], fields: dict[str, Any]) -> FilterInfo:
    """:func:`packed_info` of a block and names already checked (``fields``: the other fields)."""
    rows = dict(zip(names, block, strict=True))
    info = FilterInfo(**fields, **rows)
    info.__dict__["_packed"] = [(block, names, rows)]
    return info


def add_packed(info: FilterInfo, block: np.ndarray, names: tuple[str, ...]) -> None:
    """Set the float per-obstacle fields ``names`` of ``info`` to the rows of ``block`` (K, R), made when first read.

    As :func:`packed_info`'s block: :meth:`FilterInfo.as_dict` copies (and fills) it at once while its rows are the
    fields. ``names`` must be fields of no packed block of ``info`` yet (unchecked: the callers' own fields).
    """
    values = info.__dict__
    for name in names:
        values.pop(name, None)
    values.setdefault("_packed", []).append((block, names, {}))


def _packed_copies(info: FilterInfo, fill_value: float | None) -> dict[str, np.ndarray]:
    """The fields of the packed blocks, each block copied (and NaN filled) at once.

    None of a block where any of its fields changed.

    ``_packed`` is a list of ``(block, names, rows)``: ``rows`` the rows handed out so far by name (a field not read
    yet, :class:`_PackedRow`, is its row).
    """
    values = info.__dict__
    out: dict[str, np.ndarray] = {}
    for block, names, rows in values.get("_packed", ()):
        if _changed(values, block, names, rows):
            continue
        copy = block.copy() if fill_value is None else nan_filled(block, fill_value)
        out.update(zip(names, copy, strict=True))
    return out


def nan_filled(block: np.ndarray, fill_value: float) -> np.ndarray:
    """``np.where(np.isnan(block), fill_value, block)`` of a float64 block (K, R), compiled where the engines are.

    The compiled one is :func:`safety_filter.kernels.single.nan_filled`; the numpy expression is its reference.
    """
    if block.ndim == 2 and block.flags.c_contiguous and kernels.use_compiled():
        return kernels.module("single").nan_filled(block, float(fill_value))
    return np.where(np.isnan(block), fill_value, block)


def _changed(values: dict[str, Any], block: np.ndarray, names: tuple[str, ...], rows: dict[str, np.ndarray]) -> bool:
    """Whether a field of a packed block is no longer its row: set anew, or unpickled (each field on its own then)."""
    if not rows:  # no row handed out: changed where a field was set
        return not values.keys().isdisjoint(names)
    owner = block if block.base is None else block.base  # (numpy's views name the array that owns the memory)
    for row in rows.values():
        if row.base is not owner:
            return True
        break
    for name in names:
        if name in values and values[name] is not rows.get(name):
            return True
    return False


def _plain(value: Any) -> Any:
    """A field's value as :meth:`FilterInfo.as_dict` reports it: an array copy or a Python scalar."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


FIELDS: tuple[InfoField, ...] = tuple(InfoField(f.name, *f.metadata["info"]) for f in dataclasses.fields(FilterInfo))
"""The result table: every :class:`FilterInfo` field, in declaration order."""

_BY_NAME = {spec.name: spec for spec in FIELDS}
_STACKED_NAMES = tuple(spec.name for spec in FIELDS if spec.stacked)
_PLAIN_KINDS = frozenset((bool, int, float, str))
""":meth:`FilterInfo.as_dict` reports a value of exactly these types as it is."""
_FILLABLE = frozenset(spec.name for spec in FIELDS if spec.shape == OBSTACLE and spec.name != "in_range")
for _name in _FILLABLE:  # the fields a packed block may hold
    setattr(FilterInfo, _name, _PackedRow(_name))
_ENGINE_OBSTACLE = tuple(spec for spec in FIELDS if spec.shape == OBSTACLE and spec.layer != ABOVE)
_FILL_PACKED = tuple(spec.name for spec in _ENGINE_OBSTACLE if spec.name in _FILLABLE and spec.dtype == _F)
_FILL_VALUES = np.array([[_BY_NAME[name].fill] for name in _FILL_PACKED], dtype=float)
_FILL_OTHERS = tuple(spec for spec in _ENGINE_OBSTACLE if spec.name not in _FILL_PACKED)


def layer_fields(*layers: str) -> tuple[str, ...]:
    """Names of the fields of ``layers``, in declaration order."""
    return tuple(spec.name for spec in FIELDS if spec.layer in layers)


def empty_step_info(rows: int, **fields: Any) -> FilterInfo:
    """The :class:`FilterInfo` of a step with nothing in range: ``fields``, each engine per-obstacle field at its fill.

    The float ones are the rows of one block (:func:`packed_info`), the others (``in_range``) arrays of their own.
    """
    block = np.empty((len(_FILL_PACKED), rows))
    block[:] = _FILL_VALUES
    others = {spec.name: spec.column(1, rows)[0] for spec in _FILL_OTHERS}
    return packed_info(block, _FILL_PACKED, **fields, **others)


def engine_info_fields() -> tuple[str, ...]:
    """The ``FilterInfo`` fields a step engine fills (the :data:`ABOVE` layer's are filled above it)."""
    return _ENGINE_FIELDS


_ENGINE_FIELDS = tuple(spec.name for spec in FIELDS if spec.layer != ABOVE)


PER_OBSTACLE_INFO: tuple[str, ...] = tuple(spec.name for spec in FIELDS if spec.shape == OBSTACLE)
"""The per-obstacle fields of :class:`FilterInfo` (one entry per observation row, NaN out of range)."""

CERTIFICATE_INFO = layer_fields(CERTIFICATE)
"""``FilterInfo`` fields an engine adds after its decision (as :meth:`SafetyFilter.filter` reports them): every env
of a batch reports them, in ``BatchInfo.extra``."""


@dataclass
class BatchInfo:
    """What one batched filter step did, per env (leading axis B; R observation rows per env).

    Same meaning as the fields of :class:`FilterInfo`, stacked: its :data:`DECISION` fields are the attributes
    below, the others are in ``extra`` (:data:`FIELDS` gives each column's dtype and fill).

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
        extra: the further per-env fields of ``FilterInfo`` (:data:`CERTIFICATE` ones: ``certified``,
            ``fallback``, ``rhs``, ``cvar_dist``, ``cvar_true``, ``margin``, ``liveness_bias``; :data:`ABOVE`
            ones: the calibration's), stacked (B, ...), for every env.
        phase_time: wall time of the whole batch per phase [s]: "parse" (parsing and the vectorised input),
            "decide" (the compiled engine: its numpy preparation and kernel), "pack" (the info arrays),
            "reference" (envs on the reference engine).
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
        """Env ``i``'s entries as Python scalars and arrays (the layout of ``FilterInfo.as_dict``).

        The :data:`FIELDS` the batch carries, in their order, then ``reference`` and any further ``extra`` entry.
        """
        out: dict[str, Any] = {}
        for spec in FIELDS:
            if not spec.stacked:
                continue
            value = getattr(self, spec.name) if spec.layer == DECISION else self.extra.get(spec.name)
            if value is not None:
                out[spec.name] = _item(value[i])
        out["reference"] = _item(self.reference[i])
        for key, value in self.extra.items():
            if key not in out:
                out[key] = _item(value[i])
        return out


def _item(item: Any) -> Any:
    """One env's entry of a batch column: an array copy, or a Python scalar."""
    return item.copy() if isinstance(item, np.ndarray) else item.item() if hasattr(item, "item") else item


_BATCH_COLUMNS = tuple(f.name for f in dataclasses.fields(BatchInfo))[:-3]
if _BATCH_COLUMNS != tuple(spec.name for spec in FIELDS if spec.layer == DECISION and spec.stacked):
    raise TypeError(f"BatchInfo's columns {_BATCH_COLUMNS} are not FilterInfo's stacked DECISION fields")


def empty_batch(b: int, rows: int) -> BatchInfo:
    """A :class:`BatchInfo` of ``b`` envs and ``rows`` observation rows, every column at its fill value.

    The :data:`DECISION` columns (``extra`` starts empty: :func:`column` allocates the others). The columns of one
    dtype and shape are the rows of one array, copied from a template at once.
    """
    columns: dict[str, np.ndarray] = {}
    for template, names in _batch_layout(b, rows):
        columns.update(zip(names, template.copy(), strict=True))
    return BatchInfo(**columns, reference=np.zeros(b, bool))


@functools.lru_cache(maxsize=64)
def _batch_layout(b: int, rows: int) -> tuple[tuple[np.ndarray, tuple[str, ...]], ...]:
    """:func:`empty_batch`'s templates: per (dtype, shape) group of columns one array at the fill values, and names."""
    groups: dict[tuple[str, str], list[InfoField]] = {}
    for name in _BATCH_COLUMNS:
        spec = _BY_NAME[name]
        groups.setdefault((spec.dtype, spec.shape), []).append(spec)
    layout = []
    for specs in groups.values():
        template = np.stack([spec.column(b, rows) for spec in specs])
        template.flags.writeable = False
        layout.append((template, tuple(spec.name for spec in specs)))
    return tuple(layout)


def column(info: BatchInfo, name: str) -> np.ndarray:
    """The (B, ...) column of field ``name`` in ``info`` (an attribute, or ``extra``, allocated at its fill).

    Raises:
        ValueError: ``name`` is not a stacked :class:`FilterInfo` field.
    """
    spec = _BY_NAME.get(name)
    if spec is None or not spec.stacked:
        raise ValueError(f"{name!r} is not a stacked FilterInfo field; known: {[s.name for s in FIELDS if s.stacked]}")
    if spec.layer == DECISION:
        return getattr(info, name)
    if name not in info.extra:
        b, rows = info.in_range.shape
        info.extra[name] = spec.column(b, rows)
    return info.extra[name]


def packed_batch(groups: tuple[tuple[np.ndarray, tuple[str, ...]], ...], reference: np.ndarray) -> BatchInfo:
    """A :class:`BatchInfo` whose every column is a row of one of a few arrays.

    The batch of a compiled engine entry's outputs, built from the blocks at once: ``BatchInfo(**columns)`` with
    each column the row of its block (a view).

    Args:
        groups: ``(block, names)``: row k of ``block`` (K, B, ...) is the column of ``names[k]``; the names of all
            groups are every :data:`DECISION` column and some :data:`CERTIFICATE` ones (``extra``, in the order of
            :data:`FIELDS`, as :func:`write_env` adds them to a reference batch).
        reference: (B,) bool, the ``reference`` column.
    """
    columns: dict[str, np.ndarray] = {}
    for block, names in groups:
        columns.update(zip(names, tuple(block), strict=True))
    decision = {name: columns.pop(name) for name in _BATCH_COLUMNS}
    extra = {name: columns.pop(name) for name in _STACKED_NAMES if name in columns}  # in declaration order
    extra.update(columns)  # any further entry after them
    return BatchInfo(**decision, reference=reference, extra=extra)


def _group_values(block: np.ndarray, i: int) -> Any:
    """Env ``i``'s entries of a packed group's ``block`` (K, B, ...): Python scalars (a list), else a (K, ...) copy."""
    sub = block[:, i]
    return sub.tolist() if sub.ndim == 1 else sub.copy()


FLOAT_ROWS = tuple(spec.name for spec in FIELDS if spec.layer != ABOVE and spec.shape == OBSTACLE and spec.dtype == _F)
"""The engines' float per-obstacle fields, in declaration order: the rows of a step record's packed block."""
_FLOAT_SET = frozenset(FLOAT_ROWS)
_SAME_ORDER = np.arange(0)
""":func:`_float_order`'s answer for a group already in the order of :data:`FLOAT_ROWS`."""


@functools.lru_cache(maxsize=64)
def _float_order(names: tuple[str, ...]) -> np.ndarray | None:
    """Where a packed group's rows ``names`` are the float per-obstacle fields: their rows in :data:`FLOAT_ROWS` order.

    :data:`_SAME_ORDER` where ``names`` is that order, the row index array (read only) where it is another; None where
    the group holds other fields.
    """
    if names == FLOAT_ROWS:
        return _SAME_ORDER
    if len(names) != len(FLOAT_ROWS) or set(names) != _FLOAT_SET:
        return None
    order = np.array([names.index(name) for name in FLOAT_ROWS], dtype=np.intp)
    order.flags.writeable = False
    return order


def group_record(groups: tuple[tuple[np.ndarray, tuple[str, ...]], ...], i: int) -> FilterInfo:
    """Env ``i`` of :func:`packed_batch`'s ``groups`` as one step's :class:`FilterInfo`, without the batch's record.

    The same entries as env ``i`` of ``packed_batch(groups, reference)``, read from the blocks directly; the group
    that holds the float per-obstacle fields (:data:`FLOAT_ROWS`, in any row order) becomes the record's packed block
    (:func:`packed_info`), in the order of :data:`FLOAT_ROWS`.
    """
    fields: dict[str, Any] = {}
    block = None
    for source, names in groups:
        order = _float_order(names)
        if order is None:
            fields.update(zip(names, _group_values(source, i), strict=True))
        else:  # a copy of env i's rows, in the order of FLOAT_ROWS
            block = source[:, i].copy() if order is _SAME_ORDER else source[order, i]
    if block is None:
        raise ValueError(f"group_record needs a group of the float per-obstacle fields {FLOAT_ROWS}")
    return _packed_record(block, FLOAT_ROWS, fields)


def step_record(block: np.ndarray, controls: np.ndarray, in_range: np.ndarray, status: str,
                scalars: tuple[Any, ...]) -> FilterInfo:
    """One step's :class:`FilterInfo` from a compiled entry's outputs, its arrays views of them.

    The same record as :func:`group_record` of the groups of those outputs (``solve_time`` 0, the fields not given at
    their defaults), built without the dataclass's ``__init__``; the rows of ``block`` are made when first read
    (:class:`_PackedRow`).

    Args:
        block: (10, R) float64, the rows :data:`FLOAT_ROWS` (the record's packed block, :func:`packed_info`).
        controls: (3, 2): ``u_safe``, ``u_nominal``, ``liveness_bias``.
        in_range: (R,) bool.
        status: the status.
        scalars: the Python scalars of :data:`STEP_SCALARS`, in order.
    """
    info = object.__new__(FilterInfo)
    values = info.__dict__
    values.update(zip(STEP_SCALARS, scalars, strict=True))
    values.update(u_safe=controls[0], u_nominal=controls[1], liveness_bias=controls[2], in_range=in_range,
                  status=status, solve_time=0.0, calibration_radius=np.zeros(0), calibration_miss=np.zeros(0),
                  calibration_scored=np.zeros(0, dtype=bool), backup_policy=-1, backup_margin=0.0,
                  backup_replaced=False, problem=None, _packed=[(block, FLOAT_ROWS, {})])
    return info


STEP_SCALARS = ("beta_k", "beta_bar_u", "violation", "feasible", "intervened", "certified", "fallback", "num_solves",
                "num_in_range")
""":func:`step_record`'s scalar fields, in the order of its ``scalars``."""


def write_env(info: BatchInfo, i: int, finfo: FilterInfo, names: tuple[str, ...]) -> None:
    """Store the fields ``names`` of one reference-path ``FilterInfo`` as env ``i`` (objects are not stacked)."""
    for name in names:
        if _BY_NAME[name].stacked:
            column(info, name)[i] = getattr(finfo, name)
    info.reference[i] = True
