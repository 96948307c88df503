"""The one configuration of :class:`crowd_gym.env.CrowdNavEnv`.

Every field has a default taken from the paper (or, where the paper is silent,
from the authors' code); ``docs/PROTOCOL.md`` lists the source of each value.
``gym.make("CrowdNav-CVaR-v0", **overrides)`` builds a :class:`CrowdNavConfig`
from the keyword arguments, so an unknown key or an out-of-range value raises a
``ValueError`` that names the field and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crowd_gym.layout import capacity
from crowd_gym.prediction import SAMPLINGS, Mixture
from crowd_gym.presets import preset_overrides

ROBOT_MODELS = ("double_integrator", "holonomic", "unicycle")
UNICYCLE_BOXES = ("heading", "square")
UNICYCLE_ANCHORS = ("lookahead", "body")
SCENARIOS = ("circle_crossing", "square_crossing")
OBSTACLE_POLICIES = ("sfm", "linear", "orca", "mixed")
COST_MODES = ("collision", "near_contact")
OBSTACLE_NOISES = ("position", "velocity")
"""``CrowdNavConfig.obstacle_noise``: what the step noise perturbs (the position [m] or the velocity [m/s])."""
OBSTACLE_SPEED_CAPS = ("axis", "norm")
OBSTACLE_SPEED_DRAWS = ("choice", "uniform")
OBSTACLE_SPAWNS = ("scenario", "outer_circle")
ROBOT_SPAWNS = ("fixed", "circle_random")
PREDICTION_SAMPLINGS = SAMPLINGS
"""``CrowdNavConfig.prediction_sampling`` values (see :data:`crowd_gym.prediction.SAMPLINGS`)."""


def _number(name: str, value: Any) -> float:
    """``value`` as a Python float, or a ValueError naming the field (bools and strings are refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} must be a real number")  # noqa: TRY004 - config errors are ValueErrors naming the field
    return float(value)


def _integer(name: str, value: Any, low: int, high: int) -> int:
    """``value`` as a Python int in [low, high] (numpy integers accepted, bools and floats refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} must be an int in [{low}, {high}]")  # noqa: TRY004 - config errors are ValueErrors naming the field
    if not low <= int(value) <= high:
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} is out of range; allowed: int in [{low}, {high}]")
    return int(value)


def _boolean(name: str, value: Any) -> bool:
    """``value`` as a Python bool; only True/False (or numpy bools) are accepted, never strings or ints."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} must be True or False")  # noqa: TRY004 - config errors are ValueErrors naming the field
    return bool(value)


