"""The compiled engine of the sound formulation (``formulation="sound"``): a batch of steps in one kernel.

:func:`decide` (called by :mod:`safety_filter.engines`, which serves a single step as a batch of one) runs
:func:`safety_filter.kernels.sound.step` -- the whole of :meth:`safety_filter.sound.SoundStep.run` and the
certification of its control, per env -- and packs its arrays into a :class:`~safety_filter.info.BatchInfo` equal to
the reference engine's (to 1e-9 on every field); a single step's ``FilterInfo.problem`` is the kernel's last
linearised problem (:func:`env_problem`).

The liveness bias stays in Python, above the kernel (:func:`safety_filter.engines.batch_input`, per env from that
env's own monitor): the kernel gets the biased nominal ``u_target``. Envs the kernel does not finish are handed back
as pending: where nothing is feasible and certified, the fallback on the kernel's outcome (:func:`not_found`); an
inconclusive solve, the reference step; both with the same bias.

It serves the barrier kinds and look-ahead modes of :mod:`safety_filter.kernels.sound` and the risk policies
"adaptive" and "fixed" (:func:`accepts`); the fields it implements are declared in
:class:`~safety_filter.config.FilterConfig`.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import barriers, kernels
from .batch import kernel_record, scale_mode
from .config import FilterConfig
from .info import STATUS_DTYPE, BatchInfo, FilterInfo
from .problem import LinearizedProblem
from .risk_policy import derives_beta_bar, risk_policy
from .sound import SoundStep
from .step_model import Decided, EngineBatch, StepFilter, StepModel, identity_cache, per_env


def accepts(config: FilterConfig) -> bool:
    """Whether the kernel knows ``config``'s barrier, look-ahead mode and risk policy (beyond the declarations)."""
    ksound = kernels.module("sound")
    return (config.barrier in ksound.BARRIER_CODES and config.lookahead_mode in ksound.MODE_CODES
            and config.risk in ("adaptive", "fixed"))


def decide(sf: StepFilter, data: EngineBatch) -> Decided:
    """The kernel on every env of ``data``; see the module docstring."""
    t0 = time.perf_counter()
    parsed = data.parsed
    out = run_kernel(sf, data)
    t1 = time.perf_counter()
    build, env = _records(out, t1 - t0)
    kpaper = kernels.module("paper")
    pending, num_in_range = out.record[1][kpaper.B_PENDING], out.record[2][kpaper.I_IN_RANGE]

    def finish(i: int, model: StepModel) -> tuple[np.ndarray, FilterInfo]:
        if out.inconclusive[i]:
            return sf.decide_reference(model)
        return not_found(sf, model, out, i, out.caps[i, parsed.in_range[i]])  # the in-range rows, in order

    def problem(i: int) -> LinearizedProblem | None:
        return env_problem(data, out, i) if num_in_range[i] else None

    return Decided(pending, finish, problem, build, env)


class KernelOutput:
    """What the kernel decided, per env (B,) and per row (B, R), NaN off range and on envs not found.

    Holds the kernel's output arrays; each attribute below is a view of them, made when read (a single step reads
    few of them).

    Args:
        out_f, out_i: the kernel's float and int outputs, (B, NUM_FLOAT_OUTPUTS) and (B, NUM_INT_OUTPUTS).
        obstacle: the kernel's per-row outputs, (NUM_OBSTACLE_OUTPUTS + 1, B, R) (``kernels.sound.O_*``, then
            ``kernels.sound_entry.O_R_SAFE``).
        problem: ``(a, gx, gy, c)`` of the last problem, (B, K R, L) and (B, K R).
        num_families: K.
        record: the record columns ``(scal, flags, ints, ctl, in_range)`` and the number of envs without obstacles
            (:func:`safety_filter.kernels.sound_entry.decide`).

    Attributes:
        inconclusive: (B,) a solve reached its iteration limit: the reference step must run.
        beta: (B,) beta_k; u_lin: (B, 2) linearisation point of the last problem (on envs not found: of
            ``SoundStep.run``'s first attempt).
        status: (B,) code of :data:`safety_filter.kernels.sound.STATUS_NAMES`.
        num_solves: (B,); caps: (B, R).
    """

    __slots__ = ("out_f", "out_i", "obstacle", "problem", "num_families", "record")

    def __init__(self, out_f: np.ndarray, out_i: np.ndarray, obstacle: np.ndarray,
                 problem: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], num_families: int,
                 record: tuple[Any, ...]) -> None:
        self.out_f, self.out_i, self.obstacle = out_f, out_i, obstacle
        self.problem, self.num_families, self.record = problem, num_families, record

    inconclusive = property(lambda self: self.out_i[:, _ksound().R_INCONCLUSIVE] != 0)
    beta = property(lambda self: self.out_f[:, 2])
    u_lin = property(lambda self: self.out_f[:, 3:5])
    status = property(lambda self: self.out_i[:, _ksound().R_STATUS])
    num_solves = property(lambda self: self.out_i[:, _ksound().R_SOLVES])
    caps = property(lambda self: self.obstacle[_ksound().O_CAPS])


