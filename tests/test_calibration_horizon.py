"""Per-horizon-step calibration of the backup rollout (``FilterConfig.calibration_horizon``)."""

from __future__ import annotations

import dataclasses
from statistics import NormalDist

import gymnasium as gym
import numpy as np
import pytest
from filter_equality import go_to_goal, rollout

import crowd_gym  # noqa: F401 - registers the env
from safety_filter import SafetyFilter, make_config
from safety_filter.calibration import GROWTH_KEY, CalibrationSettings, Calibrator, HorizonCalibrator

DT = 0.1
STEPS = 15


def _settings(**kw) -> CalibrationSettings:
    return CalibrationSettings.from_config(make_config("Proposed (calibrated)", **kw))


@pytest.mark.parametrize(("overrides", "needed"), [
    ({"calibration_horizon": "yes"}, "True or False"),
    ({"calibration_horizon": 1}, "True or False"),
    ({"calibration_horizon": True, "backup": False, "backup_escape": False}, "backup=True"),
    ({"calibration_horizon": True, "calibration": False}, "calibration=True"),
    ({"calibration_horizon": True, "calibration_apply": "shift"}, "calibration_apply='radius'"),
])
def test_bad_settings_name_the_field(overrides, needed):
    with pytest.raises(ValueError, match="calibration_horizon") as err:
        make_config("Proposed (backup, escape)", **overrides)
    assert needed in str(err.value)


def test_off_by_default_and_key_neutral():
    from crowd_bench.runner import KEY_NEUTRAL_FILTER

    assert make_config("Proposed (backup, escape)").calibration_horizon is False
    assert KEY_NEUTRAL_FILTER["calibration_horizon"] is False
    assert SafetyFilter("Proposed (backup, escape)").calibrator().horizon is None
    on = SafetyFilter(make_config("Proposed (backup, escape)", calibration_horizon=True))
    assert on.calibrator().horizon.steps == 15  # round(1.5 s / 0.1 s)


class _Stream:
    """One robot and R rows, the robot retreating as fast as the rows approach (distances stay put).

    Each row's observed velocity under-estimates its speed by ``bias`` [m/s] and its observed position carries
    Gaussian noise ``noise`` [m]: the prediction for rollout step j (j + 1 steps ahead) comes closer by
    ``(j + 1) dt bias`` plus the difference of two noises, so its (1 - alpha) quantile grows linearly in j.
    """

    def __init__(self, rows=1, bias=0.1, noise=0.01, speed=0.5, seed=0):
        self.rng = np.random.default_rng(seed)
        self.rows, self.bias, self.noise, self.speed = rows, bias, noise, speed
        self.t = 0
        self.offset = np.zeros(rows)

    def observe(self, in_range=None):
        shift = -self.speed * DT * self.t
        robot = np.zeros((1, 2))
        robot[0, 0] = shift
        obstacles = np.zeros((1, self.rows, 5))
        obstacles[0, :, 0] = shift + 3.0 + np.arange(self.rows) + self.offset + self.rng.normal(0, self.noise,
                                                                                                 self.rows)
        obstacles[0, :, 1] = 2.0 * np.arange(self.rows)
        obstacles[0, :, 2] = -(self.speed - self.bias)
        obstacles[0, :, 4] = 0.3
        samples = obstacles[:, :, None, 0:2] + DT * obstacles[:, :, None, 2:4] + np.zeros((1, self.rows, 3, 2))
        mask = np.ones((1, self.rows), bool) if in_range is None else np.asarray(in_range, bool)[None]
        self.t += 1
        return robot, obstacles, mask, samples


