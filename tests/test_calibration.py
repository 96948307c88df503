"""Online calibration of the prediction samples (safety_filter.calibration) and the out-of-model env options."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from filter_equality import compiled_path, go_to_goal, rollout

import crowd_gym  # noqa: F401 - registers the env
from safety_filter import PRESETS, SafetyFilter, make_config
from safety_filter.calibration import CalibrationSettings, Calibrator, calibrate_observation


def _settings(**kw) -> CalibrationSettings:
    return CalibrationSettings.from_config(make_config("Proposed (calibrated)", **kw))


def _scene(robot_xy, obstacle_xy, sample_xy, rows=1, samples=4):
    """Arrays (B=1) of one robot and ``rows`` identical obstacles whose samples all sit at ``sample_xy``."""
    robot = np.zeros((1, 7))
    robot[0, 0:2] = robot_xy
    robot[0, 6] = 0.3
    obstacles = np.zeros((1, rows, 5))
    obstacles[0, :, 0:2] = obstacle_xy
    obstacles[0, :, 4] = 0.3
    s = np.zeros((1, rows, samples, 2))
    s[0, :, :] = sample_xy
    return robot, obstacles, np.ones((1, rows), bool), s


def test_long_run_miss_rate_is_alpha_within_the_tracking_bound():
    """Quantile tracking: |miss rate - alpha| <= (q_max + eta) / (eta T), and q nears the error's quantile."""
    eta, alpha, q_max, steps = 0.005, 0.05, 0.3, 12_000
    cal = Calibrator(_settings(calibration_rates=(eta,), calibration_alpha=alpha, calibration_max=q_max))
    rng = np.random.default_rng(0)
    misses, radii = [], []
    cal.step(*_scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0)))
    for _ in range(steps):
        e = rng.exponential(0.01)  # the obstacle comes this much closer than every sample predicted
        out = cal.step(*_scene((0.0, 0.0), (3.0 - e, 0.0), (3.0, 0.0)))
        misses.append(out.miss[0, 0])
        radii.append(out.radius[0, 0])
    rate = float(np.mean(misses))
    assert abs(rate - alpha) <= (q_max + eta) / (eta * steps)
    true_quantile = -0.01 * np.log(alpha)
    assert np.median(radii[steps // 2:]) == pytest.approx(true_quantile, rel=0.25)


@pytest.mark.parametrize("score", ["egocentric", "isotropic"])
def test_scores(score):
    """Egocentric: only approaches count; isotropic: any distance to the nearest sample."""
    cal = Calibrator(_settings(calibration_score=score))
    cal.step(*_scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0)))
    away = cal.step(*_scene((0.0, 0.0), (3.1, 0.0), (3.0, 0.0)))  # 0.1 m farther than predicted
    expected = 0.0 if score == "egocentric" else 0.1
    assert away.score[0, 0] == pytest.approx(expected, abs=1e-12)
    closer = cal.step(*_scene((0.0, 0.0), (2.9, 0.0), (3.0, 0.0)))
    assert closer.score[0, 0] == pytest.approx(0.1, abs=1e-12)
    assert closer.miss[0, 0] == 1.0


