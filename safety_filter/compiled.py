"""The compiled engines: a batch of prepared steps in one kernel entry per formulation, through one glue.

:meth:`Formulation.decide` (called by :mod:`safety_filter.engines`, which serves a single step as a batch of one)
does the job both compiled engines share: the batch's arrays in the entries' common order (:func:`kernel_input`),
the record outputs, the entry's call (:func:`run_kernel`), the status column, the batch's and env i's records as
views of the outputs (:func:`kernel_record`) and the envs handed back as pending
(:class:`~safety_filter.step_model.Decided`): an inconclusive solve runs the whole reference step, the other pending
envs the formulation's finish. What a formulation adds is a :class:`Run` subclass (its kernel entry, parameter
packer, own arguments, statuses, finish and problem), one row of :data:`PAPER` / :data:`SOUND`:

* paper (:class:`PaperRun`, :func:`safety_filter.kernels.paper.decide` around :func:`safety_filter.kernels.step.step`):
  per env it linearises ``h_{k+1}`` about the clipped nominal control, derives ``beta_bar_u``, searches the risk
  level with the exact solver, runs the linearisation restarts when no level is feasible, and certifies the solution.
  A pending env the kernel found nothing for has only the fallback left; failed restarts change nothing but the solve
  count, so the reference step runs without them and the kernel's restart solves are added.
* sound (:class:`SoundRun`, :func:`safety_filter.kernels.sound_entry.decide` around
  :func:`safety_filter.kernels.sound.step`, the whole of :meth:`safety_filter.sound.SoundStep.run` and the
  certification of its control): a pending env gets the fallback on the kernel's outcome (:func:`not_found`); a
  single step's ``FilterInfo.problem`` is the kernel's last linearised problem (:func:`env_problem`). The liveness
  bias stays in Python, above the kernel (:func:`safety_filter.engines.batch_input`): the kernel gets the biased
  nominal ``u_target``, the reference finishes the same bias.

The fields each engine implements are declared in :class:`~safety_filter.config.FilterConfig`; ``accepts`` adds the
value checks (a barrier its kernel knows, ...).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from . import barriers, kernels
from .config import FilterConfig
from .dynamics import BOX_KEY, DoubleIntegrator, LinearDynamics, SingleIntegrator
from .info import STATUS_DTYPE, BatchInfo, FilterInfo, group_record, packed_batch, step_record
from .problem import MAX_MAGNITUDE, LinearizedProblem, single_buffer
from .risk_policy import RiskPolicy, derives_beta_bar, risk_policy
from .sound import SoundStep
from .step_model import NOMINAL_BOUND, Decided, EngineBatch, StepFilter, StepModel, identity_cache, per_env

__all__ = ["PAPER", "SOUND", "Formulation", "Run", "env_problem", "kernel_input", "kernel_record", "not_found",
           "run_kernel", "scale_mode"]


class Run:
    """One batch on a formulation's kernel entry: what the formulation adds to :meth:`Formulation.decide`.

    Attributes:
        entry: the kernels module of the entry (its ``decide`` and ``RECORD_ROWS``).
        num_ints: rows of the entry's ``ints`` record output.
        obstacle: the entry's per-obstacle record output (rows ``RECORD_ROWS``), set by :meth:`arguments`.
    """

    entry = ""
    num_ints = 4
    obstacle: np.ndarray

    def __init__(self, sf: StepFilter, data: EngineBatch) -> None:
        self.sf, self.data = sf, data

    def params(self) -> tuple[np.ndarray, ...]:
        """The entry's ``(fparams, iparams, pparams, modes)`` (``modes[0]``: the zone-scale mode)."""
        raise NotImplementedError

    def arguments(self, inputs: tuple[np.ndarray, ...]) -> tuple[Any, ...]:
        """The entry's own arguments after the common ones (``inputs``: :func:`kernel_input`'s)."""
        raise NotImplementedError

    def statuses(self, record: tuple[np.ndarray, ...]) -> np.ndarray:
        """The (B,) status column of the entry's outputs ``record`` (and any record column left to numpy)."""
        return _status_template(record[0].shape[1]).copy()

    def finish(self, i: int, model: StepModel, record: tuple[np.ndarray, ...]) -> tuple[np.ndarray, FilterInfo]:
        """Pending env i (no inconclusive solve) on the reference engine, from its prepared step ``model``."""
        raise NotImplementedError

    def problem(self, i: int) -> LinearizedProblem | None:
        """Env i's last linearised problem (None: the entry builds none)."""
        return None


