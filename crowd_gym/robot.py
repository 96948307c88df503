"""Robot motion models as array functions. State x = [px, py, vx, vy] in the world frame (m, m/s).

``double_integrator``: the action is the acceleration a (m/s^2), clipped to |a_i| <= max_accel;
    v_{k+1} = clip(v_k + dt a, +-max_speed) and p_{k+1} = p_k + dt (v_k + v_{k+1}) / 2, which is
    the exact double integrator p + dt v + dt^2/2 a whenever the speed limit is not hit.
``holonomic``: the action is the velocity (m/s), clipped to |v_i| <= max_speed; p_{k+1} = p_k + dt v.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowd_gym.config import CrowdNavConfig


@dataclass(frozen=True)
class RobotModel:
    """Constants of the robot model.

    ``double_integrator`` (else holonomic), dt [s], per-axis ``action_limit`` (m/s^2 or m/s), per-axis
    ``max_speed`` [m/s] and disc ``radius`` [m].
    """

    double_integrator: bool
    dt: float
    action_limit: float
    max_speed: float
    radius: float

    @classmethod
    def from_config(cls, config: CrowdNavConfig) -> RobotModel:
        """Build the model from the env config (``config.robot`` picks the dynamics)."""
        di = config.robot == "double_integrator"
        return cls(di, config.dt, config.max_accel if di else config.max_speed, config.max_speed, config.robot_radius)


def robot_step(model: RobotModel, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Next states (B, 4) from states (B, 4) and validated actions (B, 2) (clipped to the action box)."""
    lim, vmax, dt = model.action_limit, model.max_speed, model.dt
    u = np.minimum(np.maximum(action, -lim), lim)
    out = state.copy()
    if model.double_integrator:
        v = state[:, 2:]
        v_next = np.minimum(np.maximum(v + dt * u, -vmax), vmax)
        out[:, :2] += 0.5 * dt * (v + v_next)
        out[:, 2:] = v_next
    else:
        out[:, :2] += dt * u
        out[:, 2:] = u
    return out
