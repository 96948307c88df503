"""API correctness of the filter and its wrappers: action units, robot model, Gymnasium conventions and
bad input (each test is a regression test of a path that once did the wrong thing silently)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import (
    ClipAction,
    FlattenObservation,
    RescaleAction,
    StickyAction,
    TransformAction,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import (
    PRESETS,
    FilterConfig,
    FilteredPolicy,
    SafetyFilter,
    SafetyFilterWrapper,
    make_config,
)
from safety_filter.action_units import ActionMap, env_action_map
from safety_filter.dynamics import DoubleIntegrator, SingleIntegrator
from safety_filter.synthetic import random_observation

ENV_ID = "CrowdNav-CVaR-v0"
pytestmark = pytest.mark.filterwarnings("ignore:.*precision lowered by casting:UserWarning")  # RescaleAction(-1.0, 1.0)


class Recorder(gym.Wrapper):
    """Records every action that reaches the wrapped env and the acceleration the robot executed with it."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.accelerations: list[np.ndarray] = []

    def _velocity(self) -> np.ndarray:
        return self.env.unwrapped.ground_truth()["robot_state"][2:4]

    def step(self, action):
        v0 = self._velocity()
        self.actions.append(np.array(action, copy=True))
        out = self.env.step(action)
        v1 = self._velocity()
        self.accelerations.append((v1 - v0) / self.env.unwrapped.config.dt)
        return out


def _base(**kwargs) -> Recorder:
    return Recorder(gym.make(ENV_ID, **{"num_obstacles": 8, **kwargs}))


# ----------------------------------------------------------------------------- item 1: action units
ORDERS = {
    "filter(env)": lambda base: SafetyFilterWrapper(base, "Proposed"),
    "filter(RescaleAction(env))": lambda base: SafetyFilterWrapper(RescaleAction(base, -1.0, 1.0), "Proposed"),
    "RescaleAction(filter(env))": lambda base: RescaleAction(SafetyFilterWrapper(base, "Proposed"), -1.0, 1.0),
    "filter(ClipAction(RescaleAction(env)))": lambda base: SafetyFilterWrapper(
        ClipAction(RescaleAction(base, np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32))),
        "Proposed"),
}


@pytest.mark.parametrize("order", list(ORDERS))
def test_the_robot_executes_the_certified_control_in_every_wrapper_order(order):
    """Over seeded episodes, the acceleration the robot executes (velocity change / dt in the unwrapped
    env) is the certified ``u_safe`` on every step, whatever RescaleAction/ClipAction sit around the filter."""
    base = _base()
    env = ORDERS[order](base)
    rng = np.random.default_rng(1)
    u_safe = []
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(60):
            action = rng.uniform(-1.5, 1.5, 2).astype(np.float32)
            _, _, terminated, truncated, info = env.step(action)
            u_safe.append(info["safety_filter"]["u_safe"])
            if terminated or truncated:
                break
    applied = np.array(base.accelerations)
    np.testing.assert_allclose(applied, np.array(u_safe), atol=1e-5)
    assert np.max(np.abs(applied)) > 1.0  # the actions were not trivially small


def test_nominal_action_in_rescaled_units_is_read_as_the_physical_control_it_stands_for():
    """Behind RescaleAction(-1, 1) an action a stands for 3 a m/s^2: that is the filter's nominal."""
    env = SafetyFilterWrapper(RescaleAction(gym.make(ENV_ID, num_obstacles=3), -1.0, 1.0), "Proposed")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, -0.25], np.float32))
    np.testing.assert_allclose(info["safety_filter"]["u_nominal"], [1.5, -0.75])


@pytest.mark.parametrize(
    "make_inner",
    [
        lambda e: TransformAction(e, lambda a: 0.5 * a, None),
        lambda e: StickyAction(e, repeat_action_probability=0.5),
    ],
    ids=["TransformAction", "StickyAction"],
)
def test_an_action_wrapper_without_known_inverse_below_the_filter_is_refused(make_inner):
    """Other action wrappers below the filter raise, naming the right order."""
    with pytest.raises(ValueError, match=r"RescaleAction\(SafetyFilterWrapper\(env, preset\), -1, 1\)"):
        SafetyFilterWrapper(make_inner(gym.make(ENV_ID)), "Proposed")


