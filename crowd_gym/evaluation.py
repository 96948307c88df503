"""Seeded evaluation: run one episode of a policy and aggregate episodes into the paper's metrics.

Outcomes (exactly one per episode):
    ``success``    reached the goal, with every step feasible and no collision;
    ``collision``  the robot touched an obstacle (the episode ends);
    ``infeasible`` the safety filter reported an infeasible problem (the episode ends at that step);
    ``timeout``    the time limit was reached.
Metrics (paper, "Performance Metrics"): SR = successes / episodes, FR = episodes with every step
feasible / episodes, CR = collisions / episodes, ATL / ATT = mean path length [m] / time [s] over
successes; plus the timeout rate and the per-step compute time (policy + filter) in ms: the mean over
all steps and the p95 (median over episodes of each episode's 95th percentile).
FR is None for methods that solve no optimisation.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np

OUTCOMES = ("success", "collision", "infeasible", "timeout")


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode of one method (a row of the benchmark CSV). Times in seconds, lengths in metres."""

    method: str
    seed: int
    outcome: str
    steps: int
    time: float
    path_length: float
    min_separation: float
    step_ms_mean: float
    step_ms_p95: float
    uses_filter: bool
    intervention_rate: float = float("nan")
    beta_k_mean: float = float("nan")
    beta_bar_u_mean: float = float("nan")
    settings: str = ""

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome={self.outcome!r} is not allowed; choose one of {list(OUTCOMES)}")

    def as_row(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_row(cls, row: dict[str, str]) -> "EpisodeRecord":
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        conv = {"int": int, "float": float, "bool": lambda s: str(s) in ("True", "true", "1"), "str": str}
        return cls(**{k: conv[types[k]](v) for k, v in row.items() if k in types})


def run_episode(
    env,
    act: Callable[[dict[str, np.ndarray]], np.ndarray],
    seed: int,
    method: str = "",
    options: dict[str, Any] | None = None,
    on_step: Callable[[dict[str, np.ndarray], np.ndarray, dict[str, Any]], None] | None = None,
    settings: str = "",
) -> EpisodeRecord:
    """Run one seeded episode of ``act`` on ``env`` (possibly wrapped in a SafetyFilterWrapper).

    The episode ends on success, collision, time limit, or the first step whose filter problem is
    infeasible (``info["safety_filter"]["feasible"]`` False). ``on_step(obs, action, info)`` is called
    after every step (for rendering or logging).
    """
    obs, info = env.reset(seed=seed, options=options)
    step_ms: list[float] = []
    interventions, betas, beta_bars = [], [], []
    uses_filter = False
    outcome = "timeout"
    while True:
        start = time.perf_counter()
        action = act(obs)
        policy_s = time.perf_counter() - start
        obs, _, terminated, truncated, info = env.step(action)
        sf = info.get("safety_filter")
        filter_s = 0.0
        if sf is not None:
            uses_filter = True
            filter_s = float(sf["solve_time"])
            interventions.append(bool(sf["intervened"]))
            betas.append(float(sf["beta_k"]))
            beta_bars.append(float(sf["beta_bar_u"]))
        step_ms.append(1e3 * (policy_s + filter_s))
        if on_step is not None:
            on_step(obs, action, info)
        if sf is not None and not sf["feasible"]:
            outcome = "infeasible"
            break
        if info["collision"]:
            outcome = "collision"
            break
        if info["is_success"]:
            outcome = "success"
            break
        if terminated or truncated:
            break
    ms = np.asarray(step_ms)
    return EpisodeRecord(
        method=method,
        seed=int(seed),
        outcome=outcome,
        steps=len(step_ms),
        time=float(info["elapsed_time"]),
        path_length=float(info["path_length"]),
        min_separation=float(info["min_separation"]),
        step_ms_mean=float(ms.mean()),
        step_ms_p95=float(np.percentile(ms, 95)),
        uses_filter=uses_filter,
        intervention_rate=float(np.mean(interventions)) if interventions else float("nan"),
        beta_k_mean=float(np.nanmean(betas)) if betas and np.isfinite(betas).any() else float("nan"),
        beta_bar_u_mean=float(np.nanmean(beta_bars)) if beta_bars and np.isfinite(beta_bars).any() else float("nan"),
        settings=settings,
    )


@dataclass(frozen=True)
class Metrics:
    """Aggregate of a list of episodes; rates in [0, 1]. ``fr`` is None without a filter."""

    episodes: int
    sr: float
    fr: float | None
    cr: float
    timeout_rate: float
    atl: float
    att: float
    step_ms_mean: float
    step_ms_p95: float


def aggregate(records: Iterable[EpisodeRecord]) -> Metrics:
    """SR, FR, CR, timeout rate, ATL, ATT (over successes; NaN if none) and compute time of ``records``."""
    recs = list(records)
    if not recs:
        raise ValueError("aggregate() needs at least one episode record")
    n = len(recs)
    outcome = np.array([r.outcome for r in recs])
    success = outcome == "success"
    uses_filter = any(r.uses_filter for r in recs)
    steps = np.array([r.steps for r in recs], float)
    ms_mean = float(np.sum(steps * np.array([r.step_ms_mean for r in recs])) / steps.sum())
    return Metrics(
        episodes=n,
        sr=float(success.mean()),
        fr=float((outcome != "infeasible").mean()) if uses_filter else None,
        cr=float((outcome == "collision").mean()),
        timeout_rate=float((outcome == "timeout").mean()),
        atl=float(np.mean([r.path_length for r in recs if r.outcome == "success"])) if success.any() else float("nan"),
        att=float(np.mean([r.time for r in recs if r.outcome == "success"])) if success.any() else float("nan"),
        step_ms_mean=ms_mean,
        step_ms_p95=float(np.median([r.step_ms_p95 for r in recs])),
    )


# ---------------------------------------------------------------------------- many episodes
@dataclass(frozen=True)
class Task:
    """One episode to run: a method name, env settings (CrowdNavConfig overrides) and a seed."""

    method: str
    settings: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def label(self) -> str:
        return settings_label(dict(self.settings))

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.method, self.label, self.seed)


