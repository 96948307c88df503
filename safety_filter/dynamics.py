"""Robot models ``x_{k+1} = A x_k + B u`` and the box of admissible controls they imply.

Two models, both with per-axis limits (as the paper and the authors' code):

* :class:`DoubleIntegrator` (default; the paper's robot): state ``[px, py, vx, vy]``, control =
  acceleration [m/s^2], ``p+ = p + dt v + dt^2/2 u``, ``v+ = v + dt u``; ``|u_i| <= max_accel`` and
  the next-step velocity bound ``|v+_i| <= max_speed``.
* :class:`SingleIntegrator` (holonomic): state ``[px, py]``, control = velocity [m/s],
  ``p+ = p + dt u``; ``|u_i| <= max_speed``. Its "next velocity" is ``u`` itself.

For both models the next position and velocity are affine in ``u``: ``p+ = p0 + Bp u`` and
``v+ = v0 + Bv u`` (:meth:`LinearDynamics.next_maps`), which is all the barrier functions need, and
the input bounds together with the next-step velocity bounds reduce to a per-axis box on ``u``
(:meth:`LinearDynamics.control_box`).

A third robot, :class:`Unicycle` (state ``[px, py, theta]``, control ``(v, omega)``), is not linear; the
filter sees it through a transform onto the single integrator: the look-ahead point
``q = p + l [cos theta, sin theta]`` moves with ``q_dot = R(theta) diag(1, l) (v, omega)``, so the filter
certifies ``q_dot`` as a holonomic robot's velocity (:attr:`Unicycle.point_model`), at the body centre (default)
or at ``q``, with the safety radius grown by the one-step bound of the gap (:attr:`Unicycle.radius_growth`), and
the certified ``q_dot`` maps back to ``(v, omega)`` exactly (:meth:`Unicycle.to_unicycle`). The point model's box
at each step is an axis-aligned box inside the unicycle's box rotated by the current heading
(:meth:`Unicycle.point_box`, carried to the engines as the point observation's :data:`BOX_KEY` entry,
:func:`step_box`), so the executed ``(v, omega)`` is the certified control itself, never clipped (see
:class:`Unicycle`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np


class NextStateMap(NamedTuple):
    """The next state as an affine map of the control: ``p_{k+1} = p0 + Bp u``, ``v_{k+1} = v0 + Bv u``.

    Attributes:
        p0: [m], shape (2,) (or (B, 2) for a batch of states).
        Bp: [m per control unit], shape (2, 2); does not depend on the state.
        v0: [m/s], shape (2,) (or (B, 2)).
        Bv: [m/s per control unit], shape (2, 2); does not depend on the state.
    """

    p0: np.ndarray
    Bp: np.ndarray  # noqa: N815 (paper notation)
    v0: np.ndarray
    Bv: np.ndarray  # noqa: N815 (paper notation)


BOX_KEY = "control_box"
"""Observation entry of a step's own control box, shape (..., 2, 2) (rows: lower, upper corner), which replaces
the robot model's box (:func:`step_box`): the unicycle's point observation carries its heading's box
(:meth:`Unicycle.point_observation`)."""

UNICYCLE_BOXES = ("heading", "square")
"""The point model's box of :class:`Unicycle` (``Unicycle.box``): the heading's box or the rotation-invariant square."""

UNICYCLE_ANCHORS = ("lookahead", "body")
"""The position :class:`Unicycle`'s point model stands for (``Unicycle.anchor``): the look-ahead point or the body."""

MAX_LIMIT = 1000.0
"""Largest accepted ``max_accel`` [m/s^2] / ``max_speed`` [m/s] (the filter clips nominal controls far beyond it)."""


def _positive(cls: str, name: str, value: float, high: float = np.inf) -> None:
    if not (isinstance(value, (int, float)) and np.isfinite(value) and 0 < value <= high):
        raise ValueError(f"{cls}.{name} = {value!r} is not allowed; it must be a finite number in (0, {high}]")


