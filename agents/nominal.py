"""Go-to-goal proportional controller: the nominal input that the safety filter corrects.

Gains follow the authors' code (see docs/PROTOCOL.md): the position error e = goal - p gets a
per-axis dead band of 0.05 m; the desired velocity v_des = k_v e is norm-clipped to the per-axis
speed box's diagonal; the double integrator tracks it with a = k_a (v_des - v), norm-clipped to the
acceleration box's diagonal (the env, or the filter, clips per axis). The holonomic robot gets v_des.
"""

from __future__ import annotations

import numpy as np


def _norm_clip(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.hypot(x[0], x[1]))
    return x if n <= limit else x * (limit / n)


class GoToGoal:
    """Nominal controller. Args: robot model, per-axis speed [m/s] and acceleration [m/s^2] limits, gains."""

    def __init__(
        self,
        robot: str = "double_integrator",
        max_speed: float = 2.0,
        max_accel: float = 3.0,
        k_v: float = 0.5,
        k_a: float = 2.5,
        dead_band: float = 0.05,
    ) -> None:
        if robot not in ("double_integrator", "holonomic"):
            raise ValueError(f"robot={robot!r} is not allowed; choose 'double_integrator' or 'holonomic'")
        self.robot = robot
        self.v_lim = np.sqrt(2.0) * max_speed
        self.a_lim = np.sqrt(2.0) * max_accel
        self.k_v, self.k_a, self.dead_band = k_v, k_a, dead_band

    @classmethod
    def for_env(cls, env) -> "GoToGoal":
        cfg = env.unwrapped.config
        return cls(cfg.robot, cfg.max_speed, cfg.max_accel)

    def reset(self) -> None:
        pass

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        r = np.asarray(observation["robot"], dtype=np.float64)
        e = r[4:6] - r[0:2]
        e = np.sign(e) * np.maximum(np.abs(e) - self.dead_band, 0.0)
        v_des = _norm_clip(self.k_v * e, self.v_lim)
        if self.robot == "holonomic":
            return v_des
        return _norm_clip(self.k_a * (v_des - r[2:4]), self.a_lim)
