"""Online calibration of the prediction samples against the positions actually observed.

The filter's CVaR constraints hold against its own prediction samples; a crowd whose motion the samples do
not describe (zero or under-estimated noise, another motion model, a biased predictor) closes a zero-width
barrier boundary by its prediction error. This module measures that error online, from observations alone,
and grows the safety radius of each obstacle by an adaptive conformal quantile of it, so that it serves any
env and any predictor (the env's, a user's ``predictor=``, a learned one).

Per env and observation row (one obstacle), every step:

1. **Score** the last step's prediction: the samples ``s_l`` an observation gave for the next step are
   compared with the obstacle position ``p_o`` the next observation shows, robot at ``p_r``:

   * ``"egocentric"`` (default; errors that bring the obstacle closer, as ECP-MPC):
     ``e = max(0, min_l ||s_l - p_r|| - ||p_o - p_r||)``, how much closer to the robot the obstacle came
     than the closest sample;
   * ``"isotropic"``: ``e = min_l ||s_l - p_o||``, the distance to the nearest sample.

   Rows not in range at either step, and rows whose observed position jumped by more than
   :data:`RESPAWN_JUMP` (a respawned obstacle), are not scored; a respawned or newly seen row starts afresh.
2. **Miss**: ``e > q`` where ``q`` is the radius applied at the last step: the observed position lay outside
   the calibrated set. ``FilterInfo.calibration_miss`` reports it (1 / 0, NaN where not scored).
3. **Update** (lagged quantile tracking, Angelopoulos et al. 2023; the online form of adaptive conformal
   prediction): each rate ``eta`` of ``calibration_rates`` keeps its own radius
   ``q <- clip(q + eta (1[e > q] - alpha), 0, calibration_max)``; its long-run miss rate is ``alpha``
   wherever the clip is not active. With several rates (a bank, as DtACI), the radius applied is that of the
   rate with the smallest discounted pinball loss (discount :data:`BANK_DISCOUNT`).
4. **Apply** to the next step's samples, before the CVaR: ``"radius"`` adds ``q`` to the obstacle's radius
   (hence to its safe radius), ``"shift"`` moves every sample by ``q`` toward the robot. Either way the
   egocentric miss means the same thing: the obstacle came closer than the calibrated set allowed.

**Per horizon step** (``FilterConfig.calibration_horizon``, :class:`HorizonCalibrator`): the backup layer's
rollout (:mod:`safety_filter.backup`) carries each sample forward at its obstacle's observed velocity,
``s_l + j dt v_o`` at rollout step j (time k+1+j). Each such prediction is scored with the same score j+1
steps later, when the position it predicts is observed (rows tracked without a break over those steps), and
each step j keeps its own radius q_j, by the same tracking (alpha, rates, bank, pooled tracker; a row not yet
scorable at step j follows the env's pooled tracker of step j). q_0 is the one-step radius; the rollout's
clearance at step j uses the safe radius plus q_j instead of plus q_0 (:data:`GROWTH_KEY`).

A row first seen starts from the env's pooled tracker (updated with the mean miss of all rows scored in that
env), itself starting at ``calibration_initial``. :meth:`Calibrator.reset` (an episode start) clears an env;
a robot position that jumps by more than :data:`RESPAWN_JUMP` also does. The state is deterministic: the
same observations give the same radii.

Example:
    >>> from safety_filter import SafetyFilter
    >>> sf = SafetyFilter("Proposed (calibrated)")
    >>> sf.config.calibration, sf.config.calibration_alpha
    (True, 0.01)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import kernels

SCORES = ("egocentric", "isotropic")
"""Nonconformity scores of :class:`Calibrator` (module docstring, step 1)."""
APPLIES = ("radius", "shift")
"""How the calibrated radius enters the filter (module docstring, step 4)."""
RESPAWN_JUMP = 1.0
"""A row (or the robot) whose position changed by more than this between two steps [m] starts afresh."""
BANK_DISCOUNT = 0.95
"""Per-step discount of each rate's pinball loss when several rates form a bank."""
GROWTH_KEY = "calibration_horizon_growth"
"""Observation key (added by :func:`calibrate_observation` with a horizon tracker) of ``q_j - q_0`` per row and
rollout step j, (R, J) (a batch: (B, R, J)) [m], 0 on rows not in range; read by the backup layer."""
INFO_FIELDS = ("calibration_radius", "calibration_miss", "calibration_scored")
"""The per-obstacle ``FilterInfo`` fields the calibration layer fills (above the step engines)."""