def test_action_map_round_trips_and_composes_rescale_and_clip():
    """to_agent inverts to_physical inside the box; RescaleAction over ClipAction over RescaleAction composes."""
    base = gym.make(ENV_ID, robot="holonomic", max_speed=1.5)
    inner = RescaleAction(base, np.array([0.0, -2.0], np.float32), np.array([1.0, 2.0], np.float32))
    amap = env_action_map(inner)
    np.testing.assert_allclose(amap.physical_low, [-1.5, -1.5])
    np.testing.assert_allclose(amap.physical_high, [1.5, 1.5])
    u = np.array([0.3, -1.2])
    np.testing.assert_allclose(amap.to_physical(amap.to_agent(u)), u, atol=1e-6)
    np.testing.assert_allclose(inner.action(amap.to_agent(u)), u, atol=1e-6)  # what RescaleAction sends down
    clipped = env_action_map(ClipAction(inner))
    np.testing.assert_allclose(clipped.to_agent(np.array([9.0, -9.0])), [1.0, -2.0])
    with pytest.raises(ValueError, match="scale > 0"):
        ActionMap(np.zeros(2), np.ones(2), np.array([1.0, -1.0]), np.zeros(2))


@pytest.mark.parametrize("offset", [0.0, -0.0, 0.25])
def test_a_unit_scale_action_map_is_the_affine_formula_to_the_bit(offset):
    """Scale 1 skips the multiplication and the division: the same bytes as ``offset + scale a`` and its inverse."""
    amap = ActionMap(np.full(2, -2.0), np.full(2, 2.0), np.ones(2), np.full(2, offset))
    values = np.array([[0.0, -0.0], [1e-300, -3.5], [np.inf, np.nan], [7.25, -1.0 / 3.0]])
    for a in (values, values[1], values.astype(np.float32)):
        a64 = np.asarray(a, dtype=float)
        assert amap.to_physical(a).tobytes() == (amap.offset + amap.scale * a64).tobytes()
        assert amap.to_agent(a, clip=False).tobytes() == ((a64 - amap.offset) / amap.scale).tobytes()
        full = np.minimum(np.maximum((a64 - amap.offset) / amap.scale, amap.low), amap.high).astype(np.float32)
        assert amap.to_agent(a).tobytes() == full.tobytes()


class _ConstantModel:
    """A stand-in for an SB3 model: an action space and a predict() that always pushes to +x."""

    def __init__(self, space: gym.spaces.Box, action: np.ndarray, metadata: dict | None = None) -> None:
        self.action_space = space
        self.action = np.asarray(action, space.dtype)
        if metadata is not None:
            self.metadata = metadata

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        n = np.shape(obs["robot"])[0] if np.ndim(obs["robot"]) == 2 else None
        return (np.tile(self.action, (n, 1)) if n is not None else self.action.copy()), state


def test_evaluate_policy_steps_the_env_with_the_certified_control():
    """``evaluate_policy(FilteredPolicy(model, ...), env)`` with a tiny SB3 PPO acting in [-1, 1] on
    RescaleAction(env): every action that reaches the unwrapped env is the certified u_safe."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    base = _base(num_obstacles=6, time_limit=4.0)
    env = RescaleAction(base, -1.0, 1.0)
    model = PPO("MultiInputPolicy", RescaleAction(gym.make(ENV_ID, num_obstacles=6), -1.0, 1.0),
                policy_kwargs={"net_arch": [8]}, n_steps=16, batch_size=16, seed=0, device="cpu")
    policy = FilteredPolicy(model, "Proposed", env)
    certified = []

    def on_step(local_vars, _globals):
        certified.append(policy.last_infos[0].u_safe.copy())

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "not wrapped with a Monitor"
        evaluate_policy(policy, env, n_eval_episodes=2, deterministic=True, callback=on_step)
    assert len(certified) == len(base.actions) > 5
    np.testing.assert_allclose(np.array(base.actions), np.array(certified), atol=1e-5)
    np.testing.assert_allclose(np.array(base.accelerations), np.array(certified), atol=1e-5)


def test_filtered_policy_returns_the_model_units_of_any_box():
    """A model acting in [0, 10] x [-1, 1] on a holonomic robot (2 m/s): predict() answers in that box."""
    space = gym.spaces.Box(np.array([0.0, -1.0], np.float32), np.array([10.0, 1.0], np.float32))
    obs = random_observation(np.random.default_rng(3), 5, 3)
    policy = FilteredPolicy(_ConstantModel(space, [7.5, 0.5]), "Proposed", {"robot": "holonomic"})
    action, _ = policy.predict(obs)
    info = policy.last_infos[0]
    np.testing.assert_allclose(info.u_nominal, [1.0, 1.0])  # 7.5 in [0, 10] -> 1 m/s in [-2, 2]
    assert space.contains(action)
    np.testing.assert_allclose(policy.action_map.to_physical(action), info.u_safe, atol=1e-6)


# ----------------------------------------------------------------------------- item 2: robot model
def test_for_env_builds_the_robot_model_of_the_env():
    """SafetyFilter.for_env reads the env's robot, dt and limits (through any wrapper) or a config."""
    env = RescaleAction(gym.make(ENV_ID, robot="holonomic", max_speed=1.2, dt=0.05), -1.0, 1.0)
    sf = SafetyFilter.for_env(env, "CBF(Cone)", gamma=0.2)
    assert sf.dynamics == SingleIntegrator(dt=0.05, max_speed=1.2)
    assert sf.config == PRESETS["CBF(Cone)"].replace(gamma=0.2)
    assert SafetyFilter.for_env(env.unwrapped.config).dynamics == sf.dynamics
    assert SafetyFilter.for_env(gym.make(ENV_ID)).dynamics == DoubleIntegrator()


