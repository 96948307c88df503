"""Robot motion models as array functions. State x = [px, py, vx, vy] in the world frame (m, m/s).

``double_integrator``: the action is the acceleration a (m/s^2), clipped to |a_i| <= max_accel;
    v_{k+1} = clip(v_k + dt a, +-max_speed) and p_{k+1} = p_k + dt (v_k + v_{k+1}) / 2, which is
    the exact double integrator p + dt v + dt^2/2 a whenever the speed limit is not hit.
``holonomic``: the action is the velocity (m/s), clipped to |v_i| <= max_speed; p_{k+1} = p_k + dt v.
``unicycle``: the action is (v, omega), forward speed [m/s] and turn rate [rad/s], clipped to |v| <= max_speed
    and |omega| <= max_turn_rate, held over the step and integrated exactly (an arc):
    theta_{k+1} = theta_k + dt omega and p_{k+1} = p_k + dt v sinc(dt omega / 2) [cos, sin](theta_k + dt omega / 2)
    (sinc(x) = sin(x) / x). The state's [vx, vy] is v [cos, sin](theta_{k+1}); the heading (wrapped to
    [-pi, pi)) and omega are kept beside it (:func:`unicycle_step`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowd_gym.config import CrowdNavConfig


@dataclass(frozen=True)
class RobotModel:
    """Constants of the robot model.

    ``kind`` (``CrowdNavConfig.robot``), dt [s], per-axis ``action_limit`` (m/s^2 or m/s; the unicycle: its
    |v| bound), per-axis ``max_speed`` [m/s], disc ``radius`` [m] and the unicycle's ``max_turn_rate`` [rad/s].
    """

    double_integrator: bool
    dt: float
    action_limit: float
    max_speed: float
    radius: float
    unicycle: bool = False
    max_turn_rate: float = 0.0

    @classmethod
    def from_config(cls, config: CrowdNavConfig) -> RobotModel:
        """Build the model from the env config (``config.robot`` picks the dynamics)."""
        di = config.robot == "double_integrator"
        return cls(di, config.dt, config.max_accel if di else config.max_speed, config.max_speed, config.robot_radius,
                   config.robot == "unicycle", config.max_turn_rate)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The action box ``(low, high)``, each (2,) in physical units."""
        if self.unicycle:
            high = np.array([self.max_speed, self.max_turn_rate])
        else:
            high = np.full(2, self.action_limit)
        return -high, high


def robot_step(model: RobotModel, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Next states (B, 4) from states (B, 4) and validated actions (B, 2) (clipped to the action box).

    Not for the unicycle (see :func:`unicycle_step`). One compiled pass (:func:`crowd_gym.kernels.robot_step`).
    """
    from crowd_gym import kernels

    out = np.empty(state.shape)
    kernels.robot_step(state, np.asarray(action, dtype=np.float64), model.double_integrator, model.action_limit,
                       model.max_speed, model.dt, out)
    return out


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles [rad] wrapped to [-pi, pi)."""
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


def unicycle_step(model: RobotModel, state: np.ndarray, heading: np.ndarray,
                  action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unicycle's exact arc step (module docstring).

    Args:
        model: constants (``max_speed`` bounds |v|, ``max_turn_rate`` |omega|).
        state: states (B, 4) [px, py, vx, vy].
        heading: headings (B,) [rad].
        action: validated actions (B, 2) (v [m/s], omega [rad/s]), clipped to the box here.

    Returns:
        The next states (B, 4), headings (B,) [rad] and the executed turn rates (B,) [rad/s].
    """
    dt = model.dt
    v = np.minimum(np.maximum(action[:, 0], -model.max_speed), model.max_speed)
    omega = np.minimum(np.maximum(action[:, 1], -model.max_turn_rate), model.max_turn_rate)
    half = 0.5 * dt * omega
    chord = dt * v * np.sinc(half / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
    mid = heading + half
    nxt = heading + 2.0 * half
    out = state.copy()
    out[:, 0] += chord * np.cos(mid)
    out[:, 1] += chord * np.sin(mid)
    out[:, 2] = v * np.cos(nxt)
    out[:, 3] = v * np.sin(nxt)
    return out, wrap_angle(nxt), omega
