"""Named env presets: published evaluation protocols as sets of ``CrowdNavConfig`` overrides.

``gym.make("CrowdNav-CVaR-v0", preset="diffcvar", **overrides)`` (or ``CrowdNavConfig.from_kwargs(preset=...)``,
or ``env.preset = "diffcvar"`` in a sweep file) starts from the preset's values; explicit overrides win.
``docs/PROTOCOL.md`` (section 5) gives the source of each value and the choices made where the source is silent.
"""

from __future__ import annotations

from typing import Any

DIFFCVAR_MIXTURE = ((0.6, 0.1), (0.2, 0.2), (0.2, 0.2))
"""The DiffCVaR protocol's 3-mode Gaussian-mixture noise as (weight, std [m]) pairs; the modes' means are
not published and are taken as zero (so the two 0.2 m modes coincide)."""

DIFFCVAR: dict[str, Any] = {
    "num_obstacles": 20,
    "obstacle_radii": (0.4,),
    "obstacle_speeds": (0.5, 0.75, 1.0, 1.25, 1.5),
    "noise_mixture": DIFFCVAR_MIXTURE,
    "robot": "holonomic",
    "max_speed": 1.5,
}
"""DiffCVaR (arXiv 2605.21257) as its project page publishes it: 20 obstacles of radius 0.4 m, obstacle speeds
0.5-1.5 m/s, the 3-mode mixture noise :data:`DIFFCVAR_MIXTURE`, robot input bounded by 1.5.

Choices where the page is silent: the speeds are the set {0.5, 0.75, 1.0, 1.25, 1.5} m/s (each obstacle's
maximum speed per axis is drawn uniformly from it); the mixture's modes are zero-mean and isotropic, their
stds are the position noise [m] added each 0.1 s step (as ``noise_std``), and the prediction samples are
drawn from the same mixture; the robot is this env's holonomic (single-integrator) robot, whose action is a
velocity bounded by 1.5 m/s per axis (a box, not a disc); arena (12 m, circle crossing, SFM obstacles that
ignore the robot), time limit (50 s), dt (0.1 s) and the rest are this env's defaults."""

PRESETS: dict[str, dict[str, Any]] = {
    "diffcvar": DIFFCVAR,
    "diffcvar-orca": {**DIFFCVAR, "obstacle_policy": "orca"},
    "diffcvar-30": {**DIFFCVAR, "num_obstacles": 30},
    "diffcvar-r0.5": {**DIFFCVAR, "obstacle_radii": (0.5,)},
    "diffcvar-unicycle": {**DIFFCVAR, "robot": "unicycle", "max_turn_rate": 3.0},
}
"""Every preset by name: "diffcvar" (:data:`DIFFCVAR`) and its out-of-distribution variants "diffcvar-orca"
(ORCA obstacles, single env only), "diffcvar-30" (30 obstacles) and "diffcvar-r0.5" (obstacle radius 0.5 m),
and the unicycle variant "diffcvar-unicycle": the unicycle robot, action (v, omega) with |v| <= 1.5 m/s (the
published bound) and |omega| <= 3 rad/s (not published; ours)."""


def preset_overrides(name: Any) -> dict[str, Any]:
    """The overrides of preset ``name`` (a copy).

    Raises:
        ValueError: ``name`` is not a preset, with the valid names.
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"preset = {name!r} is not allowed; choose one of {list(PRESETS)}")
    return dict(PRESETS[name])
