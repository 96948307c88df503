"""An observation-only freeze (deadlock) detector: too little progress toward the goal for too long.

The detector reads the robot's position and goal from the observation alone (never the filter's
internals), so it judges every method alike. After each step it takes the robot's distance to its goal
d_t [m]; the robot is *frozen* at step t when, over the last :data:`FREEZE_WINDOW` seconds (W steps),

    (d_{t-W} - d_t) / (W dt) < FREEZE_PROGRESS   and   d_t > FREEZE_GOAL_DISTANCE,

i.e. its average progress toward the goal stayed below 0.05 m/s for 2 s while it was farther than 0.5 m
from the goal (standing still, dithering in place or circling all count; moving away counts as no
progress). A *freeze event* is a maximal run of frozen steps; ``frozen_time`` is the time spent in such
runs, from each detection (so the 2 s window that detects a freeze is not included) to its end. The
first W steps of an episode cannot be frozen (no window yet).

This differs from the speed-based ``deadlocks`` of :class:`crowd_bench.runner.EpisodeTally` (speed below
0.05 m/s for more than 2 s), which misses a robot that moves without getting closer.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

FREEZE_PROGRESS = 0.05
"""Average progress toward the goal [m/s] below which the robot makes no headway."""
FREEZE_WINDOW = 2.0
"""Length [s] of the window the progress is averaged over."""
FREEZE_GOAL_DISTANCE = 0.5
"""Distance [m] from the goal within which slow progress is not a freeze (the robot is arriving)."""


def goal_distance(robot: np.ndarray) -> float:
    """Distance [m] from the robot to its goal, from an observation's robot row (px, py, vx, vy, gx, gy, r)."""
    row = np.asarray(robot, float)
    return float(np.hypot(row[0] - row[4], row[1] - row[5]))


@dataclass
class FreezeDetector:
    """Freeze events and frozen time of one episode (see the module docstring).

    Args:
        dt: env time step [s].
    """

    dt: float
    distances: deque = field(init=False)
    frozen: bool = False
    events: int = 0
    frozen_steps: int = 0

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"FreezeDetector.dt = {self.dt!r} is not allowed; it must be > 0 [s]")
        self._window = max(1, int(round(FREEZE_WINDOW / self.dt)))
        self._span = self._window * self.dt
        self.distances = deque(maxlen=self._window + 1)

    @property
    def window(self) -> int:
        """Steps in the progress window (at least one)."""
        return self._window

    @property
    def frozen_time(self) -> float:
        """Time spent frozen so far [s]."""
        return self.frozen_steps * self.dt

    def update(self, distance: float) -> bool:
        """Take the goal distance [m] after a step; returns whether the robot is frozen at that step."""
        self.distances.append(float(distance))
        full = len(self.distances) == self._window + 1
        progress = (self.distances[0] - distance) / self._span if full else np.inf
        frozen = bool(full and progress < FREEZE_PROGRESS and distance > FREEZE_GOAL_DISTANCE)
        self.events += frozen and not self.frozen
        self.frozen_steps += frozen
        self.frozen = frozen
        return frozen
