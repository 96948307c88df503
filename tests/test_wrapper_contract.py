"""Every wrapper executes the control it certified, follows the env's robot model, defaults to one preset
and passes gymnasium's ``check_env`` with its defaults (regression tests of paths that once did the wrong
thing silently: a vector wrapper reading [-1, 1] actions as physical ones, a double-integrator filter on a
holonomic env, a filter left on the old model after ``configure()``)."""

from __future__ import annotations

import inspect
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv
from gymnasium.wrappers import RescaleAction, TransformAction
from gymnasium.wrappers import vector as vwrappers

import crowd_gym  # noqa: F401  (registers the env)
import safety_filter
from safety_filter import (
    DEFAULT_PRESET,
    FilteredPolicy,
    SafetyFilter,
    SafetyFilterVectorWrapper,
    SafetyFilterWrapper,
    make_config,
)
from safety_filter.dynamics import DoubleIntegrator, SingleIntegrator
from safety_filter.risk_action import RiskActionVectorWrapper, RiskActionWrapper, vector_default_preset

ENV_ID = "CrowdNav-CVaR-v0"
pytestmark = pytest.mark.filterwarnings("ignore:.*precision lowered by casting:UserWarning")


class Recorder(gym.Wrapper):
    """Records the control the robot executed on each step: acceleration (double integrator) or velocity."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.applied: list[np.ndarray] = []

    def _velocity(self) -> np.ndarray:
        return np.array(self.env.unwrapped.ground_truth()["robot_state"][2:4], dtype=float)

    def step(self, action):
        v0 = self._velocity()
        out = self.env.step(action)
        v1 = self._velocity()
        cfg = self.env.unwrapped.config
        self.applied.append(v1 if cfg.robot == "holonomic" else (v1 - v0) / cfg.dt)
        return out


def _sync(n: int, wrap=None, **kwargs) -> tuple[SyncVectorEnv, list[Recorder]]:
    recorders = [Recorder(gym.make(ENV_ID, **{"num_obstacles": 4, **kwargs})) for _ in range(n)]
    envs = [wrap(r) if wrap else r for r in recorders]
    return SyncVectorEnv([lambda e=e: e for e in envs]), recorders


def _run_vector(venv, steps: int, low: float, high: float, seed: int = 0) -> list[tuple[int, np.ndarray]]:
    """(env index, certified u_safe) of every active sub-env step."""
    rng = np.random.default_rng(seed)
    venv.reset(seed=seed)
    certified = []
    for _ in range(steps):
        actions = rng.uniform(low, high, (venv.num_envs, 2)).astype(np.float32)
        _, _, _, _, info = venv.step(actions)
        sf = info["safety_filter"]
        certified += [(i, sf["u_safe"][i]) for i in np.flatnonzero(sf["_u_safe"])]
    return certified


def _check_applied(recorders: list[Recorder], certified: list[tuple[int, np.ndarray]]) -> None:
    per_env: dict[int, list[np.ndarray]] = {}
    for i, u in certified:
        per_env.setdefault(i, []).append(u)
    for i, rec in enumerate(recorders):
        np.testing.assert_allclose(np.array(rec.applied), np.array(per_env[i]), atol=1e-5)
    assert max(np.max(np.abs(np.array(r.applied))) for r in recorders) > 1.0  # not trivially small actions


# ------------------------------------------------------------------------------- hole 1: vector action units
VECTOR_ORDERS = {
    "filter(RescaleAction(venv))": lambda venv: SafetyFilterVectorWrapper(vwrappers.RescaleAction(venv, -1.0, 1.0)),
    "filter(ClipAction(RescaleAction(venv)))": lambda venv: SafetyFilterVectorWrapper(
        vwrappers.ClipAction(vwrappers.RescaleAction(venv, np.array([-1.0, 0.0], np.float32),
                                                     np.array([1.0, 2.0], np.float32)))),
    "filter(venv)": lambda venv: SafetyFilterVectorWrapper(venv),
}


@pytest.mark.parametrize("order", list(VECTOR_ORDERS))
def test_vector_wrapper_executes_the_certified_control_under_rescale_and_clip(order):
    """The control each sub-env's robot executes is the info's u_safe, in every supported wrapper order."""
    venv, recorders = _sync(2)
    wrapped = VECTOR_ORDERS[order](venv)
    _check_applied(recorders, _run_vector(wrapped, 25, -1.5, 1.5))


def test_vector_wrapper_reads_a_rescaled_nominal_as_the_physical_control_it_stands_for():
    """Behind vector RescaleAction(-1, 1), the action 0.5 stands for 1.5 m/s^2: that is the nominal."""
    venv, _ = _sync(2)
    wrapped = SafetyFilterVectorWrapper(vwrappers.RescaleAction(venv, -1.0, 1.0))
    wrapped.reset(seed=0)
    _, _, _, _, info = wrapped.step(np.array([[0.5, 0.0], [-0.25, 0.5]], np.float32))
    np.testing.assert_allclose(info["safety_filter"]["u_nominal"], [[1.5, 0.0], [-0.75, 1.5]], atol=1e-6)


def test_vector_wrapper_maps_the_sub_envs_own_rescale():
    """A SyncVectorEnv of RescaleAction sub-envs: its [-1, 1] actions are mapped, and executed as certified."""
    venv, recorders = _sync(2, wrap=lambda e: RescaleAction(e, -1.0, 1.0))
    _check_applied(recorders, _run_vector(SafetyFilterVectorWrapper(venv), 25, -1.5, 1.5))


def test_vector_wrapper_refuses_action_wrappers_it_cannot_invert():
    venv, _ = _sync(1)
    with pytest.raises(ValueError, match="TransformAction"):
        SafetyFilterVectorWrapper(vwrappers.TransformAction(venv, lambda a: 0.5 * a))
    sub, _ = _sync(1, wrap=lambda e: TransformAction(e, lambda a: 0.5 * a, None))
    with pytest.raises(ValueError, match="TransformAction"):
        SafetyFilterVectorWrapper(sub)


def test_risk_vector_wrapper_executes_the_certified_control_under_rescale():
    venv, recorders = _sync(2)
    wrapped = RiskActionVectorWrapper(vwrappers.RescaleAction(venv, -1.0, 1.0))
    rng = np.random.default_rng(0)
    wrapped.reset(seed=0)
    certified = []
    for _ in range(20):
        _, _, _, _, info = wrapped.step(rng.uniform(-1, 1, (2, wrapped.mapping.size)))
        sf = info["safety_filter"]
        certified += [(i, sf["u_safe"][i]) for i in np.flatnonzero(sf["_u_safe"])]
    _check_applied(recorders, certified)


# ------------------------------------------------------------------------------- hole 2: robot model
def test_vector_wrapper_refuses_a_double_integrator_filter_on_a_holonomic_env():
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", robot="holonomic")
    with pytest.raises(ValueError, match="holonomic"):
        SafetyFilterVectorWrapper(venv, SafetyFilter("Proposed"))
    wrapped = SafetyFilterVectorWrapper(venv, SafetyFilter.for_env({"robot": "holonomic"}, "Proposed"))
    assert isinstance(wrapped.safety_filter.dynamics, SingleIntegrator)
    assert isinstance(SafetyFilterVectorWrapper(venv).safety_filter.dynamics, SingleIntegrator)


# ------------------------------------------------------------------------------- hole 3: configure()
def test_configure_under_the_wrapper_rebuilds_the_filter_for_the_new_robot():
    """configure(robot="holonomic") below the wrapper: the filter follows, and the robot executes u_safe."""
    recorder = Recorder(gym.make(ENV_ID, num_obstacles=4))
    env = SafetyFilterWrapper(recorder, "Proposed")
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    env.unwrapped.configure(robot="holonomic", max_speed=1.5)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=1)
    assert env.safety_filter.dynamics == SingleIntegrator(dt=0.1, max_speed=1.5)
    assert env.safety_filter.config == make_config("Proposed")
    recorder.applied.clear()
    certified = []
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, _, terminated, truncated, info = env.step(rng.uniform(-2, 2, 2).astype(np.float32))
        certified.append(info["safety_filter"]["u_safe"])
        if terminated or truncated:
            break
    np.testing.assert_allclose(np.array(recorder.applied), np.array(certified), atol=1e-5)


def test_configure_under_a_ready_filter_is_refused():
    env = SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=4), SafetyFilter.for_env(gym.make(ENV_ID), "Proposed"))
    env.reset(seed=0)
    env.unwrapped.configure(robot="holonomic")
    with pytest.raises(ValueError, match="ready SafetyFilter"):
        env.reset(seed=0)


def test_configure_of_the_limits_rereads_the_action_map_below_the_filter():
    """RescaleAction below the filter keeps its old affine map after configure(max_accel=...): the
    filter reads the map RescaleAction applies, so the robot still executes u_safe."""
    recorder = Recorder(gym.make(ENV_ID, num_obstacles=4))
    env = SafetyFilterWrapper(RescaleAction(recorder, -1.0, 1.0), "Proposed")
    env.unwrapped.configure(max_accel=2.0)
    env.reset(seed=0)
    assert env.safety_filter.dynamics.max_accel == 2.0
    certified = []
    for _ in range(15):
        _, _, terminated, truncated, info = env.step(np.array([1.0, -1.0], np.float32))
        certified.append(info["safety_filter"]["u_safe"])
        if terminated or truncated:
            break
    np.testing.assert_allclose(np.array(recorder.applied), np.array(certified), atol=1e-5)


def test_risk_wrapper_and_filtered_policy_follow_configure():
    env = RiskActionWrapper(gym.make(ENV_ID, num_obstacles=4), "Proposed")
    env.unwrapped.configure(robot="holonomic")
    env.reset(seed=0)
    assert isinstance(env.dynamics, SingleIntegrator) and isinstance(env.adaptive_filter.dynamics, SingleIntegrator)

    base = gym.make(ENV_ID, num_obstacles=4)
    policy = FilteredPolicy(_Zero(), "Proposed", base)
    base.unwrapped.configure(robot="holonomic")
    obs, _ = base.reset(seed=0)
    policy.predict(obs)
    assert isinstance(policy.safety_filter.dynamics, SingleIntegrator)


class _Zero:
    """A model without metadata that always asks for zero control (physical units)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.zeros(2, np.float32), state


