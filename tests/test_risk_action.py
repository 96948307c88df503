"""RiskActionWrapper: the policy chooses (nominal control, beta, margin); the filter keeps its guarantees."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym
from safety_filter import PRESETS, SafetyFilter
from safety_filter.risk_action import BETA_SOURCES, RiskActionSpace, RiskActionWrapper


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


def test_learned_risk_row_runs_behind_the_risk_action_wrapper():
    pytest.importorskip("stable_baselines3")
    from crowd_bench.methods import build, get_method, policy_path
    from crowd_bench.runner import run_episode

    method = get_method("CrowdNav + learned risk")
    if not policy_path(method.policy).is_file():
        pytest.skip("learned-risk weights are not installed")
    built = build(method, {"num_obstacles": 5, "noise_std": 0.05, "time_limit": 3.0})
    assert isinstance(built.env, RiskActionWrapper)
    assert built.policy.act(built.env.reset(seed=0)[0]).shape == built.env.action_space.shape
    record = run_episode(built.env, built.policy, 30000, "deploy")
    assert record.steps > 0
    assert "risk_action" in method.fingerprint()
