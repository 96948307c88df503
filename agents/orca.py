"""ORCA as a robot policy (holonomic, as in the paper) through the reference RVO2 library (pyrvo).

Each step builds an RVO2 simulation of the robot and the obstacles in sensor range (observed
positions and velocities), gives the robot a preferred velocity towards the goal and returns the
collision-free velocity ORCA picks for it. Obstacles keep their observed velocity as preferred one.
A unicycle robot (``robot="unicycle"``) takes ORCA's velocity as the velocity of its look-ahead point and
executes it as (v, omega) (:meth:`safety_filter.dynamics.Unicycle.to_unicycle`, clipped to its box), as
the go-to-goal controller does.
"""

from __future__ import annotations

import numpy as np

from crowd_gym.orca import MAX_NEIGHBORS, NEIGHBOR_DIST, TIME_HORIZON, TIME_HORIZON_OBST, require_pyrvo
from safety_filter.dynamics import Unicycle

SAFETY_SPACE = 0.05  # m added to the robot radius, as CrowdNav's ORCA baseline does with its safety space


class OrcaPolicy:
    """ORCA robot.

    Args: max_speed per axis [m/s] (the speed norm is capped at max_speed); ``unicycle``: the unicycle model
    whose (v, omega) executes ORCA's velocity (None: a holonomic robot, acting with it).
    """

    def __init__(self, max_speed: float = 2.0, time_horizon: float = TIME_HORIZON, dt: float = 0.1,
                 unicycle: Unicycle | None = None) -> None:
        self.rvo = require_pyrvo()
        self.max_speed = max_speed
        self.time_horizon = time_horizon
        self.dt = dt
        self.unicycle = unicycle

    @classmethod
    def for_env(cls, env) -> OrcaPolicy:
        """Build the policy from a holonomic or unicycle CrowdNav-CVaR-v0 env's config (max_speed [m/s], dt [s])."""
        cfg = env.unwrapped.config
        if cfg.robot not in ("holonomic", "unicycle"):
            raise ValueError("OrcaPolicy outputs velocities: make the env with robot='holonomic' (or 'unicycle')")
        unicycle = None
        if cfg.robot == "unicycle":
            unicycle = Unicycle(dt=cfg.dt, max_speed=cfg.max_speed, max_turn_rate=cfg.max_turn_rate)
        return cls(cfg.max_speed, dt=cfg.dt, unicycle=unicycle)

    def reset(self) -> None:
        """Do nothing: ORCA keeps no state between steps."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Return ORCA's collision-free robot velocity (2,) [m/s], each axis clipped to max_speed.

        A unicycle: that velocity as its (v, omega), clipped to its box.
        """
        r = np.asarray(observation["robot"], dtype=np.float64)
        mask = observation["obstacle_mask"].astype(bool)
        obst = np.asarray(observation["obstacles"], dtype=np.float64)[mask]
        sim = self.rvo.RVOSimulator(self.dt, NEIGHBOR_DIST, MAX_NEIGHBORS, self.time_horizon, TIME_HORIZON_OBST,
                                    0.3, self.max_speed)
        sim.add_agent(tuple(r[0:2]), NEIGHBOR_DIST, MAX_NEIGHBORS, self.time_horizon, TIME_HORIZON_OBST,
                      float(r[6]) + SAFETY_SPACE, self.max_speed, tuple(r[2:4]))
        for px, py, vx, vy, rad in obst:
            sim.add_agent((px, py), NEIGHBOR_DIST, MAX_NEIGHBORS, self.time_horizon, TIME_HORIZON_OBST,
                          float(rad) + 0.01, float(np.hypot(vx, vy)) + 1e-3, (vx, vy))
            sim.set_agent_pref_velocity(sim.get_num_agents() - 1, (vx, vy))
        offset = r[4:6] - r[0:2]
        dist = float(np.hypot(*offset))
        pref = offset * (min(self.max_speed, dist / self.dt) / max(dist, 1e-9))
        sim.set_agent_pref_velocity(0, tuple(pref))
        sim.do_step()
        v = np.clip(np.array(sim.get_agent_velocity(0).to_tuple()), -self.max_speed, self.max_speed)
        if self.unicycle is None:
            return v
        high = self.unicycle.action_high
        return np.clip(self.unicycle.to_unicycle(float(observation["robot_heading"][0]), v), -high, high)
