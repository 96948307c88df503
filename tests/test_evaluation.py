"""Metric aggregation on hand-made episode records, and the episode runner."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from agents import GoToGoal
from crowd_gym import ENV_ID
from crowd_gym.evaluation import EpisodeRecord, aggregate, run_episode


def rec(outcome, length=12.0, time=10.0, steps=100, ms=1.0, uses_filter=True):
    return EpisodeRecord("m", 0, outcome, steps, time, length, 0.1, ms, 2 * ms, uses_filter)


def test_rates_follow_the_paper_definitions():
    records = [rec("success", 12.0, 10.0), rec("success", 14.0, 12.0), rec("collision"), rec("infeasible"),
               rec("timeout")]
    m = aggregate(records)
    assert m.episodes == 5
    assert m.sr == pytest.approx(0.4)
    assert m.cr == pytest.approx(0.2)
    assert m.fr == pytest.approx(0.8)  # every episode but the infeasible one was feasible throughout
    assert m.timeout_rate == pytest.approx(0.2)
    assert m.atl == pytest.approx(13.0) and m.att == pytest.approx(11.0)
    assert m.sr + m.cr + m.timeout_rate + (1 - m.fr) == pytest.approx(1.0)


def test_fr_is_none_without_filter_and_atl_nan_without_success():
    m = aggregate([rec("collision", uses_filter=False), rec("timeout", uses_filter=False)])
    assert m.fr is None
    assert math.isnan(m.atl) and math.isnan(m.att)


def test_compute_time_is_step_weighted():
    m = aggregate([rec("success", steps=100, ms=1.0), rec("success", steps=300, ms=3.0)])
    assert m.step_ms_mean == pytest.approx((100 * 1.0 + 300 * 3.0) / 400)


def test_bad_records_and_empty_input_raise():
    with pytest.raises(ValueError, match="outcome"):
        rec("crashed")
    with pytest.raises(ValueError, match="at least one"):
        aggregate([])


def test_record_csv_round_trip():
    r = EpisodeRecord("Proposed", 7, "success", 120, 12.0, 13.5, 0.2, 0.3, 0.5, True, 0.25, 0.1, 0.6, "n=5")
    row = {k: str(v) for k, v in r.as_row().items()}
    assert EpisodeRecord.from_row(row) == r


def test_run_episode_matches_env_info_and_is_reproducible():
    env = gym.make(ENV_ID)
    ctrl = GoToGoal.for_env(env)
    a = run_episode(env, ctrl.act, seed=3, method="nominal")
    b = run_episode(env, ctrl.act, seed=3, method="nominal")
    assert a.outcome == b.outcome and a.steps == b.steps and a.path_length == b.path_length
    assert a.outcome in ("success", "collision", "timeout")
    assert a.time == pytest.approx(a.steps * 0.1)
    assert not a.uses_filter and math.isnan(a.beta_k_mean)
    assert np.isfinite(a.step_ms_mean) and a.step_ms_p95 >= 0