def _ksound() -> Any:
    """:mod:`safety_filter.kernels.sound` (imported on first use)."""
    return kernels.module("sound")


def _families(config: FilterConfig) -> np.ndarray:
    """Family codes of ``SoundStep.specs``, in order (K,)."""
    from .kernels import sound as ksound

    fams = [ksound.FAMILY_BARRIER]
    if config.explicit_guarantee:
        fams.append(ksound.FAMILY_GUARANTEE)
    if config.contact_floor:
        fams.append(ksound.FAMILY_CONTACT)
    return np.array(fams, dtype=np.intp)


@identity_cache
def _settings(config: FilterConfig, dt: float) -> tuple[np.ndarray, ...]:
    """``(families, fparams, iparams, pparams, modes)`` of the kernel for ``config`` and time step ``dt`` [s].

    Cached per config (configs are frozen) and time step.
    """
    fparams, iparams = _params(config, dt)
    pparams = np.array([config.margin, risk_policy(config).default_beta], dtype=float)
    return _families(config), fparams, iparams, pparams, np.array([scale_mode(config)], dtype=np.intp)


def _params(config: FilterConfig, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(fparams, iparams)`` of the kernel (:mod:`safety_filter.kernels.sound` ``F_*`` and ``I_*``).

    The second-order families (``second_order``) drift one step of ``dt`` [s]: ``F_SHIFT`` = dt and
    ``F_BASE_WEIGHT`` = 1 - gamma (both 0 for first order).
    """
    from .kernels import search as ksearch
    from .kernels import sound as ksound

    fixed = config.risk == "fixed"
    derive = derives_beta_bar(config)
    fparams = np.array([config.kappa, config.gamma, config.tol, config.beta_u, config.beta_max, config.bisection_tol,
                        config.certify_tol, config.lookahead, config.beta,
                        dt if config.second_order else 0.0, 1.0 - config.gamma if config.second_order else 0.0,
                        config.second_order_gamma, config.beta_min], dtype=float)
    iparams = np.array([
        ksound.BARRIER_CODES[config.barrier], derive, config.delta_tail == "lower", config.beta_bar_scope == "shared",
        ksearch.GRID if config.adaptive_search == "grid" else ksearch.BISECTION, config.num_candidates,
        config.linearization_restarts, config.restart_grid, ksound.MODE_CODES[config.lookahead_mode],
        config.explicit_guarantee, config.contact_floor, config.refine_iters, config.relinearize_iters, fixed,
    ], dtype=np.intp)
    return fparams, iparams


def run_kernel(sf: StepFilter, data: EngineBatch) -> KernelOutput:
    """Run :func:`safety_filter.kernels.sound.step` on ``data`` for ``sf``'s config and dynamics.

    Through :func:`safety_filter.kernels.sound_entry.decide`, which also writes the batch's record columns
    (``KernelOutput.record``, with the clipped nominal and the liveness bias).
    """
    kentry = kernels.module("sound_entry")
    ksound = kernels.module("sound")
    kpaper = kernels.module("paper")
    cfg = sf.config
    parsed = data.parsed
    robot, obs = parsed.robot, parsed.obstacles
    b, rows = parsed.in_range.shape
    L = parsed.weights.shape[2]
    fams, fparams, iparams, pparams, modes = _settings(cfg, float(sf.dynamics.dt))
    scale = _NONE
    if modes[kentry.M_SCALE] == kpaper.SCALE_GIVEN:
        scale = barriers.zone_scale(obs[..., 2:4], cfg.zone_variant, cfg.v_est)
    maps = sf.dynamics.next_maps(robot[:, 0:2], robot[:, 2:4])
    k = fams.shape[0]
    out_f = np.full((b, ksound.NUM_FLOAT_OUTPUTS), np.nan)
    out_i = np.zeros((b, ksound.NUM_INT_OUTPUTS), dtype=np.intp)
    out_o = np.full((ksound.NUM_OBSTACLE_OUTPUTS + 1, b, rows), np.nan)
    shape = (b, k * rows, L)
    prob = (np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape[:2]))
    scal, flags = np.empty((4, b)), np.empty((6, b), dtype=bool)
    ints, ctl, in_range = np.empty((5, b), dtype=np.int64), np.empty((3, b, 2)), np.empty((b, rows), dtype=bool)
    c64 = kernels.kernel_array
    none = kentry.decide(
        c64(robot, dtype=float), c64(obs, dtype=float), c64(parsed.in_range, dtype=bool),
        c64(parsed.samples, dtype=float), c64(parsed.weights, dtype=float), c64(scale, dtype=float),
        c64(per_env(maps.p0, b), dtype=float), c64(per_env(maps.v0, b), dtype=float),
        c64(maps.Bp, dtype=float), c64(maps.Bv, dtype=float), c64(data.lower, dtype=float),
        c64(data.upper, dtype=float), c64(data.u_target, dtype=float), c64(parsed.u_nominal, dtype=float),
        c64(data.bias, dtype=float), fams, fparams, iparams, pparams, modes, out_f, out_i, out_o, *prob, True,
        scal, flags, ints, ctl, in_range,
    )
    return KernelOutput(out_f, out_i, out_o, prob, k, (scal, flags, ints, ctl, in_range, none))


_NONE = np.zeros((1, 1))
"""The kernel's ``scale`` argument where it knows the scales (never read)."""


def env_problem(data: EngineBatch, out: KernelOutput, env: int) -> LinearizedProblem:
    """The last linearised problem of env ``env`` of a finished batch (K n rows, n obstacles in range)."""
    parsed = data.parsed
    rows = np.flatnonzero(parsed.in_range[env])
    return _env_problem(out, env, data.u_target[env], data.lower[env], data.upper[env], parsed.weights[env, rows],
                        out.problem[3][env, :out.num_families * rows.size].copy())


def _env_problem(out: KernelOutput, env: int, u_target: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 weights: np.ndarray, c: np.ndarray) -> LinearizedProblem:
    """The kernel's last problem of env ``env``: K n rows with right-hand sides ``c``, ``weights`` (n, L)."""
    rows = c.shape[0]
    a, gx, gy = (p[env, :rows] for p in out.problem[:3])
    g = np.empty((*gx.shape, 2))
    g[..., 0], g[..., 1] = gx, gy
    return LinearizedProblem(
        u_nominal=np.asarray(u_target, dtype=float), lower=lower, upper=upper, a=a.copy(), g=g,
        weights=np.concatenate([weights] * out.num_families), c=c, u_lin=out.u_lin[env].copy(),
    )


def not_found(sf: StepFilter, model: StepModel, out: KernelOutput, env: int,
              bb: np.ndarray) -> tuple[np.ndarray, FilterInfo]:
    """The fallback and :class:`FilterInfo` of a step the kernel found nothing for.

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
    step = sound.outcome(None, ksound.STATUS_NAMES[int(out.status[env])], float(out.beta[env]), bb, problem,
                         int(out.num_solves[env]))
    done = sf.execute(model, step)
    return done.u, sf.step_info(model, step, done)


def _records(out: KernelOutput, decide_time: float) -> tuple[Callable[[], BatchInfo], Callable[[int], FilterInfo]]:
    """The batch's and env i's records of the envs the kernel finished and of the envs without obstacles in range.

    Their columns are views of the kernel's outputs (``out.record``, ``out.obstacle``):
    :func:`safety_filter.batch.kernel_record`.
    """
    kentry = kernels.module("sound_entry")
    kpaper = kernels.module("paper")
    scal, flags, ints, ctl, in_range, none = out.record
    status = _status_names()[ints[kentry.I_STATUS]]
    if none:
        status[ints[kpaper.I_IN_RANGE] == 0] = "no_obstacles"
    return kernel_record(kentry.RECORD_ROWS, out.obstacle, (scal, flags, ints, ctl, in_range), status, decide_time)


@functools.cache
def _status_names() -> np.ndarray:
    """:data:`safety_filter.kernels.sound.STATUS_NAMES` as an array of the batch's status dtype."""
    return np.asarray(kernels.module("sound").STATUS_NAMES, dtype=STATUS_DTYPE)
