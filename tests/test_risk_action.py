"""RiskActionWrapper: the policy chooses (nominal control, beta, margin); the filter keeps its guarantees."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym
from safety_filter import PRESETS, SafetyFilter
from safety_filter.risk_action import (
    BETA_SOURCES,
    REWARD_TERMS,
    RISK_INFO,
    RiskActionSpace,
    RiskActionVectorWrapper,
    RiskActionWrapper,
)


def make(preset: str = "Proposed", **kwargs) -> RiskActionWrapper:
    env_kwargs = {k: kwargs.pop(k) for k in ("num_obstacles", "noise_std") if k in kwargs}
    return RiskActionWrapper(gym.make(crowd_gym.ENV_ID, **env_kwargs), preset, record_time=False, **kwargs)


class RecordActions(gym.Wrapper):
    """Remembers every action the wrapped env executes."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.executed: list[np.ndarray] = []

    def step(self, action):
        self.executed.append(np.array(action, dtype=float))
        return self.env.step(action)


def goal_action(obs: dict[str, np.ndarray], beta: float, margin: float) -> np.ndarray:
    robot = obs["robot"]
    d = robot[4:6] - robot[0:2]
    return np.array([*(d / (np.linalg.norm(d) + 1e-9)), beta, margin])


# ---------------------------------------------------------------------------------------------- mapping
def test_beta_and_margin_map_the_ends_exactly_and_are_monotone():
    space = RiskActionSpace(beta_min=1e-3, beta_hi=0.5, margin_max=0.3)
    assert space.beta(-1.0) == pytest.approx(1e-3)
    assert space.beta(1.0) == 0.5
    assert space.margin(-1.0) == 0.0
    assert space.margin(1.0) == pytest.approx(0.3)
    a = np.linspace(-1.0, 1.0, 101)
    betas = np.array([space.beta(x) for x in a])
    margins = np.array([space.margin(x) for x in a])
    assert np.all(np.diff(betas) >= 0) and np.all(np.diff(margins) >= 0)
    assert len(set(betas)) == space.beta_levels and len(set(margins)) == space.margin_levels
    # log-spaced: constant ratio between consecutive levels
    levels = np.array([space.beta_value(i) for i in range(space.beta_levels)])
    ratios = levels[1:] / levels[:-1]
    assert np.allclose(ratios, ratios[0])
    # out-of-range components are clipped, not extrapolated
    assert space.beta(5.0) == 0.5 and space.margin(-7.0) == 0.0


def test_action_space_and_nominal_units_follow_the_env_and_preset():
    env = make(margin_max=0.3)
    assert env.action_space.shape == (4,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    limit = env.unwrapped.config.max_accel  # double integrator: acceleration [m/s^2]
    assert env.nominal_control(np.array([1.0, -1.0, 0.0, 0.0])) == pytest.approx([limit, -limit])
    assert env.nominal_control(np.array([0.5, 0.0, 0.0, 0.0])) == pytest.approx([0.5 * limit, 0.0])
    assert env.mapping.beta_hi == PRESETS["Proposed"].beta_u
    assert make(margin_max=0.0).action_space.shape == (3,)


def test_filters_are_cached_per_quantised_level():
    env = make()
    first = env.policy_filter(3, 2)
    assert env.policy_filter(3, 2) is first
    assert first.config.risk == "fixed"
    assert first.config.beta == pytest.approx(env.mapping.beta_value(3))
    assert first.config.margin == pytest.approx(env.mapping.margin_value(2))


@pytest.mark.parametrize(("field", "kwargs"), [
    ("margin_max", {"margin_max": -0.1}),
    ("beta_min", {"beta_min": 0.9}),
    ("beta_levels", {"beta_levels": 1}),
    ("intervention_cost", {"intervention_cost": -1.0}),
])
def test_bad_settings_name_the_field(field, kwargs):
    with pytest.raises(ValueError, match=field):
        make(**kwargs)


def test_wrong_action_shape_is_refused():
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))


# ---------------------------------------------------------------------------------------------- guarantees
def test_infeasible_policy_level_falls_back_to_the_adaptive_search():
    env = make(num_obstacles=15, noise_std=0.15)
    obs, _ = env.reset(seed=0)
    action = goal_action(obs, -1.0, 1.0)  # most risk-averse beta and the largest margin
    u_nom = env.nominal_control(action)
    strict = env.policy_filter(*env.mapping.indices(action))
    _, strict_info = strict.filter(obs, u_nom)
    assert not strict_info.feasible  # the scene asks for an infeasible level
    u_adaptive, adaptive_info = SafetyFilter(PRESETS["Proposed"], env.dynamics).filter(obs, u_nom)
    assert adaptive_info.feasible
    _, _, _, _, info = env.step(action)
    sf = info["safety_filter"]
    assert sf["beta_source"] == "adaptive"
    assert sf["policy_feasible"] is False and sf["feasible"] is True
    assert sf["u_safe"] == pytest.approx(u_adaptive)
    assert sf["beta_k"] == pytest.approx(adaptive_info.beta_k)
    assert info["reward_terms"]["infeasible"] == -env.infeasible_cost