def settings_label(settings: dict[str, Any]) -> str:
    """Canonical text of a settings dict, e.g. ``"noise_std=0.05;num_obstacles=5"``."""
    return ";".join(f"{k}={settings[k]}" for k in sorted(settings))


Builder = Callable[[str, dict[str, Any]], tuple[Any, Callable[[dict[str, np.ndarray]], np.ndarray]]]
_WORKER_CACHE: dict[tuple[str, str], Any] = {}


def _run_task(args: tuple[Builder, Task]) -> EpisodeRecord:
    build, task = args
    cache_key = (task.method, task.label)
    if cache_key not in _WORKER_CACHE:
        _WORKER_CACHE.clear()  # one env at a time per worker: tasks arrive grouped by method
        _WORKER_CACHE[cache_key] = build(task.method, dict(task.settings))
    env, act = _WORKER_CACHE[cache_key]
    return run_episode(env, act, task.seed, method=task.method, settings=task.label)


def _init_worker() -> None:
    try:  # keep each worker on one core; torch is optional
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def read_records(csv_path) -> list[EpisodeRecord]:
    """Episode records already written to ``csv_path`` (empty if the file does not exist)."""
    import csv
    from pathlib import Path

    path = Path(csv_path)
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [EpisodeRecord.from_row(row) for row in csv.DictReader(f)]


def run_tasks(
    tasks: list[Task],
    build: Builder,
    csv_path,
    workers: int = 1,
    progress: bool = True,
) -> list[EpisodeRecord]:
    """Run ``tasks`` over ``workers`` processes, appending each record to ``csv_path`` as it finishes.

    Tasks whose (method, settings, seed) already has a row in ``csv_path`` are skipped, so an
    interrupted run resumes where it stopped. Returns the records of all ``tasks`` (old and new).
    Outcomes depend only on the tasks, not on the number of workers or the order of completion.
    """
    import csv
    import multiprocessing as mp
    from pathlib import Path

    from tqdm import tqdm

    path = Path(csv_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wanted = {t.key for t in tasks}
    done = {(r.method, r.settings, r.seed): r for r in read_records(path) if (r.method, r.settings, r.seed) in wanted}
    todo = sorted((t for t in tasks if t.key not in done), key=lambda t: (t.method, t.label, t.seed))
    fields = [f.name for f in dataclasses.fields(EpisodeRecord)]
    new_file = not path.exists() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if new_file:
            writer.writeheader()
        bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress or not todo)
        if workers <= 1:
            _init_worker()
            results = (_run_task((build, t)) for t in todo)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker)
            results = pool.imap_unordered(_run_task, [(build, t) for t in todo], chunksize=4)
        try:
            for record in results:
                writer.writerow(record.as_row())
                f.flush()
                done[(record.method, record.settings, record.seed)] = record
                bar.update()
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
    return [done[t.key] for t in tasks]