def test_linear_error_growth_gives_growing_radii_at_miscoverage_alpha():
    """q_j grows with j near the true (1 - alpha) quantile; each step's miss rate is alpha within the bound."""
    eta, alpha, q_max, n = 0.005, 0.05, 0.3, 6000
    hc = HorizonCalibrator(_settings(calibration_rates=(eta,), calibration_alpha=alpha, calibration_max=q_max),
                           STEPS, DT)
    stream = _Stream()
    radii = np.array([hc.step(*stream.observe())[0, 0] for _ in range(n)])  # (n, J)
    late = np.median(radii[n // 2:], axis=0)
    assert np.all(np.diff(late) > 0)
    lag = np.arange(1, STEPS + 2)
    true = lag * DT * stream.bias + NormalDist().inv_cdf(1 - alpha) * np.sqrt(2) * stream.noise
    np.testing.assert_allclose(late, true, rtol=0.15)
    rate = hc.missed / hc.scored
    assert np.all(hc.scored == n - lag)
    assert np.all(np.abs(rate - alpha) <= (q_max + eta) / (eta * hc.scored))


def test_step_zero_is_the_one_step_calibration():
    """q_0 equals the one-step tracker's radius (same score, same update): the growth at step 0 vanishes."""
    settings = _settings()
    cal = Calibrator(settings, HorizonCalibrator(settings, STEPS, DT))
    stream = _Stream(rows=3, noise=0.03)
    for t in range(400):
        robot, obstacles, mask, samples = stream.observe()
        if t == 200:
            cal.reset()
        robot7 = np.concatenate([robot, np.zeros((1, 5))], axis=1)
        out = cal.step(robot7, obstacles, mask, samples, compiled=False)
        assert out.growth.shape == (1, 3, STEPS + 1)
        assert np.all(out.growth[..., 0] == 0.0)
    assert np.any(out.growth[..., -1] > 0.05)


def test_respawn_exit_and_reset_restart_a_row_from_the_pooled_tracker():
    """A respawned (or out-of-range) row is scored at step j only j + 1 steps after; until then it follows the
    env's pooled tracker of step j. A reset scores nothing until the predictions of the new episode arrive."""
    settings = _settings(calibration_rates=(0.005,))
    hc = HorizonCalibrator(settings, STEPS, DT)
    stream = _Stream(rows=2)
    for _ in range(100):
        hc.step(*stream.observe())
    lag = np.arange(1, STEPS + 2)
    for event in ("respawn", "exit"):
        before = hc.scored.copy()
        if event == "respawn":
            stream.offset[1] += 5.0
            radii = hc.step(*stream.observe())
        else:
            radii = hc.step(*stream.observe(in_range=[True, False]))
            assert np.all(np.isnan(radii[0, 1]))
            radii = hc.step(*stream.observe())
            before = before + 1  # row 0 on the exit step
        np.testing.assert_array_equal(hc.scored - before, np.ones(STEPS + 1))
        np.testing.assert_array_equal(radii[0, 1], hc._state.pooled_q[:, 0, 0])
        for m in range(1, STEPS + 2):
            before = hc.scored.copy()
            radii = hc.step(*stream.observe())
            np.testing.assert_array_equal(hc.scored - before, 1 + (m >= lag))
            fresh = m < lag
            np.testing.assert_array_equal(radii[0, 1][fresh], hc._state.pooled_q[fresh, 0, 0])
    hc.reset()
    radii = hc.step(*stream.observe())
    np.testing.assert_array_equal(hc._state.pooled_q[..., 0], np.full((STEPS + 1, 1), settings.initial))
    for m in range(1, STEPS + 2):
        before = hc.scored.copy()
        hc.step(*stream.observe())
        np.testing.assert_array_equal(hc.scored - before, 2 * (m >= lag))


def _records(sf, seed=20003, steps=120):
    return [(u, info) for _, u, info in rollout(sf, seed, steps, num_obstacles=20, noise_std=0.0)]


def _same_records(a, b):
    assert len(a) == len(b)
    for (ua, ia), (ub, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ua, ub)
        for f in dataclasses.fields(ia):
            va, vb = getattr(ia, f.name), getattr(ib, f.name)
            if f.name == "solve_time" or not isinstance(va, (bool, int, float, str, np.ndarray, np.generic)):
                continue  # the timing, and objects (the linearised problem) whose arrays the fields report
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=f.name)


def test_zero_growth_gives_the_records_of_the_option_off(monkeypatch):
    """With every q_j forced to q_0 the option changes nothing (the layer's numpy rollout with the growth equals
    the compiled one without): off, the preset's records are today's; on, only the per-step radius differs."""
    off = _records(SafetyFilter(make_config("Proposed (backup, escape)")))
    step = Calibrator.step

    def zero_growth(self, *args, **kw):
        out = step(self, *args, **kw)
        return dataclasses.replace(out, growth=np.zeros_like(out.growth))

    monkeypatch.setattr(Calibrator, "step", zero_growth)
    sf = SafetyFilter(make_config("Proposed (backup, escape)", calibration_horizon=True))
    _same_records(off, _records(sf))
    assert any(i.backup_replaced for _, i in off)  # the search ran, with the growth on its numpy path
    assert sf.calibrator().horizon.scored.sum() > 0
    monkeypatch.undo()
    on = _records(SafetyFilter(make_config("Proposed (backup, escape)", calibration_horizon=True)))
    margins_off = np.array([i.backup_margin for _, i in off[:len(on)]])
    margins_on = np.array([i.backup_margin for _, i in on[:len(off)]])
    assert not np.array_equal(margins_off, margins_on)


def test_growth_reaches_the_rollout_clearance():
    """A growth of g at every step lowers each rollout's clearance by g (the reference horizon check)."""
    from safety_filter import backup

    sf = SafetyFilter(make_config("Proposed (backup, escape)", calibration_horizon=True))
    settings = backup.settings_of(sf)
    rng = np.random.default_rng(3)
    robot = np.zeros((2, 7))
    robot[:, 2] = 0.4
    obstacles = np.zeros((2, 4, 5))
    obstacles[..., 0:2] = rng.uniform(1.0, 3.0, (2, 4, 2))
    obstacles[..., 2:4] = rng.normal(0, 0.5, (2, 4, 2))
    obstacles[..., 4] = 0.3
    samples = obstacles[:, :, None, 0:2] + rng.normal(0, 0.02, (2, 4, 5, 2))
    weights = np.full((2, 4, 5), 0.2)
    in_range = np.ones((2, 4), bool)
    r_safe = np.full((2, 4), 0.6)
    u = rng.normal(0, 1, (2, 2))
    base, _ = backup.check(sf, settings, robot, obstacles, samples, weights, in_range, r_safe, u, compiled=False)
    fast, _ = backup.check(sf, settings, robot, obstacles, samples, weights, in_range, r_safe, u, compiled=True)
    grown, _ = backup.check(sf, settings, robot, obstacles, samples, weights, in_range, r_safe, u,
                            growth=np.full((2, 4, settings.steps + 1), 0.05))
    zero, _ = backup.check(sf, settings, robot, obstacles, samples, weights, in_range, r_safe, u,
                           growth=np.zeros((2, 4, settings.steps + 1)))
    np.testing.assert_allclose(fast, base, atol=1e-12)
    np.testing.assert_array_equal(zero, base)
    np.testing.assert_allclose(grown, base - 0.05, atol=1e-12)
    assert GROWTH_KEY == "calibration_horizon_growth"


def test_batch_equals_single_per_env():
    """filter_batch keeps one horizon state per env: each env's control and record equal a single filter's."""
    config = make_config("Proposed (backup, escape)", calibration_horizon=True)
    num = 2
    envs = [gym.make("CrowdNav-CVaR-v0", num_obstacles=20, noise_std=0.0) for _ in range(num)]
    obs = [e.reset(seed=20040 + i)[0] for i, e in enumerate(envs)]
    batch_sf = SafetyFilter.for_env(envs[0], config)
    singles = [SafetyFilter.for_env(envs[0], config) for _ in range(num)]
    for _ in range(60):
        stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        u_nom = np.stack([go_to_goal(o) for o in obs])
        u_b, info = batch_sf.filter_batch(stacked, u_nom)
        for i in range(num):
            u_s, finfo = singles[i].filter(obs[i], u_nom[i])
            np.testing.assert_array_equal(u_b[i], u_s)
            assert info.extra["backup_margin"][i] == finfo.backup_margin
        for i in range(num):
            obs[i], _, term, trunc, _ = envs[i].step(u_b[i])
            if term or trunc:
                obs[i] = envs[i].reset(seed=20100 + i)[0]
                batch_sf.reset(i)
                singles[i].reset()
    np.testing.assert_array_equal(batch_sf.calibrator(batched=True).horizon.scored,
                                  sum(s.calibrator().horizon.scored for s in singles))


def test_risk_action_wrapper_carries_the_growth_to_its_level_filters():
    """The risk-action wrapper calibrates once per step with the horizon tracker; its steps run."""
    from safety_filter import RiskActionWrapper

    config = make_config("Proposed (backup, escape)", calibration_horizon=True)
    env = RiskActionWrapper(gym.make("CrowdNav-CVaR-v0", num_obstacles=8, noise_std=0.0), config)
    obs, _ = env.reset(seed=20040)
    rng = np.random.default_rng(1)
    for _ in range(30):
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if term or trunc:
            break
    horizon = env.filters._calibrators[False].horizon
    assert horizon is not None and horizon.scored[0] > 0
    assert np.isfinite(env.last_info.backup_margin)
