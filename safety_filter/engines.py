"""The engines that decide a filter step, declared once, and the one dispatch between them.

Three engines decide steps 3-8 of :mod:`safety_filter.filter`:

* the *reference* engine, the numpy formulation step (:meth:`SafetyFilter.decide_reference`), which decides any
  config;
* the *compiled paper* engine (:data:`safety_filter.compiled.PAPER`, the fused kernel of
  :mod:`safety_filter.kernels.step`);
* the *compiled sound* engine (:data:`safety_filter.compiled.SOUND`, :mod:`safety_filter.kernels.sound`),

both through the one glue of :mod:`safety_filter.compiled`.

What a compiled engine implements is data: each :class:`~safety_filter.config.FilterConfig` field declares the
engines that implement it at any value (``metadata["engines"]``, :func:`safety_filter.config.option`), or that it
is handled above the engines (the calibration and backup layers); an engine takes a config only while every field
it does not implement is at its default (:func:`implements`), so a field declared for no compiled engine
(:data:`~safety_filter.config.REFERENCE_ONLY`) sends its non-default configs to the reference engine.
:data:`ENGINES` adds each compiled engine's formulation, its value checks (a barrier its kernel knows, ...) and the
record layers it fills. :func:`select` picks the engine of a config (cached per frozen config object) with
:func:`safety_filter.kernels.use_compiled`, the one on/off switch; the layers above the engines (calibration,
backup, the observation checks of ``SafetyFilter.prepare``) read it only for their own kernels.

A compiled engine only decides batches (:class:`~safety_filter.step_model.EngineBatch`): a single step is a batch
of one (:func:`step`), as one observation reshaped with a leading axis of 1. The rule "what the compiled engine
cannot do, or leaves inconclusive, runs on the reference engine" is :func:`_run`'s: the engine hands back the envs it
did not finish (:class:`~safety_filter.step_model.Decided`) and each is finished on the reference from its prepared
step, with the liveness bias already computed for it.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import compiled, kernels
from .config import ABOVE_ENGINES, PAPER_KERNEL, SOUND_KERNEL, FilterConfig
from .dynamics import BOX_KEY, step_box
from .info import (
    CERTIFICATE,
    DECISION,
    BatchInfo,
    FilterInfo,
    defer_problem,
    empty_batch,
    engine_info_fields,
    layer_fields,
    write_env,
)
from .problem import OBS_KEYS, ParsedBatch, parse_batch
from .step_model import NOMINAL_BOUND, Decided, EngineBatch, StepFilter, StepModel, identity_cache, per_env

__all__ = ["COMPILED_PAPER", "COMPILED_SOUND", "ENGINES", "REFERENCE", "Engine", "filter_batch",
           "implements", "select", "single_input", "decide_single", "step", "supports"]


@dataclass(frozen=True)
class Engine:
    """One engine of the dispatch table.

    Attributes:
        name: as the ``FilterConfig`` field declarations name it (:data:`safety_filter.config.COMPILED`).
        formulation: the ``FilterConfig.formulation`` it decides (None: any, the reference engine).
        layers: the ``FilterInfo`` layers it fills (:mod:`safety_filter.info`).
        accepts: value checks beyond the field declarations (None: none).
        decide: the batch decision (None: the reference engine, one env at a time).
        single: one step's record in one call, equal to the batch of one's (None where the engine has none, or where
            it returns None: the batch of one decides the step then).
    """

    name: str
    formulation: str | None
    layers: tuple[str, ...]
    accepts: Callable[[FilterConfig], bool] | None = None
    decide: Callable[[StepFilter, EngineBatch], Decided] | None = None
    single: Callable[[StepFilter, Any, Any], FilterInfo | None] | None = None


REFERENCE = Engine("reference", None, (DECISION, CERTIFICATE))
COMPILED_PAPER = Engine(PAPER_KERNEL, "paper", (DECISION, CERTIFICATE), compiled.PAPER.accepts, compiled.PAPER.decide,
                        compiled.single_step)
COMPILED_SOUND = Engine(SOUND_KERNEL, "sound", (DECISION, CERTIFICATE), compiled.SOUND.accepts, compiled.SOUND.decide)
ENGINES = (COMPILED_PAPER, COMPILED_SOUND)
"""The compiled engines, in the order :func:`select` tries them (the reference engine decides the rest)."""


def implements(engine: Engine, config: FilterConfig) -> bool:
    """Whether every field of ``config`` that ``engine`` does not implement (or no layer above it) is at its default."""
    defaults = _defaults(type(config))
    for f in dataclasses.fields(config):
        declared = f.metadata.get("engines", ())
        if engine.name in declared or ABOVE_ENGINES in declared:
            continue
        if getattr(config, f.name) != getattr(defaults, f.name):
            return False
    return True


def supports(engine: Engine, config: FilterConfig, info_fields: tuple[str, ...] | None = None) -> bool:
    """Whether ``engine`` reproduces the reference engine on ``config`` (and fills every field of ``info_fields``).

    ``info_fields`` defaults to the fields an engine must fill (:func:`~safety_filter.info.engine_info_fields`).
    """
    fields = engine_info_fields() if info_fields is None else info_fields
    if not set(layer_fields(*engine.layers)).issuperset(fields):
        return False
    if engine.decide is None:
        return True
    return (config.formulation == engine.formulation and implements(engine, config)
            and (engine.accepts is None or engine.accepts(config)))


def select(config: FilterConfig, compiled: bool | None = None) -> Engine:
    """The engine that decides ``config``'s steps: a compiled one where it applies and the switch is on.

    Args:
        config: the filter's config (the answer is cached per config object; configs are frozen).
        compiled: force the compiled engines on (True) or off (False) for this call; None reads
            :func:`safety_filter.kernels.use_compiled`.
    """
    return _selected(config) if kernels.use_compiled(compiled) else REFERENCE


@identity_cache
def _selected(config: FilterConfig) -> Engine:
    """The first compiled engine that supports ``config``, else the reference engine."""
    return next((e for e in ENGINES if supports(e, config)), REFERENCE)


@functools.cache
def _defaults(kind: type[FilterConfig]) -> FilterConfig:
    """The default config of ``kind`` (``FilterConfig()``), built once."""
    return kind()


# ------------------------------------------------------------------------------------------ inputs
class _GivenBias:
    """Stands in for an env's liveness monitor while its reference step is prepared: the bias is already known.

    (The env's own monitor was advanced once, before the engine ran.)
    """

    def __init__(self, bias: np.ndarray) -> None:
        self.bias = bias
        self.braking = False  # the known bias already includes any recovery braking

    def update(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The known bias, shape (2,) (``position`` and ``goal`` are ignored)."""
        return self.bias.copy()

    def notify(self, feasible: bool) -> None:
        """Nothing: the env's own monitor hears the step's verdict once the step is done."""


def batch_input(sf: StepFilter, observations: dict[str, Any], u_nominal: np.ndarray,
                monitors: Callable[[int], Any] | None,
                env_observation: Callable[[int], dict[str, Any]] | None = None) -> EngineBatch:
    """Parse and vectorise a batch once for a compiled engine (leading axis B on every array).

    Args:
        sf: the filter.
        observations: dict of arrays with a leading axis B.
        u_nominal: (B, 2) nominal controls, physical units.
        monitors: env i's liveness monitor (advanced once here, in env order), or None without liveness.
        env_observation: env i's observation, for its reference step (None: row i of ``observations``).
    """
    parsed = parse_batch(observations, u_nominal, sf.config.max_obstacles, NOMINAL_BOUND,
                         kernels.module("parse").check_batch)
    robot, u_nom = parsed.robot, parsed.u_nominal
    b = robot.shape[0]
    bias = np.zeros((b, 2))
    if monitors is not None:
        for i in range(b):  # each env keeps its own stall history
            bias[i] = sf.nominal_change(monitors(i), robot[i, 0:2], robot[i, 2:4], robot[i, 4:6], u_nom[i])
    lo, hi = step_box(sf.control_box(robot[:, 2:4]), observations)  # a unicycle's: its heading's box
    lo, hi = per_env(lo, b), per_env(hi, b)

    def model(i: int) -> StepModel:
        if env_observation is not None:
            obs_i = env_observation(i)
        else:
            obs_i = {key: np.asarray(value)[i] for key, value in observations.items()}
        shared = sf.liveness
        sf.liveness = _GivenBias(bias[i]) if monitors is not None else None
        try:
            return sf.prepare(obs_i, u_nom[i])
        finally:
            sf.liveness = shared

    return EngineBatch(parsed, u_nom + bias, bias, lo, hi, model)


def model_input(model: StepModel) -> EngineBatch:
    """A prepared step (obstacles in range) as a batch of one: its observation rows, box and biased nominal.

    The rows out of range are padding (as :func:`~safety_filter.problem.parse_batch` leaves them: zeros, uniform
    weights); the engines read the in-range rows only.
    """
    scene = model.scene
    robot, compact = scene.as_batch()
    rows, index = scene.num_rows, scene.index
    size = scene.weights.shape[1]
    obstacles = np.zeros((1, rows, 5))
    obstacles[0, index] = compact[0]
    samples = np.zeros((1, rows, size, 2))
    samples[0, index] = scene.samples
    weights = np.full((1, rows, size), 1.0 / size)
    weights[0, index] = scene.weights
    parsed = ParsedBatch(robot, obstacles, scene.in_range[None], samples, weights, model.u_nominal[None])
    return EngineBatch(parsed, model.u_target[None], model.liveness_bias[None], model.lower[None], model.upper[None],
                       lambda i: model)


# ------------------------------------------------------------------------------------------ dispatch
def _run(sf: StepFilter, engine: Engine, data: EngineBatch,
         write: bool = True) -> tuple[Decided, dict[int, FilterInfo]]:
    """``engine`` on ``data``; every env it leaves pending finishes on the reference engine.

    Args:
        sf: the filter.
        engine: a compiled engine.
        data: its input.
        write: write the reference's records into the batch's (a single step returns the reference's own).

    Returns:
        The engine's :class:`Decided` and the reference ``FilterInfo`` of each pending env, by env index.
    """
    decided = engine.decide(sf, data)
    finished: dict[int, FilterInfo] = {}
    if np.count_nonzero(decided.pending):  # (cheaper than .any() on a batch of one)
        fields = engine_info_fields()
        for i in np.flatnonzero(decided.pending):
            _, finfo = decided.finish(int(i), data.model(int(i)))
            if write:
                write_env(decided.info, int(i), finfo, fields)
            finished[int(i)] = finfo
    return decided, finished


def filter_batch(sf: StepFilter, observations: dict[str, Any], u_nominal: np.ndarray,
                 compiled: bool | None = None) -> tuple[np.ndarray, BatchInfo]:
    """Steps 1-8 for a batch (the engines' part of :meth:`SafetyFilter.filter_batch`), equal to ``sf.step`` per env.

    Args:
        sf: the filter.
        observations: dict of arrays with a leading axis B (as a Gymnasium vector env returns them).
        u_nominal: nominal controls, shape (B, 2), physical units.
        compiled: as :func:`select`.

    Returns:
        ``(u_safe (B, 2), BatchInfo)``; ``BatchInfo.reference`` flags the envs the reference engine decided.
    """
    t0 = time.perf_counter()
    engine = select(sf.config, compiled)
    if engine.decide is None:
        return _reference_batch(sf, observations, u_nominal, t0)
    monitors = sf.env_liveness if sf.liveness is not None else None
    data = batch_input(sf, observations, u_nominal, monitors)
    b = data.u_target.shape[0]
    if b == 0:
        return np.zeros((0, 2)), empty_batch(0, data.parsed.in_range.shape[1])
    t1 = time.perf_counter()
    decided, _ = _run(sf, engine, data)
    info = decided.info
    t2 = time.perf_counter()
    if monitors is not None:
        for i in range(b):
            monitors(i).notify(bool(info.feasible[i]))
    info.solve_time[~info.reference] = (t2 - t0) / b
    info.phase_time = {"parse": t1 - t0, **info.phase_time, "reference": t2 - t1 - sum(info.phase_time.values())}
    return info.u_safe.copy(), info


def _reference_batch(sf: StepFilter, observations: dict[str, Any], u_nominal: np.ndarray,
                     started: float) -> tuple[np.ndarray, BatchInfo]:
    """Every env on the reference engine, one after the other (each with its own liveness monitor)."""
    parsed = parse_batch(observations, u_nominal, sf.config.max_obstacles)  # the batch's checks and messages
    b, rows = parsed.in_range.shape
    info = empty_batch(b, rows)
    t1 = time.perf_counter()
    fields = engine_info_fields()
    shared = sf.liveness
    try:
        for i in range(b):
            obs_i = {k: np.asarray(v)[i] for k, v in observations.items()}
            sf.liveness = sf.env_liveness(i)
            _, finfo = sf.decide_reference(sf.prepare(obs_i, parsed.u_nominal[i]))
            if sf.liveness is not None:
                sf.liveness.notify(finfo.feasible)
            write_env(info, i, finfo, fields)
    finally:
        sf.liveness = shared
    info.phase_time = {"parse": t1 - started, "reference": time.perf_counter() - t1}
    return info.u_safe.copy(), info


def step(sf: StepFilter, engine: Engine, observation: dict[str, Any],
         u_nominal: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
    """One step on a compiled ``engine``, as a batch of one; the liveness monitor is ``sf.liveness`` (not notified).

    Equal to env i of :func:`filter_batch` by construction; the info also carries the engine's last linearised
    problem (``FilterInfo.problem``, where the engine builds one). The engine's single-step entry where it has one
    that applies (``Engine.single``), else :func:`single_input`, then :func:`decide_single`.
    """
    started = time.perf_counter()
    if engine.single is not None:
        finfo = engine.single(sf, observation, u_nominal)
        if finfo is not None:
            finfo.solve_time = time.perf_counter() - started
            return finfo.u_safe.copy(), finfo
    return decide_single(sf, engine, single_input(sf, observation, u_nominal), started)


def single_input(sf: StepFilter, observation: dict[str, Any], u_nominal: np.ndarray) -> EngineBatch:
    """One observation as a batch of one (:func:`batch_input`), advancing ``sf.liveness`` once.

    Raises:
        ValueError: as :meth:`SafetyFilter.prepare` (the single step's messages, without an env index).
    """
    monitor = sf.liveness
    try:
        if not isinstance(observation, Mapping):
            raise TypeError("not a mapping")  # sf.prepare below words the error
        batched = {key: np.asarray(observation[key])[None] for key in _INPUT_KEYS if key in observation}
        return batch_input(sf, batched, np.asarray(u_nominal)[None], None if monitor is None else lambda i: monitor,
                           lambda i: observation)
    except (TypeError, ValueError, AttributeError):
        sf.prepare(observation, u_nominal)  # raises with the single step's message (no env index)
        raise


_INPUT_KEYS = (*OBS_KEYS, BOX_KEY)
"""The observation keys :func:`batch_input` reads (the filter's, and a state-dependent control box)."""


def decide_single(sf: StepFilter, engine: Engine, data: EngineBatch, started: float) -> tuple[np.ndarray, FilterInfo]:
    """The step of a batch of one: env 0's record, or the reference's own ``FilterInfo`` where it finished the step.

    ``started``: ``time.perf_counter()`` when the step began (``FilterInfo.solve_time`` counts from it).
    """
    decided, finished = _run(sf, engine, data, write=False)
    if 0 in finished:
        finfo = finished[0]
    else:  # the engine's own record of env 0, read without building the batch's
        finfo = decided.env(0)
        defer_problem(finfo, functools.partial(decided.problem, 0))  # built when read
    finfo.solve_time = time.perf_counter() - started
    return finfo.u_safe.copy(), finfo