@dataclass(frozen=True)
class Formulation:
    """A compiled engine: the shared glue of :meth:`decide` and the formulation's :class:`Run`.

    Attributes:
        run: the formulation's :class:`Run` subclass.
        accepts: its value checks beyond the field declarations.
    """

    run: type[Run]
    accepts: Callable[[FilterConfig], bool]

    def decide(self, sf: StepFilter, data: EngineBatch) -> Decided:
        """The kernel entry on every env of ``data``; see the module docstring.

        Returns:
            The envs the kernel finished (and those without obstacles in range) in ``info``, the others pending.
        """
        t0 = time.perf_counter()
        kpaper, kentry = kernels.module("paper"), kernels.module(self.run.entry)
        run = self.run(sf, data)
        params = run.params()
        inputs = kernel_input(sf, data, params[3][kpaper.M_SCALE] == kpaper.SCALE_GIVEN)
        b, rows = data.parsed.in_range.shape
        record = (np.empty((4, b)), np.empty((6, b), dtype=bool), np.empty((run.num_ints, b), dtype=np.intp),
                  np.empty((3, b, 2)), np.empty((b, rows), dtype=bool))
        none = run_kernel(kentry, (*inputs, *params, *record, *run.arguments(inputs)))
        t1 = time.perf_counter()
        status = run.statuses(record)
        ints = record[2]
        if none:
            status[ints[kpaper.I_IN_RANGE] == 0] = "no_obstacles"
        build, env = kernel_record(kentry.RECORD_ROWS, run.obstacle, record, status, t1 - t0)
        inconclusive = ints[kpaper.I_INCONCLUSIVE]

        def finish(i: int, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
            return finish_pending(sf, model, bool(inconclusive[i]), lambda: run.finish(i, model, record))

        return Decided(record[1][kpaper.B_PENDING], finish, run.problem, build, env)


def finish_pending(sf: StepFilter, model: StepModel, inconclusive: bool,
                   finish: Callable[[], tuple[np.ndarray, FilterInfo]]) -> tuple[np.ndarray, FilterInfo]:
    """A pending env on the reference engine: its whole step after an inconclusive solve, else ``finish()``."""
    return sf.decide_reference(model) if inconclusive else finish()


def run_kernel(entry: Any, args: tuple[Any, ...]) -> int:
    """``entry.decide(*args)`` (a kernels module's), the one call of a compiled entry: envs without obstacles."""
    return entry.decide(*args)


def kernel_input(sf: StepFilter, data: EngineBatch, scale: bool) -> tuple[np.ndarray, ...]:
    """The entries' first 15 arguments for ``data`` (:func:`safety_filter.kernels.paper.decide`), kernel arrays.

    The parsed batch, the zone scales (computed where ``scale``, else not read), the next-state maps, the box, the
    biased and clipped nominals and the liveness bias.
    """
    cfg, parsed = sf.config, data.parsed
    robot, obs = parsed.robot, parsed.obstacles
    b = robot.shape[0]
    zone = _NO_SCALE
    if scale:
        zone = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    c64 = kernels.kernel_array
    return (c64(robot, dtype=float), c64(obs, dtype=float), c64(parsed.in_range, dtype=bool),
            c64(parsed.samples, dtype=float), c64(parsed.weights, dtype=float), c64(zone, dtype=float),
            c64(per_env(maps.p0, b), dtype=float), c64(per_env(maps.v0, b), dtype=float), c64(maps.Bp, dtype=float),
            c64(maps.Bv, dtype=float), c64(data.lower, dtype=float), c64(data.upper, dtype=float),
            c64(data.u_target, dtype=float), c64(parsed.u_nominal, dtype=float), c64(data.bias, dtype=float))


_NO_SCALE = np.zeros((1, 1))
"""The entries' ``scale`` (and the paper entry's ``fixed``) where they are not read."""


def scale_mode(cfg: FilterConfig) -> int:
    """The compiled entries' zone-scale mode of ``cfg`` (``kernels.paper.SCALE_*``, as ``barriers.zone_scale``)."""
    kpaper = kernels.module("paper")
    if not barriers.is_zone(cfg.barrier):
        return kpaper.SCALE_ZERO
    return kpaper.SCALE_ONE if cfg.zone_variant == "relative" else kpaper.SCALE_GIVEN


@functools.lru_cache(maxsize=64)
def _status_template(b: int) -> np.ndarray:
    """``b`` statuses "solved" (read-only; copied per batch)."""
    out = np.full(b, "solved", dtype=STATUS_DTYPE)
    out.flags.writeable = False
    return out


def _search_kind(cfg: FilterConfig, fixed: bool) -> int:
    """The search kernel's code for ``cfg`` (fixed levels, grid or bisection)."""
    ksearch = kernels.module("search")
    if fixed:
        return ksearch.FIXED
    return ksearch.GRID if cfg.adaptive_search == "grid" else ksearch.BISECTION


def _common_params(cfg: FilterConfig, codes: dict[str, int], search: int) -> tuple[list[float], list[Any]]:
    """The float and int parameters both step kernels start with (``kernels.step.F_*`` and ``I_*``).

    ``codes``: the kernel's barrier codes; ``search``: its search kind (``kernels.search``).
    """
    return ([cfg.kappa, cfg.gamma, cfg.tol, cfg.beta_u, cfg.beta_max, cfg.bisection_tol, cfg.certify_tol],
            [codes[cfg.barrier], derives_beta_bar(cfg), cfg.delta_tail == "lower",
             cfg.beta_bar_scope == "shared", search, cfg.num_candidates, cfg.linearization_restarts,
             cfg.restart_grid])


# ------------------------------------------------------------------------------------------ paper
class PaperRun(Run):
    """The paper formulation's batch on :func:`safety_filter.kernels.paper.decide` (see the module docstring)."""

    entry = "paper"

    def __init__(self, sf: StepFilter, data: EngineBatch) -> None:
        super().__init__(sf, data)
        self.policy = policy = sf.risk_policy
        self.samples, self.weights = policy.samples(data.parsed.samples, data.parsed.weights)
        self.fixed = policy.fixed_levels(self.weights)  # (B, R), None: searched per step

    def params(self) -> tuple[np.ndarray, ...]:
        """The paper entry's parameters (cached per config and time step)."""
        return _paper_params(self.sf.config, self.fixed is not None, float(self.sf.dynamics.dt))

    def arguments(self, inputs: tuple[np.ndarray, ...]) -> tuple[Any, ...]:
        """The policy's samples, weights and fixed levels, and the per-obstacle output ``rec``."""
        parsed, c64 = self.data.parsed, kernels.kernel_array
        b, rows = parsed.in_range.shape
        self.obstacle = np.empty((len(kernels.module("paper").RECORD_ROWS), b, rows))
        return (inputs[3] if self.samples is parsed.samples else c64(self.samples, dtype=float),
                inputs[4] if self.weights is parsed.weights else c64(self.weights, dtype=float),
                _NO_SCALE if self.fixed is None else c64(self.fixed, dtype=float), self.fixed is not None,
                self.obstacle)

    def statuses(self, record: tuple[np.ndarray, ...]) -> np.ndarray:
        """Every env "solved"; a non-adaptive policy also reports its beta."""
        if self.fixed is not None:
            kpaper, policy = kernels.module("paper"), self.policy
            scal, ints, in_range = record[0], record[2], record[4]
            scal[kpaper.S_BETA_K] = np.where(ints[kpaper.I_IN_RANGE] == 0, policy.default_beta,
                                             policy.reported_beta(np.where(in_range, self.fixed, np.nan)))
        return super().statuses(record)

    def finish(self, i: int, model: StepModel, record: tuple[np.ndarray, ...]) -> tuple[np.ndarray, FilterInfo]:
        """The reference step without restarts (:func:`_paper_finish`)."""
        return _paper_finish(self.sf, model, int(record[2][kernels.module("paper").I_RESTART_SOLVES][i]))


def _paper_finish(sf: StepFilter, model: StepModel, restart_solves: int) -> tuple[np.ndarray, FilterInfo]:
    """A pending paper step the kernel found nothing for: the reference step without restarts, plus their solves.

    The restarts failed in the kernel; ``restart_solves`` is their solve count.
    """
    u_i, finfo = _without_restarts(sf).decide_reference(model)
    finfo.num_solves += restart_solves
    return u_i, finfo


def _paper_accepts(config: FilterConfig) -> bool:
    """Whether the paper kernel knows ``config``'s barrier (the value check beyond the field declarations)."""
    return config.barrier in kernels.module("step").BARRIER_CODES


@identity_cache
def _without_restarts(sf: StepFilter) -> StepFilter:
    """``sf`` with ``linearization_restarts = 0`` (same dynamics), cached per filter."""
    return type(sf)(sf.config.replace(linearization_restarts=0), sf.dynamics)


@identity_cache
def _paper_params(cfg: FilterConfig, fixed: bool, dt: float) -> tuple[np.ndarray, ...]:
    """The paper entry's ``(fparams, iparams, pparams, modes)`` for ``cfg`` (``fixed``: the policy fixes the levels).

    ``dt``: the robot model's time step [s]. Cached per config object and ``dt`` (configs are frozen; the kernel
    only reads them).
    """
    kpaper = kernels.module("paper")
    if cfg.h_k_obstacle == "current":
        now = kpaper.NOW_CURRENT
    else:  # SafetyFilter._h_k_obstacle
        now = kpaper.NOW_NOMINAL if cfg.h_k_center == "nominal" else kpaper.NOW_PREDICTED
    factor = barriers.radius_factor(cfg.barrier, cfg.distance_inflation)  # as SafetyFilter._barrier_model
    floats, ints = _common_params(cfg, kernels.module("step").BARRIER_CODES, _search_kind(cfg, fixed))
    return (np.array([*floats, cfg.beta_min], dtype=float), np.array(ints, dtype=np.intp),
            np.array([cfg.margin, risk_policy(cfg).default_beta, dt, factor], dtype=float),
            np.array([scale_mode(cfg), now], dtype=np.intp))


PAPER = Formulation(PaperRun, _paper_accepts)
"""The compiled paper engine."""


# ------------------------------------------------------------------------------------------ paper, one step
def single_step(sf: StepFilter, observation: Any, u_nominal: Any) -> FilterInfo | None:
    """One step of the compiled paper engine in one kernel call (:func:`safety_filter.kernels.single.decide`).

    The same step as the engine's batch of one (:func:`safety_filter.engines.step`): the parse's checks, the box, the
    next-state maps, the fused step and the record in one compiled call, the record's parts taken as views of its
    outputs; a pending step finishes on the reference engine as the batch's does.

    Returns:
        The step's record (``solve_time`` 0: the caller sets it), or None where the entry does not apply (the batch
        of one then runs): a config or robot model it does not cover (:func:`_single_plan`), a liveness monitor, an
        observation it cannot cast, of other shapes or with the state's own box (:data:`BOX_KEY`), a nominal that is
        not a writable, contiguous float64 (2,) array, or values the parse's checks do not accept (the batch of one
        words the error).
    """
    plan = _plan_of(sf)
    if plan is None or sf.liveness is not None or type(u_nominal) is not np.ndarray or u_nominal.shape != (2,) \
            or u_nominal.dtype != np.float64 or not _writable_c(u_nominal.flags):
        return None
    entry = kernels.module("single")
    cast = single_buffer(observation, entry.cast, entry.CAST_DTYPES)
    if cast is None or BOX_KEY in observation:
        return None
    flat, rows, size = cast
    controls, in_range, block = np.empty((3, 2)), np.empty(rows, dtype=bool), np.empty((10, rows))
    result = entry.decide(flat, rows, size, u_nominal, *plan, controls, in_range, block)
    none = result[entry.R_NONE]
    if none == entry.REFUSED:
        return None
    if result[entry.R_PENDING]:
        return _single_pending(sf, observation, u_nominal, result[entry.R_INCONCLUSIVE],
                               result[entry.R_RESTART_SOLVES])
    return step_record(block, controls, in_range, "no_obstacles" if none else "solved", result[entry.R_SCALARS:])


def _writable_c(flags: Any) -> bool:
    """Whether an array's ``flags`` say C-contiguous and writable (the entry's one signature)."""
    return flags.c_contiguous and flags.writeable


def _single_pending(sf: StepFilter, observation: Any, u_nominal: np.ndarray, inconclusive: bool,
                    restart_solves: int) -> FilterInfo:
    """A single step the entry left pending, on the reference engine from its prepared step (as the batch's)."""
    model = sf.prepare(observation, u_nominal)
    return finish_pending(sf, model, inconclusive, lambda: _paper_finish(sf, model, restart_solves))[1]


def _plan_of(sf: StepFilter) -> tuple[np.ndarray, ...] | None:
    """:func:`_single_plan` of ``sf``'s config and robot model, cached per config and robot model object."""
    plans, dynamics = _plans(sf.config), sf.dynamics
    hit = plans.get(id(dynamics))
    if hit is None or hit[0] is not dynamics:
        if len(plans) > 64:
            plans.clear()
        hit = plans[id(dynamics)] = (dynamics, _single_plan(sf.config, dynamics))
    return hit[1]


@identity_cache
def _plans(cfg: FilterConfig) -> dict[int, tuple[LinearDynamics, tuple[np.ndarray, ...] | None]]:
    """The plans of ``cfg`` by robot model id (:func:`_plan_of`'s cache)."""
    return {}


def _single_plan(cfg: FilterConfig, dynamics: LinearDynamics) -> tuple[np.ndarray, ...] | None:
    """The single-step entry's ``(model, fparams, iparams, pparams, modes)``, or None where it does not apply.

    The arguments of :func:`safety_filter.kernels.single.decide` for ``cfg`` and ``dynamics``. It applies to the
    configs of the compiled paper engine (those it decides) whose risk policy keeps the parsed samples and searches
    the levels, whose zone scales are zeros or ones, without ``max_obstacles``, with the robot model's own box, on a
    double or single integrator.
    """
    kinds = {DoubleIntegrator: 0, SingleIntegrator: 1}
    policy = type(risk_policy(cfg))
    if (type(dynamics) not in kinds or cfg.formulation != "paper" or not _paper_accepts(cfg)
            or policy.samples is not RiskPolicy.samples
            or policy.fixed_levels is not RiskPolicy.fixed_levels or cfg.max_obstacles is not None
            or scale_mode(cfg) == kernels.module("paper").SCALE_GIVEN
            or (cfg.velocity_bound == "dcbf" and dynamics.control == "acceleration")):
        return None
    ksingle = kernels.module("single")
    maps = dynamics.next_maps(np.zeros(2), np.zeros(2))
    model = np.zeros(ksingle.MODEL_SIZE)
    model[[ksingle.M_KIND, ksingle.M_DT, ksingle.M_BOUND, ksingle.M_NOMINAL_BOUND]] = (
        kinds[type(dynamics)], dynamics.dt, MAX_MAGNITUDE, NOMINAL_BOUND)
    model[ksingle.M_MAX_ACCEL] = getattr(dynamics, "max_accel", 0.0)
    model[ksingle.M_MAX_SPEED] = dynamics.max_speed
    model[ksingle.M_BP:ksingle.M_BP + 4] = maps.Bp.ravel()
    model[ksingle.M_BV:ksingle.M_BV + 4] = maps.Bv.ravel()
    return (model, *_paper_params(cfg, False, float(dynamics.dt)))


# ------------------------------------------------------------------------------------------ sound
class SoundOutput(NamedTuple):
    """The sound kernel's own outputs, NaN off range and on envs not found (B envs, R rows, K families, L samples).

    Attributes:
        out_f, out_i: float and int outputs, (B, NUM_FLOAT_OUTPUTS) and (B, NUM_INT_OUTPUTS) (``kernels.sound.R_*``;
            ``out_f[:, 2]`` beta_k, ``out_f[:, 3:5]`` the last problem's linearisation point).
        obstacle: per-row outputs, (NUM_OBSTACLE_OUTPUTS + 1, B, R) (``kernels.sound.O_*``, then
            ``kernels.sound_entry.O_R_SAFE``).
        problem: ``(a, gx, gy, c)`` of the last problem, (B, K R, L) and (B, K R).
        num_families: K.
    """

    out_f: np.ndarray
    out_i: np.ndarray
    obstacle: np.ndarray
    problem: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    num_families: int


class SoundRun(Run):
    """The sound formulation's batch on :func:`safety_filter.kernels.sound_entry.decide` (see the module docstring).

    Attributes:
        families: the constraint families' codes (K,) (set by :meth:`params`).
        out: the kernel's own outputs (set by :meth:`arguments`).
    """

    entry = "sound_entry"
    num_ints = 5
    families: np.ndarray
    out: SoundOutput

    def params(self) -> tuple[np.ndarray, ...]:
        """The sound entry's parameters (cached per config and time step)."""
        self.families, *params = _sound_params(self.sf.config, float(self.sf.dynamics.dt))
        return tuple(params)

    def arguments(self, inputs: tuple[np.ndarray, ...]) -> tuple[Any, ...]:
        """The constraint families, the kernel's own outputs and its last problems (wanted)."""
        ksound = kernels.module("sound")
        fams = self.families
        b, rows = self.data.parsed.in_range.shape
        shape = (b, fams.shape[0] * rows, self.data.parsed.weights.shape[2])
        self.out = SoundOutput(np.full((b, ksound.NUM_FLOAT_OUTPUTS), np.nan),
                               np.zeros((b, ksound.NUM_INT_OUTPUTS), dtype=np.intp),
                               np.full((ksound.NUM_OBSTACLE_OUTPUTS + 1, b, rows), np.nan),
                               (np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape[:2])), fams.shape[0])
        self.obstacle = self.out.obstacle
        return (fams, self.out.out_f, self.out.out_i, self.out.obstacle, *self.out.problem, True)

    def statuses(self, record: tuple[np.ndarray, ...]) -> np.ndarray:
        """The kernel's status codes as names."""
        return _status_names()[record[2][kernels.module("sound_entry").I_STATUS]]

    def finish(self, i: int, model: StepModel, record: tuple[np.ndarray, ...]) -> tuple[np.ndarray, FilterInfo]:
        """The fallback on the kernel's outcome (:func:`not_found`)."""
        caps = self.out.obstacle[kernels.module("sound").O_CAPS]
        return not_found(self.sf, model, self.out, i, caps[i, self.data.parsed.in_range[i]])

    def problem(self, i: int) -> LinearizedProblem | None:
        """Env i's last problem (None without obstacles in range)."""
        return env_problem(self.data, self.out, i) if self.data.parsed.in_range[i].any() else None