@pytest.mark.parametrize(
    "env_kwargs, dynamics",
    [({"robot": "holonomic"}, DoubleIntegrator()), ({}, SingleIntegrator()), ({"dt": 0.05}, DoubleIntegrator())],
    ids=["holonomic env, double integrator filter", "double integrator env, holonomic filter", "other dt"],
)
def test_a_ready_filter_for_another_robot_is_refused(env_kwargs, dynamics):
    """SafetyFilterWrapper and FilteredPolicy refuse a SafetyFilter whose robot model is not the env's."""
    env = gym.make(ENV_ID, **env_kwargs)
    with pytest.raises(ValueError, match="SafetyFilter.for_env"):
        SafetyFilterWrapper(env, SafetyFilter("Proposed", dynamics))
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    with pytest.raises(ValueError, match="robot model"):
        FilteredPolicy(_ConstantModel(space, [0.0, 0.0]), SafetyFilter("Proposed", dynamics), env)
    assert SafetyFilterWrapper(env, SafetyFilter.for_env(env)).safety_filter.dynamics.dt == env.unwrapped.config.dt


def test_filtered_policy_refuses_a_model_trained_for_another_robot():
    """A model whose metadata names the double integrator cannot run a holonomic robot."""
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    model = _ConstantModel(space, [0.0, 0.0], metadata={"env": {"robot": "double_integrator"}})
    with pytest.raises(ValueError, match="trained for robot='double_integrator'"):
        FilteredPolicy(model, "Proposed", gym.make(ENV_ID, robot="holonomic"))
    FilteredPolicy(model, "Proposed", gym.make(ENV_ID))


def test_go_to_goal_acts_in_the_units_of_its_env():
    """GoToGoal.for_env on RescaleAction(filter(env)) gives the same physical nominal as on the plain env."""
    plain = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=4), "Proposed")
    scaled = RescaleAction(SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=4), "Proposed"), -1.0, 1.0)
    nominal = {}
    for name, env in (("plain", plain), ("scaled", scaled)):
        obs, _ = env.reset(seed=4)
        ctrl = GoToGoal.for_env(env)
        trace = []
        for _ in range(10):
            obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
            trace.append(info["safety_filter"]["u_nominal"])
            if terminated or truncated:
                break
        nominal[name] = np.array(trace)
    np.testing.assert_allclose(nominal["scaled"], nominal["plain"], atol=1e-6)
    assert np.max(np.abs(nominal["plain"])) > 1.0


@pytest.fixture(scope="module")
def shipped():
    pytest.importorskip("stable_baselines3")
    from agents import rl

    return rl


def test_load_policy_refuses_weights_for_another_robot(shipped):
    """The shipped double-integrator weights are refused on a holonomic env, accepted on their own."""
    with pytest.raises(ValueError, match="trained for robot='double_integrator'"):
        shipped.load_policy("crowdnav", env=gym.make(ENV_ID, robot="holonomic"))
    with pytest.raises(ValueError, match="holonomic"):
        shipped.load_policy("crowdnav", env={"robot": "holonomic"})
    policy = shipped.load_policy("crowdnav", env=gym.make(ENV_ID, num_obstacles=12))  # N may differ
    assert policy.metadata["env"]["robot"] == "double_integrator"


def test_load_policy_refuses_another_observation_layout(shipped):
    """CrowdNav++ reads a 5-step prediction horizon: an env with 3 steps is refused, naming the key."""
    with pytest.raises(ValueError, match="predicted_positions"):
        shipped.load_policy("crowdnav++", env=gym.make(ENV_ID, prediction_horizon=3))