def test_respawn_and_entry_are_not_scored_and_start_from_the_pooled_radius():
    cal = Calibrator(_settings(calibration_initial=0.02, calibration_rates=(0.002,)))
    first = cal.step(*_scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0)))
    assert np.isnan(first.miss).all() and first.radius[0, 0] == pytest.approx(0.02)
    for _ in range(30):  # errors of 5 cm push the radius up
        cal.step(*_scene((0.0, 0.0), (2.95, 0.0), (3.0, 0.0)))
    grown = cal.step(*_scene((0.0, 0.0), (2.95, 0.0), (3.0, 0.0))).radius[0, 0]
    assert grown > 0.02
    jumped = cal.step(*_scene((0.0, 0.0), (-3.0, 2.0), (3.0, 0.0)))  # a 6 m jump: a respawned obstacle
    assert np.isnan(jumped.miss[0, 0]) and np.isnan(jumped.score[0, 0])
    pooled = cal._state.pooled_q[0, 0]
    assert jumped.radius[0, 0] == pytest.approx(pooled)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("key", ["robot", "obstacles", "obstacle_mask", "prediction_samples"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_observation_is_left_to_the_filter_and_scores_nothing(compiled, key, bad):
    """One NaN / inf entry in any key: the observation comes back unchanged, an all-NaN step, the state untouched."""
    robot, obstacles, in_range, samples = _scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0), rows=2)
    obs = {"robot": robot[0], "obstacles": obstacles[0], "obstacle_mask": in_range[0].astype(float),
           "prediction_samples": samples[0], "prediction_weights": np.full((2, 4), 0.25)}
    spoiled = {**obs, key: obs[key].copy()}
    spoiled[key].reshape(-1)[-1] = bad
    with compiled_path(compiled):
        cal, plain = Calibrator(_settings(calibration_initial=0.05)), Calibrator(_settings(calibration_initial=0.05))
        _, good = calibrate_observation(cal, obs, batched=False)
        calibrate_observation(plain, obs, batched=False)
        assert np.isfinite(good.radius).all()  # a finite observation is calibrated
        out, step = calibrate_observation(cal, spoiled, batched=False)
        assert all(out[k] is spoiled[k] for k in spoiled)
        assert np.isnan(step.radius).all() and np.isnan(step.miss).all()
        again, expected = (calibrate_observation(c, obs, batched=False)[1] for c in (cal, plain))
    for name in ("radius", "miss", "score"):  # as if the refused step had not been: the state was left alone
        np.testing.assert_array_equal(getattr(again, name), getattr(expected, name), err_msg=name)
    assert np.isfinite(again.miss).all()


def test_masked_rows_are_neither_scored_nor_inflated():
    cal = Calibrator(_settings(calibration_initial=0.05))
    robot, obstacles, in_range, samples = _scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0), rows=2)
    in_range[0, 1] = False
    out = cal.step(robot, obstacles, in_range, samples)
    assert out.obstacles[0, 0, 4] == pytest.approx(0.35) and out.obstacles[0, 1, 4] == pytest.approx(0.3)
    assert np.isnan(out.radius[0, 1])
    out = cal.step(robot, obstacles, in_range, samples)
    assert np.isfinite(out.miss[0, 0]) and np.isnan(out.miss[0, 1])


def test_reset_starts_an_episode_afresh():
    cal = Calibrator(_settings(calibration_rates=(0.002,)))
    for x in (3.0, 2.9, 2.8, 2.7):
        cal.step(*_scene((0.0, 0.0), (x, 0.0), (x + 0.1, 0.0)))
    assert cal.step(*_scene((0.0, 0.0), (2.6, 0.0), (2.7, 0.0))).radius[0, 0] > 0
    cal.reset()
    out = cal.step(*_scene((0.0, 0.0), (2.5, 0.0), (2.6, 0.0)))
    assert np.isnan(out.miss).all() and out.radius[0, 0] == 0.0


def test_shift_moves_every_sample_toward_the_robot_by_the_radius():
    cal = Calibrator(_settings(calibration_apply="shift", calibration_initial=0.04))
    robot, obstacles, in_range, samples = _scene((0.0, 0.0), (3.0, 0.0), (3.0, 0.0))
    samples[0, 0, 1] = (2.0, 2.0)
    out = cal.step(robot, obstacles, in_range, samples)
    before = np.linalg.norm(samples[0, 0], axis=-1)
    after = np.linalg.norm(out.samples[0, 0], axis=-1)
    np.testing.assert_allclose(before - after, 0.04, atol=1e-12)
    np.testing.assert_array_equal(out.obstacles, obstacles)  # the radius is left alone


