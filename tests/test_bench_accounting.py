"""Collision, freeze and coverage accounting: per-episode record fields, their aggregates and summary columns."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

from crowd_bench.freeze import FREEZE_GOAL_DISTANCE, FreezeDetector
from crowd_bench.methods import get_method, split_available
from crowd_bench.metrics import aggregate, metric_value
from crowd_bench.records import FIELDS, EpisodeRecord
from crowd_bench.reports import accounting_metrics, markdown_table
from crowd_bench.runner import EpisodeSpec, run_episode, run_spec
from crowd_bench.schema import EnvKey, FilterKey, Outcome, Protocol
from crowd_bench.seeds import seed_range
from crowd_bench.store import RecordStore, read_records
from crowd_bench.sweep import load_sweep, summarize, sweep_specs

ROOT = Path(__file__).resolve().parents[1]
DT = 0.1


# ---------------------------------------------------------------------------------------------- the detector
def _run(distances):
    det = FreezeDetector(DT)
    flags = [det.update(d) for d in distances]
    return det, flags


def test_standing_still_far_from_the_goal_is_one_freeze_after_two_seconds():
    det, flags = _run([3.0] * 50)
    assert det.window == 20 and flags[:20] == [False] * 20 and all(flags[20:])
    assert det.events == 1 and det.frozen_time == pytest.approx(3.0)


def test_progress_at_or_above_the_threshold_is_no_freeze():
    det, _ = _run([10.0 - 0.006 * k for k in range(100)])  # 0.06 m/s toward the goal
    assert det.events == 0 and det.frozen_time == 0.0
    slow, _ = _run([10.0 - 0.004 * k for k in range(100)])  # 0.04 m/s: too slow
    assert slow.events == 1


def test_slow_near_the_goal_and_moving_away_and_two_separate_stalls():
    near, _ = _run([FREEZE_GOAL_DISTANCE - 0.01] * 60)
    assert near.events == 0
    away, _ = _run([3.0 + 0.05 * k for k in range(40)])  # moving, but away from the goal
    assert away.events == 1
    stalls = [5.0] * 30 + [5.0 - 0.1 * k for k in range(1, 31)] + [2.0] * 30
    twice, flags = _run(stalls)
    assert twice.events == 2 and sum(flags) == twice.frozen_steps


def test_the_detector_refuses_a_bad_time_step():
    with pytest.raises(ValueError, match="dt"):
        FreezeDetector(0.0)


# ---------------------------------------------------------------------------------------------- scripted loop
class ScriptedEnv:
    """A stand-in env: the robot's positions (toward a goal at (0, 10)) and speeds, and filter reports, scripted."""

    def __init__(self, ys, speeds, collide_at=None, extra=None, feasible_at_contact=True):
        self.ys, self.speeds, self.collide_at, self.extra = ys, speeds, collide_at, extra or {}
        self.feasible_at_contact = feasible_at_contact
        self.unwrapped = SimpleNamespace(config=SimpleNamespace(dt=DT, goal_tolerance=0.3))

    def reset(self, seed=None, options=None):
        self.k = 0
        return self._obs(0.0, 0.0), {}

    def _obs(self, y, speed):
        return {EnvKey.OBS_ROBOT: np.array([0, y, 0, speed, 0, 10, 0.38], np.float32)}

    def step(self, action):
        k, self.k = self.k, self.k + 1
        collision = self.k == self.collide_at
        feasible = self.feasible_at_contact if collision else True
        sf = {FilterKey.FEASIBLE: feasible, FilterKey.INTERVENED: False, FilterKey.SOLVE_TIME: 0.0,
              FilterKey.BETA_K: 0.1, FilterKey.BETA_BAR_U: 0.5, FilterKey.CERTIFIED: feasible,
              FilterKey.FALLBACK: not feasible, **{key: values[k] for key, values in self.extra.items()}}
        info = {EnvKey.FILTER_INFO: sf, EnvKey.COLLISION: collision, EnvKey.SUCCESS: False,
                EnvKey.ELAPSED_TIME: DT * self.k, EnvKey.PATH_LENGTH: 0.0, EnvKey.MIN_SEPARATION: 1.0,
                EnvKey.GOAL_DISTANCE: 10.0 - self.ys[k]}
        return self._obs(self.ys[k], self.speeds[k]), 0.0, collision, self.k >= len(self.ys), info


def stop(_obs):
    return np.zeros(2)


def test_a_robot_at_rest_that_is_hit_is_a_passive_collision():
    ys = [0.0] * 40
    hit = run_episode(ScriptedEnv(ys, [0.01] * 40, collide_at=30), stop, 0, Protocol.DEPLOY)
    assert hit.outcome == Outcome.COLLISION.value and hit.passive_collision == 1.0
    assert hit.collision_speed == pytest.approx(0.01, abs=1e-6)
    assert (hit.collision_feasible, hit.collision_certified, hit.collision_fallback) == (1.0, 1.0, 0.0)
    assert hit.freezes == 1.0 and hit.frozen_time == pytest.approx(1.0)  # steps 21..30 of 30


