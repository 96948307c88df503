"""PPO with the attention extractors: smoke training, save/load, vector envs, policy wrapper, train script."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

th = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import crowd_gym  # noqa: E402
from agents.extractors import CrowdNavExtractor, CrowdNavPPExtractor  # noqa: E402
from agents.rl import SB3Policy, load_policy  # noqa: E402

th.set_num_threads(1)
EXTRACTORS = [CrowdNavExtractor, CrowdNavPPExtractor]


def _env(**overrides) -> gym.Env:
    unit = np.ones(2, np.float32)  # float32 bounds, as scripts/train.py, so the Box keeps its dtype
    return gym.wrappers.RescaleAction(gym.make(crowd_gym.ENV_ID, **overrides), -unit, unit)


def _model(cls, n_envs: int = 2, seed: int = 0) -> PPO:
    venv = DummyVecEnv([_env for _ in range(n_envs)])
    return PPO(
        "MultiInputPolicy",
        venv,
        n_steps=64,
        batch_size=64,
        n_epochs=2,
        seed=seed,
        device="cpu",
        policy_kwargs=dict(features_extractor_class=cls, net_arch=dict(pi=[32], vf=[32])),
    )


@pytest.fixture(scope="module", params=EXTRACTORS, ids=["crowdnav", "crowdnav++"])
def trained(request):
    """A model per extractor after a 256-step smoke training, with its initial parameters."""
    model = _model(request.param)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(256)
    return model, before


def test_smoke_training_runs_and_updates_the_extractor(trained):
    model, before = trained
    assert model.num_timesteps >= 256
    after = model.policy.state_dict()
    changed = [k for k in after if k.startswith("features_extractor.") and not th.equal(before[k], after[k])]
    assert changed, "PPO updates did not reach the features extractor"
    assert all(th.isfinite(v).all() for v in after.values())


def test_save_load_round_trip_gives_identical_actions(trained, tmp_path):
    model, _ = trained
    env = _env()
    observations = []
    obs, _ = env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(20):
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    model.save(tmp_path / "m.zip")
    loaded = PPO.load(tmp_path / "m.zip", device="cpu")
    assert type(loaded.policy.features_extractor) is type(model.policy.features_extractor)
    for o in observations:
        a, _ = model.predict(o, deterministic=True)
        b, _ = loaded.predict(o, deterministic=True)
        np.testing.assert_array_equal(a, b)


def test_predict_on_a_vector_env(trained):
    model, _ = trained
    venv = DummyVecEnv([_env for _ in range(3)])
    venv.seed(11)
    obs = venv.reset()
    for _ in range(5):
        actions, _ = model.predict(obs, deterministic=False)
        assert actions.shape == (3, 2)
        assert np.all(np.abs(actions) <= 1.0)
        obs, rewards, dones, infos = venv.step(actions)
        assert rewards.shape == (3,)
    venv.close()


def test_policy_wrapper_acts_in_physical_units(trained):
    model, _ = trained
    policy = SB3Policy(model, action_limit=3.0)
    env = gym.make(crowd_gym.ENV_ID)
    obs, _ = env.reset(seed=5)
    policy.reset()
    for _ in range(10):
        action = policy.act(obs)
        assert action.shape == (2,) and action.dtype == np.float64
        assert np.all(np.abs(action) <= 3.0)
        normalised, _ = policy.predict(obs)
        np.testing.assert_allclose(action, normalised * 3.0, rtol=1e-6, atol=1e-6)
        obs, *_ = env.step(action)


def test_policy_wrapper_accepts_another_number_of_obstacles(trained):
    model, _ = trained
    env = gym.make(crowd_gym.ENV_ID, num_obstacles=12)
    obs, _ = env.reset(seed=1)
    action = SB3Policy(model, 3.0).act(obs)
    assert action.shape == (2,) and np.all(np.isfinite(action))


def test_load_policy_needs_an_action_limit(trained, tmp_path):
    model, _ = trained
    model.save(tmp_path / "bare.zip")
    with pytest.raises(ValueError, match="action_limit"):
        load_policy(tmp_path / "bare.zip")
    assert load_policy(tmp_path / "bare", action_limit=2.0).action_limit == 2.0
    (tmp_path / "bare.json").write_text(json.dumps({"env": {"action_limit": 3.0}}))
    assert load_policy(tmp_path / "bare.zip").action_limit == 3.0
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.zip")


def test_train_script_writes_model_metadata_and_logs(tmp_path):
    from scripts.train import main

    out = tmp_path / "run"
    meta = main([
        "--policy", "crowdnav++", "--timesteps", "256", "--n-envs", "2", "--n-steps", "64", "--batch-size", "64",
        "--n-epochs", "1", "--eval-every", "128", "--val-episodes", "1", "--eval-episodes", "1",
        "--final-noise-std", "0", "--net-arch", "16", "--env", "time_limit=10", "--no-progress", "--out", str(out),
    ])
    for name in ("model.zip", "model.json", "best_model.zip", "best_model.json", "evaluations.jsonl"):
        assert (out / name).is_file(), name
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    saved = json.loads((out / "model.json").read_text())
    assert saved == meta
    assert saved["timesteps"] >= 256 and saved["steps_per_s"] > 0 and saved["seed"] == 0
    assert saved["command"].startswith("python scripts/train.py --policy crowdnav++")
    assert set(saved["final_eval"]) == {"sigma=0"}
    assert saved["env"]["action_limit"] == 3.0
    policy = load_policy(out / "model.zip")
    obs, _ = gym.make(crowd_gym.ENV_ID).reset(seed=0)
    assert np.all(np.abs(policy.act(obs)) <= 3.0)


def test_train_script_with_the_safety_filter_in_the_loop(tmp_path):
    import safety_filter.wrappers  # noqa: F401
    from scripts.train import main

    meta = main([
        "--policy", "crowdnav", "--timesteps", "128", "--n-envs", "2", "--n-steps", "64", "--batch-size", "64",
        "--n-epochs", "1", "--filter", "Proposed", "--val-episodes", "1", "--eval-episodes", "1",
        "--final-noise-std", "0.05", "--net-arch", "16", "--env", "time_limit=5", "--no-progress",
        "--out", str(tmp_path),
    ])
    assert meta["filter"] == "Proposed"
    assert set(meta["final_eval"]) == {"sigma=0.05", "sigma=0.05 filter=Proposed"}


def test_training_env_factory_puts_the_filter_inside_the_rescaling():
    import safety_filter.wrappers  # noqa: F401
    from scripts.train import make_train_env

    env = make_train_env({"num_obstacles": 5}, "Proposed")()
    assert np.allclose(env.action_space.low, -1.0) and np.allclose(env.action_space.high, 1.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0, 1.0], np.float32))
    np.testing.assert_allclose(info["safety_filter"]["u_nominal"], [3.0, 3.0])


def test_native_training_env_puts_the_batched_filter_inside_the_rescaling():
    from crowd_bench.train import make_vec_env

    venv = make_vec_env({"num_obstacles": 5}, 2, "Proposed", "native")
    assert np.allclose(venv.action_space.low, -1.0) and np.allclose(venv.action_space.high, 1.0)
    venv.seed(0)
    venv.reset()
    _, _, _, infos = venv.step(np.array([[1.0, 1.0], [-1.0, 0.0]], np.float32))
    np.testing.assert_allclose(infos[0]["safety_filter"]["u_nominal"], [3.0, 3.0])
    np.testing.assert_allclose(infos[1]["safety_filter"]["u_nominal"], [-3.0, 0.0])
    venv.close()


def test_native_vector_env_refuses_orca_obstacles_on_the_command_line():
    from scripts.train import main

    with pytest.raises(SystemExit):
        main(["--env", "obstacle_policy=orca", "--timesteps", "64", "--no-progress"])


def test_filter_options_reach_the_training_filter_and_are_validated():
    """``--filter-option KEY=VALUE`` overrides the preset of the training loop (a FilterConfig), bad fields are
    refused by name, and an option without ``--filter`` is an error."""
    from crowd_bench.train import build_parser, check_args, filter_spec

    parser = build_parser()
    args = parser.parse_args(["--filter", "Proposed (sound)", "--filter-option", "second_order=false",
                              "--timesteps", "64"])
    check_args(parser, args)
    spec = filter_spec(args)
    assert spec.second_order is False and spec.formulation == "sound"
    plain = parser.parse_args(["--filter", "Proposed (sound)", "--timesteps", "64"])
    assert filter_spec(plain) == "Proposed (sound)"
    for argv in (["--filter", "Proposed (sound)", "--filter-option", "no_such_field=1"],
                 ["--filter-option", "second_order=false"]):
        bad = parser.parse_args([*argv, "--timesteps", "64"])
        with pytest.raises(SystemExit):
            check_args(parser, bad)


def test_an_env_preset_keeps_its_own_obstacles_noise_and_robot_unless_named():
    """``--preset`` (or ``--env preset=...``) is not overridden by the command line's defaults; explicit options
    win over it; without a preset the training defaults apply."""
    from agents.metadata import training_env
    from crowd_bench.train import TRAIN_DEFAULTS, build_parser, env_overrides, recorded_env
    from crowd_gym import CrowdNavConfig

    parser = build_parser()
    for argv in (["--preset", "diffcvar"], ["--env", "preset=diffcvar"]):
        config = CrowdNavConfig.from_kwargs(**env_overrides(parser.parse_args(argv)))
        assert (config.num_obstacles, config.robot, config.noise_mixture is not None) == (20, "holonomic", True)
    named = env_overrides(parser.parse_args(["--preset", "diffcvar", "--num-obstacles", "7"]))
    assert CrowdNavConfig.from_kwargs(**named).num_obstacles == 7
    assert env_overrides(parser.parse_args([])) == TRAIN_DEFAULTS
    recorded = recorded_env(env_overrides(parser.parse_args(["--preset", "diffcvar"])), 1.5)
    assert training_env({"env": recorded}) == {"robot": "holonomic", "max_speed": 1.5}  # checkable without the preset
    with pytest.raises(SystemExit):
        parser.parse_args(["--preset", "no-such-preset"])