def test_miss_and_radius_match_an_own_check_on_a_rollout():
    """The reported miss is recomputed from the raw observations and the radius reported one step earlier."""
    sf = SafetyFilter.for_env(gym.make("CrowdNav-CVaR-v0"), "Proposed (calibrated)")
    steps = rollout(sf, seed=20011, steps=120, num_obstacles=10, noise_std=0.0)
    checked = 0
    for (prev, _, prev_info), (obs, _, info) in zip(steps, steps[1:], strict=False):
        p_r = obs["robot"][0:2]
        for i in range(obs["obstacles"].shape[0]):
            both = prev["obstacle_mask"][i] == 1 and obs["obstacle_mask"][i] == 1
            moved = np.linalg.norm(obs["obstacles"][i, 0:2] - prev["obstacles"][i, 0:2])
            if not both or moved > 1.0:
                assert np.isnan(info.calibration_miss[i])
                continue
            closest = min(np.linalg.norm(s - p_r) for s in prev["prediction_samples"][i])
            score = max(0.0, closest - np.linalg.norm(obs["obstacles"][i, 0:2] - p_r))
            assert info.calibration_miss[i] == float(score > prev_info.calibration_radius[i])
            checked += 1
        in_range = obs["obstacle_mask"] == 1
        assert np.all(np.isfinite(info.calibration_radius[in_range]))
        assert np.all(info.calibration_radius[in_range] >= 0) and np.all(info.calibration_radius[in_range] <= 0.3)
    assert checked > 100


def test_radius_enters_the_safe_radius():
    """The filter sees each in-range obstacle's radius grown by the calibration radius."""
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=10, noise_std=0.0)
    plain = SafetyFilter.for_env(env, "Proposed (sound)")
    cal = SafetyFilter.for_env(env, "Proposed (calibrated)", calibration_initial=0.07)
    obs, _ = env.reset(seed=20003)
    for _ in range(30):
        _, a = plain.filter(obs, go_to_goal(obs))
        _, b = cal.filter(obs, go_to_goal(obs))
        used = a.in_range & b.in_range
        np.testing.assert_allclose(b.r_safe[used] - a.r_safe[used], b.calibration_radius[used], atol=1e-12)
        assert np.isnan(a.calibration_radius).all() and np.isnan(a.calibration_miss).all()
        obs, *_ = env.step(go_to_goal(obs))


def test_batch_equals_single_per_env():
    """filter_batch keeps one calibration state per env: each env's result equals a single filter's."""
    num = 3
    envs = [gym.make("CrowdNav-CVaR-v0", num_obstacles=8, noise_std=0.0) for _ in range(num)]
    obs = [e.reset(seed=20020 + i)[0] for i, e in enumerate(envs)]
    batch_sf = SafetyFilter.for_env(envs[0], "Proposed (calibrated)")
    singles = [SafetyFilter.for_env(envs[0], "Proposed (calibrated)") for _ in range(num)]
    for _ in range(40):
        stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        u_nom = np.stack([go_to_goal(o) for o in obs])
        u_b, info = batch_sf.filter_batch(stacked, u_nom)
        for i in range(num):
            u_s, finfo = singles[i].filter(obs[i], u_nom[i])
            np.testing.assert_allclose(u_b[i], u_s, atol=1e-9)
            np.testing.assert_array_equal(info.extra["calibration_radius"][i], finfo.calibration_radius)
            np.testing.assert_array_equal(info.extra["calibration_miss"][i], finfo.calibration_miss)
        for i in range(num):
            obs[i], _, term, trunc, _ = envs[i].step(u_b[i])
            if term or trunc:
                obs[i] = envs[i].reset(seed=20100 + i)[0]
                batch_sf.reset(i)
                singles[i].reset()


def test_same_observations_give_the_same_radii():
    a = rollout(SafetyFilter("Proposed (calibrated)"), 20031, 60, num_obstacles=10, noise_std=0.0)
    b = rollout(SafetyFilter("Proposed (calibrated)"), 20031, 60, num_obstacles=10, noise_std=0.0)
    for (_, _, ia), (_, _, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ia.calibration_radius, ib.calibration_radius)
        np.testing.assert_array_equal(ia.u_safe, ib.u_safe)


def test_calibration_wraps_a_single_observation_without_changing_it():
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=5)
    obs, _ = env.reset(seed=3)
    copy = {k: v.copy() for k, v in obs.items()}
    cal = Calibrator(_settings(calibration_initial=0.05))
    seen, step = calibrate_observation(cal, obs, batched=False)
    for k in obs:
        np.testing.assert_array_equal(obs[k], copy[k])
    in_range = obs["obstacle_mask"] == 1
    np.testing.assert_allclose(seen["obstacles"][in_range, 4] - obs["obstacles"][in_range, 4], 0.05)
    assert step.radius.shape == (1, 5)