def _positive_tuple(name: str, value: Any) -> tuple[float, ...]:
    """A non-empty tuple of finite numbers > 0; a scalar or a string is refused by name."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} must be a tuple of numbers, e.g. ({value!r},)")
    items = tuple(value)
    ok = bool(items) and all(
        not isinstance(v, (bool, np.bool_)) and isinstance(v, numbers.Real) and math.isfinite(v) and v > 0
        for v in items
    )
    if not ok:
        raise ValueError(f"CrowdNavConfig.{name} = {value!r}; allowed: a non-empty tuple of finite numbers > 0")
    return tuple(float(v) for v in items)


def _real(value: Any) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, numbers.Real) and math.isfinite(value)


def _mixture(name: str, value: Any) -> Mixture | None:
    """None, or a non-empty tuple of (weight > 0, std in [0, 1]) pairs whose weights sum to 1 (within 1e-6)."""
    if value is None:
        return None
    allowed = "None or a non-empty tuple of (weight > 0, std [m] in [0, 1]) pairs whose weights sum to 1"
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r}; allowed: {allowed}")
    pairs = [tuple(p) if hasattr(p, "__iter__") and not isinstance(p, (str, bytes)) else (p,) for p in value]
    ok = bool(pairs) and all(
        len(p) == 2 and _real(p[0]) and _real(p[1]) and p[0] > 0 and 0 <= p[1] <= 1 for p in pairs
    )
    if not ok or abs(sum(p[0] for p in pairs) - 1.0) > 1e-6:
        raise ValueError(f"CrowdNavConfig.{name} = {value!r}; allowed: {allowed}")
    return tuple((float(w), float(s)) for w, s in pairs)


def _angles(name: str, value: Any, modes: int) -> tuple[float, ...]:
    """A tuple of ``modes`` finite angles [rad] in [-pi, pi]; anything else is refused by name."""
    allowed = f"None or a tuple of {modes} angles [rad] in [-pi, pi], one per noise_mixture mode"
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r}; allowed: {allowed}")
    items = tuple(value)
    if len(items) != modes or not all(_real(v) and abs(v) <= math.pi for v in items):
        raise ValueError(f"CrowdNavConfig.{name} = {value!r}; allowed: {allowed}")
    return tuple(float(v) for v in items)


def _check_range(name: str, value: float, low: float, high: float, *, low_open: bool = False) -> None:
    """Raise a ValueError naming ``name`` unless ``value`` is a real number in [low, high] ((low, high] if low_open)."""
    value = _number(name, value)
    ok = (low < value if low_open else low <= value) and value <= high
    if not ok:
        left = "(" if low_open else "["
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} is out of range; allowed: {left}{low}, {high}]")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise a ValueError naming ``name`` unless ``value`` is one of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"CrowdNavConfig.{name} = {value!r} is not allowed; choose one of {list(choices)}")


@dataclass(frozen=True)
class RewardConfig:
    """CrowdNav-style reward terms (CrowdNav++ magnitudes); each is reported in ``info["reward_terms"]``.

    Per step, the reward is the sum of
      * ``success``: +success_reward when the robot reaches the goal;
      * ``collision``: collision_penalty (< 0) when the robot touches an obstacle;
      * ``discomfort``: (d_min - discomfort_dist) * discomfort_factor * dt when the smallest
        surface gap d_min [m] to any obstacle is below discomfort_dist;
      * ``progress``: progress_factor * (previous goal distance - goal distance) [m], a
        potential-based shaping term.
    """

    success_reward: float = 10.0
    collision_penalty: float = -20.0
    discomfort_dist: float = 0.25
    discomfort_factor: float = 10.0
    progress_factor: float = 2.0

    def __post_init__(self) -> None:
        _check_range("reward.collision_penalty", self.collision_penalty, -1e6, 0.0)
        _check_range("reward.success_reward", self.success_reward, 0.0, 1e6)
        _check_range("reward.discomfort_dist", self.discomfort_dist, 0.0, 5.0)
        _check_range("reward.discomfort_factor", self.discomfort_factor, 0.0, 1e6)
        _check_range("reward.progress_factor", self.progress_factor, 0.0, 1e6)
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, float(getattr(self, f.name)))


@dataclass(frozen=True)
class CrowdNavConfig:
    """Simulation protocol of CrowdNav-CVaR-v0 (units: metres, seconds, m/s, m/s^2).

    Arena and episode:
        arena_size: side of the square arena centred at the origin (12 m).
        scenario: "circle_crossing" (obstacles cross a circle to the antipodal point) or
            "square_crossing" (obstacles cross the square from one side to the other).
        robot_start_distance: the robot starts at (0, -d/2) and its goal is (0, +d/2).
        robot_spawn: "fixed" (default: the start and goal above) or "circle_random" (start at a uniform
            angle on the circle of radius arena_size / 2, goal uniform in the arena at least
            ``robot_goal_min_distance`` [m] from the start).
        robot_goal_min_distance: the "circle_random" goal's smallest distance to the start [m].
        goal_tolerance: success when the robot centre is closer than this to the goal.
        time_limit: the episode is truncated at this time [s].
    Robot:
        robot: "double_integrator" (action = acceleration), "holonomic" (action = velocity) or "unicycle"
            (action = forward speed v [m/s] and turn rate omega [rad/s], |v| <= max_speed, |omega| <= max_turn_rate).
        robot_radius, max_accel (per axis, m/s^2), max_speed (per axis, m/s; the unicycle's |v|), dt [s].
        max_turn_rate: the unicycle's |omega| bound [rad/s] (unused by the other robots).
        unicycle_lookahead, unicycle_box, unicycle_anchor: the safety filter's model of the unicycle, read by
            ``safety_filter.dynamics.make_dynamics`` (the env itself ignores them): the look-ahead l [m] of its
            look-ahead point (0: ``max_speed / max_turn_rate``), its point box, "heading" (the box of the
            current heading) or "square" (the rotation-invariant square), and the position the filter keeps
            clear, "lookahead" (the look-ahead point) or "body" (the body centre); docs/PROTOCOL.md section 5.1.
    Obstacles:
        num_obstacles: number of obstacles N (the observation is padded to N).
        obstacle_policy: "sfm" (Social Force Model), "linear" (straight to the goal) or
            "orca" (reference RVO2 library through the optional ``pyrvo`` package) or "mixed" (a mixed
            crowd: the even-indexed obstacles follow ORCA, the others the SFM; single env only).
        cooperative: if True the obstacles also avoid the robot; by default they ignore it.
        obstacle_speeds / obstacle_radii: each obstacle's maximum speed per axis and radius are
            drawn uniformly from these sets.
        obstacle_speed_draw: "choice" (default: each obstacle's maximum speed uniform from the set
            ``obstacle_speeds``) or "uniform" (one draw from U[min, max] of ``obstacle_speeds``).
        obstacle_speed_cap: "axis" (default: the maximum speed bounds each velocity component) or "norm"
            (it bounds the speed |v|; a longer velocity is scaled down to it).
        obstacle_spawn: "scenario" (default: the ``scenario``'s starts and goals, an obstacle at its goal
            turns round) or "outer_circle" (starts on the circle of radius arena_size / sqrt(2) around the
            arena, outside it, jittered by U(-1, 1) m per axis, goals antipodal; an obstacle within its
            radius + 0.1 m of its goal draws a new goal on that circle; centres are clipped to
            +-(arena_size / sqrt(2) + 2) m instead of the arena; see :mod:`crowd_gym.scenarios`).
        sfm_strength, sfm_range, sfm_relaxation: SFM repulsion A [m/s^2], range B [m] and
            relaxation time tau [s] of the goal force.
        circle_radius: radius of the circle-crossing circle.
    Uncertainty and prediction:
        noise_std: std sigma [m] of the zero-mean Gaussian position noise added to every
            obstacle's true motion each step (unused when ``noise_mixture`` is set).
        noise_mixture: None (default: the Gaussian of ``noise_std``), or a zero-mean isotropic Gaussian
            mixture as (weight, std [m]) pairs, weights summing to 1: each obstacle's step noise picks
            mode k with probability weight_k, then draws N(0, std_k^2 I); with ``prediction_std`` None
            the prediction samples are drawn from the same mixture. With ``obstacle_noise="velocity"`` the
            stds are velocity noise [m/s].
        obstacle_noise: "position" (default: the noise is added to the position, ``p + dt v + w``) or
            "velocity" (the noise perturbs the velocity each step, which the obstacle keeps: mode k rotates
            the capped commanded velocity by ``noise_mixture_rotations[k]`` and adds N(0, std_k^2 I) [m/s],
            then the speed cap applies and the obstacle moves by dt v; no noise within 2 radii of its
            goal; needs ``noise_mixture``; the prediction samples are p + dt R(angle_k) v + dt N(0, std_k^2 I)).
        noise_mixture_rotations: None (no rotation) or one angle [rad] per ``noise_mixture`` mode (velocity
            noise only).
        prediction_std: std of the prediction samples; None means "same as noise_std" (or, with
            ``noise_mixture``, "from the same mixture").
        prediction_bias: a biased predictor: the constant-velocity prediction under-estimates every
            obstacle's speed by this much [m/s] (its velocity estimate shrinks toward zero; 0: unbiased),
            in the samples and the horizon means alike; single env only.
        num_samples: L samples of each obstacle's next position in the observation.
        resample_predictions: draw the L sample offsets afresh every step; by default each
            obstacle's finite uncertainty set is drawn once per episode (paper's set W, authors' code).
        prediction_sampling: how the L offsets and their weights are drawn: "truncated" (default, the
            paper: N(0, sigma^2 I) truncated at +-3 sigma, antithetic pairs, weights 1/L) or
            "pdf_weighted" (the authors' code: untruncated i.i.d. N(0, sigma^2 I) draws weighted by their
            own density, an effective spread of sigma / sqrt(2)).
        prediction_horizon: H steps of mean predicted positions in the observation.
        sensor_range: obstacles farther than this from the robot are masked out.
    Safety cost and collisions (constrained RL, Safety-Gymnasium convention):
        cost_mode: what ``info["cost"]`` counts each step. "collision": 1.0 on a step where the
            robot overlaps an obstacle, else 0.0; "near_contact": the number of obstacles whose
            surface gap to the robot is below ``cost_distance`` (zone intrusions, collisions included).
        cost_distance: surface gap [m] of the "near_contact" zone.
        terminate_on_collision: if False a collision does not end the episode: the step is still
            flagged (``info["collision"]``), penalised and costed, and the episode goes on.

    Construction validates every field: a wrong type (a string for a bool, a scalar for a tuple,
    a float for an int), a non-finite or out-of-range value, or more obstacles than the scenario
    can place (see :func:`crowd_gym.layout.capacity`) raises a ``ValueError`` naming the field.
    numpy scalars are accepted and stored as Python numbers.
    """

    arena_size: float = 12.0
    scenario: str = "circle_crossing"
    robot_start_distance: float = 12.0
    robot_spawn: str = "fixed"
    robot_goal_min_distance: float = 8.0
    goal_tolerance: float = 0.3
    time_limit: float = 50.0
    dt: float = 0.1

    robot: str = "double_integrator"
    robot_radius: float = 0.38
    max_accel: float = 3.0
    max_speed: float = 2.0
    max_turn_rate: float = 3.0
    unicycle_lookahead: float = 0.0
    unicycle_box: str = "heading"
    unicycle_anchor: str = "body"

    num_obstacles: int = 5
    obstacle_policy: str = "sfm"
    cooperative: bool = False
    obstacle_speeds: tuple[float, ...] = (0.3, 0.6, 0.9, 1.2)
    obstacle_radii: tuple[float, ...] = (0.3, 0.4, 0.5)
    sfm_strength: float = 2.0
    sfm_range: float = 0.5
    sfm_relaxation: float = 1.0
    circle_radius: float = 4.5
    obstacle_speed_draw: str = "choice"
    obstacle_speed_cap: str = "axis"
    obstacle_spawn: str = "scenario"

    noise_std: float = 0.05
    noise_mixture: tuple[tuple[float, float], ...] | None = None
    obstacle_noise: str = "position"
    noise_mixture_rotations: tuple[float, ...] | None = None
    prediction_std: float | None = None
    prediction_bias: float = 0.0
    num_samples: int = 20
    resample_predictions: bool = False
    prediction_horizon: int = 5
    sensor_range: float = 5.0

    cost_mode: str = "collision"
    cost_distance: float = 0.25
    terminate_on_collision: bool = True

    reward: RewardConfig = field(default_factory=RewardConfig)

    prediction_sampling: str = "truncated"

    def __post_init__(self) -> None:
        self._check_floats()
        object.__setattr__(self, "noise_mixture", _mixture("noise_mixture", self.noise_mixture))
        _check_choice("scenario", self.scenario, SCENARIOS)
        _check_choice("prediction_sampling", self.prediction_sampling, PREDICTION_SAMPLINGS)
        _check_choice("robot", self.robot, ROBOT_MODELS)
        _check_choice("obstacle_policy", self.obstacle_policy, OBSTACLE_POLICIES)
        _check_choice("cost_mode", self.cost_mode, COST_MODES)
        _check_choice("obstacle_noise", self.obstacle_noise, OBSTACLE_NOISES)
        _check_choice("obstacle_speed_draw", self.obstacle_speed_draw, OBSTACLE_SPEED_DRAWS)
        _check_choice("obstacle_speed_cap", self.obstacle_speed_cap, OBSTACLE_SPEED_CAPS)
        _check_choice("obstacle_spawn", self.obstacle_spawn, OBSTACLE_SPAWNS)
        _check_choice("robot_spawn", self.robot_spawn, ROBOT_SPAWNS)
        self._check_velocity_noise()
        for name in ("cooperative", "resample_predictions", "terminate_on_collision"):
            object.__setattr__(self, name, _boolean(name, getattr(self, name)))
        object.__setattr__(self, "num_obstacles", _integer("num_obstacles", self.num_obstacles, 1, 200))
        object.__setattr__(self, "num_samples", _integer("num_samples", self.num_samples, 1, 1000))
        object.__setattr__(self, "prediction_horizon", _integer("prediction_horizon", self.prediction_horizon, 1, 100))
        object.__setattr__(self, "obstacle_speeds", _positive_tuple("obstacle_speeds", self.obstacle_speeds))
        object.__setattr__(self, "obstacle_radii", _positive_tuple("obstacle_radii", self.obstacle_radii))
        if max(self.obstacle_radii) > self.arena_size / 4:
            raise ValueError(
                f"CrowdNavConfig.obstacle_radii = {self.obstacle_radii!r}; allowed: radii <= arena_size / 4 = "
                f"{self.arena_size / 4}"
            )
        if isinstance(self.reward, dict):
            object.__setattr__(self, "reward", _build(RewardConfig, self.reward, "reward."))
        elif not isinstance(self.reward, RewardConfig):
            raise ValueError(f"CrowdNavConfig.reward = {self.reward!r} must be a RewardConfig or a dict of its fields")  # noqa: TRY004 - config errors are ValueErrors naming the field
        self._check_capacity()

    def _check_floats(self) -> None:
        """Range-check every float field and store it as a Python float."""
        _check_range("arena_size", self.arena_size, 2.0, 1000.0)
        _check_range("robot_start_distance", self.robot_start_distance, 0.5, self.arena_size * 1.5)
        _check_range("robot_goal_min_distance", self.robot_goal_min_distance, 0.0, self.arena_size * 1.5)
        _check_range("goal_tolerance", self.goal_tolerance, 0.0, 5.0, low_open=True)
        _check_range("dt", self.dt, 0.0, 1.0, low_open=True)
        _check_range("time_limit", self.time_limit, self.dt, 1e5)
        _check_range("robot_radius", self.robot_radius, 0.0, 2.0, low_open=True)
        _check_range("max_accel", self.max_accel, 0.0, 100.0, low_open=True)
        _check_range("max_speed", self.max_speed, 0.0, 20.0, low_open=True)
        _check_range("max_turn_rate", self.max_turn_rate, 0.0, 100.0, low_open=True)
        _check_range("unicycle_lookahead", self.unicycle_lookahead, 0.0, 10.0)
        _check_choice("unicycle_box", self.unicycle_box, UNICYCLE_BOXES)
        _check_choice("unicycle_anchor", self.unicycle_anchor, UNICYCLE_ANCHORS)
        _check_range("sfm_strength", self.sfm_strength, 0.0, 100.0)
        _check_range("sfm_range", self.sfm_range, 0.0, 10.0, low_open=True)
        _check_range("sfm_relaxation", self.sfm_relaxation, 0.0, 100.0, low_open=True)
        _check_range("circle_radius", self.circle_radius, 0.5, self.arena_size / 2)
        _check_range("noise_std", self.noise_std, 0.0, 1.0)
        if self.prediction_std is not None:
            _check_range("prediction_std", self.prediction_std, 0.0, 1.0)
        _check_range("prediction_bias", self.prediction_bias, 0.0, 10.0)
        _check_range("sensor_range", self.sensor_range, 0.0, 1000.0, low_open=True)
        _check_range("cost_distance", self.cost_distance, 0.0, 100.0)
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))

    def _check_velocity_noise(self) -> None:
        """The velocity noise needs a mixture; rotations need the velocity noise and one angle per mode."""
        velocity = self.obstacle_noise == "velocity"
        if velocity and self.noise_mixture is None:
            raise ValueError("CrowdNavConfig.obstacle_noise = 'velocity' needs noise_mixture (the modes' stds [m/s])")
        if velocity and self.sample_mixture is not None and self.prediction_sampling != "truncated":
            raise ValueError(f"CrowdNavConfig.prediction_sampling = {self.prediction_sampling!r}: the velocity-noise "
                             "samples are drawn 'truncated' only (or set prediction_std)")
        if self.noise_mixture_rotations is not None:
            if not velocity:
                raise ValueError(f"CrowdNavConfig.noise_mixture_rotations = {self.noise_mixture_rotations!r} needs "
                                 "obstacle_noise = 'velocity'")
            rotations = _angles("noise_mixture_rotations", self.noise_mixture_rotations, len(self.noise_mixture))
            object.__setattr__(self, "noise_mixture_rotations", rotations)

    def _check_capacity(self) -> None:
        """Refuse more obstacles than the configured scenario can place with its clearances.

        The outer circle places any number (a crowded draw keeps its first candidate, :mod:`crowd_gym.scenarios`).
        """
        if self.obstacle_spawn == "outer_circle":
            return
        largest = capacity(self, self.scenario)
        if self.num_obstacles > largest:
            raise ValueError(
                f"CrowdNavConfig.num_obstacles = {self.num_obstacles} does not fit scenario {self.scenario!r} with "
                f"obstacle_radii up to {max(self.obstacle_radii)} m in a {self.arena_size} m arena; allowed: at most "
                f"{largest} (smaller radii or a larger arena fit more)"
            )

    @property
    def sample_std(self) -> float:
        """Std [m] of the prediction samples (``prediction_std`` or, if None, ``noise_std``)."""
        return self.noise_std if self.prediction_std is None else self.prediction_std

    @property
    def sample_mixture(self) -> Mixture | None:
        """The mixture the prediction samples are drawn from: ``noise_mixture`` when ``prediction_std`` is None."""
        return self.noise_mixture if self.prediction_std is None else None

    @property
    def velocity_rotations(self) -> tuple[float, ...] | None:
        """The velocity noise's per-mode rotations [rad] (zeros without ``noise_mixture_rotations``).

        None for position noise.
        """
        if self.obstacle_noise != "velocity":
            return None
        return self.noise_mixture_rotations or (0.0,) * len(self.noise_mixture)

    @property
    def sample_rotations(self) -> tuple[float, ...] | None:
        """The prediction samples' per-mode rotations [rad] if drawn from the velocity-noise mixture, else None."""
        return self.velocity_rotations if self.sample_mixture is not None else None

    @property
    def max_steps(self) -> int:
        """Number of steps before truncation."""
        return round(self.time_limit / self.dt)

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> CrowdNavConfig:
        """Build a config from keyword overrides, rejecting unknown keys with the list of valid ones.

        ``preset=NAME`` (a :data:`crowd_gym.presets.PRESETS` name) starts from that preset's values; the
        other keyword overrides win over them.
        """
        if "preset" in kwargs:
            kwargs = {**preset_overrides(kwargs.pop("preset")), **kwargs}
        return _build(cls, kwargs, "")

    @classmethod
    def coerce(cls, config: CrowdNavConfig | dict[str, Any] | None, **overrides: Any) -> CrowdNavConfig:
        """The config an env gets from ``config=`` (None, a CrowdNavConfig or a dict of fields) plus overrides.

        An override ``preset=NAME`` applies that preset's values over ``config``; the other overrides win.
        """
        if config is None:
            base = cls()
        elif isinstance(config, cls):
            base = config
        elif isinstance(config, dict):
            base = cls.from_kwargs(**config)
        else:
            raise ValueError(f"config = {config!r} must be a CrowdNavConfig, a dict of its fields or None")
        if "preset" in overrides:
            overrides = {**preset_overrides(overrides.pop("preset")), **overrides}
        return base.replace(**overrides) if overrides else base

    def replace(self, **kwargs: Any) -> CrowdNavConfig:
        """A copy with some fields changed (validated)."""
        return _build(type(self), {**dataclasses.asdict(self), "reward": self.reward, **kwargs}, "")


_FLOAT_FIELDS = (
    "arena_size", "robot_start_distance", "goal_tolerance", "time_limit", "dt", "robot_radius", "max_accel",
    "max_speed", "max_turn_rate", "unicycle_lookahead", "sfm_strength", "sfm_range", "sfm_relaxation", "circle_radius",
    "noise_std",
    "prediction_std", "sensor_range", "cost_distance", "prediction_bias", "robot_goal_min_distance",
)


def _build(cls: type, kwargs: dict[str, Any], prefix: str) -> Any:
    """``cls(**kwargs)`` after rejecting unknown keys with the list of valid ones."""
    if not isinstance(kwargs, dict):
        raise ValueError(f"{cls.__name__} overrides must be a dict of field values, got {kwargs!r}")  # noqa: TRY004 - config errors are ValueErrors naming the field
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(kwargs) - names)
    if unknown:
        fields = [prefix + u for u in unknown]
        raise ValueError(f"unknown {cls.__name__} field(s) {fields}; valid fields: {sorted(names)}")
    return cls(**kwargs)