# ------------------------------------------------------------------------------- one default preset
WRAPPERS = [SafetyFilterWrapper, FilteredPolicy, SafetyFilterVectorWrapper, RiskActionWrapper]


@pytest.mark.parametrize("cls", WRAPPERS, ids=lambda c: c.__name__)
def test_every_wrapper_defaults_to_the_one_default_preset(cls):
    params = list(inspect.signature(cls.__init__).parameters.values())
    assert params[2].default == safety_filter.DEFAULT_PRESET


def test_the_built_filters_use_the_default_preset():
    expected = make_config(DEFAULT_PRESET)
    assert SafetyFilterWrapper(gym.make(ENV_ID)).safety_filter.config == expected
    assert FilteredPolicy(_Zero(), env_config=gym.make(ENV_ID)).safety_filter.config == expected
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
    assert SafetyFilterVectorWrapper(venv).safety_filter.config == expected
    assert RiskActionWrapper(gym.make(ENV_ID)).base_config == expected
    # the vector risk wrapper cannot batch the liveness rule: the default preset with liveness off
    assert RiskActionVectorWrapper(venv).base_config == expected.replace(liveness=False) == vector_default_preset()
    with pytest.raises(ValueError, match="liveness=False"):
        RiskActionVectorWrapper(venv, make_config(DEFAULT_PRESET, liveness=True))


