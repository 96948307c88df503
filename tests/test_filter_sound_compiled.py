"""The compiled sound formulation (safety_filter.kernels.sound, safety_filter.compiled.SOUND) equals the
reference step (safety_filter.sound) on every FilterInfo field, single steps and batches."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import independent_check as ic
import numpy as np
import pytest
from filter_equality import assert_same_info
from hypothesis import given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import SafetyFilter, SafetyFilterWrapper, SingleIntegrator, engines, kernels, make_config
from safety_filter.synthetic import go_to_goal, random_observation

SOUND = "Proposed (sound)"
VARIANTS = {
    "preset": {},
    "lookahead 0": {"lookahead": 0.0},
    "endpoint": {"lookahead_mode": "endpoint"},
    "no contact floor": {"contact_floor": False},
    "fixed risk": {"risk": "fixed", "beta": 0.2},
    "grid search": {"adaptive_search": "grid", "explicit_guarantee": False},
    "paper zone, shared": {"barrier": "zone", "beta_bar_scope": "shared", "delta_tail": "upper"},
    "distance, no polish": {"barrier": "distance", "relinearize_iters": 0, "refine_iters": 1},
    "first order": {"second_order": False},
    "first order, fixed risk": {"second_order": False, "risk": "fixed", "beta": 0.2},
    "second order, gamma2 0.1": {"second_order_gamma": 0.1},
    "second order, gamma2 0.3, no guarantee": {"second_order": True, "second_order_gamma": 0.3,
                                               "explicit_guarantee": False, "gamma": 0.2},
    "second order, fixed, distance": {"second_order": True, "risk": "fixed", "beta": 0.3, "barrier": "distance"},
}
SETTINGS = settings(max_examples=12, deadline=None)
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernels():
    kernels.warmup()
    assert kernels.NUMBA_AVAILABLE


def _scene(rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    rows = int(rng.integers(1, 9))
    obs = random_observation(rng, rows, int(rng.integers(1, rows + 1)), num_samples=int(rng.integers(1, 21)),
                             min_distance=float(rng.uniform(-0.4, 1.0)))
    return obs, go_to_goal(obs) + rng.normal(0.0, 1.5, 2)


def _both(sf: SafetyFilter, obs: dict, u_nom: np.ndarray):
    """``(compiled, reference)`` decisions of the same prepared step (compiled: None without obstacles in range)."""
    model = sf.prepare(obs, u_nom)
    if model.barrier is None:
        return None, sf.decide_reference(model)
    compiled = engines.decide_single(sf, engines.COMPILED_SOUND, engines.model_input(model), model.started)
    return compiled, sf.decide_reference(model)


@pytest.mark.parametrize("variant", list(VARIANTS))
@SETTINGS
@given(seed=seeds)
def test_compiled_sound_step_equals_the_reference(variant, seed):
    """On random scenes the compiled step (the kernel, and the fallback on its outcome where nothing is
    feasible) has the reference's control and every FilterInfo field to 1e-9, the last linearised problem
    too; the kernel finds a solution exactly where the reference is feasible."""
    rng = np.random.default_rng(seed)
    sf = SafetyFilter(SOUND, **VARIANTS[variant])
    assert engines.select(sf.config) is engines.COMPILED_SOUND
    for _ in range(4):
        compiled, (u_ref, i_ref) = _both(sf, *_scene(rng))
        if compiled is None:
            continue
        u_c, i_c = compiled
        assert i_c.fallback == (not i_ref.feasible)
        np.testing.assert_allclose(u_c, u_ref, atol=1e-9, rtol=0)
        assert_same_info(i_c, i_ref)
        for name in ("a", "g", "weights", "c", "u_lin", "lower", "upper", "u_nominal"):
            np.testing.assert_allclose(getattr(i_c.problem, name), getattr(i_ref.problem, name), atol=1e-9,
                                       err_msg=name)


def test_the_compiled_path_serves_filter_and_the_switch_restores_numpy():
    """``filter`` takes the kernel for the sound preset (its steps carry the kernel's problem) and the numpy
    path with ``use_compiled(False)``; both give the same answers."""
    rng = np.random.default_rng(3)
    served = 0
    saved = kernels.use_compiled()
    try:
        for _ in range(25):
            obs, u_nom = _scene(rng)
            kernels.set_compiled(False)
            u_ref, i_ref = SafetyFilter(SOUND).filter(obs, u_nom)
            kernels.set_compiled(True)
            sf = SafetyFilter(SOUND)
            assert engines.select(sf.config) is engines.COMPILED_SOUND
            u_new, i_new = sf.filter(obs, u_nom)
            served += i_new.num_in_range > 0 and i_new.problem is not None
            np.testing.assert_allclose(u_new, u_ref, atol=1e-9, rtol=0)
            assert_same_info(i_new, i_ref)
    finally:
        kernels.set_compiled(saved)
    assert served >= 10


@pytest.mark.parametrize(("robot", "variant", "seed"), [
    ("double_integrator", "preset", 31),
    ("double_integrator", "endpoint", 32),
    ("holonomic", "preset", 33),
    ("double_integrator", "fixed risk", 34),
    ("double_integrator", "first order", 35),
    ("holonomic", "first order", 36),
])
def test_compiled_sound_step_equals_the_reference_on_env_rollouts(robot, variant, seed):
    """Along a filtered go-to-goal rollout (dense crowd), every step: compiled == reference, and the
    independent checker confirms every certified step (no predicted contact, barrier family holds)."""
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", robot=robot, num_obstacles=10, noise_std=0.05),
                              SOUND, **VARIANTS[variant])
    sf = env.safety_filter
    policy = GoToGoal.for_env(env)
    checker = ic.RobotModel.from_env_config(env.unwrapped.config)
    constraint = ic.Constraint.from_config(sf.config)
    obs, _ = env.reset(seed=seed)
    compared = 0
    for _ in range(60):
        compiled, (u_ref, i_ref) = _both(SafetyFilter(sf.config, sf.dynamics), obs, policy.physical_action(obs))
        if compiled is not None:
            compared += 1
            np.testing.assert_allclose(compiled[0], u_ref, atol=1e-9, rtol=0)
            assert_same_info(compiled[1], i_ref)
            check = ic.check_step(obs, compiled[0], checker, compiled[1].levels, constraint, margin=sf.config.margin)
            assert compiled[1].certified and check.contact_free and check.in_box
            if check.constraint_holds is not None:
                assert check.constraint_holds, check.constraint_margin
        obs, _, terminated, truncated, _ = env.step(policy.act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + 100)
    assert compared > 20


def _batch(seed: int, size: int = 10, rows: int = 6):
    rng = np.random.default_rng(seed)
    L = int(rng.integers(1, 21))
    obs = [random_observation(rng, rows, int(rng.integers(0, rows + 1)), num_samples=L,
                              min_distance=float(rng.uniform(-0.4, 1.0))) for _ in range(size)]
    u = np.array([go_to_goal(o) + rng.normal(0.0, 1.5, 2) for o in obs])
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}, u


@pytest.mark.parametrize("variant", ["preset", "lookahead 0", "fixed risk", "no contact floor", "first order"])
@settings(max_examples=4, deadline=None)
@given(seed=seeds)
def test_compiled_sound_batch_equals_reference_batches(variant, seed):
    """filter_batch on the kernel == the numpy reference batch, env by env, over consecutive calls (each env's
    liveness history advances once per call on both paths; the stall rule triggers on the repeated scenes)."""
    batch, u = _batch(seed)
    compiled = SafetyFilter(SOUND, **VARIANTS[variant], stall_time=0.3)
    reference = SafetyFilter(SOUND, **VARIANTS[variant], stall_time=0.3)
    saved = kernels.use_compiled()
    biased = 0
    try:
        for _ in range(5):
            kernels.set_compiled(True)
            u_c, info_c = compiled.filter_batch(batch, u)
            kernels.set_compiled(False)
            u_r, info_r = reference.filter_batch(batch, u)
            np.testing.assert_allclose(u_c, u_r, atol=1e-9, rtol=0)
            assert not info_r.reference.any() or info_r.reference.all()
            for i in range(len(u)):
                got, want = info_c.env(i), info_r.env(i)
                got.pop("reference"), want.pop("reference")
                assert_same_info(got, want)
            assert np.array_equal(info_c.reference, ~info_c.feasible & (info_c.num_in_range > 0))
            biased += int(np.any(info_c.extra["liveness_bias"] != 0.0))
    finally:
        kernels.set_compiled(saved)
    assert biased > 0


def test_batch_with_a_holonomic_robot_and_max_obstacles_equals_single_steps():
    """Another robot model and a nearest-obstacle cap: filter_batch == filter per env (fresh filters)."""
    batch, u = _batch(11, size=8)
    sf = SafetyFilter(SOUND, SingleIntegrator(), max_obstacles=3, liveness=False)
    u_b, info = sf.filter_batch(batch, u)
    for i in range(len(u)):
        obs_i = {k: v[i] for k, v in batch.items()}
        u_i, f_i = SafetyFilter(SOUND, SingleIntegrator(), max_obstacles=3, liveness=False).filter(obs_i, u[i])
        np.testing.assert_allclose(u_b[i], u_i, atol=1e-9, rtol=0)
        got = info.env(i)
        got.pop("reference")
        assert_same_info(got, f_i)


def test_unsupported_settings_take_the_reference_path():
    """A non-exact solver, an uncompiled barrier, or a config field no compiled engine declares that is not at
    its default: the reference path. The same field at its default keeps the compiled path."""
    base = SafetyFilter(SOUND).config
    sound = engines.COMPILED_SOUND
    assert engines.supports(sound, base)
    assert not engines.supports(sound, base.replace(solver="piqp"))
    assert not engines.supports(sound, base.replace(barrier="cone"))
    assert not engines.supports(sound, SafetyFilter("Proposed").config)
    assert engines.supports(sound, base.replace(refine_iters=base.refine_iters + 1))  # declared: any value
    assert engines.select(base.replace(nonlinear_grid=41)) is engines.REFERENCE  # declared by no engine
    assert engines.select(base.replace(velocity_bound="dcbf")) is engines.REFERENCE  # the paper kernel's only
    assert not engines.supports(sound, base, ("u_safe", "a_new_field"))


def test_a_field_added_without_a_declaration_keeps_the_compiled_engine_only_at_its_default():
    """A ``FilterConfig`` field that declares no engine (a later option): compiled only while at its default."""
    extended = dataclasses.make_dataclass("Extended", [("new_option", int, dataclasses.field(default=0))],
                                          bases=(type(SafetyFilter(SOUND).config),), frozen=True)
    base = SafetyFilter(SOUND).config
    at_default = extended(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
    assert engines.select(at_default, compiled=True) is engines.COMPILED_SOUND
    assert engines.select(dataclasses.replace(at_default, new_option=1), compiled=True) is engines.REFERENCE


@pytest.mark.parametrize("overrides", [{"lookahead_mode": "braking"},
                                       {"second_order": False, "lookahead_mode": "braking"}])
def test_options_the_kernel_does_not_implement_take_the_reference_path(overrides):
    """Opt-in options of the sound formulation without a compiled counterpart run on the numpy step."""
    config = make_config("Proposed (sound)", **overrides)
    assert engines.select(config) is engines.REFERENCE
    rng = np.random.default_rng(5)
    obs = random_observation(rng, 4, 3)
    u, info = SafetyFilter(config).filter(obs, go_to_goal(obs))
    assert np.all(np.isfinite(u)) and (info.certified or not info.feasible)