def _sound_accepts(config: FilterConfig) -> bool:
    """Whether the kernel knows ``config``'s barrier, look-ahead mode and risk policy (beyond the declarations)."""
    ksound = kernels.module("sound")
    return (config.barrier in ksound.BARRIER_CODES and config.lookahead_mode in ksound.MODE_CODES
            and config.risk in ("adaptive", "fixed"))


@identity_cache
def _sound_params(config: FilterConfig, dt: float) -> tuple[np.ndarray, ...]:
    """``(families, fparams, iparams, pparams, modes)`` of the sound kernel for ``config`` and time step ``dt`` [s].

    Families: the codes of ``SoundStep.specs``, in order (K,). The second-order families (``second_order``) drift
    one step of ``dt``: ``F_SHIFT`` = dt and ``F_BASE_WEIGHT`` = 1 - gamma (both 0 for first order). Cached per
    config (configs are frozen) and time step.
    """
    ksound = kernels.module("sound")
    fams = [ksound.FAMILY_BARRIER]
    if config.explicit_guarantee:
        fams.append(ksound.FAMILY_GUARANTEE)
    if config.contact_floor:
        fams.append(ksound.FAMILY_CONTACT)
    floats, ints = _common_params(config, ksound.BARRIER_CODES, _search_kind(config, False))
    second = config.second_order
    fparams = np.array([*floats, config.lookahead, config.beta, dt if second else 0.0,
                        1.0 - config.gamma if second else 0.0, config.second_order_gamma, config.beta_min], dtype=float)
    iparams = np.array([*ints, ksound.MODE_CODES[config.lookahead_mode], config.explicit_guarantee,
                        config.contact_floor, config.refine_iters, config.relinearize_iters, config.risk == "fixed"],
                       dtype=np.intp)
    return (np.array(fams, dtype=np.intp), fparams, iparams,
            np.array([config.margin, risk_policy(config).default_beta], dtype=float),
            np.array([scale_mode(config)], dtype=np.intp))