@pytest.mark.parametrize(("field", "value"), [
    ("calibration_alpha", 0.0), ("calibration_alpha", 0.7), ("calibration_score", "mean"),
    ("calibration_apply", "inflate"), ("calibration_rates", ()), ("calibration_rates", (0.01, -1.0)),
    ("calibration_max", 0.0), ("calibration_initial", 1.0), ("calibration", 1),
])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"FilterConfig.{field}"):
        make_config("Proposed (calibrated)", **{field: value})


def test_presets_pin_the_earlier_rows():
    """The earlier presets keep calibration off, so committed tables keep their meaning."""
    calibrated = PRESETS["Proposed (calibrated)"]
    assert calibrated.calibration and calibrated.replace(
        calibration=False, calibration_alpha=0.05, calibration_rates=(0.002,)) == PRESETS["Proposed (sound)"]
    built_on_it = ("Proposed (calibrated)", "Proposed (backup)", "Proposed (backup, escape)", "Proposed (dense)",
                   "Proposed (backup, near-clear escape)")
    assert not any(cfg.calibration for name, cfg in PRESETS.items() if name not in built_on_it)


# ------------------------------------------------------------------------ out-of-model env options
def test_mixed_crowd_commands_orca_on_even_and_sfm_on_odd_obstacles():
    pytest.importorskip("pyrvo")
    velocity = {}
    for policy in ("sfm", "orca", "mixed"):
        env = gym.make("CrowdNav-CVaR-v0", num_obstacles=6, noise_std=0.0, obstacle_policy=policy)
        env.reset(seed=11)
        env.step(np.zeros(2))
        velocity[policy] = env.unwrapped.crowd.velocities.copy()
    np.testing.assert_allclose(velocity["mixed"][0::2], velocity["orca"][0::2], atol=1e-12)
    np.testing.assert_allclose(velocity["mixed"][1::2], velocity["sfm"][1::2], atol=1e-12)
    assert not np.allclose(velocity["sfm"][0::2], velocity["orca"][0::2])


def test_biased_predictor_under_estimates_speed():
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=5, noise_std=0.0, prediction_bias=0.2, sensor_range=100.0)
    env.reset(seed=4)
    obs, *_ = env.step(np.zeros(2))  # the obstacles start at rest
    p, v = obs["obstacles"][:, 0:2].astype(float), obs["obstacles"][:, 2:4].astype(float)
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(10):
        obs, *_ = env.step(np.zeros(2))
    p, v = obs["obstacles"][:, 0:2].astype(float), obs["obstacles"][:, 2:4].astype(float)
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    assert (speed > 0.2).any() and (speed > 0).all()
    expected = p + 0.1 * v * np.maximum(speed - 0.2, 0.0) / speed
    np.testing.assert_allclose(obs["prediction_samples"].mean(axis=1), expected, atol=1e-5)
    with pytest.raises(ValueError, match="prediction_bias"):
        gym.make("CrowdNav-CVaR-v0", prediction_bias=-0.1)
    with pytest.raises(ValueError, match="prediction_bias"):
        gym.make_vec("CrowdNav-CVaR-v0", num_envs=2, prediction_bias=0.1)