def test_a_moving_robot_at_fault_after_a_fallback_step():
    ys = [0.05 * k for k in range(40)]
    r = run_episode(ScriptedEnv(ys, [0.5] * 40, collide_at=12, feasible_at_contact=False), stop, 0, Protocol.DEPLOY)
    assert r.passive_collision == 0.0 and r.collision_speed == pytest.approx(0.5)
    assert (r.collision_feasible, r.collision_certified, r.collision_fallback) == (0.0, 0.0, 1.0)
    assert r.freezes == 0.0 and r.frozen_time == 0.0
    none = run_episode(ScriptedEnv(ys, [0.5] * 40), stop, 0, Protocol.DEPLOY)
    assert none.passive_collision == 0.0 and math.isnan(none.collision_speed) and math.isnan(none.collision_feasible)


def test_calibration_arrays_are_pooled_per_episode():
    nan = math.nan
    miss = [np.array([nan, nan])] * 2 + [np.array([1.0, 0.0]), np.array([0.0, nan]), np.array([1.0, 1.0])] * 2
    radius = [np.array([0.2, nan])] * len(miss)
    ys = [0.1 * k for k in range(len(miss))]
    r = run_episode(ScriptedEnv(ys, [1.0] * len(ys), extra={FilterKey.CALIBRATION_MISS: miss,
                                                             FilterKey.CALIBRATION_RADIUS: radius}), stop, 0)
    assert (r.coverage_scored, r.coverage_misses) == (10, 6)
    assert r.calibration_radius_mean == pytest.approx(0.2)
    plain = run_episode(ScriptedEnv(ys, [1.0] * len(ys)), stop, 0)
    assert (plain.coverage_scored, plain.coverage_misses) == (0, 0) and math.isnan(plain.calibration_radius_mean)


# ---------------------------------------------------------------------------------------------- aggregates
def rec(outcome, **kw):
    base = {"passive_collision": 0.0, "freezes": 0.0, "frozen_time": 0.0}
    return EpisodeRecord("m", 0, outcome, 100, 10.0, 12.0, 0.1, 1.0, 2.0, True, **{**base, **kw})


def test_passive_and_at_fault_collision_rates_split_the_collision_rate():
    recs = ([rec("collision", passive_collision=1.0)] * 2 + [rec("collision")] * 3 + [rec("success")] * 5)
    m = aggregate(recs)
    assert (m.passive_cr.count, m.at_fault_cr.count, m.cr.count) == (2, 3, 5)
    assert m.passive_cr.total == 10 and metric_value(m, "passive_cr").low == pytest.approx(0.0567, abs=1e-3)


def test_freeze_rate_and_frozen_time():
    m = aggregate([rec("timeout", freezes=2.0, frozen_time=4.0)] + [rec("success")] * 3)
    assert (m.freeze.count, m.freeze.total) == (1, 4) and m.frozen_time == pytest.approx(1.0)
    low, high = m.freeze.interval
    assert 0 < low < 0.25 < high < 1


def test_miscoverage_is_pooled_over_scored_entries():
    m = aggregate([rec("success", coverage_scored=90, coverage_misses=9), rec("success", coverage_scored=10,
                                                                               coverage_misses=1)])
    assert m.miscoverage.value == pytest.approx(0.1) and m.miscoverage.total == 100
    assert math.isnan(metric_value(m, "miscoverage").low)
    assert aggregate([rec("success")]).miscoverage is None


def test_records_before_the_accounting_are_unknown_not_zero():
    old = EpisodeRecord("m", 0, "collision", 100, 10.0, 12.0, 0.1, 1.0, 2.0, True)
    m = aggregate([old, rec("success")])
    assert m.passive_cr is None and m.at_fault_cr is None and m.freeze is None and m.frozen_time is None
    assert accounting_metrics([m]) == []
    text = markdown_table({"m": m}, {}, Protocol.DEPLOY)
    assert "passive" not in text and "freeze" not in text and "miscoverage" not in text
    known = aggregate([rec("collision", passive_collision=1.0), rec("success", coverage_scored=4, coverage_misses=1)])
    assert accounting_metrics([m, known]) == ["passive_cr", "at_fault_cr", "freeze", "frozen_time", "miscoverage"]
    lines = markdown_table({"old": m, "new": known}, {}, Protocol.DEPLOY).splitlines()
    head, old_row, new_row = ([c.strip() for c in line.strip("|").split("|")] for line in (lines[0], *lines[2:]))
    assert head[-5:] == ["passive CR [95% CI]", "at-fault CR [95% CI]", "freeze episodes [95% CI]", "frozen time [s]",
                         "miscoverage (scored)"]  # last: the other columns keep their places
    assert old_row[-5:] == ["-"] * 5
    assert new_row[-5:] == ["0.500 [0.095, 0.905]", "0.000 [0.000, 0.658]", "0.000 [0.000, 0.658]", "0.000",
                            "0.250 (4 scored)"]