@dataclass(frozen=True)
class CalibrationSettings:
    """The calibration fields of a ``FilterConfig`` (see its docstring), validated there."""

    alpha: float
    score: str
    apply: str
    rates: tuple[float, ...]
    max_radius: float
    initial: float

    @classmethod
    def from_config(cls, config: Any) -> CalibrationSettings:
        """The settings of a ``FilterConfig``."""
        return cls(float(config.calibration_alpha), config.calibration_score, config.calibration_apply,
                   tuple(float(r) for r in config.calibration_rates), float(config.calibration_max),
                   float(config.calibration_initial))


@dataclass
class _State:
    """Per env (B) and row (R) state; K rates."""

    valid: np.ndarray  # (B, R) bool: the row holds last step's prediction
    samples: np.ndarray  # (B, R, L, 2): last step's samples (the prediction of this step's position)
    position: np.ndarray  # (B, R, 2): last observed obstacle positions
    radius: np.ndarray  # (B, R): the radius applied last step
    q: np.ndarray  # (B, R, K)
    loss: np.ndarray  # (B, R, K): discounted pinball loss per rate
    pooled_q: np.ndarray  # (B, K)
    pooled_loss: np.ndarray  # (B, K)
    robot: np.ndarray  # (B, 2): last robot position
    started: np.ndarray  # (B,) bool: the env has seen an observation since its reset


@dataclass(frozen=True)
class CalibrationStep:
    """What one call of :meth:`Calibrator.step` did (B envs, R rows).

    Attributes:
        samples: the samples to filter with, (B, R, L, 2) (shifted toward the robot with ``apply="shift"``).
        obstacles: the obstacle rows to filter with, (B, R, 5) (radius grown with ``apply="radius"``).
        radius: the calibrated radius applied per row [m], (B, R), NaN where the row is not in range.
        miss: 1.0 where last step's calibrated set missed the observed position, 0.0 where it covered it,
            NaN where the row was not scored, (B, R).
        score: the nonconformity score per row [m], (B, R), NaN where not scored.
        growth: with a horizon tracker, ``q_j - radius`` per row and rollout step j, (B, R, J) [m], 0 where
            not in range; else None.
    """

    samples: np.ndarray
    obstacles: np.ndarray
    radius: np.ndarray
    miss: np.ndarray
    score: np.ndarray
    growth: np.ndarray | None = None