@pytest.mark.parametrize("score", ["egocentric", "isotropic"])
@pytest.mark.parametrize("rates", [(0.004,), (0.001, 0.004, 0.02)])
def test_compiled_update_equals_the_reference(score, rates):
    """Random batches with entries, exits, respawns and robot jumps: the same radii, misses and scores."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(7)
    settings = _settings(calibration_score=score, calibration_rates=rates, calibration_initial=0.01)
    ref, fast = Calibrator(settings), Calibrator(settings)
    b, r, n = 4, 6, 5
    robot = np.zeros((b, 7))
    pos = rng.uniform(-4, 4, (b, r, 2))
    for t in range(80):
        robot[:, 0:2] += rng.normal(0, 0.05, (b, 2))
        if t == 40:
            robot[1, 0:2] += 5.0  # a new episode without reset()
        pos = pos + rng.normal(0, 0.05, pos.shape)
        if t % 17 == 0:
            pos[rng.integers(b), rng.integers(r)] += 6.0  # a respawn
        obstacles = np.concatenate([pos, np.zeros((b, r, 2)), np.full((b, r, 1), 0.3)], axis=-1)
        in_range = rng.random((b, r)) > 0.2
        samples = pos[:, :, None, :] + rng.normal(0, 0.03, (b, r, n, 2))
        if t == 60:
            ref.reset(2)
            fast.reset(2)
        a = ref.step(robot, obstacles, in_range, samples, compiled=False)
        c = fast.step(robot, obstacles, in_range, samples, compiled=True)
        for name in ("radius", "miss", "score", "obstacles", "samples"):
            np.testing.assert_allclose(getattr(c, name), getattr(a, name), rtol=0, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("vector", [False, True])
def test_records_count_coverage_of_a_calibrated_episode(vector):
    """The episode record counts the scored steps and misses the filter reported (single and lockstep runners)."""
    from crowd_bench.methods import get_method
    from crowd_bench.runner import EpisodeSpec, run_spec
    from crowd_bench.schema import Protocol

    spec = EpisodeSpec(get_method("Proposed (calibrated)"), (("noise_std", 0.0), ("num_obstacles", 10)), 20005,
                       Protocol.DEPLOY)
    if vector:
        from crowd_bench.vector_runner import run_specs_vectorised

        (record,) = run_specs_vectorised([spec], num_envs=2)
    else:
        record = run_spec(spec)
    assert record.error == ""
    # an own count: the same episode through the default wrapper, misses where scored
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=10, noise_std=0.0)
    sf = SafetyFilter.for_env(env, "Proposed (calibrated)")
    from agents import GoToGoal

    policy = GoToGoal.for_env(env)
    obs, _ = env.reset(seed=20005)
    scored = misses = 0
    while True:
        u, info = sf.filter(obs, policy.act(obs))
        scored += int(info.calibration_scored.sum())
        misses += int(np.nansum(info.calibration_miss[info.calibration_scored]))
        obs, _, term, trunc, _ = env.step(u)
        if term or trunc:
            break
    assert scored > 100
    assert (record.coverage_scored, record.coverage_misses) == (scored, misses)
    assert 0.0 < record.calibration_radius_mean < 0.3


def test_risk_action_wrapper_calibrates_once_per_step():
    """Whichever level filter acts, the calibration sees every step: radii equal a standalone calibrator's."""
    from safety_filter import RiskActionWrapper

    env = RiskActionWrapper(gym.make("CrowdNav-CVaR-v0", num_obstacles=8, noise_std=0.0), "Proposed (calibrated)")
    own = Calibrator(CalibrationSettings.from_config(make_config("Proposed (calibrated)")))
    obs, _ = env.reset(seed=20040)
    rng = np.random.default_rng(1)
    scored = 0
    for _ in range(40):
        expected = calibrate_observation(own, obs, batched=False)[1]
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, _, term, trunc, info = env.step(action)
        fi = env.last_info
        np.testing.assert_array_equal(fi.calibration_radius, expected.radius[0])
        np.testing.assert_array_equal(fi.calibration_miss, expected.miss[0])
        scored += int(fi.calibration_scored.sum())
        if term or trunc:
            break
    assert scored > 20


def test_calibration_report_regenerates_from_the_committed_records(capsys):
    """Both tables of docs/results.md come from the committed records (no episode is run)."""
    from scripts.calibration_report import main

    assert main([]) == 0
    out = capsys.readouterr().out
    figure3, matrix, rl = out.strip().split("\n\n")
    rows = [line for line in figure3.splitlines()[2:] if line.startswith("|")]
    assert len(rows) == 11 and all(row.split("|")[3].strip() == "60" for row in rows)
    cells = [line for line in matrix.splitlines()[2:] if line.startswith("|")]
    assert len(cells) == 28 and all(cell.split("|")[4].strip() == "40" for cell in cells)
    policies = [line for line in rl.splitlines()[2:] if line.startswith("|")]
    assert len(policies) == 4 and all(row.split("|")[2].strip() == "120" for row in policies)