def env_problem(data: EngineBatch, out: SoundOutput, env: int) -> LinearizedProblem:
    """The last linearised problem of env ``env`` of a finished batch (K n rows, n obstacles in range)."""
    parsed = data.parsed
    rows = np.flatnonzero(parsed.in_range[env])
    return _env_problem(out, env, data.u_target[env], data.lower[env], data.upper[env], parsed.weights[env, rows],
                        out.problem[3][env, :out.num_families * rows.size].copy())


def _env_problem(out: SoundOutput, env: int, u_target: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 weights: np.ndarray, c: np.ndarray) -> LinearizedProblem:
    """The kernel's last problem of env ``env``: K n rows with right-hand sides ``c``, ``weights`` (n, L)."""
    rows = c.shape[0]
    a, gx, gy = (p[env, :rows] for p in out.problem[:3])
    g = np.empty((*gx.shape, 2))
    g[..., 0], g[..., 1] = gx, gy
    return LinearizedProblem(
        u_nominal=np.asarray(u_target, dtype=float), lower=lower, upper=upper, a=a.copy(), g=g,
        weights=np.concatenate([weights] * out.num_families), c=c, u_lin=out.out_f[env, 3:5].copy(),
    )


def not_found(sf: StepFilter, model: StepModel, out: SoundOutput, env: int,
              bb: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
    """The fallback and :class:`FilterInfo` of a sound step the kernel found nothing for.

    ``SoundStep.run``'s outcome is rebuilt from the kernel's (its first attempt's level ``beta_k``, caps
    ``bb`` (N,), last problem, status and solve count); the reference fallback and info follow
    (:meth:`SafetyFilter.execute`, :meth:`SafetyFilter.step_info`).

    Raises:
        InfeasibleError: ``on_infeasible="raise"``.
    """
    ksound = kernels.module("sound")
    scene = model.scene
    sound = SoundStep(sf.config, sf.dynamics, scene, model.barrier, model.u_target, (model.lower, model.upper),
                      sf.solve)
    problem = _env_problem(out, env, model.u_target, model.lower, model.upper, scene.weights,
                           np.concatenate([spec.rhs for spec in sound.specs]))
    step = sound.outcome(None, ksound.STATUS_NAMES[int(out.out_i[env, ksound.R_STATUS])], float(out.out_f[env, 2]), bb,
                         problem, int(out.out_i[env, ksound.R_SOLVES]))
    done = sf.execute(model, step)
    return done.u, sf.step_info(model, step, done)


@functools.cache
def _status_names() -> np.ndarray:
    """:data:`safety_filter.kernels.sound.STATUS_NAMES` as an array of the batch's status dtype."""
    return np.asarray(kernels.module("sound").STATUS_NAMES, dtype=STATUS_DTYPE)


SOUND = Formulation(SoundRun, _sound_accepts)
"""The compiled sound engine."""


# ------------------------------------------------------------------------------------------ records
def kernel_record(record_rows: tuple[str, ...], obstacle: np.ndarray, record: tuple[np.ndarray, ...],
                  status: np.ndarray, decide_time: float) -> tuple[Callable[[], BatchInfo], Callable[[int], Any]]:
    """``(build, env)`` of :class:`~safety_filter.step_model.Decided`: the records of an entry's outputs, as views.

    ``build()``: the batch's :class:`BatchInfo`, packed once (``phase_time`` "decide": ``decide_time`` [s], "pack"
    its own); ``env(i)``: env i's :class:`FilterInfo` read from the outputs (:func:`~safety_filter.info.group_record`).
    ``obstacle`` (R, B, rows): the rows ``record_rows``; ``record``: the entry's ``scal`` (4, B), ``flags`` (6, B),
    ``ints`` (>= 2, B), ``ctl`` (3, B, 2), ``in_range`` (B, rows) (``kernels.paper``'s rows); ``status`` (B,).
    """
    kpaper = kernels.module("paper")
    scal, flags, ints, ctl, in_range = record
    groups = ((obstacle, record_rows), (scal, kpaper.SCALAR_ROWS), (flags[:4], kpaper.FLAG_ROWS),
              (ints[:2], kpaper.INT_ROWS), (ctl, kpaper.CONTROL_ROWS), (in_range[None], _IN_RANGE),
              (status[None], _STATUS))
    reference = flags[kpaper.B_REFERENCE]

    def build() -> BatchInfo:
        t0 = time.perf_counter()
        info = packed_batch(groups, reference)
        info.phase_time.update({"decide": decide_time, "pack": time.perf_counter() - t0})
        return info

    return build, functools.partial(group_record, groups)


_IN_RANGE, _STATUS = ("in_range",), ("status",)
"""The names of the one-row groups of :func:`kernel_record` (the column as a block of one row)."""