def test_load_policy_with_an_env_needs_the_robot_in_the_metadata(shipped, tmp_path):
    """Weights without a metadata robot cannot be checked against an env: a clear error."""
    (tmp_path / "bare.zip").write_bytes((shipped.weights_dir() / "crowdnav.zip").read_bytes())
    with pytest.raises(ValueError, match="env.robot"):
        shipped.load_policy(tmp_path / "bare.zip", action_limit=3.0, env=gym.make(ENV_ID))


# ----------------------------------------------------------------------------- item 3: conventions
def test_check_env_passes_on_the_filtered_env():
    """gymnasium's check_env passes with the default reproducible infos (no wall time, rows not in range 0)."""
    from gymnasium.utils.env_checker import check_env

    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=6), "Proposed")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "different from the unwrapped version", "symmetric and normalized"
        check_env(env, skip_render_check=True)
    _, _, _, _, info = env.step(env.action_space.sample())
    sf = info["safety_filter"]
    assert np.all(np.isfinite(sf["h_k"])) and np.all(sf["h_k"][~sf["in_range"]] == 0.0)


def test_nan_fill_marks_rows_out_of_range():
    """With fill_value=nan, rows not in range are NaN (and in_range is False there)."""
    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=6, sensor_range=1.0), "Proposed", fill_value=np.nan)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    sf = info["safety_filter"]
    assert not np.all(sf["in_range"])
    assert np.all(np.isnan(sf["h_k"][~sf["in_range"]])) and np.all(np.isnan(sf["levels"][~sf["in_range"]]))


def test_a_flattened_observation_under_the_filter_is_a_clear_error():
    """FlattenObservation below the filter: TypeError naming the Dict keys and the right order."""
    with pytest.raises(TypeError, match=r"'robot', 'obstacles'.*FlattenObservation\(SafetyFilterWrapper"):
        SafetyFilterWrapper(FlattenObservation(gym.make(ENV_ID)), "Proposed")


def test_an_observation_wrapper_under_the_filter_is_refused_even_if_it_keeps_the_dict():
    """TransformObservation could change units unseen (same Dict space): refused, naming the right order."""
    from gymnasium.wrappers import TransformObservation

    inner = gym.make(ENV_ID)
    with pytest.raises(TypeError, match=r"TransformObservation\(SafetyFilterWrapper\(env, preset\)\)"):
        SafetyFilterWrapper(TransformObservation(inner, lambda o: o, inner.observation_space), "Proposed")


def test_a_non_dict_observation_space_is_a_clear_error():
    """An env whose observation is a Box (no observation wrapper involved) is refused by name."""
    class BoxObs(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (10,))
        action_space = gym.spaces.Box(-1.0, 1.0, (2,))

    with pytest.raises(TypeError, match="Dict observation"):
        SafetyFilterWrapper(BoxObs(), "Proposed")


# ----------------------------------------------------------------------------- item 4: bad input
@pytest.fixture()
def obs():
    return random_observation(np.random.default_rng(7), 6, 4)


@pytest.mark.parametrize("bad", [np.zeros(30), [1.0, 2.0], "robot", None], ids=["array", "list", "str", "None"])
def test_a_non_mapping_observation_is_a_clear_error(bad):
    """A ValueError (and TypeError) that names the expected keys, not an IndexError from inside."""
    sf = SafetyFilter("Proposed")
    with pytest.raises(ValueError, match="must be a mapping with keys"):
        sf.filter(bad, np.zeros(2))
    with pytest.raises(TypeError):
        sf.filter(bad, np.zeros(2))


@pytest.mark.parametrize("radius", [0.0, -0.3])
def test_non_positive_radii_are_refused(obs, radius):
    """The robot radius and every in-range obstacle radius must be > 0; the message names the key."""
    sf = SafetyFilter("Proposed")
    robot = dict(obs, robot=obs["robot"].copy())
    robot["robot"][6] = radius
    with pytest.raises(ValueError, match=r"observation\['robot'\]\[6\]"):
        sf.filter(robot, np.zeros(2))
    obstacles = dict(obs, obstacles=obs["obstacles"].copy())
    obstacles["obstacles"][int(np.flatnonzero(obs["obstacle_mask"])[0]), 4] = radius
    with pytest.raises(ValueError, match=r"observation\['obstacles'\]\[:, 4\]"):
        sf.filter(obstacles, np.zeros(2))


def test_masked_rows_may_hold_zero_radii(obs):
    """The env writes zeros in rows that are out of range: those are not checked."""
    masked = {k: np.asarray(v).copy() for k, v in obs.items()}
    masked["obstacle_mask"][0] = 0
    masked["obstacles"][0] = 0.0
    u, info = SafetyFilter("Proposed").filter(masked, np.zeros(2))
    assert not info.in_range[0] and np.all(np.isfinite(u))


