"""Every engine gives the same records: local processes (1 and 2 workers), a Dask LocalCluster, local Ray."""

from __future__ import annotations

import pytest

from crowd_bench.engine import Engine, batches, run
from crowd_bench.methods import get_method
from crowd_bench.runner import EpisodeSpec

SETTINGS = {"num_obstacles": 5, "time_limit": 8.0}


def specs():
    return [EpisodeSpec.make(get_method(m), SETTINGS, 20000 + i, p)
            for m in ("Proposed", "CBF(Cone)") for i in range(3) for p in ("paper", "deploy")]


def outcome(records):
    """Everything but the timings, by key."""
    skip = {"wall_s", "step_ms_mean", "step_ms_p95"}
    return {r.key: tuple((k, str(v)) for k, v in r.as_row().items() if k not in skip) for r in records}


@pytest.fixture(scope="module")
def reference():
    got = []
    run(specs(), Engine("processes", 1), got.extend)
    assert len(got) == len(specs()) and not any(r.failed for r in got)
    return outcome(got)


def test_batches_never_mix_methods_or_settings():
    b = batches(specs(), 4)
    assert all(len({(s.method, s.env) for s in batch}) == 1 for batch in b)
    assert sum(len(x) for x in b) == len(specs()) and max(len(x) for x in b) <= 4


def test_two_local_processes_give_the_same_records(reference):
    got = []
    stats = run(specs(), Engine("processes", 2, batch=1), got.extend)
    assert outcome(got) == reference
    assert stats.episodes == len(specs()) and stats.episode_s > 0


@pytest.mark.parametrize("processes", [False, True])
def test_dask_local_cluster_gives_the_same_records(reference, processes):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=processes,
                                  dashboard_address=None) as cluster:
        got = []
        run(specs(), Engine("dask", 2, cluster.scheduler_address, batch=2), got.extend)
    assert outcome(got) == reference


def test_ray_local_gives_the_same_records(reference, monkeypatch):
    """Ray's joblib backend cannot stream results: they come round by round (here one task per worker)."""
    ray = pytest.importorskip("ray")
    from crowd_bench import engine

    monkeypatch.setattr(engine, "ROUND_TASKS_PER_JOB", 1)
    calls = []
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        got = []
        run(specs(), Engine("ray", 2, batch=3), lambda records: (got.extend(records), calls.append(len(records))))
    finally:
        ray.shutdown()
    assert outcome(got) == reference
    assert calls == [3, 3, 3, 3]  # four tasks of three episodes, in two rounds


def test_engine_fields_are_validated():
    for kwargs, field in (({"backend": "slurm"}, "backend"), ({"workers": 0}, "workers"), ({"batch": 0}, "batch"),
                          ({"address": "tcp://x:1"}, "address")):
        with pytest.raises(ValueError, match=field):
            Engine(**kwargs)