def test_feasible_policy_level_is_applied_as_a_fixed_risk():
    env = make()
    obs, _ = env.reset(seed=3)
    for _ in range(30):
        action = goal_action(obs, 1.0, -1.0)
        obs, _, terminated, truncated, info = env.step(action)
        sf = info["safety_filter"]
        if sf["beta_source"] == "policy":
            assert sf["beta_k"] == pytest.approx(env.mapping.beta_hi)
            assert sf["margin_policy"] == 0.0
            assert info["reward_terms"]["infeasible"] == 0.0
        if terminated or truncated:
            break
    assert sf["beta_source"] in BETA_SOURCES


def test_the_env_executes_exactly_the_filters_u_safe_and_keeps_the_cost():
    recorder = RecordActions(gym.make(crowd_gym.ENV_ID, num_obstacles=10, noise_std=0.1))
    env = RiskActionWrapper(recorder, "Proposed", record_time=False)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    sources = set()
    for _ in range(40):
        action = rng.uniform(-1, 1, 4)
        _, reward, terminated, truncated, info = env.step(action)
        sf = info["safety_filter"]
        sources.add(sf["beta_source"])
        assert recorder.executed[-1] == pytest.approx(sf["u_safe"])
        assert sf["u_nominal"] == pytest.approx(env.nominal_control(action))
        assert "cost" in info
        assert reward == pytest.approx(sum(info["reward_terms"].values()))
        assert info["reward_terms"]["intervention"] == -env.intervention_cost * sf["intervened"]
        if terminated or truncated:
            env.reset(seed=2)
    assert sources <= set(BETA_SOURCES)


@pytest.mark.parametrize("preset", ["Proposed", "Proposed (sound)"])
def test_works_with_the_adaptive_presets(preset):
    if preset not in PRESETS:
        pytest.skip(f"preset {preset!r} is not in this version of safety_filter")
    env = make(preset, num_obstacles=10, noise_std=0.1)
    obs, _ = env.reset(seed=4)
    certified = SafetyFilter(PRESETS[preset], env.dynamics).filter(obs, np.zeros(2))[1]
    for _ in range(10):
        obs, _, terminated, truncated, info = env.step(goal_action(obs, 0.0, 0.0))
        sf = info["safety_filter"]
        assert sf["beta_source"] in BETA_SOURCES
        if hasattr(certified, "certified"):
            assert "certified" in sf
        if terminated or truncated:
            break


# ---------------------------------------------------------------------------------------------- vector envs
DENSE = {"num_obstacles": 10, "noise_std": 0.1, "time_limit": 2.0}


