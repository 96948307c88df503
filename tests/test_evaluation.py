"""Outcome definition, aggregation with Wilson intervals, the record schema and the one episode loop."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

from agents import GoToGoal
from crowd_bench.metrics import Rate, aggregate, metric_value, wilson_interval
from crowd_bench.records import FIELDS, EpisodeRecord
from crowd_bench.runner import run_episode
from crowd_bench.schema import EnvKey, FilterKey, Outcome, Protocol
from crowd_bench.store import read_records
from crowd_gym import ENV_ID

ROOT = Path(__file__).resolve().parents[1]


def rec(outcome, length=12.0, time=10.0, steps=100, ms=1.0, uses_filter=True, **kw):
    return EpisodeRecord("m", 0, outcome, steps, time, length, 0.1, ms, 2 * ms, uses_filter, **kw)


# ---------------------------------------------------------------------------------------------- intervals
def test_wilson_interval_matches_the_closed_form():
    low, high = wilson_interval(5, 10)  # textbook value: [0.2366, 0.7634]
    assert low == pytest.approx(0.23659, abs=1e-4) and high == pytest.approx(0.76341, abs=1e-4)
    low, high = wilson_interval(101, 120)  # SR 0.842 on 120 episodes
    assert low == pytest.approx(0.7653, abs=1e-3) and high == pytest.approx(0.8966, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    a, b = wilson_interval(3, 40), wilson_interval(37, 40)
    assert a[0] == pytest.approx(1 - b[1]) and a[1] == pytest.approx(1 - b[0])
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 3)


# ---------------------------------------------------------------------------------------------- aggregation
def test_rates_follow_the_paper_definitions_and_carry_intervals():
    records = [rec("success", 12.0, 10.0), rec("success", 14.0, 12.0), rec("collision"), rec("infeasible"),
               rec("timeout")]
    m = aggregate(records)
    assert m.episodes == 5 and m.failed == 0
    assert m.sr.value == pytest.approx(0.4) and m.cr.value == pytest.approx(0.2)
    assert m.fr.value == pytest.approx(0.8)  # every episode but the infeasible one was feasible throughout
    assert m.timeout.value == pytest.approx(0.2)
    assert m.atl == pytest.approx(13.0) and m.att == pytest.approx(11.0)
    assert m.sr.interval == wilson_interval(2, 5)
    e = metric_value(m, "cr")
    assert e.low < e.value < e.high


def test_fr_is_none_without_filter_and_atl_nan_without_success():
    m = aggregate([rec("collision", uses_filter=False), rec("timeout", uses_filter=False)])
    assert m.fr is None and m.infeasible_steps is None
    assert math.isnan(m.atl) and math.isnan(m.att)
    e = metric_value(m, "fr")
    assert math.isnan(e.value) and math.isnan(e.low) and math.isnan(e.high)


def test_failed_episodes_are_counted_apart():
    failed = EpisodeRecord.failure("m", 3, "paper", "", "k", "Traceback ...\nRuntimeError: boom")
    m = aggregate([rec("success"), rec("collision"), failed])
    assert m.episodes == 2 and m.failed == 1 and m.sr.value == pytest.approx(0.5)


def test_step_rates_are_over_filter_steps():
    m = aggregate([rec("success", steps=100, infeasible_steps=10, certified_steps=80.0),
                   rec("timeout", steps=300, infeasible_steps=30, certified_steps=300.0, deadlocks=2)])
    assert m.infeasible_steps == Rate(40, 400.0)
    assert m.certified_steps.value == pytest.approx(380 / 400)
    assert m.deadlock.value == pytest.approx(0.5)
    unknown = aggregate([rec("success", certified_steps=float("nan")), rec("success", certified_steps=5.0)])
    assert unknown.certified_steps is None  # unknown on some episode: not reported as a rate


def test_compute_time_is_step_weighted():
    m = aggregate([rec("success", steps=100, ms=1.0), rec("success", steps=300, ms=3.0)])
    assert m.step_ms_mean == pytest.approx((100 * 1.0 + 300 * 3.0) / 400)


def test_bad_records_and_empty_input_raise():
    with pytest.raises(ValueError, match="outcome"):
        rec("crashed")
    with pytest.raises(ValueError, match="protocol"):
        rec("success", protocol="field")
    with pytest.raises(ValueError, match="at least one"):
        aggregate([])
    with pytest.raises(ValueError, match="metric"):
        metric_value(aggregate([rec("success")]), "speed")


def test_record_csv_round_trip_keeps_every_field():
    r = rec("timeout", infeasible_steps=4, certified_steps=float("nan"), fallback_steps=4.0, fallback_contact=0,
            deadlocks=1, ended_frozen=True, beta_k_mean=0.1, protocol="deploy", settings="n=5", key="abc", wall_s=0.5)
    row = {k: str(v) for k, v in r.as_row().items()}
    back = EpisodeRecord.from_row(row)
    assert tuple(row) == FIELDS
    for name in FIELDS:
        a, b = getattr(back, name), getattr(r, name)
        assert (isinstance(a, float) and math.isnan(a) and math.isnan(b)) or a == b, name


def test_first_release_episode_file_stays_readable():
    """The committed records of the first release (no keys, old columns) parse and aggregate to the committed table."""
    path = ROOT / "docs" / "results" / "episodes.csv"
    table = ROOT / "docs" / "results" / "table1.md"
    if not path.exists() or "episodes per row" in table.read_text():
        pytest.skip("the first release's episodes.csv has been replaced")
    table_setting = "noise_std=0.05;num_obstacles=5"
    records = [r for r in read_records(path) if r.method == "Proposed" and r.settings == table_setting]
    assert len(records) == 120 and all(r.key == "" for r in records)
    row = next(line for line in table.read_text().splitlines() if line.startswith("| Proposed |")).split("|")
    assert aggregate(records).sr.value == pytest.approx(float(row[2].split()[0]), abs=5e-4)


# ---------------------------------------------------------------------------------------------- the loop, scripted
class ScriptedEnv:
    """A stand-in env whose steps return scripted filter reports and robot speeds."""

    def __init__(self, steps, collide_at=None, time_limit=40, filter_keys=True):
        self.script, self.collide_at, self.time_limit, self.filter_keys = steps, collide_at, time_limit, filter_keys
        self.unwrapped = SimpleNamespace(config=SimpleNamespace(dt=0.1, goal_tolerance=0.3))

    def reset(self, seed=None, options=None):
        self.k = 0
        return self._obs(1.0), {}

    def _obs(self, speed):
        return {EnvKey.OBS_ROBOT: np.array([0, 0, speed, 0, 0, 5, 0.38], np.float32)}

    def step(self, action):
        feasible, fallback, speed = self.script[min(self.k, len(self.script) - 1)]
        self.k += 1
        sf = {FilterKey.FEASIBLE: feasible, FilterKey.INTERVENED: not feasible, FilterKey.SOLVE_TIME: 0.0,
              FilterKey.BETA_K: 0.1, FilterKey.BETA_BAR_U: 0.5}
        if self.filter_keys:
            sf.update({FilterKey.CERTIFIED: feasible, FilterKey.FALLBACK: fallback})
        collision = self.k == self.collide_at
        truncated = self.k >= self.time_limit
        info = {EnvKey.FILTER_INFO: sf, EnvKey.COLLISION: collision, EnvKey.SUCCESS: False,
                EnvKey.ELAPSED_TIME: 0.1 * self.k, EnvKey.PATH_LENGTH: 0.0, EnvKey.MIN_SEPARATION: 1.0,
                EnvKey.GOAL_DISTANCE: 5.0}
        return self._obs(speed), 0.0, collision, truncated, info


def stop(_obs):
    return np.zeros(2)


def test_paper_protocol_ends_at_the_first_infeasible_step_and_deploy_continues():
    script = [(True, False, 1.0)] * 5 + [(False, True, 1.0)] + [(True, False, 1.0)] * 50
    paper = run_episode(ScriptedEnv(script), stop, 0, Protocol.PAPER)
    deploy = run_episode(ScriptedEnv(script), stop, 0, Protocol.DEPLOY)
    assert paper.outcome == Outcome.INFEASIBLE.value and paper.steps == 6
    assert deploy.outcome == Outcome.TIMEOUT.value and deploy.steps == 40
    assert deploy.infeasible_steps == 1 and deploy.fallback_steps == 1.0 and deploy.certified_steps == 39.0


def test_contacts_after_a_fallback_are_counted_within_ten_steps():
    script = [(True, False, 1.0)] * 3 + [(False, True, 1.0)] + [(True, False, 1.0)] * 50
    near = run_episode(ScriptedEnv(script, collide_at=12), stop, 0, Protocol.DEPLOY)  # fallback at step 4
    far = run_episode(ScriptedEnv(script, collide_at=20), stop, 0, Protocol.DEPLOY)
    assert near.outcome == far.outcome == Outcome.COLLISION.value
    assert near.fallback_contact == 1 and far.fallback_contact == 0


def test_missing_optional_filter_keys_are_unknown_not_zero():
    script = [(True, False, 1.0)] * 3 + [(False, True, 1.0)] + [(True, False, 1.0)] * 50
    r = run_episode(ScriptedEnv(script, collide_at=8, filter_keys=False), stop, 0, Protocol.DEPLOY)
    assert math.isnan(r.certified_steps) and math.isnan(r.fallback_steps)
    assert r.fallback_contact == 1  # without a `fallback` key the infeasible step is where the fallback ran


def test_deadlocks_need_more_than_two_seconds_below_the_speed_threshold():
    moving, frozen = (True, False, 1.0), (True, False, 0.01)
    script = [moving] * 5 + [frozen] * 20 + [moving] * 5 + [frozen] * 21 + [moving] * 5 + [frozen] * 30
    r = run_episode(ScriptedEnv(script, time_limit=len(script)), stop, 0, Protocol.DEPLOY)
    assert r.deadlocks == 2  # 20 steps (2.0 s) is not more than 2 s; 21 and 30 are
    assert r.ended_frozen
    short = run_episode(ScriptedEnv(script, time_limit=60), stop, 0, Protocol.DEPLOY)
    assert short.deadlocks == 1 and not short.ended_frozen


# ---------------------------------------------------------------------------------------------- the loop, real env
def test_run_episode_matches_env_info_and_is_reproducible():
    env = gym.make(ENV_ID)
    ctrl = GoToGoal.for_env(env)
    a = run_episode(env, ctrl, seed=3, method="nominal")
    b = run_episode(env, ctrl.act, seed=3, method="nominal")
    assert (a.outcome, a.steps, a.path_length) == (b.outcome, b.steps, b.path_length)
    assert a.outcome in ("success", "collision", "timeout")
    assert a.time == pytest.approx(a.steps * 0.1)
    assert not a.uses_filter and math.isnan(a.beta_k_mean) and math.isnan(a.certified_steps)
    assert np.isfinite(a.step_ms_mean) and a.step_ms_p95 >= 0 and a.wall_s > 0
