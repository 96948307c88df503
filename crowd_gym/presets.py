"""Named env presets: published evaluation protocols as sets of ``CrowdNavConfig`` overrides.

``gym.make("CrowdNav-CVaR-v0", preset="diffcvar", **overrides)`` (or ``CrowdNavConfig.from_kwargs(preset=...)``,
or ``env.preset = "diffcvar"`` in a sweep file) starts from the preset's values; explicit overrides win.
``docs/PROTOCOL.md`` (section 5) gives the source of each value and the choices made where the source is silent.
"""

from __future__ import annotations

import math
from typing import Any

DIFFCVAR_MIXTURE = ((0.6, 0.1), (0.2, 0.2), (0.2, 0.2))
"""The DiffCVaR protocol's 3-mode Gaussian-mixture velocity noise as (weight, std [m/s]) pairs."""

DIFFCVAR_ROTATIONS = (0.0, math.atan(0.3), -math.atan(0.3))
"""Each mode's rotation of the obstacle's velocity [rad]: the nominal one, then +-atan(0.3) (about 16.7 deg)
at the same speed (the authors' lateral ratio 0.3)."""

DIFFCVAR: dict[str, Any] = {
    "arena_size": 12.0,
    "dt": 0.1,
    "time_limit": 40.0,
    "num_obstacles": 20,
    "obstacle_radii": (0.4,),
    "obstacle_speeds": (0.5, 1.5),
    "obstacle_speed_draw": "uniform",
    "obstacle_speed_cap": "norm",
    "obstacle_spawn": "outer_circle",
    "sfm_strength": 8.0,
    "sfm_range": 0.2,
    "sfm_relaxation": 1.0 / 3.0,
    "noise_mixture": DIFFCVAR_MIXTURE,
    "obstacle_noise": "velocity",
    "noise_mixture_rotations": DIFFCVAR_ROTATIONS,
    "robot": "holonomic",
    "max_speed": 1.5,
    "robot_radius": 0.3,
    "goal_tolerance": 0.3,
    "robot_spawn": "circle_random",
    "robot_goal_min_distance": 8.0,
    "sensor_range": 15.0,
}
"""DiffCVaR (arXiv 2605.21257) as the authors' public code runs it (docs/PROTOCOL.md section 5 gives each value's
source): 20 obstacles of radius 0.4 m that start on the circle of radius 6 sqrt(2) m around the 12 m workspace
and draw a new goal on it at their goal, each with a speed-norm cap from U[0.5, 1.5] m/s, social forces
(A 8, B 0.2, relaxation 1/3 s) that ignore the robot, and the 3-mode velocity noise (:data:`DIFFCVAR_MIXTURE`,
:data:`DIFFCVAR_ROTATIONS`) every 0.1 s step; the holonomic robot (|v_x|, |v_y| <= 1.5 m/s, radius 0.3 m) starts
on the radius-6 circle, its goal uniform in the workspace at least 8 m away, tolerance 0.3 m, 40 s limit; every
obstacle observed (15 m). The prediction samples are drawn from the same velocity mixture."""

PRESETS: dict[str, dict[str, Any]] = {
    "diffcvar": DIFFCVAR,
    "diffcvar-orca": {**DIFFCVAR, "obstacle_policy": "orca"},
    "diffcvar-30": {**DIFFCVAR, "num_obstacles": 30},
    "diffcvar-r0.5": {**DIFFCVAR, "obstacle_radii": (0.5,)},
    "diffcvar-unicycle": {**DIFFCVAR, "robot": "unicycle", "max_turn_rate": 1.57, "goal_tolerance": 0.6,
                          "robot_goal_min_distance": 6.0},
}
"""Every preset by name: "diffcvar" (:data:`DIFFCVAR`) and its out-of-distribution variants "diffcvar-orca"
(ORCA obstacles, single env only), "diffcvar-30" (30 obstacles) and "diffcvar-r0.5" (obstacle radius 0.5 m),
and the unicycle variant "diffcvar-unicycle": the unicycle robot, action (v, omega) with |v| <= 1.5 m/s and
|omega| <= 1.57 rad/s, goal tolerance 0.6 m, goal at least 6 m from the start (the authors' unicycle config)."""


def preset_overrides(name: Any) -> dict[str, Any]:
    """The overrides of preset ``name`` (a copy).

    Raises:
        ValueError: ``name`` is not a preset, with the valid names.
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"preset = {name!r} is not allowed; choose one of {list(PRESETS)}")
    return dict(PRESETS[name])