# ---------------------------------------------------------------------------------------------- stored records
def test_a_log_of_the_older_schema_loads_with_defaults_and_is_migrated_on_append(tmp_path):
    old_fields = [f for f in FIELDS if f not in {
        "collision_speed", "passive_collision", "collision_feasible", "collision_certified", "collision_fallback",
        "freezes", "frozen_time", "coverage_scored", "coverage_misses", "calibration_radius_mean"}]
    row = rec("collision", key="k1").as_row()
    with (tmp_path / "records.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=old_fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerow(row)
    store = RecordStore(tmp_path)
    (old,) = store.stored().values()
    assert math.isnan(old.passive_collision) and math.isnan(old.freezes) and old.coverage_scored == 0
    new = rec("success", key="k2", freezes=1.0, coverage_scored=3)
    store.append([new])
    header = (tmp_path / "records.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == FIELDS
    loaded = {r.key: r for r in read_records(tmp_path / "records.csv")}
    assert math.isnan(loaded["k1"].passive_collision) and loaded["k1"].outcome == "collision"
    assert loaded["k2"].freezes == 1.0 and loaded["k2"].coverage_scored == 3


def test_a_log_of_another_schema_is_still_refused(tmp_path):
    (tmp_path / "records.csv").write_text("method,seed,surprise,key\nm,0,1,k\n")
    with pytest.raises(ValueError, match="another record schema"):
        RecordStore(tmp_path)


def test_the_committed_deploy_summary_regenerates_unchanged_from_its_records(tmp_path):
    """Records of the older schema give the committed summary byte for byte (no accounting column)."""
    folder = ROOT / "docs" / "results" / "deploy"
    sweep = load_sweep(ROOT / "sweeps" / "deploy_table1.toml")
    found = split_available(list(sweep.methods))
    if found.skipped:
        pytest.skip(f"methods unavailable here: {found.skipped}")
    pairs = sweep_specs(sweep, found.methods, seed_range(sweep.seeds, sweep.configs))
    stored = {r.key: r for r in read_records(folder / "records.csv")}
    records = [stored[spec.key] for _, spec in pairs]
    summarize(sweep, pairs, records, tmp_path)
    for suffix in ("md", "csv"):
        name = f"{sweep.name}_summary.{suffix}"
        assert (tmp_path / name).read_text() == (folder / name).read_text()


# ---------------------------------------------------------------------------------------------- real rollouts
def test_a_real_filtered_rollout_fills_the_collision_and_freeze_fields():
    spec = EpisodeSpec.make(get_method("Proposed"), {"num_obstacles": 5, "time_limit": 8.0}, 10003, "deploy")
    r = run_spec(spec)
    assert r.error == "" and r.uses_filter
    assert r.passive_collision in (0.0, 1.0) and np.isfinite(r.freezes) and np.isfinite(r.frozen_time)
    assert (r.coverage_scored, r.coverage_misses) == (0, 0) and math.isnan(r.calibration_radius_mean)
    if r.outcome == Outcome.COLLISION.value:
        assert np.isfinite(r.collision_speed) and r.collision_feasible in (0.0, 1.0)
    else:
        assert math.isnan(r.collision_speed) and math.isnan(r.collision_feasible)


class CalibrationInfo(gym.Wrapper):
    """Adds calibration arrays to a filtered env's report: obstacle 0 scored every step, missed every 4th."""

    def reset(self, **kw):
        self.k = 0
        return self.env.reset(**kw)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.k += 1
        n = len(obs["obstacles"])
        miss, radius = np.full(n, np.nan), np.full(n, np.nan)
        miss[0], radius[0] = float(self.k % 4 == 0), 0.3
        info = {**info, EnvKey.FILTER_INFO: {**info[EnvKey.FILTER_INFO], FilterKey.CALIBRATION_MISS: miss,
                                             FilterKey.CALIBRATION_RADIUS: radius,
                                             FilterKey.CALIBRATION_SCORED: np.isfinite(miss)}}
        return obs, reward, terminated, truncated, info


def test_a_real_rollout_at_rest_is_frozen_and_counts_reported_calibration():
    from crowd_bench.methods import build

    built = build(get_method("Proposed"), {"num_obstacles": 5, "time_limit": 6.0})
    env = CalibrationInfo(built.env)
    r = run_episode(env, stop, 10001, Protocol.DEPLOY)
    assert r.steps > 20 and r.freezes >= 1.0 and r.frozen_time > 0
    assert r.frozen_time == pytest.approx(DT * (r.steps - 20), abs=1e-9) or r.outcome == Outcome.COLLISION.value
    assert r.coverage_scored == r.steps and r.coverage_misses == r.steps // 4
    assert r.calibration_radius_mean == pytest.approx(0.3)
    if r.outcome == Outcome.COLLISION.value:
        assert r.passive_collision == float(r.collision_speed < 0.05)
    as_dict = dataclasses.asdict(r)
    assert EpisodeRecord.from_row({k: str(v) for k, v in as_dict.items()}).coverage_scored == r.coverage_scored