@pytest.mark.parametrize("value", [0.5, 2, -1])
def test_a_mask_that_is_not_zero_or_one_is_refused(obs, value):
    """obstacle_mask must hold 0/1; 0.5 would silently count as out of range."""
    bad = dict(obs, obstacle_mask=np.asarray(obs["obstacle_mask"], dtype=float).copy())
    bad["obstacle_mask"][1] = value
    with pytest.raises(ValueError, match="obstacle_mask"):
        SafetyFilter("Proposed").filter(bad, np.zeros(2))


@pytest.mark.parametrize(
    "preset, solver",
    [("Proposed", "exact"), ("CVaR(Dist) beta=0.99", "exact"), ("RCBF(Cone)", "exact"), ("Proposed", "clarabel")],
)
@pytest.mark.parametrize("magnitude", [1e155, 1e200, 1.7e308])
def test_huge_nominal_controls_give_a_finite_in_box_action(obs, preset, solver, magnitude):
    """Nominal controls up to the float64 maximum: a finite in-box action and finite FilterInfo when feasible
    (once an OverflowError from the exact solver's projection)."""
    if solver not in __import__("safety_filter").available_solvers():
        pytest.skip(f"{solver} is not installed")
    sf = SafetyFilter(preset, solver=solver)
    lo, hi = sf.dynamics.control_box(obs["robot"][2:4].astype(float))
    for direction in ([1.0, -0.3], [-1.0, -1.0], [0.2, 1.0]):
        u, info = sf.filter(obs, magnitude * np.array(direction))
        assert np.all(np.isfinite(u)) and np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        assert np.all(np.isfinite(info.u_nominal))
        if info.feasible:
            rows = info.in_range
            for arr in (info.h_k, info.cvar, info.levels, info.r_safe):
                assert np.all(np.isfinite(arr[rows]))


def test_robot_limits_beyond_the_nominal_bound_are_refused():
    """The filter clips nominal controls to +-1e4 per axis, so the robot models accept limits up to 1e3."""
    with pytest.raises(ValueError, match=r"DoubleIntegrator.max_accel = 2000.0 .* \(0, 1000.0\]"):
        DoubleIntegrator(max_accel=2000.0)
    with pytest.raises(ValueError, match="SingleIntegrator.max_speed"):
        SingleIntegrator(max_speed=0.0)
    assert DoubleIntegrator(max_accel=1000.0, max_speed=1000.0).action_limit == 1000.0


# ----------------------------------------------------------------------------- item 5: solver name
def test_an_unknown_solver_is_refused_at_construction_naming_the_available_ones():
    """FilterConfig(solver=...) checks the name against safety_filter.available_solvers()."""
    from safety_filter import available_solvers

    for make in (lambda: FilterConfig(solver="nope"), lambda: make_config("Proposed", solver="nope"),
                 lambda: SafetyFilterWrapper(gym.make(ENV_ID), "Proposed", solver="nope")):
        with pytest.raises(ValueError, match=r"FilterConfig.solver = 'nope'.*'exact'") as err:
            make()
        assert all(name in str(err.value) for name in available_solvers())
    with pytest.raises(ValueError, match="FilterConfig.solver"):
        FilterConfig(solver=3)
    for name in available_solvers():
        assert FilterConfig(solver=name).solver == name


# ----------------------------------------------------------------------------- never outside the space
WRAPPINGS = {
    "plain": lambda base: base,
    "RescaleAction": lambda base: RescaleAction(base, -1.0, 1.0),
    "ClipAction": lambda base: ClipAction(base),
}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    robot=st.sampled_from(["double_integrator", "holonomic"]),
    wrapping=st.sampled_from(list(WRAPPINGS)),
    seed=st.integers(0, 10_000),
    actions=st.lists(
        st.tuples(*[st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)] * 2), min_size=1, max_size=6
    ),
)
def test_the_filter_never_steps_its_env_outside_the_action_space(robot, wrapping, seed, actions):
    """Whatever finite action the agent sends, the action the filter sends down lies in that layer's action
    space (dtype included), and so does the action that reaches the unwrapped env."""
    base = Recorder(gym.make(ENV_ID, robot=robot, num_obstacles=6))
    below = Recorder(WRAPPINGS[wrapping](base))
    env = SafetyFilterWrapper(below, "Proposed")
    env.reset(seed=seed)
    for a in actions:
        _, _, terminated, truncated, _ = env.step(np.array(a))
        if terminated or truncated:
            break
    for layer in (below, base):
        assert layer.actions
        for sent in layer.actions:
            assert layer.action_space.contains(sent), (layer.action_space, sent)