@dataclass(frozen=True)
class LinearDynamics:
    """Common interface of the linear robot models (see the module docstring)."""

    dt: float = 0.1

    #: "acceleration" or "velocity": what the control means.
    control: str = "acceleration"

    #: the env's name of this robot model (``CrowdNavConfig.robot``).
    robot: ClassVar[str] = ""

    @property
    def action_limit(self) -> float:
        """Per-axis bound of the control in physical units: the env's action box is ``[-limit, limit]^2``."""
        raise NotImplementedError

    @property
    def A(self) -> np.ndarray:  # noqa: N802 (paper notation)
        """State matrix, shape (n, n)."""
        raise NotImplementedError

    @property
    def B(self) -> np.ndarray:  # noqa: N802 (paper notation)
        """Input matrix, shape (n, 2)."""
        raise NotImplementedError

    def state(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Model state from a position [m] and a velocity [m/s] (each shape (2,))."""
        raise NotImplementedError

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``A x + B u``."""
        return self.A @ np.asarray(x, dtype=float) + self.B @ np.asarray(u, dtype=float)

    def next_maps(self, position: np.ndarray, velocity: np.ndarray) -> NextStateMap:
        """:class:`NextStateMap` ``(p0, Bp, v0, Bv)`` with ``p_{k+1} = p0 + Bp u`` and ``v_{k+1} = v0 + Bv u``.

        Shapes (2,), (2, 2), (2,), (2, 2) (``position``, ``velocity`` may also be (B, 2); then
        ``p0``, ``v0`` are (B, 2)); units m, m/(control), m/s, m/s/(control).
        """
        raise NotImplementedError

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis bounds ``(lower, upper)`` on u, each shape (2,)."""
        raise NotImplementedError

    def brake(self, velocity: np.ndarray) -> np.ndarray:
        """The fallback "braking" control (within the box), shape (2,)."""
        raise NotImplementedError


@functools.lru_cache(maxsize=64)
def _scaled_eye(scale: float) -> np.ndarray:
    """``scale * np.eye(2)`` (read-only, built once per scale; :meth:`LinearDynamics.next_maps` returns copies)."""
    out = scale * np.eye(2)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class DoubleIntegrator(LinearDynamics):
    """Double integrator; control = acceleration [m/s^2] (see the module docstring).

    Attributes:
        dt: time step [s].
        max_accel: per-axis acceleration bound [m/s^2].
        max_speed: per-axis velocity bound at the next step [m/s].
    """

    dt: float = 0.1
    control: str = "acceleration"
    max_accel: float = 3.0
    max_speed: float = 2.0

    robot: ClassVar[str] = "double_integrator"

    def __post_init__(self) -> None:
        _positive("DoubleIntegrator", "dt", self.dt)
        for name in ("max_accel", "max_speed"):
            _positive("DoubleIntegrator", name, getattr(self, name), MAX_LIMIT)

    @property
    def action_limit(self) -> float:
        """``max_accel`` [m/s^2]."""
        return float(self.max_accel)

    @property
    def A(self) -> np.ndarray:  # noqa: N802
        """State matrix (4, 4)."""
        a = np.eye(4)
        a[0, 2] = a[1, 3] = self.dt
        return a

    @property
    def B(self) -> np.ndarray:  # noqa: N802
        """Input matrix (4, 2)."""
        return np.vstack([0.5 * self.dt**2 * np.eye(2), self.dt * np.eye(2)])

    def state(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """``[px, py, vx, vy]``."""
        return np.concatenate([np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)])

    def next_maps(self, position, velocity):  # noqa: D102 (documented in the base class)
        p = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        bp, bv = _scaled_eye(0.5 * self.dt**2).copy(), _scaled_eye(self.dt).copy()
        return NextStateMap(p + self.dt * v, bp, v.copy(), bv)

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``|u_i| <= max_accel`` and ``|v_i + dt u_i| <= max_speed``, per axis.

        If the current velocity is so far beyond ``max_speed`` that no admissible acceleration
        brings it back in one step, the box degenerates to the point of maximal braking on that
        axis (``-max_accel * sign(v_i)``).
        """
        v = np.asarray(velocity, dtype=float)
        lo = np.maximum(-self.max_accel, (-self.max_speed - v) / self.dt)
        hi = np.minimum(self.max_accel, (self.max_speed - v) / self.dt)
        empty = lo > hi
        if np.count_nonzero(empty):
            brake = -self.max_accel * np.sign(v)
            lo = np.where(empty, brake, lo)
            hi = np.where(empty, brake, hi)
        return lo, hi

    def brake(self, velocity: np.ndarray) -> np.ndarray:
        """Maximal braking toward zero velocity, ``clip(-v / dt, box)``."""
        lo, hi = self.control_box(velocity)
        return np.clip(-np.asarray(velocity, dtype=float) / self.dt, lo, hi)


@dataclass(frozen=True)
class SingleIntegrator(LinearDynamics):
    """Holonomic robot; control = velocity [m/s] (see the module docstring).

    Attributes:
        dt: time step [s].
        max_speed: per-axis velocity bound [m/s].
    """

    dt: float = 0.1
    control: str = "velocity"
    max_speed: float = 2.0

    robot: ClassVar[str] = "holonomic"

    def __post_init__(self) -> None:
        _positive("SingleIntegrator", "dt", self.dt)
        _positive("SingleIntegrator", "max_speed", self.max_speed, MAX_LIMIT)

    @property
    def action_limit(self) -> float:
        """``max_speed`` [m/s]."""
        return float(self.max_speed)

    @property
    def A(self) -> np.ndarray:  # noqa: N802
        """State matrix (2, 2)."""
        return np.eye(2)

    @property
    def B(self) -> np.ndarray:  # noqa: N802
        """Input matrix (2, 2)."""
        return self.dt * np.eye(2)

    def state(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """``[px, py]`` (the velocity is the control)."""
        return np.asarray(position, dtype=float).copy()

    def next_maps(self, position, velocity):  # noqa: D102 (documented in the base class)
        p = np.asarray(position, dtype=float)
        return NextStateMap(p.copy(), _scaled_eye(self.dt).copy(), np.zeros_like(p), _scaled_eye(1.0).copy())

    def control_box(self, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``|u_i| <= max_speed``."""
        return np.full(2, -self.max_speed), np.full(2, self.max_speed)

    def brake(self, velocity: np.ndarray) -> np.ndarray:
        """Zero velocity."""
        return np.zeros(2)


@dataclass(frozen=True)
class Unicycle:
    """The unicycle robot and its transform onto the single integrator of its look-ahead point.

    The env (``crowd_gym.robot.unicycle_step``) holds ``(v, omega)`` over the step and integrates the arc
    exactly; ``|v| <= max_speed``, ``|omega| <= max_turn_rate``.

    The filter's model: ``q = p + l e(theta)``, ``e(theta) = [cos theta, sin theta]``, has
    ``q_dot = R(theta) diag(1, l) (v, omega)`` (:meth:`to_point`; :meth:`to_unicycle` is its exact inverse),
    and the filter predicts ``q_{k+1} = q_k + dt q_dot`` (a single integrator). Over a step the true
    ``q_{k+1}`` differs from that by at most ``eps = dt^2 omega_max (v_max + l omega_max) / 2`` [m] (the arc's
    chord and the turned look-ahead arm, each bounded by the turned angle), so the body centre ``p_{k+1}``
    lies within ``l + eps`` of the predicted ``q_{k+1}``: the body disc of radius ``r`` is inside the disc of
    radius ``r + l + eps`` (:attr:`radius_growth`) around it, which is the disc the filter keeps clear
    (``anchor="lookahead"``). With ``anchor="body"`` the point model stands at the body centre ``p`` and moves
    with the same ``q_dot``: ``p_{k+1} = q_{k+1} - l e(theta_{k+1})`` differs from the predicted
    ``p_k + dt q_dot = q_k + dt q_dot - l e(theta_k)`` by at most ``eps + l dt omega_max``
    (``|e(theta_{k+1}) - e(theta_k)| <= dt |omega|``), the radius growth then (0.17 m instead of 0.98 m at the
    ``diffcvar-unicycle`` limits; the default, chosen on development configurations, sweeps/dev_unicycle_box.toml).
    The one-step certificate holds either way; the filter's multi-step checks
    (its barrier's look-ahead, the fallback and backup rollouts) extrapolate the point model, which the look-ahead
    point follows (up to ``eps`` a step) but the body only along its heading.

    Control limits: in ``q_dot`` space the unicycle's box is the rectangle ``[-v_max, v_max] x [-l omega_max,
    l omega_max]`` rotated by ``theta``; the filter's box is axis-aligned. :attr:`point_speed`
    ``S = min(v_max, l omega_max) / sqrt(2)`` gives the largest axis-aligned square inside it at every heading
    (``|v| <= S (|cos| + |sin|) <= sqrt(2) S``, likewise ``l |omega|``): the point model's own box
    (:attr:`point_model`), which the look-ahead checks of later steps (fallback and backup rollouts) keep,
    since the heading changes along them. The step's own box (:meth:`point_box`, ``box="heading"``) uses the
    heading known at the step: the largest-area axis-aligned box inside the rotated rectangle that contains
    that square (the rectangle itself at ``theta = 0, pi/2``); ``box="square"`` keeps the square. Either way
    every control of the step maps back into the unicycle's box and is executed as certified (no clip after
    the filter).

    Attributes:
        dt: time step [s].
        max_speed: bound of |v| [m/s].
        max_turn_rate: bound of |omega| [rad/s].
        lookahead: l [m] (None: ``max_speed / max_turn_rate``, the smallest l that gives ``S = v_max / sqrt(2)``).
        box: the step's point box, one of :data:`UNICYCLE_BOXES` (:meth:`point_box`).
        anchor: the point model's position, one of :data:`UNICYCLE_ANCHORS` (class docstring).
    """

    dt: float = 0.1
    max_speed: float = 2.0
    max_turn_rate: float = 3.0
    lookahead: float | None = None
    box: str = "heading"
    anchor: str = "body"

    robot: ClassVar[str] = "unicycle"
    control: ClassVar[str] = "unicycle"

    def __post_init__(self) -> None:
        _positive("Unicycle", "dt", self.dt)
        _positive("Unicycle", "max_speed", self.max_speed, MAX_LIMIT)
        _positive("Unicycle", "max_turn_rate", self.max_turn_rate, MAX_LIMIT)
        if self.lookahead is None:
            object.__setattr__(self, "lookahead", float(self.max_speed) / float(self.max_turn_rate))
        _positive("Unicycle", "lookahead", self.lookahead, 10.0)
        if self.box not in UNICYCLE_BOXES:
            raise ValueError(f"Unicycle.box = {self.box!r} is not allowed; choose one of {list(UNICYCLE_BOXES)}")
        if self.anchor not in UNICYCLE_ANCHORS:
            raise ValueError(f"Unicycle.anchor = {self.anchor!r} is not allowed; "
                             f"choose one of {list(UNICYCLE_ANCHORS)}")

    @property
    def action_limit(self) -> float:
        """``max_speed`` [m/s], the bound of the first action axis."""
        return float(self.max_speed)

    @property
    def action_high(self) -> np.ndarray:
        """The action box's upper corner ``(max_speed, max_turn_rate)`` (2,); the box is symmetric."""
        return np.array([self.max_speed, self.max_turn_rate], dtype=float)

    @property
    def point_speed(self) -> float:
        """The point model's per-axis speed bound S [m/s] (class docstring)."""
        return float(min(float(self.max_speed), float(self.lookahead) * float(self.max_turn_rate)) / np.sqrt(2.0))

    @property
    def radius_growth(self) -> float:
        """The growth [m] of the robot radius the filter keeps clear (class docstring).

        ``eps + dt l omega_max`` (``anchor="body"``) or ``l + eps``, ``eps = dt^2 omega_max (v_max + l omega_max) / 2``.
        """
        w, arm = float(self.max_turn_rate), float(self.lookahead)
        eps = 0.5 * self.dt**2 * w * (float(self.max_speed) + arm * w)
        return eps + (self.dt * arm * w if self.anchor == "body" else arm)

    @property
    def point_model(self) -> SingleIntegrator:
        """The look-ahead point's single integrator (speed bound :attr:`point_speed`)."""
        return SingleIntegrator(dt=self.dt, max_speed=self.point_speed)

    def point_box(self, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step's box ``(lower, upper)`` on ``q_dot`` [m/s] at headings (...,) [rad], each shape (..., 2).

        ``box="square"``: ``[-S, S]^2`` (:attr:`point_speed`). ``box="heading"``: the symmetric box
        ``[-X, X] x [-Y, Y]`` of largest area inside the rotated rectangle (class docstring) with ``X, Y >= S``:
        with ``c = |cos theta|``, ``s = |sin theta|``, ``a = l omega_max``, the box is inside exactly when
        ``c X + s Y <= v_max`` and ``s X + c Y <= a`` (the rectangle's corners are the box's), and the largest
        ``X Y`` is at one of the candidates below (each constraint's own optimum, their intersection, or a
        constraint meeting ``X = S`` or ``Y = S``); as the rectangle is symmetric about 0, no box inside it that
        contains the square has a larger area. The box is then shrunk by a relative ``1e-12`` so that the rounding
        of :meth:`to_unicycle` keeps its corners inside the unicycle's box to the bit (it contains the square
        shrunk by that factor).
        """
        th = np.asarray(heading, dtype=float)
        s_box = self.point_speed
        if self.box == "square":
            hi = np.full((*th.shape, 2), s_box)
            return -hi, hi
        v, a = float(self.max_speed), float(self.lookahead) * float(self.max_turn_rate)
        c, s = np.abs(np.cos(th))[..., None], np.abs(np.sin(th))[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            det = c * c - s * s
            x = np.concatenate([v / (2 * c), a / (2 * s), (v * c - a * s) / det, np.full_like(c, s_box),
                                np.minimum((v - s * s_box) / c, (a - c * s_box) / s)], axis=-1)
            y = np.concatenate([v / (2 * s), a / (2 * c), (a * c - v * s) / det,
                                np.minimum((v - c * s_box) / s, (a - s * s_box) / c), np.full_like(c, s_box)], axis=-1)
            tol = 1e-12 * max(v, a)
            ok = ((c * x + s * y <= v + tol) & (s * x + c * y <= a + tol) & (x >= s_box - tol) & (y >= s_box - tol)
                  & np.isfinite(x) & np.isfinite(y))
            area = np.where(ok, x * y, -np.inf)
        best = np.argmax(area, axis=-1)[..., None]
        hi = np.stack([np.take_along_axis(x, best, -1)[..., 0], np.take_along_axis(y, best, -1)[..., 0]], axis=-1)
        hi = np.maximum(hi, s_box) * (1.0 - 1e-12)
        return -hi, hi

    def to_point(self, heading: np.ndarray, control: np.ndarray) -> np.ndarray:
        """``q_dot = R(theta) diag(1, l) (v, omega)`` [m/s], shape (..., 2), for headings (...,) [rad]."""
        th = np.asarray(heading, dtype=float)
        u = np.asarray(control, dtype=float)
        c, s = np.cos(th), np.sin(th)
        lw = self.lookahead * u[..., 1]
        return np.stack([c * u[..., 0] - s * lw, s * u[..., 0] + c * lw], axis=-1)

    def to_unicycle(self, heading: np.ndarray, point_velocity: np.ndarray) -> np.ndarray:
        """The exact inverse of :meth:`to_point`: ``(v, omega) = diag(1, 1/l) R(theta)^T q_dot``, shape (..., 2)."""
        th = np.asarray(heading, dtype=float)
        q = np.asarray(point_velocity, dtype=float)
        c, s = np.cos(th), np.sin(th)
        return np.stack([c * q[..., 0] + s * q[..., 1], (c * q[..., 1] - s * q[..., 0]) / self.lookahead], axis=-1)

    def point_observation(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """The observation as the point model sees it (one observation or a batch with a leading axis).

        The robot row becomes ``[x, q_dot, goal, r + radius_growth]``, ``x`` the look-ahead point ``q``
        (``anchor="lookahead"``) or the body centre ``p`` (``anchor="body"``), with ``q_dot`` the point's velocity under
        the last executed ``(v, omega)`` at the current heading (``v = <(vx, vy), e(theta)>``, omega from
        ``robot_heading``), and :data:`BOX_KEY` holds the heading's box (:meth:`point_box`); every other entry is
        shared, unchanged.

        Raises:
            ValueError: the observation has no ``robot_heading`` (not a unicycle env's observation), or the
                heading entries are not finite.
        """
        if "robot_heading" not in observation:
            raise ValueError("the unicycle's filter needs observation['robot_heading'] (theta, omega) of a "
                             "CrowdNav-CVaR-v0 env made with robot='unicycle'")
        heading = np.asarray(observation["robot_heading"], dtype=float)
        robot = np.array(observation["robot"], dtype=float)
        if heading.shape[-1:] != (2,) or heading.shape[:-1] != robot.shape[:-1] or not np.all(np.isfinite(heading)):
            raise ValueError(f"observation['robot_heading'] = {heading!r} must be finite (theta, omega) per robot row")
        th = heading[..., 0]
        e = np.stack([np.cos(th), np.sin(th)], axis=-1)
        v = np.sum(robot[..., 2:4] * e, axis=-1)
        robot[..., 2:4] = self.to_point(th, np.stack([v, heading[..., 1]], axis=-1))
        if self.anchor != "body":
            robot[..., 0:2] = robot[..., 0:2] + self.lookahead * e
        robot[..., 6] = robot[..., 6] + self.radius_growth
        out = dict(observation)
        out["robot"] = robot
        out[BOX_KEY] = np.stack(self.point_box(th), axis=-2)
        return out


def step_box(box: tuple[np.ndarray, np.ndarray], observation: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A step's control box: the observation's :data:`BOX_KEY` entry where it has one, else ``box``.

    Args:
        box: the robot model's box ``(lower, upper)``, each (2,) (or (B, 2)).
        observation: one observation (the entry (2, 2)) or a batch (the entry (B, 2, 2)).
    """
    own = observation.get(BOX_KEY)
    if own is None:
        return box
    own = np.asarray(own, dtype=float)
    return own[..., 0, :].copy(), own[..., 1, :].copy()


def action_bounds(dynamics: LinearDynamics | Unicycle) -> tuple[np.ndarray, np.ndarray]:
    """The env's physical action box ``(low, high)`` of a robot model, each (2,)."""
    high = dynamics.action_high if isinstance(dynamics, Unicycle) else np.full(2, dynamics.action_limit)
    return -high, high


RobotDynamics = LinearDynamics | Unicycle
"""A robot model of ``CrowdNavConfig.robot``: a linear model, or the unicycle (through its point model)."""

ROBOT_MODELS = ("double_integrator", "holonomic", "unicycle")
"""The robot models of ``CrowdNavConfig.robot``, each with its model (:data:`RobotDynamics`)."""


def make_dynamics(env_config: Any) -> RobotDynamics:
    """Build the robot model of an env config.

    ``env_config`` is a ``crowd_gym.config.CrowdNavConfig`` (fields ``robot``, ``dt`` [s], ``max_accel``
    [m/s^2], ``max_speed`` [m/s], ``max_turn_rate`` [rad/s], and the unicycle's filter model
    ``unicycle_lookahead`` [m] (0: ``max_speed / max_turn_rate``), ``unicycle_box`` and ``unicycle_anchor``) or a
    mapping with the same keys (missing keys take the env's defaults).

    Raises:
        ValueError: ``robot`` is not one of :data:`ROBOT_MODELS`, or a limit is not a finite number > 0.
    """
    if isinstance(env_config, Mapping):
        get = env_config.get
    else:
        def get(key: str, default: Any = None) -> Any:
            return getattr(env_config, key, default)
    robot = get("robot", "double_integrator")
    dt = float(get("dt", 0.1))
    if robot == "double_integrator":
        return DoubleIntegrator(dt=dt, max_accel=float(get("max_accel", 3.0)), max_speed=float(get("max_speed", 2.0)))
    if robot == "holonomic":
        return SingleIntegrator(dt=dt, max_speed=float(get("max_speed", 2.0)))
    if robot == "unicycle":
        arm = float(get("unicycle_lookahead", 0.0))
        return Unicycle(dt=dt, max_speed=float(get("max_speed", 2.0)), max_turn_rate=float(get("max_turn_rate", 3.0)),
                        lookahead=arm if arm > 0.0 else None, box=str(get("unicycle_box", "heading")),
                        anchor=str(get("unicycle_anchor", "body")))
    raise ValueError(f"robot = {robot!r} is not allowed; choose one of {list(ROBOT_MODELS)}")


def env_config_of(env_or_config: Any) -> Any:
    """The env config behind an env (any wrapper: ``env.unwrapped.config``), or the argument itself.

    Args:
        env_or_config: a Gymnasium env (wrapped or not) whose unwrapped env has a ``config``, a
            ``CrowdNavConfig`` or a mapping with its keys.

    Raises:
        TypeError: an env without ``unwrapped.config``, or None.
    """
    if env_or_config is None:
        raise TypeError("pass the env or its config (CrowdNavConfig or a dict with 'robot', 'dt', ...), not None")
    unwrapped = getattr(env_or_config, "unwrapped", None)
    if unwrapped is None:
        return env_or_config
    config = getattr(unwrapped, "config", None)
    if config is None:
        raise TypeError(
            f"{unwrapped!r} has no 'config' attribute; the robot model is read from env.unwrapped.config "
            "(a CrowdNavConfig with fields robot, dt, max_accel, max_speed)"
        )
    return config


def dynamics_for_env(env_or_config: Any) -> RobotDynamics:
    """The robot model of an env or env config (see :func:`env_config_of` and :func:`make_dynamics`)."""
    return make_dynamics(env_config_of(env_or_config))


def check_same_robot(dynamics: RobotDynamics, expected: RobotDynamics, what: str) -> None:
    """Refuse a robot model that is not the env's.

    Args:
        dynamics: the model that is about to be used (e.g. a ready ``SafetyFilter``'s).
        expected: the env's model (:func:`dynamics_for_env`).
        what: what carries ``dynamics``, for the message.

    Raises:
        ValueError: the models differ in kind, ``dt`` or limits; the message names both.
    """
    if dynamics != expected:
        raise ValueError(
            f"{what} uses the robot model {dynamics!r} but the env's robot is {expected!r} "
            f"(robot={expected.robot!r}); build it with SafetyFilter.for_env(env, preset)"
        )
