"""Run a list of episodes against an output folder: resume by key, engine, progress, failures."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crowd_bench import engine as engines
from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import EpisodeSpec
from crowd_bench.store import RecordStore


@dataclass(frozen=True)
class Outcomes:
    """Records of a run in the order of its specs, and the run's timing (None when nothing ran)."""

    records: list[EpisodeRecord]
    stats: engines.RunStats | None

    @property
    def failed(self) -> list[EpisodeRecord]:
        """Records of episodes that raised an exception."""
        return [r for r in self.records if r.failed]


def execute(specs: list[EpisodeSpec], out: Path, engine: engines.Engine, retry_failed: bool = False,
            progress: bool = True) -> Outcomes:
    """Run ``specs`` (reusing stored records with matching keys) and log every new record in ``out``.

    Prints how many records were reused, the harness overhead over the bare episodes and any failed
    episodes (seed and last traceback line).
    """
    from tqdm import tqdm

    store = RecordStore(out)
    unique = list({s.key: s for s in specs}.values())
    reuse = store.resume([s.key for s in unique], retry_failed)
    found = dict(reuse.found)
    print(reuse.message(store.path, len(unique)))
    todo = [s for s in unique if s.key not in found]
    todo.sort(key=lambda s: (s.method.name, s.label, s.protocol.value, s.seed))
    stats = None
    if todo:
        bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, dynamic_ncols=True)

        def on_records(records: list[EpisodeRecord]) -> None:
            store.append(records)
            found.update((r.key, r) for r in records)
            bar.update(len(records))

        try:
            stats = engines.run(todo, engine, on_records)
        finally:
            bar.close()
        print(f"ran {stats.episodes} episodes in {stats.wall_s:.1f} s on {engine.backend} with {engine.workers} "
              f"workers ({stats.startup_s:.1f} s to start it); harness overhead over the bare episodes: "
              f"{100 * stats.overhead:.1f}%")
    result = Outcomes([found[s.key] for s in specs], stats)
    failed = {r.key: r for r in result.failed}
    if failed:
        print(f"{len(failed)} episodes failed (recorded with their tracebacks in {store.path}; rerun them with "
              "--retry-failed):")
        for r in list(failed.values())[:10]:
            last = r.error.strip().splitlines()[-1] if r.error.strip() else "?"
            print(f"  {r.method} seed {r.seed} [{r.settings}]: {last}")
    return result