def make_vector(num_envs: int, preset: str = "Proposed", **env_kwargs) -> RiskActionVectorWrapper:
    venv = gym.make_vec(crowd_gym.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", **env_kwargs)
    return RiskActionVectorWrapper(venv, preset, record_time=False)


def make_single_envs(num_envs: int, **env_kwargs) -> gym.vector.SyncVectorEnv:
    def one() -> RiskActionWrapper:
        return RiskActionWrapper(gym.make(crowd_gym.ENV_ID, **env_kwargs), "Proposed", record_time=False)

    return gym.vector.SyncVectorEnv([one for _ in range(num_envs)])


def test_batched_indices_equal_the_single_ones_ties_included():
    space = RiskActionSpace(beta_min=1e-3, beta_hi=0.5, margin_max=0.3)
    rng = np.random.default_rng(0)
    grid = np.linspace(-1.0, 1.0, 2 * (space.beta_levels - 1) + 1)  # every level and every half-way tie
    column = np.concatenate([grid, np.linspace(-1.0, 1.0, 2 * (space.margin_levels - 1) + 1),
                             rng.uniform(-1.5, 1.5, 200)]).astype(np.float32)
    actions = np.zeros((column.size, 4), np.float32)
    actions[:, 2] = column
    actions[:, 3] = column[::-1]
    beta_i, margin_i = space.indices_batch(actions)
    assert [tuple(map(int, pair)) for pair in zip(beta_i, margin_i, strict=True)] == [space.indices(a) for a in actions]
    assert np.array_equal(space.beta_table()[beta_i], [space.beta(a) for a in actions[:, 2]])
    with pytest.raises(ValueError, match="not finite"):
        space.indices_batch(np.array([[0.0, 0.0, np.nan, 0.0]]))


def test_vector_wrapper_equals_single_wrappers_on_the_same_seeds():
    """Same observations, rewards, flags and info["safety_filter"] per env as RiskActionWrapper on single
    envs, through autoresets, with the policy's level used on some steps and the adaptive filter on others."""
    n = 4
    vec, ref = make_vector(n, **DENSE), make_single_envs(n, **DENSE)
    o1, _ = vec.reset(seed=5)
    o2, _ = ref.reset(seed=5)
    rng = np.random.default_rng(0)
    sources, resets = set(), 0
    for _ in range(50):
        a = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
        a[:, 2] = rng.choice([-1.0, -0.5, 0.3, 1.0], n)  # few levels: groups of several envs
        o1, r1, te1, tr1, i1 = vec.step(a)
        o2, r2, te2, tr2, i2 = ref.step(a)
        for key in o1:
            np.testing.assert_array_equal(o1[key], o2[key])
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(te1 | tr1, te2 | tr2)
        mask = i2.get("_safety_filter", np.zeros(n, dtype=bool))  # absent when every env resets
        np.testing.assert_array_equal(i1["_safety_filter"], mask)
        sf1, sf2 = i1["safety_filter"], i2.get("safety_filter", {})
        assert set(RISK_INFO) <= set(sf1)
        for key, want in sf2.items():
            if key.startswith("_"):
                continue
            np.testing.assert_array_equal(sf1[f"_{key}"], mask, err_msg=key)
            got, want = np.asarray(sf1[key])[mask], np.asarray(want)[mask]
            if got.dtype.kind == "f":
                np.testing.assert_allclose(got, want, atol=1e-9, rtol=0, err_msg=key)
            else:
                np.testing.assert_array_equal(got, want, err_msg=key)
        for name in REWARD_TERMS:
            np.testing.assert_array_equal(i1["reward_terms"][f"_{name}"], mask)
            if mask.any():
                np.testing.assert_array_equal(i1["reward_terms"][name][mask], i2["reward_terms"][name][mask])
        sources |= set(sf1["beta_source"][mask].tolist())
        resets += int(np.sum(~mask))
    assert {"policy", "adaptive"} <= sources  # both branches were compared
    assert resets > 0  # and the autoreset steps
    vec.close()
    ref.close()


def test_vector_wrapper_executes_u_safe_and_adds_the_costs_to_the_reward():
    n = 3
    vec = make_vector(n, **DENSE)
    raw = gym.make_vec(crowd_gym.ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **DENSE)
    vec.reset(seed=11)
    raw.reset(seed=11)
    rng = np.random.default_rng(1)
    for _ in range(10):
        a = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
        _, reward, terminated, truncated, info = vec.step(a)
        sf = info["safety_filter"]
        np.testing.assert_allclose(sf["u_nominal"], np.clip(a[:, :2], -1, 1) * vec.limit)
        _, raw_reward, _, _, _ = raw.step(sf["u_safe"].astype(np.float32))  # the same control, without wrapper
        terms = info["reward_terms"]
        costs = terms["intervention"] + terms["infeasible"]
        np.testing.assert_allclose(reward, raw_reward + costs)
        np.testing.assert_array_equal(terms["infeasible"] < 0, sf["beta_source"] != "policy")
        np.testing.assert_array_equal(terms["intervention"] < 0, sf["intervened"])
        assert "cost" in info
        if np.any(terminated | truncated):
            break


def test_vector_wrapper_checks_its_inputs():
    vec = make_vector(2)
    assert vec.action_space.shape == (2, 4) and vec.single_action_space.shape == (4,)
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((2, 4)))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="margin_max"):
        RiskActionVectorWrapper(vec.env, "Proposed", margin_max=-1.0)
    if "Proposed (sound)" in PRESETS and PRESETS["Proposed (sound)"].liveness:
        with pytest.raises(ValueError, match="liveness"):
            RiskActionVectorWrapper(vec.env, "Proposed (sound)")


def test_training_on_the_native_vector_env_equals_training_on_single_envs():
    """PPO on the native env behind RiskActionVectorWrapper learns exactly what it learns on a DummyVecEnv
    of RiskActionWrappers (same seeds): the same rollouts, hence the same weights."""
    pytest.importorskip("stable_baselines3")
    import torch as th
    from stable_baselines3 import PPO

    from agents.extractors import EXTRACTORS
    from crowd_bench import train

    th.set_num_threads(1)
    weights, episodes = {}, {}
    for vec_env in ("dummy", "native"):
        venv = train.make_vec_env({"num_obstacles": 5, "noise_std": 0.05, "time_limit": 2.0}, 3, "Proposed", vec_env,
                                  train.RiskAction())
        model = PPO("MultiInputPolicy", venv, n_steps=48, batch_size=72, n_epochs=1, seed=0, device="cpu",
                    policy_kwargs={"features_extractor_class": EXTRACTORS["crowdnav"], "net_arch": [8]})
        venv.seed(7)
        model.learn(288)
        weights[vec_env] = model.policy.state_dict()
        episodes[vec_env] = [(float(e["r"]), int(e["l"])) for e in model.ep_info_buffer]
    assert episodes["native"]
    assert [length for _, length in episodes["native"]] == [length for _, length in episodes["dummy"]]
    # Monitor rounds returns to 6 digits, VecMonitor keeps float32
    assert [r for r, _ in episodes["native"]] == pytest.approx([r for r, _ in episodes["dummy"]], abs=1e-5)
    for name, value in weights["dummy"].items():
        assert th.equal(weights["native"][name], value), name


