"""Deadlock detection and resolution (``FilterConfig.liveness``).

A filter that freezes the robot is not a success. The rule, applied before filtering:

* **Stall.** The robot is *stalled* when, over the last ``stall_time`` [s], its distance to the goal
  decreased by less than ``stall_speed * stall_time`` (an average progress below ``stall_speed``
  [m/s]; a robot at rest is the special case of zero progress) while it is farther than
  ``stall_goal_distance`` [m] from the goal. A stall declares a deadlock. (A robot hovering around an
  obstacle that lingers on its path moves, yet makes no progress: that is the common case in dense
  crowds.)
* **Resolution.** For the next ``liveness_hold`` [s] the nominal control gets a tangential bias of
  magnitude ``liveness_bias`` [control units: m/s^2 for the double integrator, m/s for the
  holonomic robot], perpendicular to the goal direction, always on the same side (to the left of
  the goal direction), so the robot slides around the blocking obstacle instead of pressing into it.
* **Recovery** (``recovery_hold`` > 0, off by default). After a step the filter reports infeasible,
  the nominal is replaced by maximal braking for the next ``recovery_hold`` [s], so that the steps
  right after an emergency do not accelerate back into the approach that made the step infeasible.
* **The filter stays the last word.** Only the NOMINAL is changed; the biased nominal goes through
  the same constraints, certification and fallback, so the rule preserves every guarantee.

The monitor keeps a little state between calls. A new episode is recognised by :meth:`reset` or by
a jump of the robot position larger than ``max_jump`` metres between two calls (no admissible step
moves the robot that far), so a filter reused across episodes needs no explicit reset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LivenessMonitor:
    """Progress monitor of one robot (see the module docstring).

    Attributes:
        dt: time step [s].
        stall_speed: average progress toward the goal below which the robot counts as stalled [m/s].
        stall_time: window over which the progress is measured [s].
        goal_distance: no stall is counted within this distance of the goal [m].
        bias: magnitude of the tangential bias [control units].
        hold: how long the bias stays on after a deadlock [s].
        recovery: how long the nominal is replaced by braking after an infeasible step [s] (0: never;
            :meth:`notify` reports the steps' verdicts, :attr:`braking` says whether this step brakes).
        max_jump: a larger position change between calls starts a new episode [m].
    """

    dt: float
    stall_speed: float
    stall_time: float
    goal_distance: float
    bias: float
    hold: float
    recovery: float = 0.0
    max_jump: float = 1.0
    braking: bool = False
    _distances: list[float] = field(default_factory=list)
    _hold_left: float = 0.0
    _recovery_left: float = 0.0
    _last_position: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the progress history (new episode)."""
        self._distances = []
        self._hold_left = 0.0
        self._recovery_left = 0.0
        self.braking = False
        self._last_position = None

    def notify(self, feasible: bool) -> None:
        """Report this step's verdict: an infeasible step starts ``recovery`` seconds of braking."""
        if not feasible and self.recovery > 0.0:
            self._recovery_left = self.recovery

    def update(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Advance by one step; the bias to add to the nominal control, shape (2,).

        Args:
            position: robot position, shape (2,) [m].
            goal: goal position, shape (2,) [m].

        Returns:
            The bias to add to the nominal control, shape (2,).
        """
        p = np.asarray(position, dtype=float)
        if self._last_position is not None and _norm(p - self._last_position) > self.max_jump:
            self.reset()
        self._last_position = p.copy()
        self.braking = self._recovery_left > 1e-12
        if self.braking:
            self._recovery_left -= self.dt
        to_goal = np.asarray(goal, dtype=float) - p
        dist = float(_norm(to_goal))
        window = max(round(self.stall_time / self.dt), 1)
        self._distances.append(dist)
        if len(self._distances) > window + 1:
            del self._distances[0]
        full = len(self._distances) == window + 1
        progress = self._distances[0] - dist
        if full and dist > self.goal_distance and progress < self.stall_speed * self.stall_time:
            self._hold_left = self.hold
            self._distances = [dist]  # the next deadlock needs another full window
        if self._hold_left <= 1e-12 or dist <= 1e-9:
            return np.zeros(2)
        self._hold_left -= self.dt
        direction = to_goal / dist
        return self.bias * np.array([-direction[1], direction[0]])


def _norm(x: np.ndarray) -> np.floating:
    """``np.linalg.norm`` of a real 1-D vector, as it computes it (``sqrt(x . x)``), without its Python overhead."""
    return np.sqrt(x.dot(x))
