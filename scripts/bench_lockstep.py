"""Wall and CPU time of benchmark rows in the lockstep runner, one process, with a digest of their records.

    python scripts/bench_lockstep.py                                  # the RL rows of Table I, 30 configurations
    python scripts/bench_lockstep.py --methods CrowdNav++ --configs 120 # one full-table RL method group

Each method's episodes (Table I's setting, paper seeds and protocol) run through
:func:`crowd_bench.vector_runner.run_specs_vectorised` with ``--vector-envs`` scenes; one row per method:
episodes, wall time [s], process CPU time [s] (the machine may be shared: CPU time is the steadier figure)
and the SHA-256 (first 12 hex digits) of the records without their wall-clock fields, so that two trees'
runs can be checked to give the same records.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time

from crowd_bench.experiments import experiment_specs
from crowd_bench.methods import get_method
from crowd_bench.paper import EXPERIMENTS, TABLE1
from crowd_bench.schema import Protocol
from crowd_bench.seeds import seed_range
from crowd_bench.vector_runner import run_specs_vectorised

TIMING = ("step_ms_mean", "step_ms_p95", "wall_s")
"""Record fields that are wall-clock measurements (left out of the digest)."""


def rl_rows() -> list[str]:
    """The methods of Table I whose policy is a trained network."""
    return [name for name in TABLE1 if get_method(name).uses_rl]


def digest(records: list) -> str:
    """SHA-256 (12 hex digits) of the records' fields but :data:`TIMING`."""
    rows = [{k: v for k, v in dataclasses.asdict(r).items() if k not in TIMING} for r in records]
    return hashlib.sha256(json.dumps(rows, sort_keys=True, default=repr).encode()).hexdigest()[:12]


def main() -> None:
    """Parse the command line and print one row per method and the total."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=None, help="method names (default: Table I's RL rows)")
    parser.add_argument("--configs", type=int, default=30, help="seeded configurations per method (default 30)")
    parser.add_argument("--vector-envs", type=int, default=16, help="scenes in lockstep (default 16)")
    args = parser.parse_args()
    methods = args.methods or rl_rows()
    seeds = seed_range("paper", args.configs)
    print(f"{len(methods)} methods x {args.configs} configurations, Table I setting, paper protocol, "
          f"{args.vector_envs} scenes in lockstep; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"{'method':<42} | episodes | wall [s] | CPU [s] | records")
    wall = cpu = 0.0
    every = []
    for name in methods:
        specs = experiment_specs(EXPERIMENTS["table1"], [get_method(name)], seeds, Protocol.PAPER)
        w0, c0 = time.perf_counter(), time.process_time()
        records = run_specs_vectorised(specs, args.vector_envs)
        dw, dc = time.perf_counter() - w0, time.process_time() - c0
        wall, cpu = wall + dw, cpu + dc
        every += records
        failed = sum(r.outcome == "failed" for r in records)
        note = f" ({failed} failed)" if failed else ""
        print(f"{name:<42} | {len(records):>8} | {dw:>8.1f} | {dc:>7.1f} | {digest(records)}{note}")
    print(f"{'total':<42} | {len(every):>8} | {wall:>8.1f} | {cpu:>7.1f} | {digest(every)}")


if __name__ == "__main__":
    main()