# ---------------------------------------------------------------------------------------------- SB3
def test_sb3_save_load_round_trip(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.extractors import EXTRACTORS

    venv = DummyVecEnv([lambda: make(num_obstacles=3)])
    model = PPO("MultiInputPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"features_extractor_class": EXTRACTORS["crowdnav"], "net_arch": [16]})
    model.learn(16)
    model.save(tmp_path / "risk.zip")
    loaded = PPO.load(tmp_path / "risk.zip", device="cpu")
    assert loaded.action_space == venv.action_space
    obs = venv.reset()
    a, _ = model.predict(obs, deterministic=True)
    b, _ = loaded.predict(obs, deterministic=True)
    assert a.shape == (1, 4)
    assert np.array_equal(a, b)
    _, _, _, infos = venv.step(b)
    assert infos[0]["safety_filter"]["beta_source"] in BETA_SOURCES


# ---------------------------------------------------------------------------------------------- training and rows
def test_training_with_the_risk_action_starts_from_a_2d_policy(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from agents.rl import weights_dir
    from crowd_bench import train

    base = weights_dir() / "crowdnav.zip"
    meta = train.main(["--filter", "Proposed", "--risk-action", "--init-from", str(base), "--timesteps", "64",
                       "--n-envs", "1", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--lr", "1e-12",
                       "--final-noise-std", "0", "--val-episodes", "1", "--eval-episodes", "1",
                       "--env", "time_limit=2", "--no-progress", "--out", str(tmp_path)])
    assert meta["risk_action"]["margin_max"] == 0.3 and meta["filter"] == "Proposed"
    assert list(meta["final_eval"]) == ["sigma=0 filter=Proposed"]
    model = PPO.load(tmp_path / "model.zip", device="cpu")
    assert model.action_space.shape == (4,)
    # the control rows start from the trained 2-d policy (a learning rate of 1e-12 keeps them)
    old = PPO.load(base, device="cpu").policy.state_dict()["action_net.weight"]
    new = model.policy.state_dict()["action_net.weight"]
    assert np.allclose(new[:2].numpy(), old.numpy(), atol=1e-6)


def test_risk_action_needs_a_filter():
    from crowd_bench import train

    with pytest.raises(SystemExit):
        train.main(["--risk-action", "--timesteps", "64", "--no-progress"])


@pytest.mark.parametrize("name", ["CrowdNav + learned risk", "CrowdNav + learned risk (dense)"])
def test_learned_risk_row_runs_behind_the_risk_action_wrapper(name):
    pytest.importorskip("stable_baselines3")
    from crowd_bench.methods import build, get_method, policy_path
    from crowd_bench.runner import run_episode

    method = get_method(name)
    if not policy_path(method.policy).is_file():
        pytest.skip("learned-risk weights are not installed")
    built = build(method, {"num_obstacles": 5, "noise_std": 0.05, "time_limit": 3.0})
    assert isinstance(built.env, RiskActionWrapper)
    assert built.policy.act(built.env.reset(seed=0)[0]).shape == built.env.action_space.shape
    record = run_episode(built.env, built.policy, 30000, "deploy")
    assert record.steps > 0
    assert "risk_action" in method.fingerprint()


def test_filter_trained_row_runs_its_2d_policy_behind_the_adaptive_filter():
    pytest.importorskip("stable_baselines3")
    from agents.rl import read_metadata
    from crowd_bench.methods import build, get_method, policy_path
    from crowd_bench.runner import run_episode
    from safety_filter import SafetyFilterWrapper

    method = get_method("CrowdNav (trained with filter) + filter")
    meta = read_metadata(policy_path(method.policy))
    assert meta["filter"] == method.filter and meta["risk_action"] is None  # trained with the filter, adaptive beta
    built = build(method, {"num_obstacles": 5, "noise_std": 0.05, "time_limit": 3.0})
    assert isinstance(built.env, SafetyFilterWrapper)
    obs, _ = built.env.reset(seed=0)
    assert built.policy.act(obs).shape == (2,)
    assert run_episode(built.env, built.policy, 30000, "deploy").steps > 0
