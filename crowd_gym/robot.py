"""Robot motion models. State x = [px, py, vx, vy] in the world frame (m, m/s)."""

from __future__ import annotations

import numpy as np

from crowd_gym.config import CrowdNavConfig


class Robot:
    """Point robot with a disc footprint.

    ``double_integrator``: the action is the acceleration a (m/s^2), clipped to |a_i| <= max_accel;
        v_{k+1} = clip(v_k + dt a, +-max_speed) and p_{k+1} = p_k + dt (v_k + v_{k+1}) / 2, which is
        the exact double integrator p + dt v + dt^2/2 a whenever the speed limit is not hit.
    ``holonomic``: the action is the velocity (m/s), clipped to |v_i| <= max_speed; p_{k+1} = p_k + dt v.
    """

    def __init__(self, config: CrowdNavConfig) -> None:
        self.model = config.robot
        self.dt = config.dt
        self.radius = config.robot_radius
        self.max_speed = config.max_speed
        self.action_limit = config.max_accel if self.model == "double_integrator" else config.max_speed
        self.state = np.zeros(4)

    def reset(self, position: np.ndarray) -> None:
        self.state = np.array([position[0], position[1], 0.0, 0.0])

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]

    def step(self, action: np.ndarray) -> None:
        """Advance one step with an already validated action of shape (2,)."""
        lim, vmax, dt = self.action_limit, self.max_speed, self.dt
        u = np.minimum(np.maximum(action, -lim), lim)
        state = self.state.copy()
        if self.model == "double_integrator":
            v = state[2:]
            v_next = np.minimum(np.maximum(v + dt * u, -vmax), vmax)
            state[:2] += 0.5 * dt * (v + v_next)
            state[2:] = v_next
        else:
            state[:2] += dt * u
            state[2:] = u
        self.state = state
