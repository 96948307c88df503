"""The lockstep runner (crowd_bench.vector_runner) gives the records of the episode-by-episode runner."""

from __future__ import annotations

import dataclasses
import math

import pytest

from crowd_bench.engine import Engine, run_task
from crowd_bench.methods import get_method
from crowd_bench.runner import EpisodeSpec, run_spec
from crowd_bench.vector_runner import run_specs_vectorised, supports

TIMING = ("step_ms_mean", "step_ms_p95", "wall_s")


def _assert_same_records(single, vectorised) -> None:
    assert len(single) == len(vectorised)
    for a, b in zip(single, vectorised, strict=True):
        da, db = dataclasses.asdict(a), dataclasses.asdict(b)
        for key, value in da.items():
            if key in TIMING:
                continue
            other = db[key]
            if isinstance(value, float) and math.isnan(value):
                assert isinstance(other, float) and math.isnan(other), (a.seed, key)
            elif isinstance(value, float):
                assert other == pytest.approx(value, abs=1e-9), (a.seed, key)
            else:
                assert other == value, (a.seed, key, value, other)


@pytest.mark.parametrize(
    ("method", "env", "protocol", "seeds"),
    [
        ("Proposed", {"num_obstacles": 5}, "paper", 9),
        ("CBF(Cone)", {"num_obstacles": 10, "noise_std": 0.15}, "deploy", 7),
        ("Nominal (no filter)", {"num_obstacles": 5}, "paper", 5),
        ("CrowdNav + filter", {"num_obstacles": 5}, "deploy", 3),
        ("Proposed (sound)", {"num_obstacles": 5}, "deploy", 3),
        ("CrowdNav", {"num_obstacles": 5}, "paper", 5),
        ("CrowdNav++", {"num_obstacles": 20, "noise_std": 0.0}, "paper", 4),
        ("CrowdNav++ (double integrator) + filter", {"num_obstacles": 10}, "paper", 4),
        ("CrowdNav (double integrator)", {"num_obstacles": 15}, "deploy", 4),
    ],
)
def test_lockstep_records_equal_episode_by_episode_records(method, env, protocol, seeds):
    """Fewer scenes than episodes, so slots are refilled with the next seed as their episodes end.

    The RL rows act through one batched forward per step (``act_batch``), with 3 scenes so that the batch
    shrinks from 3 to 1 running scenes as the group ends.
    """
    m = get_method(method)
    if m.uses_rl:
        pytest.importorskip("stable_baselines3")
    specs = [EpisodeSpec.make(m, env, 10000 + i, protocol) for i in range(seeds)]
    vectorised = run_specs_vectorised(specs, num_envs=3 if m.uses_rl else 2)
    _assert_same_records([run_spec(s) for s in specs], vectorised)
    assert [r.seed for r in vectorised] == [s.seed for s in specs]
    outcomes = {r.outcome for r in vectorised}
    assert "failed" not in outcomes


def test_calibrated_filter_counts_its_coverage_in_lockstep_as_episode_by_episode():
    """The calibration's per-step counts (``coverage_scored`` / ``coverage_misses`` / the mean radius) of a batch."""
    specs = [EpisodeSpec.make(get_method("Proposed (calibrated)"), {"num_obstacles": 10}, 10000 + i, "deploy")
             for i in range(3)]
    vectorised = run_specs_vectorised(specs, num_envs=2)
    _assert_same_records([run_spec(s) for s in specs], vectorised)
    assert all(r.coverage_scored > 0 and r.coverage_misses > 0 and r.calibration_radius_mean > 0 for r in vectorised)


def test_orca_runs_in_lockstep_with_its_own_policy_per_slot():
    """ORCA's policy holds the RVO2 module (not deep-copyable): each slot builds its own; same records."""
    pytest.importorskip("pyrvo")
    specs = [EpisodeSpec.make(get_method("ORCA"), {"num_obstacles": 5}, 10000 + i) for i in range(3)]
    vectorised = run_specs_vectorised(specs, num_envs=2)
    assert all(r.outcome != "failed" for r in vectorised)
    _assert_same_records([run_spec(s) for s in specs], vectorised)


def test_mixed_specs_keep_their_order_and_group_wall_time_is_shared():
    specs = [EpisodeSpec.make(get_method(m), {"num_obstacles": 5}, 10000 + i)
             for i in range(3) for m in ("Proposed", "Nominal (no filter)")]
    records = run_task(specs, vector_envs=4)
    assert [(r.method, r.seed) for r in records] == [(s.method.name, s.seed) for s in specs]
    assert all(r.wall_s > 0 for r in records)


def test_learned_risk_methods_run_episode_by_episode_and_bad_sizes_are_refused():
    assert not supports(get_method("CrowdNav + learned risk")) and supports(get_method("CrowdNav + filter"))
    with pytest.raises(ValueError, match="num_envs"):
        run_specs_vectorised([], num_envs=0)
    with pytest.raises(ValueError, match="vector_envs"):
        Engine(vector_envs=-1)



@pytest.mark.parametrize("env", [{"preset": "diffcvar-orca"}, {"num_obstacles": 5, "obstacle_policy": "mixed"},
                                 {"num_obstacles": 5, "prediction_bias": 0.1}])
def test_envs_the_native_vector_env_cannot_serve_run_episode_by_episode(env):
    """ORCA / mixed crowds and a biased prediction are single-env only: the lockstep runner runs them one by one."""
    pytest.importorskip("pyrvo")
    method = get_method("Proposed")
    assert not supports(method, env) and supports(method, {"num_obstacles": 5})
    specs = [EpisodeSpec.make(method, env, 10000 + i, "deploy") for i in range(2)]
    vectorised = run_task(specs, vector_envs=4)
    assert all(r.outcome != "failed" for r in vectorised)
    _assert_same_records([run_spec(s) for s in specs], vectorised)
