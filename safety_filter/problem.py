"""The per-step problem (paper eq. opt3), linearised in the control.

At each step the filter solves

    min_u ||u - u_nominal||^2   s.t.   lower <= u <= upper,
                                       CVaR_{beta_i}(h_{i,k+1}(u)) >= (1 - gamma) h_{i,k}   for every obstacle i,

where ``h_{i,k+1}(u)`` is the barrier on obstacle i's L predicted samples at the next state. It is
linearised about a point ``u_lin`` (the clipped nominal control, then optionally the previous
solution): ``h_ij(u) ~ a_ij + g_ij . u``. The distance barrier is convex in ``u`` (a convex
quadratic of the next position), so its linearisation is a global lower bound and, CVaR being
monotone, the linearised constraint implies the true one. The cone and zone barriers are not
convex; their linearisation is a first-order approximation (``relinearize_iters`` refines it).

``h_{i,k}`` is evaluated at the current robot state against, by default, the obstacle's mean
predicted position at k+1, as in the authors' code (``FilterConfig.h_k_obstacle="predicted"``), so
that the obstacle's own predicted motion does not consume the decay budget ``gamma h_k``; with
``h_k_obstacle="current"`` it uses the current obstacle position (the literal paper eq. safeset).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import barriers, risk

OBS_KEYS = ("robot", "obstacles", "obstacle_mask", "prediction_samples", "prediction_weights")
"""Keys of the ``CrowdNav-CVaR-v0`` observation dict that the filter reads."""

MAX_MAGNITUDE = 1e6
"""Largest ``|entry|`` of an observation array the filter accepts (positions, samples and radii [m], velocities
[m/s], weights). Squares of the entries then stay far from overflow (the barriers square distances, and their
products meet in the CVaR constraints); ``crowd_gym`` observations stay within ``crowd_gym.env.POSITION_BOUND``
= 1000 m (the arena is 12 m)."""


class ObservationTypeError(TypeError, ValueError):
    """The observation is not a mapping (e.g. a flattened array); a ``ValueError`` and a ``TypeError``."""


@dataclass(frozen=True)
class LinearizedProblem:
    """Data of one linearised per-step problem (N obstacles, L samples).

    Attributes:
        u_nominal: nominal control, shape (2,).
        lower, upper: per-axis control box, shape (2,) each.
        a: offsets of the linearised barrier samples, shape (N, L).
        g: gradients of the barrier samples in u, shape (N, L, 2).
        weights: sample probabilities, rows sum to 1, shape (N, L).
        c: right-hand sides ``(1 - gamma) h_k``, shape (N,).
        u_lin: linearisation point, shape (2,).
    """

    u_nominal: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    a: np.ndarray
    g: np.ndarray
    weights: np.ndarray
    c: np.ndarray
    u_lin: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @property
    def num_obstacles(self) -> int:
        """N."""
        return int(self.a.shape[0])

    def h(self, u: np.ndarray) -> np.ndarray:
        """Linearised barrier samples ``a + g u``, shape (N, L)."""
        u = np.asarray(u, dtype=float)
        return self.a + self.g[..., 0] * u[0] + self.g[..., 1] * u[1]

    def cvar(self, u: np.ndarray, levels: np.ndarray | float) -> np.ndarray:
        """``CVaR_{levels_i}`` of the linearised barrier at ``u``, shape (N,)."""
        return risk.cvar(self.h(u), self.weights, levels)

    def violation(self, u: np.ndarray, levels: np.ndarray | float) -> np.ndarray:
        """``c - CVaR``, shape (N,); <= 0 where the constraint holds."""
        return self.c - self.cvar(u, levels)

    def save(self, path: str | Path) -> None:
        """Write the problem to an ``.npz`` file (for replaying a failed step)."""
        np.savez(path, **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: str | Path) -> LinearizedProblem:
        """Read a problem written by :meth:`save`."""
        with np.load(path) as data:
            return cls(**{k: np.array(data[k]) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class Scene:
    """The in-range obstacles of one observation, in float64.

    Attributes:
        position, velocity: robot position [m] and velocity [m/s], shape (2,).
        robot_radius: [m].
        index: rows of the observation's obstacle arrays that are used, shape (N,).
        obstacle_position, obstacle_velocity: shape (N, 2).
        obstacle_radius: shape (N,).
        samples: predicted obstacle positions at k+1, shape (N, L, 2).
        weights: normalised sample probabilities, shape (N, L).
        predicted_next: mean predicted obstacle position at k+1, the samples' weighted mean, shape (N, 2).
        num_rows: number of obstacle rows in the observation.
    """

    position: np.ndarray
    velocity: np.ndarray
    robot_radius: float
    index: np.ndarray
    obstacle_position: np.ndarray
    obstacle_velocity: np.ndarray
    obstacle_radius: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    predicted_next: np.ndarray
    num_rows: int

    @property
    def num_obstacles(self) -> int:
        """N (in range)."""
        return int(self.index.shape[0])

    @property
    def in_range(self) -> np.ndarray:
        """Which observation rows are used, bool shape (num_rows,)."""
        mask = np.zeros(self.num_rows, dtype=bool)
        mask[self.index] = True
        return mask

    def rows(self, values: np.ndarray) -> np.ndarray:
        """Per-obstacle ``values`` (N,) as one entry per observation row (num_rows,), NaN where not used."""
        out = np.full(self.num_rows, np.nan)
        out[self.index] = values
        return out

    def as_batch(self) -> tuple[np.ndarray, np.ndarray]:
        """The in-range obstacles as a batch of one in the compiled kernels' layout.

        Returns:
            ``(robot, obstacles)`` of shapes (1, 7) (position, velocity, zero goal, radius) and (1, N, 5)
            (position, velocity, radius), float64.
        """
        robot = np.zeros((1, 7))
        robot[0, 0:2], robot[0, 2:4], robot[0, 6] = self.position, self.velocity, self.robot_radius
        obstacles = np.empty((1, self.num_obstacles, 5))
        obstacles[0, :, 0:2], obstacles[0, :, 2:4] = self.obstacle_position, self.obstacle_velocity
        obstacles[0, :, 4] = self.obstacle_radius
        return robot, obstacles

    @classmethod
    def from_observation(cls, observation: dict[str, Any], max_obstacles: int | None = None,
                         check: Callable[..., int] | None = None) -> Scene:
        """Parse and check a ``CrowdNav-CVaR-v0`` observation dict (see ``crowd_gym``).

        Args:
            observation: mapping with the keys of :data:`OBS_KEYS` (world frame, m and m/s):
                ``robot`` (7,), ``obstacles`` (N, 5), ``obstacle_mask`` (N,) of 0/1,
                ``prediction_samples`` (N, L, 2), ``prediction_weights`` (N, L).
            max_obstacles: keep only this many nearest in-range obstacles (None: all).
            check: the compiled value checks, as for :func:`parse_batch` (the same arrays; None: numpy).

        Raises:
            ObservationTypeError: ``observation`` is not a mapping (a ``TypeError`` and a ``ValueError``).
            ValueError: a key is missing, has the wrong shape, is complex or non-numeric, or holds NaN/inf;
                an entry of any key (masked rows included) exceeds :data:`MAX_MAGNITUDE` = 1e6 in magnitude
                (positions, samples and radii [m], velocities [m/s], weights: a bound that keeps every square
                the barriers form finite, far above anything ``crowd_gym`` produces: its observation space
                bounds positions at 1000 m, the arena is 12 m); the mask holds a value other than 0/1; the
                robot radius or an in-range obstacle radius is <= 0, or a masked row's radius is < 0 (masked
                rows are padding, zeros in ``crowd_gym``); or an in-range row of ``prediction_weights`` is
                negative or sums to 0 (a masked row's weights are not read). The message names the key.
        """
        if not isinstance(observation, Mapping):
            raise ObservationTypeError(
                f"observation must be a mapping with keys {list(OBS_KEYS)} (the CrowdNav-CVaR-v0 Dict observation), "
                f"got {type(observation).__name__}{_shape_note(observation)}; a flattened observation cannot be "
                "filtered: put FlattenObservation outside the safety filter"
            )
        parsed = None
        if check is not None:  # env 0 of a batch of one
            with contextlib.suppress(KeyError, TypeError, ValueError):
                batch = {key: np.asarray(observation[key])[None] for key in OBS_KEYS}
                parsed = _compiled_parse(batch, np.zeros((1, 2)), max_obstacles, None, check)
        if parsed is None:  # the numpy code (and its messages, without an env index)
            arrays = _arrays(observation, batched=False)
            robot, obs, _, samples, _ = arrays
            in_range, weights, _ = _checked_values(tuple(a[None] for a in arrays), max_obstacles, batched=False)
        else:
            robot, obs, samples = parsed.robot[0], parsed.obstacles[0], parsed.samples[0]
            in_range, weights = parsed.in_range, parsed.weights
        index = np.flatnonzero(in_range[0])
        full = index.size == obs.shape[0]
        o, s, w = (obs, samples, weights[0]) if full else (obs[index], samples[index], weights[0, index])
        return cls(position=robot[0:2], velocity=robot[2:4], robot_radius=float(robot[6]), index=index,
                   obstacle_position=o[:, 0:2], obstacle_velocity=o[:, 2:4], obstacle_radius=o[:, 4], samples=s,
                   weights=w, predicted_next=np.einsum("nl,nlk->nk", w, s),  # the samples' weighted mean
                   num_rows=obs.shape[0])


def _shape_note(value: Any) -> str:
    shape = getattr(value, "shape", None)
    return f" of shape {shape}" if shape is not None else ""


def _arrays(observation: Mapping[str, Any], batched: bool) -> tuple[np.ndarray, ...]:
    """The filter's keys (:data:`OBS_KEYS` order) as checked float64 arrays, then their shapes.

    Cast into one buffer (:func:`_cast_buffer`) and the whole buffer checked at once (``|entry| <= MAX_MAGNITUDE``
    also excludes NaN and inf), else key by key (:func:`_checked_arrays`, which raises naming the key).
    ``batched``: a batch's keys (leading axis B; the messages name the env).
    """
    cast = _cast_buffer(observation)
    if cast is not None and (not cast[0].size or np.abs(cast[0]).max() <= MAX_MAGNITUDE):
        arrays = cast[1]
    else:
        arrays = _checked_arrays(observation, batched)
    _check_shapes(*arrays, batched=batched)
    return arrays


def _checked_arrays(observation: Mapping[str, Any], batched: bool = False) -> tuple[np.ndarray, ...]:
    """The filter's keys (:data:`OBS_KEYS` order) as float64 arrays, checked key by key (not their shapes).

    ``batched``: a batch's keys (leading axis B; the messages name the env).

    Raises:
        ValueError: a missing key, or a value :func:`observation_array` refuses (the message names the key).
    """
    arrays = []
    for key in OBS_KEYS:
        try:
            value = observation[key]
        except KeyError:
            raise ValueError(f"observation is missing key {key!r}; required keys: {list(OBS_KEYS)}") from None
        arrays.append(observation_array(key, value, batched=batched))
    return tuple(arrays)


def _cast_buffer(observation: Mapping[str, Any]) -> tuple[np.ndarray, tuple[np.ndarray, ...]] | None:
    """The :data:`OBS_KEYS` entries of ``observation`` (one step or a batch) cast into one float64 buffer.

    Returns:
        ``(flat, arrays)``: the buffer and the entries as C-contiguous views of it, in :data:`OBS_KEYS` order; None
        where a key is missing or a value cannot be cast (a complex, non-numeric or ragged value). No value is
        checked.
    """
    try:
        values = [np.asarray(observation[key]) for key in OBS_KEYS]
        flat = np.concatenate([v.ravel() for v in values], dtype=float, casting="same_kind")
    except (KeyError, TypeError, ValueError):
        return None
    arrays = []
    start = 0
    for v in values:
        arrays.append(flat[start:start + v.size].reshape(v.shape))
        start += v.size
    return flat, tuple(arrays)


def observation_array(key: str, value: Any, batched: bool = False) -> np.ndarray:
    """Observation entry ``key`` as a float64 array: real, numeric, finite, every ``|entry| <= MAX_MAGNITUDE``.

    Args:
        key: the observation key (named in the error messages).
        value: its value (array-like).
        batched: ``value`` has a leading batch axis B; the messages name the first offending env.

    Raises:
        ValueError: a complex or non-numeric value, NaN/inf, or an entry beyond :data:`MAX_MAGNITUDE`.
    """
    if np.iscomplexobj(value):
        raise ValueError(f"observation[{key!r}] is complex; it must be a real array")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"observation[{key!r}] is not a numeric array: {value!r}") from None
    finite = np.isfinite(arr)
    if not finite.all():
        raise ValueError(f"observation[{key!r}] contains NaN or inf{_env_note(~finite, batched)}")
    large = np.abs(arr) > MAX_MAGNITUDE
    if large.any():
        raise ValueError(
            f"observation[{key!r}] has an entry of magnitude {float(np.max(np.abs(arr))):.3g}"
            f"{_env_note(large, batched)}; every entry must be within +-{MAX_MAGNITUDE:g} (m, m/s)"
        )
    return arr


def nominal_array(u_nominal: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The nominal control(s) as a float64 array of ``shape`` ((2,) for one step, (B, 2) for a batch).

    Raises:
        ValueError: a complex or non-numeric value, another shape, or NaN/inf (the message names ``u_nominal``).
    """
    if np.iscomplexobj(u_nominal):
        raise ValueError("u_nominal is complex; it must be a real array")
    try:
        u = np.asarray(u_nominal, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"u_nominal is not a numeric array: {u_nominal!r}") from None
    if u.shape != shape:
        raise ValueError(f"u_nominal has shape {u.shape}; expected {shape}")
    if not np.isfinite(u).all():
        raise ValueError("u_nominal contains NaN or inf")
    return u


def _env_note(bad: np.ndarray, batched: bool) -> str:
    """`` (env i)`` for the first env of a batch with a ``bad`` entry (leading axis B), else ``""``."""
    if not batched or bad.ndim == 0:
        return ""
    return f" (env {int(np.argmax(bad.reshape(bad.shape[0], -1).any(axis=1)))})"


def _check_shapes(robot: np.ndarray, obs: np.ndarray, mask: np.ndarray, samples: np.ndarray,
                  weights: np.ndarray, batched: bool = False) -> None:
    """Shapes of the observation arrays (see :meth:`Scene.from_observation`; ``batched``: a leading axis B)."""
    if robot.ndim != 1 + batched or robot.shape[-1] != 7:
        raise ValueError(f"observation['robot'] has shape {robot.shape}; expected {'(B, 7)' if batched else '(7,)'}")
    lead = robot.shape[:-1]
    if obs.ndim != 2 + batched or obs.shape[:-2] != lead or obs.shape[-1] != 5:
        raise ValueError(f"observation['obstacles'] has shape {obs.shape}; expected "
                         f"({''.join(f'{b}, ' for b in lead)}N, 5)")
    rows = obs.shape[:-1]
    if mask.shape != rows:
        raise ValueError(f"observation['obstacle_mask'] has shape {mask.shape}; expected {rows}")
    if samples.ndim != 3 + batched or samples.shape[:-2] != rows or samples.shape[-1] != 2:
        raise ValueError(f"observation['prediction_samples'] has shape {samples.shape}; expected "
                         f"({', '.join(map(str, rows))}, L, 2)")
    if weights.shape != samples.shape[:-1]:
        raise ValueError(f"observation['prediction_weights'] has shape {weights.shape}; expected {samples.shape[:-1]}")


def check_values(robot: np.ndarray, obs: np.ndarray, mask: np.ndarray, batched: bool = False) -> None:
    """Mask entries are 0 or 1, radii are >= 0 on every row and > 0 for the robot and every in-range obstacle.

    Args:
        robot: the checked ``robot`` array, (7,) or (B, 7).
        obs: the checked ``obstacles`` array, (N, 5) or (B, N, 5).
        mask: the checked ``obstacle_mask`` array, (N,) or (B, N).
        batched: the arrays have a leading batch axis B; the messages then name the first offending env.

    Raises:
        ValueError: naming the key. A masked row's radius may be 0 (``crowd_gym`` pads masked rows with zeros),
            never negative.
    """
    bad = (mask != 0) & (mask != 1)
    if bad.any():
        raise ValueError(f"observation['obstacle_mask'] must hold only 0 and 1, got {np.unique(mask[bad])[:5].tolist()}"
                         f"{_env_note(bad, batched)}")
    radius = robot[..., 6]
    bad = ~(radius > 0)
    if bad.any():
        raise ValueError(f"observation['robot'][6] (robot radius) = {float(np.min(radius))!r}"
                         f"{_env_note(bad, batched)}; it must be > 0 [m]")
    radii = obs[..., 4]
    bad = (radii < 0) | ((mask == 1) & (radii <= 0))
    if bad.any():
        which = "an in-range obstacle" if np.all(radii >= 0) else "an obstacle row (masked rows included)"
        limit = "> 0" if np.all(radii >= 0) else ">= 0 on every row (0 where masked)"
        raise ValueError(f"observation['obstacles'][:, 4] (radius) of {which} is {float(np.min(radii[bad]))!r}"
                         f"{_env_note(bad, batched)}; it must be {limit} [m]")


@dataclass(frozen=True)
class BarrierModel:
    """Barrier settings shared by the problem builder (see :mod:`safety_filter.barriers`).

    Attributes:
        kind: "distance" | "cone" | "zone".
        r_safe: safe radii, shape (N,) [m].
        gamma: CBF decay rate.
        kappa: zone softplus sharpness.
        scale: zone Delta scale, shape (N,).
    """

    kind: str
    r_safe: np.ndarray
    gamma: float
    kappa: float
    scale: np.ndarray


def control_grid(lower: np.ndarray, upper: np.ndarray, k: int) -> np.ndarray:
    """A ``k`` x ``k`` grid of controls over the box ``[lower, upper]`` ((2,) each), shape (k^2, 2), u_0 fastest."""
    gx, gy = np.meshgrid(np.linspace(lower[0], upper[0], k), np.linspace(lower[1], upper[1], k))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def next_barrier(
    model: BarrierModel, scene: Scene, maps: tuple[np.ndarray, ...], samples: np.ndarray, u_lin: np.ndarray,
    obstacle_now: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """``h_{k+1}`` on the samples (N, L, 2) at control ``u_lin`` (2,) and its u-gradient.

    The one numpy next-state barrier with gradients (:func:`safety_filter.certify.family_values` is the one
    without). With ``obstacle_now`` (N, 2) the robot now against it is an extra column L of the same arrays (``h_k``).

    Returns:
        ``(h, dh/du, h_dist, delta)``: shapes (N, L'), (N, L, 2), (N, L'), (N, L') (``delta`` None unless a zone
        barrier), L' = L + 1 with ``obstacle_now``, else L.
    """
    p0, bp, v0, bv = maps
    n, L = samples.shape[0], samples.shape[1]
    now = int(obstacle_now is not None)
    p_next = p0 + bp @ u_lin
    v_next = v0 + bv @ u_lin
    # components of p_rel, v_rel: columns 0..L-1 are the samples at k+1, column L is the state at k
    px = np.empty((n, L + now))
    py = np.empty((n, L + now))
    px[:, :L] = p_next[0] - samples[..., 0]
    py[:, :L] = p_next[1] - samples[..., 1]
    vx = np.empty((n, 1 + now))
    vy = np.empty((n, 1 + now))
    vx[:, 0] = v_next[0] - scene.obstacle_velocity[:, 0]
    vy[:, 0] = v_next[1] - scene.obstacle_velocity[:, 1]
    col = np.zeros(L + now, dtype=np.intp)
    if now:
        px[:, L] = scene.position[0] - obstacle_now[:, 0]
        py[:, L] = scene.position[1] - obstacle_now[:, 1]
        vx[:, 1] = scene.velocity[0] - scene.obstacle_velocity[:, 0]
        vy[:, 1] = scene.velocity[1] - scene.obstacle_velocity[:, 1]
        col[L] = 1
    vx, vy = vx[:, col], vy[:, col]
    h, hpx, hpy, hvx, hvy, hd, delta = barriers.evaluate_xy(
        model.kind, px, py, vx, vy, model.r_safe[:, None], model.kappa, model.scale[:, None]
    )
    grad = barriers.chain_rule(hpx[:, :L], hpy[:, :L], hvx[:, :L], hvy[:, :L], bp, bv)  # dh/dp Bp + dh/dv Bv
    return h, grad, hd, delta


def linearize(
    model: BarrierModel,
    scene: Scene,
    maps: tuple[np.ndarray, ...],
    samples: np.ndarray,
    weights: np.ndarray,
    h_k: np.ndarray,
    u_nominal: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    u_lin: np.ndarray,
) -> LinearizedProblem:
    """Linearise ``h_{k+1}`` about ``u_lin`` with a given ``h_k`` (used for re-linearisation).

    ``samples`` (N, L', 2) and ``weights`` (N, L') may differ from the scene's (e.g. the mean
    prediction for the "mean" policy).
    """
    h, grad, _, _ = next_barrier(model, scene, maps, samples, u_lin)
    return _linearized(h, grad, u_lin, u_nominal, box, weights, (1.0 - model.gamma) * np.asarray(h_k, dtype=float))


def _linearized(h_next, grad, u_lin, u_nominal, box, weights, c) -> LinearizedProblem:
    """The problem whose barrier samples are ``h_next + grad . (u - u_lin)``."""
    a = h_next - grad[..., 0] * u_lin[0] - grad[..., 1] * u_lin[1]
    return LinearizedProblem(
        u_nominal=np.asarray(u_nominal, dtype=float),
        lower=box[0],
        upper=box[1],
        a=a,
        g=grad,
        weights=weights,
        c=c,
        u_lin=np.asarray(u_lin, dtype=float).copy(),
    )


@dataclass(frozen=True)
class StepEvaluation:
    """Barrier quantities of one step, from one vectorised evaluation (see :func:`build_step`).

    Attributes:
        problem: the linearised problem about ``u_lin``.
        h_k: barrier at the current state, shape (N,).
        delta_k: zone inflation Delta_k at the current state (zeros for non-zone barriers), shape (N,).
        h_dist_next: distance barrier on the samples at ``u_lin``, shape (N, L).
        delta_next: Delta_{k+1} on the samples at ``u_lin`` (zeros for non-zone barriers), shape (N, L).
    """

    problem: LinearizedProblem
    h_k: np.ndarray
    delta_k: np.ndarray
    h_dist_next: np.ndarray
    delta_next: np.ndarray


def build_step(
    model: BarrierModel,
    scene: Scene,
    maps: tuple[np.ndarray, ...],
    samples: np.ndarray,
    weights: np.ndarray,
    u_nominal: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    u_lin: np.ndarray,
    obstacle_now: np.ndarray,
) -> StepEvaluation:
    """Evaluate ``h_k`` and ``h_{k+1}`` in one pass and linearise ``h_{k+1}`` about ``u_lin``.

    ``h_k`` compares the robot now with ``obstacle_now``, ``h_{k+1}`` the robot at ``u_lin`` with
    ``samples``; the current state is an extra column of the same arrays.
    """
    L = samples.shape[1]
    h, grad, hd, delta = next_barrier(model, scene, maps, samples, u_lin, obstacle_now)
    h_next, h_k = h[:, :L], h[:, L]
    if delta is None:
        delta = np.zeros_like(h)
    problem = _linearized(h_next, grad, u_lin, u_nominal, box, weights, (1.0 - model.gamma) * h_k)
    return StepEvaluation(problem, h_k, delta[:, L], hd[:, :L], delta[:, :L])


@dataclass(frozen=True)
class ParsedBatch:
    """A parsed batch of observations (:func:`parse_batch`): float64 arrays, leading axis B (R rows, L samples)."""

    robot: np.ndarray  # (B, 7)
    obstacles: np.ndarray  # (B, R, 5)
    in_range: np.ndarray  # (B, R) bool
    samples: np.ndarray  # (B, R, L, 2)
    weights: np.ndarray  # (B, R, L), normalised on in-range rows (uniform elsewhere)
    u_nominal: np.ndarray  # (B, 2)


def parse_batch(observations: dict[str, Any], u_nominal: np.ndarray, max_obstacles: int | None,
                nominal_bound: float | None = None, check: Callable[..., int] | None = None) -> ParsedBatch:
    """Vectorised :meth:`Scene.from_observation` over the batch (same checks, same messages + env index).

    Args:
        observations: dict of arrays with a leading axis B.
        u_nominal: (B, 2) nominal controls.
        max_obstacles: keep only this many nearest in-range obstacles per env (None: all).
        nominal_bound: clip the nominal controls to +- this per axis (None: as given).
        check: the compiled value checks (:func:`safety_filter.kernels.parse.check_batch`; None: the numpy code
            below, which is its reference). Where it accepts the batch its arrays are returned; on any other code
            the numpy code runs (and raises naming the key).
    """
    if check is not None:
        parsed = _compiled_parse(observations, u_nominal, max_obstacles, nominal_bound, check)
        if parsed is not None:
            return parsed
    arrays = _arrays(observations, batched=True)
    robot, obs, _, samples, _ = arrays
    in_range, w, u = _checked_values(arrays, max_obstacles, True, (u_nominal, nominal_bound))
    return ParsedBatch(robot, obs, in_range, samples, w, u)


def _checked_values(arrays: tuple[np.ndarray, ...], max_obstacles: int | None, batched: bool,
                    nominal: tuple[Any, float | None] | None = None) -> tuple[np.ndarray, np.ndarray, Any]:
    """The value checks of a batch's arrays (:data:`OBS_KEYS` order, leading axis B, shapes checked).

    Args:
        arrays: the cast arrays.
        max_obstacles: keep only this many nearest in-range obstacles per env (None: all).
        batched: the messages name the env (a single step is a batch of one whose messages do not).
        nominal: ``(u_nominal, bound)``: the (B, 2) nominal controls, checked, clipped to +-bound (None: as given);
            None: no nominal.

    Returns:
        ``(in_range, weights, u)``: (B, R) bool, (B, R, L) normalised on in-range rows (uniform elsewhere), the
        checked nominal (None without ``nominal``).
    """
    robot, obs, mask, _, weights = arrays
    radii = obs[..., 4]
    # check_values in a few array operations: every nonzero mask entry is a 1, radii >= 0, in-range radii > 0
    ones = mask == 1
    if not (robot[:, 6].min(initial=1.0) > 0 and np.count_nonzero(mask) == np.count_nonzero(ones)
            and radii.min(initial=0.0) >= 0 and np.count_nonzero(radii[ones]) == np.count_nonzero(ones)):
        check_values(*(arrays[:3] if batched else (a[0] for a in arrays[:3])), batched=batched)  # raises
    u = None
    if nominal is not None:
        u = nominal_array(nominal[0], (robot.shape[0], 2))
        if nominal[1] is not None:
            u = np.minimum(np.maximum(u, -nominal[1]), nominal[1])
    in_range = mask > 0.5
    if max_obstacles is not None:
        dist = np.linalg.norm(obs[..., 0:2] - robot[:, None, 0:2], axis=-1)
        rank = np.argsort(np.argsort(np.where(in_range, dist, np.inf), axis=1, kind="stable"), axis=1)
        in_range &= rank < max_obstacles
    total = weights.sum(axis=2)
    if weights.min(initial=0.0) < 0 or (total <= 0).any():  # checked on the in-range rows only
        negative = in_range & (weights < 0).any(axis=2)
        if negative.any():
            raise ValueError(f"observation['prediction_weights'] has negative entries{_env_note(negative, batched)}")
        empty = in_range & (total <= 0)
        if empty.any():
            raise ValueError("observation['prediction_weights'] has an in-range row that sums to 0"
                             f"{_env_note(empty, batched)}")
    L = weights.shape[2]
    w = np.where(in_range[..., None], weights / np.where(in_range, total, 1.0)[..., None], 1.0 / max(L, 1))
    return in_range, w, u


def _compiled_parse(observations: dict[str, Any], u_nominal: Any, max_obstacles: int | None,
                    nominal_bound: float | None, check: Callable[..., int]) -> ParsedBatch | None:
    """:func:`parse_batch` with its value checks in one compiled call; None where the numpy code must run.

    The shapes are checked here, the values by ``check`` (:func:`safety_filter.kernels.parse.check_batch`).
    """
    cast = _cast_buffer(observations)
    u = u_nominal
    if cast is None or type(u) is not np.ndarray or u.dtype.kind not in "fiu" or u.ndim != 2:
        return None
    flat, (robot, obs, mask, samples, weights) = cast
    b = robot.shape[0] if robot.ndim == 2 else -1
    if (robot.shape != (b, 7) or obs.ndim != 3 or obs.shape[0] != b or obs.shape[2] != 5 or u.shape != (b, 2)
            or mask.shape != obs.shape[:2] or samples.ndim != 4 or samples.shape[:2] != obs.shape[:2]
            or samples.shape[3] != 2 or weights.shape != samples.shape[:3]):
        return None
    u = u.astype(float)  # a copy: the caller's array is never returned
    in_range = np.empty(mask.shape, dtype=bool)
    w = np.empty(weights.shape)
    bound = np.inf if nominal_bound is None else float(nominal_bound)
    code = check(flat, robot, obs, mask, weights, u, MAX_MAGNITUDE, bound,
                 -1 if max_obstacles is None else int(max_obstacles), in_range, w, u)
    return ParsedBatch(robot, obs, in_range, samples, w, u) if code == 0 else None
