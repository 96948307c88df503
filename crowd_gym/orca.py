"""ORCA obstacles through the reference RVO2 library (optional: ``pip install crowd-cvar[orca]``).

The binding steps agents one at a time, so this policy is the one place with a per-obstacle loop.
"""

from __future__ import annotations

import numpy as np

from crowd_gym.config import CrowdNavConfig

try:
    import pyrvo
except ImportError:  # pragma: no cover - depends on the optional extra
    pyrvo = None

# ORCA parameters of CrowdNav's human policy (neighbour distance, max neighbours, time horizons).
NEIGHBOR_DIST = 10.0
MAX_NEIGHBORS = 10
TIME_HORIZON = 5.0
TIME_HORIZON_OBST = 5.0


def require_pyrvo():
    """Return the ``pyrvo`` module.

    Raises:
        ImportError: the optional RVO2 binding is not installed (the message says how to install it).
    """
    if pyrvo is None:
        raise ImportError(
            "obstacle_policy='orca' and the ORCA agent need the RVO2 binding: pip install 'crowd-cvar[orca]' "
            "(or pip install --no-deps pyrvo)"
        )
    return pyrvo


class OrcaCrowd:
    """ORCA velocities for the obstacles; the robot is an agent only when ``config.cooperative``."""

    def __init__(self, config: CrowdNavConfig, radii: np.ndarray, max_speeds: np.ndarray) -> None:
        rvo = require_pyrvo()
        self.n = len(radii)
        self.cooperative = config.cooperative
        self.sim = rvo.RVOSimulator(config.dt, NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST, 0.3, 1.0)
        # the speed cap is applied afterwards: per axis (ORCA may use the box's diagonal) or on the norm
        speeds = max_speeds if config.obstacle_speed_cap == "norm" else np.sqrt(2.0) * max_speeds
        for r, s in zip(radii, speeds, strict=True):
            self.sim.add_agent((0.0, 0.0), NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST,
                               float(r) + 0.01, float(s))
        if self.cooperative:
            self.sim.add_agent((0.0, 0.0), NEIGHBOR_DIST, MAX_NEIGHBORS, TIME_HORIZON, TIME_HORIZON_OBST,
                               config.robot_radius + 0.01, config.max_speed * np.sqrt(2.0))

    def velocities(self, pos, vel, v_pref, robot_pos, robot_vel) -> np.ndarray:
        """Run one ORCA step of ``config.dt`` and return the obstacles' new velocities.

        Args:
            pos: obstacle positions (N, 2) [m].
            vel: obstacle velocities (N, 2) [m/s].
            v_pref: obstacle preferred velocities (N, 2) [m/s].
            robot_pos: robot position (2,) [m] (used only when cooperative).
            robot_vel: robot velocity (2,) [m/s], also its preferred velocity (used only when cooperative).

        Returns:
            ORCA velocities (N, 2) [m/s] of the obstacles.
        """
        for i in range(self.n):
            self.sim.set_agent_position(i, tuple(pos[i]))
            self.sim.set_agent_velocity(i, tuple(vel[i]))
            self.sim.set_agent_pref_velocity(i, tuple(v_pref[i]))
        if self.cooperative:
            self.sim.set_agent_position(self.n, tuple(robot_pos))
            self.sim.set_agent_velocity(self.n, tuple(robot_vel))
            self.sim.set_agent_pref_velocity(self.n, tuple(robot_vel))
        self.sim.do_step()
        return np.array([self.sim.get_agent_velocity(i).to_tuple() for i in range(self.n)], dtype=float).reshape(-1, 2)
