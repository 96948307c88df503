"""Parallel engines behind one API (joblib): local processes, a Dask cluster or a Ray cluster.

Every backend runs the same pure function (:func:`crowd_bench.runner.run_specs`) on the same batches,
so the records are identical for every backend and worker count (only ``wall_s`` and the compute times
differ). Records reach the caller as each batch finishes (for the progress bar and the resumable log).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import EpisodeSpec, run_specs

BACKENDS = ("processes", "dask", "ray")


@dataclass(frozen=True)
class Engine:
    """Where episodes run.

    Attributes:
        backend: "processes" (local loky worker processes), "dask" (dask.distributed; the ``dask``
            extra) or "ray" (Ray; the ``ray`` extra).
        workers: parallel workers (processes; for dask and ray without an address, the local cluster's
            size; with an address, the number of tasks kept in flight).
        address: scheduler address of an existing cluster ("tcp://host:8786" for Dask, "auto" or
            "ray://host:10001" for Ray); None starts a local one.
        batch: episodes per task (consecutive episodes of one method and setting share a worker's env).
        vector_envs: 0 runs each task episode by episode (:func:`crowd_bench.runner.run_specs`); N > 0 runs
            its episodes N scenes at a time in lockstep (:func:`crowd_bench.vector_runner.run_specs_vectorised`:
            the same records, the native vector env and one batched filter call per step); tasks then hold at
            least ``4 N`` episodes.
    """

    backend: str = "processes"
    workers: int = 2
    address: str | None = None
    batch: int = 4
    vector_envs: int = 0

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.backend not in BACKENDS:
            raise ValueError(f"Engine.backend = {self.backend!r} is not allowed; choose one of {list(BACKENDS)}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"Engine.workers = {self.workers!r} is not allowed; choose an int >= 1")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"Engine.batch = {self.batch!r} is not allowed; choose an int >= 1")
        if not isinstance(self.vector_envs, int) or self.vector_envs < 0:
            raise ValueError(f"Engine.vector_envs = {self.vector_envs!r} is not allowed; choose an int >= 0")
        if self.address is not None and self.backend == "processes":
            raise ValueError("Engine.address needs backend 'dask' or 'ray'")


@dataclass(frozen=True)
class RunStats:
    """Timing of one engine run.

    Attributes:
        wall_s: wall time of the run [s], backend start-up included.
        startup_s: time to start the backend and its workers (a local Dask or Ray cluster, worker processes
            and their imports) [s].
        episodes: episodes run.
        episode_s: sum of the bare episodes' wall times [s].
        workers: parallel workers.
    """

    wall_s: float
    startup_s: float
    episodes: int
    episode_s: float
    workers: int

    @property
    def overhead(self) -> float:
        """Harness overhead over the bare episodes, after start-up: (wall - startup) / (episode_s / workers) - 1."""
        if not self.episodes or self.episode_s <= 0:
            return float("nan")
        return (self.wall_s - self.startup_s) / (self.episode_s / self.workers) - 1.0


def batches(specs: list[EpisodeSpec], size: int) -> list[list[EpisodeSpec]]:
    """Consecutive batches of at most ``size`` specs, never mixing (method, env) pairs."""
    out: list[list[EpisodeSpec]] = []
    for spec in specs:
        if out and len(out[-1]) < size and (out[-1][0].method, out[-1][0].env) == (spec.method, spec.env):
            out[-1].append(spec)
        else:
            out.append([spec])
    return out


@contextlib.contextmanager
def _dask(engine: Engine) -> Iterator[int]:
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:
        raise ImportError("backend 'dask' needs dask.distributed: pip install 'crowd-cvar[dask]'") from err
    import joblib

    with contextlib.ExitStack() as stack:
        if engine.address:
            client = stack.enter_context(Client(engine.address))
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=engine.workers, threads_per_worker=1,
                                                       dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        with joblib.parallel_config(backend="dask", client=client, wait_for_workers_timeout=60):
            yield engine.workers


@contextlib.contextmanager
def _ray(engine: Engine) -> Iterator[int]:
    try:
        import ray
        from ray.util.joblib import register_ray
    except ImportError as err:
        raise ImportError("backend 'ray' needs Ray: pip install 'crowd-cvar[ray]'") from err
    import joblib

    started = False
    if not ray.is_initialized():
        if engine.address:
            ray.init(address=engine.address)
        else:
            ray.init(num_cpus=engine.workers, include_dashboard=False)
        started = True
    register_ray()
    try:
        with joblib.parallel_config(backend="ray"):
            yield engine.workers
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def _processes(engine: Engine) -> Iterator[int]:
    import joblib

    with joblib.parallel_config(backend="loky"):
        yield engine.workers


def warm_up() -> None:
    """Start a worker: imports and the filter's kernels (part of the start-up, not of the overhead).

    Imports the env, the filter and the runner, and compiles (or loads from the on-disk cache) every kernel,
    so that no episode's compute time includes a compilation.
    """
    import crowd_gym  # noqa: F401
    import safety_filter.wrappers  # noqa: F401
    from crowd_bench import runner  # noqa: F401
    from safety_filter import kernels

    kernels.warmup()


ROUND_TASKS_PER_JOB = 8
"""Where a backend returns results only at the end of a call (Ray), tasks go out in rounds of this many per job."""


def _parallel(n_jobs: int):
    """A ``joblib.Parallel`` that yields results as they finish where the backend can; returns (it, streams)."""
    import joblib

    for return_as in ("generator_unordered", "generator"):
        try:
            return joblib.Parallel(n_jobs=n_jobs, return_as=return_as, batch_size=1, pre_dispatch="2*n_jobs"), True
        except ValueError:  # e.g. Ray's backend supports neither generator
            continue
    return joblib.Parallel(n_jobs=n_jobs, batch_size=1), False


def run_task(specs: list[EpisodeSpec], vector_envs: int = 0) -> list[EpisodeRecord]:
    """One engine task: episode by episode (``vector_envs = 0``) or ``vector_envs`` scenes in lockstep."""
    if vector_envs:
        from crowd_bench.vector_runner import run_specs_vectorised

        return run_specs_vectorised(specs, vector_envs)
    return run_specs(specs)


def _results(parallel, streams: bool, n_jobs: int, tasks: list[list[EpisodeSpec]],
             vector_envs: int) -> Iterator[list[EpisodeRecord]]:
    """Each task's records as it finishes, or round by round where the backend cannot stream (Ray)."""
    import joblib

    if streams:
        yield from parallel(joblib.delayed(run_task)(t, vector_envs) for t in tasks)
        return
    size = ROUND_TASKS_PER_JOB * n_jobs
    for start in range(0, len(tasks), size):
        yield from parallel(joblib.delayed(run_task)(t, vector_envs) for t in tasks[start:start + size])


_BACKEND_CONTEXTS = {"processes": _processes, "dask": _dask, "ray": _ray}


def run(specs: list[EpisodeSpec], engine: Engine, on_records: Callable[[list[EpisodeRecord]], None]) -> RunStats:
    """Run every spec on ``engine``, calling ``on_records(batch_records)`` as each batch finishes.

    Returns:
        The run's :class:`RunStats` (harness overhead included).
    """
    import joblib

    start = time.perf_counter()
    episode_s = startup_s = 0.0
    todo = batches(specs, max(engine.batch, 4 * engine.vector_envs))
    if todo:
        with _BACKEND_CONTEXTS[engine.backend](engine) as n_jobs:
            parallel, streams = _parallel(n_jobs)
            with parallel:  # one pool of workers for the warm-up and every task
                list(parallel(joblib.delayed(warm_up)() for _ in range(n_jobs)))
                startup_s = time.perf_counter() - start
                for records in _results(parallel, streams, n_jobs, todo, engine.vector_envs):
                    episode_s += sum(r.wall_s for r in records if r.wall_s == r.wall_s)
                    on_records(records)
    return RunStats(time.perf_counter() - start, startup_s, len(specs), episode_s, engine.workers)