class Calibrator:
    """Online per-obstacle calibration of the prediction samples of a batch of envs (module docstring).

    Args:
        settings: from :meth:`CalibrationSettings.from_config`.

    The state is created on the first :meth:`step` and follows the batch's shape; a call with another
    number of envs, rows or samples starts every env afresh.
    """

    def __init__(self, settings: CalibrationSettings, horizon: HorizonCalibrator | None = None) -> None:
        self.settings = settings
        self._rates = np.asarray(settings.rates, dtype=float)
        self._state: _State | None = None
        self.horizon = horizon
        """The per-horizon-step tracker (``calibration_horizon``), stepped and reset with this one; or None."""

    def reset(self, index: int | None = None) -> None:
        """Forget env ``index`` (every env when None): its next step starts a new episode."""
        if self.horizon is not None:
            self.horizon.reset(index)
        st = self._state
        if st is None:
            return
        envs = slice(None) if index is None else index
        st.started[envs] = False

    def _new_state(self, b: int, r: int, n_samples: int) -> _State:
        k = self._rates.size
        return _State(
            valid=np.zeros((b, r), bool), samples=np.zeros((b, r, n_samples, 2)), position=np.zeros((b, r, 2)),
            radius=np.zeros((b, r)), q=np.zeros((b, r, k)), loss=np.zeros((b, r, k)), pooled_q=np.zeros((b, k)),
            pooled_loss=np.zeros((b, k)), robot=np.zeros((b, 2)), started=np.zeros(b, bool),
        )

    def step(self, robot: np.ndarray, obstacles: np.ndarray, in_range: np.ndarray,
             samples: np.ndarray, compiled: bool | None = None) -> CalibrationStep:
        """Score last step's prediction, update the radii, and calibrate this step's samples.

        Args:
            robot: (B, 7) robot rows (position first) [m].
            obstacles: (B, R, 5) obstacle rows (position, velocity, radius).
            in_range: (B, R) bool, the rows the filter uses.
            samples: (B, R, L, 2) prediction samples of each row's next position [m].
            compiled: the compiled update (True), the numpy reference (False) or the default of
                :func:`safety_filter.kernels.use_compiled` (None); both give the same state and radii.

        Returns:
            The calibrated arrays and what the step measured (:class:`CalibrationStep`).
        """
        b, r, n_samples = samples.shape[:3]
        st = self._state
        if st is None or st.samples.shape != samples.shape:
            st = self._state = self._new_state(b, r, n_samples)
        radius, miss, score = np.empty((b, r)), np.empty((b, r)), np.empty((b, r))
        s = self.settings
        robot_xy = np.ascontiguousarray(robot[:, 0:2])
        grow = False  # whether the compiled update wrote the rows the filter sees (the "radius" case)
        if kernels.use_compiled(compiled):
            c64 = kernels.kernel_array
            grow = s.apply == "radius"  # the kernel grows the radii (the "shift" case is _apply's)
            grown = np.empty(obstacles.shape) if grow else _NO_ROWS
            nonzero = kernels.module("calibration").update(
                c64(robot, dtype=float), c64(obstacles, dtype=float), c64(in_range, dtype=bool),
                c64(samples, dtype=float), st.valid, st.samples, st.position, st.radius, st.q, st.loss, st.pooled_q,
                st.pooled_loss, st.robot, st.started, self._rates, s.alpha, s.max_radius, s.initial, BANK_DISCOUNT,
                RESPAWN_JUMP, s.score == "egocentric", radius, miss, score, grow, grown)
        else:
            self._update_reference(robot_xy, np.ascontiguousarray(obstacles[..., 0:2]), np.ascontiguousarray(in_range),
                                   np.ascontiguousarray(samples), radius, miss, score)
        if grow:
            out_samples, out_obstacles = samples, grown if nonzero else obstacles
        else:
            out_samples, out_obstacles = self._apply(samples, obstacles, robot_xy, radius, in_range)
        growth = None
        if self.horizon is not None:
            radii = self.horizon.step(robot_xy, obstacles, in_range, samples)
            growth = np.where(in_range[..., None], radii - np.where(in_range, radius, 0.0)[..., None], 0.0)
        return CalibrationStep(out_samples, out_obstacles, radius, miss, score, growth)

    def _update_reference(self, robot: np.ndarray, position: np.ndarray, in_range: np.ndarray, samples: np.ndarray,
                          radius: np.ndarray, miss: np.ndarray, score: np.ndarray) -> None:
        """The numpy reference of :func:`safety_filter.kernels.calibration.update` (writes the three outputs)."""
        st, s = self._state, self.settings
        scored = _tracked(st, robot, position, in_range, s.initial)
        value = _score(st.samples, position, robot, s.score == "egocentric")
        score[:] = np.where(scored, value, np.nan)
        miss[:] = np.where(scored, (value > st.radius).astype(float), np.nan)
        fresh = in_range & ~scored  # new in range, or respawned: start from the env's pooled tracker
        chosen = _track(st, np.where(scored, value, 0.0), scored, fresh, self._rates, s)
        radius[:] = np.where(in_range, chosen, np.nan)
        st.valid, st.samples, st.position, st.robot = in_range.copy(), samples.copy(), position.copy(), robot.copy()
        st.radius = np.where(in_range, chosen, 0.0)

    def _apply(self, samples: np.ndarray, obstacles: np.ndarray, robot: np.ndarray, radius: np.ndarray,
               in_range: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The samples and obstacle rows the filter sees (copies where changed).

        The numpy reference; the compiled update does the ``"radius"`` case itself (``kernels.calibration._grown``).
        """
        q = np.where(in_range, radius, 0.0)
        if not q.any():
            return samples, obstacles
        if self.settings.apply == "radius":
            out = obstacles.copy()
            out[..., 4] += q
            return samples, out
        toward = robot[:, None, None, :] - samples  # (B, R, L, 2)
        norm = np.sqrt(np.sum(toward * toward, axis=-1, keepdims=True))
        unit = np.divide(toward, norm, out=np.zeros_like(toward), where=norm > 1e-12)
        return samples + q[..., None, None] * unit, obstacles


@dataclass
class _HorizonState:
    """Per rollout step (J), env (B) and row (R) state of :class:`HorizonCalibrator`; K rates, a ring of J steps."""

    samples: np.ndarray  # (J, B, R, L, 2): the samples given t steps ago in ring slot t % J
    velocity: np.ndarray  # (J, B, R, 2): the observed obstacle velocities of those steps [m/s]
    applied: np.ndarray  # (J, B, R, J): the radii q_0..q_{J-1} applied at those steps
    run: np.ndarray  # (B, R) int: steps the row has been tracked without a break
    position: np.ndarray  # (B, R, 2)
    robot: np.ndarray  # (B, 2)
    valid: np.ndarray  # (B, R) bool: in range last step
    started: np.ndarray  # (B,) bool
    q: np.ndarray  # (J, B, R, K)
    loss: np.ndarray  # (J, B, R, K)
    pooled_q: np.ndarray  # (J, B, K)
    pooled_loss: np.ndarray  # (J, B, K)
    t: int = 0  # steps taken (the ring's write slot is t % J)


class HorizonCalibrator:
    """Per-horizon-step calibration of the backup rollout's predictions (module docstring, "Per horizon step").

    Args:
        settings: from :meth:`CalibrationSettings.from_config` (alpha, score, rates, clamp, initial radius).
        steps: the rollout's steps after the next state, m (radii for j = 0..m, J = m + 1).
        dt: the time step [s].

    Attributes:
        scored, missed: per step j, how many scores and misses (score above the q_j applied to that
            prediction) were counted since construction (episodes included), (J,) int.
        missed_one_step: the misses against the one-step radius q_0 applied to that prediction (the radius
            of every step without the option), (J,) int.

    numpy only (no compiled kernel); deterministic, per env in a batch. A call with another number of envs,
    rows or samples starts every env afresh.
    """

    def __init__(self, settings: CalibrationSettings, steps: int, dt: float) -> None:
        self.settings = settings
        self.steps, self.dt = int(steps), float(dt)
        self._rates = np.asarray(settings.rates, dtype=float)
        self._state: _HorizonState | None = None
        self.scored = np.zeros(self.steps + 1, dtype=np.int64)
        self.missed = np.zeros(self.steps + 1, dtype=np.int64)
        self.missed_one_step = np.zeros(self.steps + 1, dtype=np.int64)

    def reset(self, index: int | None = None) -> None:
        """Forget env ``index`` (every env when None): its next step starts a new episode."""
        if self._state is not None:
            self._state.started[slice(None) if index is None else index] = False

    def _new_state(self, b: int, r: int, n_samples: int) -> _HorizonState:
        j, k = self.steps + 1, self._rates.size
        return _HorizonState(
            samples=np.zeros((j, b, r, n_samples, 2)), velocity=np.zeros((j, b, r, 2)), applied=np.zeros((j, b, r, j)),
            run=np.zeros((b, r), dtype=np.int64), position=np.zeros((b, r, 2)), robot=np.zeros((b, 2)),
            valid=np.zeros((b, r), bool), started=np.zeros(b, bool), q=np.zeros((j, b, r, k)),
            loss=np.zeros((j, b, r, k)), pooled_q=np.zeros((j, b, k)), pooled_loss=np.zeros((j, b, k)),
        )

    def step(self, robot: np.ndarray, obstacles: np.ndarray, in_range: np.ndarray,
             samples: np.ndarray) -> np.ndarray:
        """Score the predictions that reach this step, update every q_j, and return this step's radii.

        Args:
            robot: (B, 2) robot positions [m].
            obstacles: (B, R, 5) obstacle rows (position, velocity, radius).
            in_range: (B, R) bool.
            samples: (B, R, L, 2) the samples of each row's next position [m] (not calibrated).

        Returns:
            q_j per row and step j, (B, R, J) [m], NaN where not in range.
        """
        b, r, n_samples = samples.shape[:3]
        st, s, j_all = self._state, self.settings, self.steps + 1
        if st is None or st.samples.shape[1:] != samples.shape:
            st = self._state = self._new_state(b, r, n_samples)
        position = obstacles[..., 0:2]
        tracked = _tracked(st, robot, position, in_range, s.initial)
        st.run = np.where(tracked, st.run + 1, 0)
        lag = np.arange(1, j_all + 1)  # the prediction for rollout step j was given j + 1 steps ago
        scored = st.run[None] >= lag[:, None, None]  # (J, B, R): the row was tracked over all those steps
        slot = (st.t - lag) % j_all
        ahead = (lag - 1) * self.dt  # (J,) the carry-forward time of step j [s]
        predicted = st.samples[slot] + ahead[:, None, None, None, None] * st.velocity[slot][:, :, :, None, :]
        value = _score(predicted, position, robot, s.score == "egocentric")  # (J, B, R)
        given = st.applied[slot]  # (J, B, R, J): the radii applied at the step each prediction was given
        applied = np.take_along_axis(given, (lag - 1)[:, None, None, None], axis=-1)[..., 0]
        self.scored += scored.sum(axis=(1, 2))
        self.missed += (scored & (value > applied)).sum(axis=(1, 2))
        self.missed_one_step += (scored & (value > given[..., 0])).sum(axis=(1, 2))
        fresh = in_range[None] & ~scored  # not yet scorable at step j: follow the env's pooled tracker of j
        chosen = _track(st, np.where(scored, value, 0.0), scored, fresh, self._rates, s)  # (J, B, R)
        radii = np.moveaxis(np.where(in_range[None], chosen, 0.0), 0, -1)  # (B, R, J)
        write = st.t % j_all
        st.samples[write], st.velocity[write], st.applied[write] = samples, obstacles[..., 2:4], radii
        st.valid, st.position, st.robot = in_range.copy(), position.copy(), robot.copy()
        st.t += 1
        return np.where(in_range[..., None], radii, np.nan)


def _tracked(st: Any, robot: np.ndarray, position: np.ndarray, in_range: np.ndarray, initial: float) -> np.ndarray:
    """The rows (B, R) seen last step and now, not respawned (the scorable ones); ``st`` updated in place.

    An env that starts or whose robot jumped (a new episode) forgets its rows and restarts its pooled trackers
    (``st.pooled_q`` (..., B, K)) at ``initial``. ``robot`` (B, 2), ``position`` (B, R, 2): now [m].
    """
    fresh_env = ~st.started | (np.linalg.norm(robot - st.robot, axis=1) > RESPAWN_JUMP)
    st.valid[fresh_env] = False
    st.pooled_q[..., fresh_env, :] = initial
    st.pooled_loss[..., fresh_env, :] = 0.0
    st.started[:] = True
    moved = np.linalg.norm(position - st.position, axis=-1)
    return st.valid & in_range & (moved <= RESPAWN_JUMP)


def _track(st: Any, e: np.ndarray, scored: np.ndarray, fresh: np.ndarray, rates: np.ndarray,
           s: CalibrationSettings) -> np.ndarray:
    """Quantile tracking (module docstring, step 3) in place on ``st``; the radius of each row's best rate [m].

    ``st``'s ``q``, ``loss`` are (..., B, R, K), ``pooled_q``, ``pooled_loss`` (..., B, K); ``e`` the scores
    (..., B, R) [m] of the ``scored`` rows (0 elsewhere); ``fresh`` rows restart from the pooled tracker.
    """
    e = e[..., None]  # (..., B, R, 1)
    st.loss = np.where(scored[..., None], BANK_DISCOUNT * st.loss + _pinball(e, st.q, s.alpha), st.loss)
    step = rates * ((e > st.q) - s.alpha)
    st.q = np.where(scored[..., None], np.clip(st.q + step, 0.0, s.max_radius), st.q)
    count = scored.sum(axis=-1)  # (..., B)
    has = (count > 0)[..., None]
    per = np.maximum(count, 1)[..., None]
    pooled = st.pooled_q[..., None, :]
    rate = np.where(scored[..., None], e > pooled, False).sum(axis=-2) / per  # (..., B, K)
    pin = np.where(scored[..., None], _pinball(e, pooled, s.alpha), 0.0).sum(axis=-2) / per
    st.pooled_loss = np.where(has, BANK_DISCOUNT * st.pooled_loss + pin, st.pooled_loss)
    st.pooled_q = np.where(has, np.clip(st.pooled_q + rates * (rate - s.alpha), 0.0, s.max_radius), st.pooled_q)
    st.q = np.where(fresh[..., None], st.pooled_q[..., None, :], st.q)
    st.loss = np.where(fresh[..., None], st.pooled_loss[..., None, :], st.loss)
    best = np.argmin(st.loss, axis=-1)
    return np.take_along_axis(st.q, best[..., None], axis=-1)[..., 0]


def _score(samples: np.ndarray, position: np.ndarray, robot: np.ndarray, egocentric: bool) -> np.ndarray:
    """Scores (module docstring, step 1) of predictions ``samples`` (..., B, R, L, 2), shape (..., B, R) [m].

    ``position``: the observed positions (B, R, 2) [m]; ``robot``: the robot's (B, 2) [m].
    """
    if egocentric:
        closest = np.linalg.norm(samples - robot[:, None, None, :], axis=-1).min(axis=-1)
        return np.maximum(closest - np.linalg.norm(position - robot[:, None, :], axis=-1), 0.0)
    return np.linalg.norm(samples - position[..., None, :], axis=-1).min(axis=-1)


def _pinball(e: np.ndarray, q: np.ndarray, alpha: float) -> np.ndarray:
    """Pinball loss of radius ``q`` at the (1 - alpha) quantile for scores ``e`` [m]."""
    return np.where(e > q, (1.0 - alpha) * (e - q), alpha * (q - e))


def calibrate_observation(calibrator: Calibrator, observation: Mapping[str, Any],
                          batched: bool) -> tuple[dict[str, Any], CalibrationStep]:
    """Run ``calibrator`` on an observation dict (a batch, or one env as a batch of one).

    Args:
        calibrator: the state to advance.
        observation: ``CrowdNav-CVaR-v0`` observation keys, with a leading batch axis when ``batched``.
        batched: whether ``observation`` has a leading batch axis.

    Returns:
        ``(observation the filter sees, step)``; the step's arrays keep the batch axis. The input is not
        modified. Keys it needs that are missing or malformed are left to the filter's own parsing: the
        observation is then returned unchanged with an all-NaN step.
    """
    try:
        robot = np.asarray(observation["robot"], dtype=float)
        obstacles = np.asarray(observation["obstacles"], dtype=float)
        mask = np.asarray(observation["obstacle_mask"], dtype=float)
        samples = np.asarray(observation["prediction_samples"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return dict(observation) if isinstance(observation, Mapping) else observation, _nan_step(None)
    if not batched:
        robot, obstacles, mask, samples = robot[None], obstacles[None], mask[None], samples[None]
    shapes_ok = (robot.ndim == 2 and robot.shape[1] >= 2 and obstacles.ndim == 3 and obstacles.shape[2] == 5
                 and mask.shape == obstacles.shape[:2] and samples.ndim == 4 and samples.shape[:2] == mask.shape
                 and samples.shape[3] == 2 and robot.shape[0] == obstacles.shape[0])
    if not (shapes_ok and _finite(robot, obstacles, mask, samples)):
        return dict(observation), _nan_step(mask if shapes_ok else None)
    step = calibrator.step(robot, obstacles, mask == 1, samples)
    out = dict(observation)
    out["prediction_samples"] = step.samples if batched else step.samples[0]
    out["obstacles"] = step.obstacles if batched else step.obstacles[0]
    if step.growth is not None:
        out[GROWTH_KEY] = step.growth if batched else step.growth[0]
    return out, step


def _finite(robot: np.ndarray, obstacles: np.ndarray, mask: np.ndarray, samples: np.ndarray) -> bool:
    """Whether every entry of the four float arrays is finite (compiled where the kernels run)."""
    if kernels.use_compiled():
        c64 = kernels.kernel_array
        return bool(kernels.module("calibration").finite(c64(robot, dtype=float), c64(obstacles, dtype=float),
                                                         c64(mask, dtype=float), c64(samples, dtype=float)))
    flat = (robot.ravel(), obstacles.ravel(), mask.ravel(), samples.ravel())
    return bool(np.isfinite(np.concatenate(flat)).all())  # one check of the four


_NO_ROWS = np.zeros((1, 1, 5))
"""The compiled update's ``grown`` argument where it does not grow the radii (never read)."""


def _nan_step(mask: np.ndarray | None) -> CalibrationStep:
    """An all-NaN step for input the filter's parser will reject (it raises with the key's name)."""
    shape = (1, 0) if mask is None else mask.shape
    nan = np.full(shape, np.nan)
    return CalibrationStep(np.zeros((*shape, 0, 2)), np.zeros((*shape, 5)), nan, nan.copy(), nan.copy())
