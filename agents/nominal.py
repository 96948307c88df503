"""Go-to-goal proportional controller: the nominal input that the safety filter corrects.

Gains follow the authors' code (see docs/PROTOCOL.md): the position error e = goal - p gets a
per-axis dead band of 0.05 m; the desired velocity v_des = k_v e is norm-clipped to the per-axis
speed box's diagonal; the double integrator tracks it with a = k_a (v_des - v), norm-clipped to the
acceleration box's diagonal (the env, or the filter, clips per axis). The holonomic robot gets v_des.
The unicycle gets v_des as the velocity of its look-ahead point q = p + l [cos theta, sin theta] (the
filter's model, :class:`safety_filter.dynamics.Unicycle`), mapped to (v, omega) exactly and clipped to its
box: v = k_v <e, heading>, omega = k_v <e, normal> / l, the classic pursuit of the goal by the body centre.

Units: :meth:`GoToGoal.act` computes a physical control; a controller built with
:meth:`GoToGoal.for_env` returns it in the units of that env's action space (e.g. [-1, 1] behind
``RescaleAction``, mapped exactly by :func:`safety_filter.action_units.env_action_map`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safety_filter.action_units import ActionMap, env_action_map
from safety_filter.dynamics import Unicycle

ROBOT_MODELS = ("double_integrator", "holonomic", "unicycle")


def _norm_clip(x: np.ndarray, limit: float) -> np.ndarray:
    """Rows of ``x`` (B, 2) scaled to Euclidean norm ``limit`` where longer (each row on its own, elementwise)."""
    n = np.hypot(x[:, 0], x[:, 1])[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n <= limit, x, x * (limit / n))


class GoToGoal:
    """Nominal go-to-goal controller.

    Args:
        robot: "double_integrator" (acts with an acceleration [m/s^2]), "holonomic" (a velocity [m/s]) or
            "unicycle" ((v [m/s], omega [rad/s]); reads ``observation["robot_heading"]``).
        max_speed: per-axis speed limit [m/s] (the unicycle: |v|).
        max_accel: per-axis acceleration limit [m/s^2].
        k_v: position gain [1/s].
        k_a: velocity gain [1/s] (double integrator).
        dead_band: per-axis position dead band [m].
        action_map: the map of the env's action units (None: physical units).
        max_turn_rate: the unicycle's |omega| bound [rad/s].
        lookahead: the unicycle's look-ahead l [m] (None: the filter model's default, ``max_speed / max_turn_rate``;
            :meth:`for_env` takes the env's ``unicycle_lookahead``, the filter's l).
    """

    def __init__(
        self,
        robot: str = "double_integrator",
        max_speed: float = 2.0,
        max_accel: float = 3.0,
        k_v: float = 0.5,
        k_a: float = 2.5,
        dead_band: float = 0.05,
        action_map: ActionMap | None = None,
        max_turn_rate: float = 3.0,
        lookahead: float | None = None,
    ) -> None:
        if robot not in ROBOT_MODELS:
            raise ValueError(f"robot={robot!r} is not allowed; choose one of {list(ROBOT_MODELS)}")
        self.robot = robot
        self.v_lim = np.sqrt(2.0) * max_speed
        self.a_lim = np.sqrt(2.0) * max_accel
        self.k_v, self.k_a, self.dead_band = k_v, k_a, dead_band
        self.action_map = None if action_map is None or action_map.is_identity else action_map
        self.unicycle = (Unicycle(max_speed=max_speed, max_turn_rate=max_turn_rate, lookahead=lookahead)
                         if robot == "unicycle" else None)

    @classmethod
    def for_env(cls, env: Any) -> GoToGoal:
        """The controller for ``env``'s robot (``env.unwrapped.config``), acting in ``env``'s action units.

        Raises:
            ValueError: an action wrapper in ``env`` other than ``RescaleAction`` / ``ClipAction``.
            TypeError: an observation wrapper in ``env`` (the controller reads the raw observation).
        """
        cfg = env.unwrapped.config
        return cls(cfg.robot, cfg.max_speed, cfg.max_accel, action_map=env_action_map(env, "GoToGoal"),
                   max_turn_rate=cfg.max_turn_rate, lookahead=getattr(cfg, "unicycle_lookahead", 0.0) or None)

    def reset(self) -> None:
        """Start of an episode (the controller is stateless)."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """One observation -> action (2,) float64: physical, or in the env's units (see :meth:`for_env`).

        Not clipped per axis: the env, or the filter, clips to the action box.
        """
        return self.act_batch({key: np.asarray(value)[None] for key, value in observation.items()})[0]

    def act_batch(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """B observations (each key with a leading axis B) -> actions (B, 2), row i that of :meth:`act` alone.

        Every operation is elementwise or within a row, so a row's bits do not depend on the batch.
        """
        u = self.physical_actions(observations)
        return u if self.action_map is None else self.action_map.to_agent(u, clip=False)

    def physical_action(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The physical control (2,): acceleration [m/s^2], velocity [m/s] or the unicycle's (v, omega)."""
        return self.physical_actions({key: np.asarray(value)[None] for key, value in observation.items()})[0]

    def physical_actions(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """:meth:`physical_action` of B observations (each key with a leading axis B) -> (B, 2)."""
        r = np.asarray(observations["robot"], dtype=np.float64)
        e = r[:, 4:6] - r[:, 0:2]
        e = np.sign(e) * np.maximum(np.abs(e) - self.dead_band, 0.0)
        v_des = _norm_clip(self.k_v * e, self.v_lim)
        if self.robot == "holonomic":
            return v_des
        if self.unicycle is not None:
            headings = np.asarray(observations["robot_heading"], dtype=np.float64)[:, 0]
            high = self.unicycle.action_high
            return np.stack([np.clip(self.unicycle.to_unicycle(float(h), v), -high, high)
                             for h, v in zip(headings, v_des, strict=True)])
        return _norm_clip(self.k_a * (v_des - r[:, 2:4]), self.a_lim)