# ------------------------------------------------------------------------------- check_env with defaults
CHECKED = {
    "SafetyFilterWrapper(env)": lambda: SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=6)),
    "RescaleAction(SafetyFilterWrapper(env))": lambda: RescaleAction(
        SafetyFilterWrapper(gym.make(ENV_ID, num_obstacles=6)), -1.0, 1.0),
    "SafetyFilterWrapper(RescaleAction(env))": lambda: SafetyFilterWrapper(
        RescaleAction(gym.make(ENV_ID, num_obstacles=6), -1.0, 1.0)),
    "RiskActionWrapper(env)": lambda: RiskActionWrapper(gym.make(ENV_ID, num_obstacles=6)),
}


@pytest.mark.parametrize("name", list(CHECKED))
def test_check_env_passes_on_every_wrapper_with_its_defaults(name):
    from gymnasium.utils.env_checker import check_env

    env = CHECKED[name]()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "different from the unwrapped version", "symmetric and normalized"
        check_env(env, skip_render_check=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    sf = info["safety_filter"]
    assert sf["solve_time"] == 0.0
    assert all(np.all(np.isfinite(sf[k])) for k in ("h_k", "cvar", "levels"))


def test_fill_value_is_an_option_of_every_wrapper():
    """The per-obstacle rows not in range hold fill_value (NaN on request), in_range says which."""
    kwargs = {"num_obstacles": 6, "sensor_range": 1.0}
    single = [SafetyFilterWrapper(gym.make(ENV_ID, **kwargs), fill_value=np.nan),
              RiskActionWrapper(gym.make(ENV_ID, **kwargs), fill_value=np.nan)]
    for env in single:
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
        sf = info["safety_filter"]
        assert not np.all(sf["in_range"]) and np.all(np.isnan(sf["h_k"][~sf["in_range"]]))
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", **kwargs)
    for fill in (np.nan, -1.0):
        wrapped = SafetyFilterVectorWrapper(venv, fill_value=fill)
        wrapped.reset(seed=0)
        _, _, _, _, info = wrapped.step(np.zeros((2, 2), np.float32))
        sf = info["safety_filter"]
        out = sf["h_k"][~sf["in_range"]]
        assert out.size and (np.all(np.isnan(out)) if np.isnan(fill) else np.all(out == fill))
        assert np.all(np.isfinite(sf["h_k"][sf["in_range"]]))


def test_filtered_policy_refuses_metadata_limits_that_are_not_the_envs():
    """A model whose json says max_speed 1.5 does not run on a 2 m/s robot (its [-1, 1] would mean 2 m/s)."""

    class Meta(_Zero):
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        metadata = {"env": {"robot": "holonomic", "max_speed": 1.5, "action_limit": 1.5}}

    with pytest.raises(ValueError, match="action_limit=1.5"):
        FilteredPolicy(Meta(), env_config=gym.make(ENV_ID, robot="holonomic"))
    policy = FilteredPolicy(Meta(), env_config=gym.make(ENV_ID, robot="holonomic", max_speed=1.5))
    assert policy.action_map.physical_high[0] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="robot='holonomic'"):
        FilteredPolicy(Meta(), env_config=gym.make(ENV_ID))
    assert isinstance(FilteredPolicy(_Zero(), env_config=gym.make(ENV_ID)).safety_filter.dynamics, DoubleIntegrator)


def test_filtered_policy_warns_about_a_normalised_model_without_metadata():
    """A bare PPO.load(...)-like model in [-1, 1]: its robot cannot be checked, and FilteredPolicy says so."""

    class Bare(_Zero):
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    with pytest.warns(UserWarning, match="agents.rl.load_policy"):
        FilteredPolicy(Bare(), env_config=gym.make(ENV_ID, robot="holonomic"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FilteredPolicy(_Zero(), env_config=gym.make(ENV_ID))  # physical units: nothing to check
