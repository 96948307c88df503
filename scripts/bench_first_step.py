"""Seconds to the first filtered step in a fresh process: what a user waits for after installing.

    python scripts/bench_first_step.py [--clear-cache] [--preset NAME] [--num-obstacles 20]

Times, in this process: the imports, building ``SafetyFilterWrapper(gym.make(...), preset)`` (the default
preset unless ``--preset``), ``reset`` and the first ``step`` (where the filter's compiled kernels are
compiled, or loaded from the on-disk cache), then a second step for comparison. ``--clear-cache`` first
deletes the on-disk compilation cache of the filter's and the env's kernels (``*.nbi`` / ``*.nbc`` under
``safety_filter/kernels`` and ``crowd_gym``): the state right after installing. A process that compiles the
filter's kernels says so on stderr.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from pathlib import Path

KERNEL_PACKAGES = ("safety_filter.kernels", "crowd_gym")
"""The packages whose numba kernels a filtered step compiles."""


def kernel_cache_files() -> list[Path]:
    """The numba cache files (index ``.nbi`` and data ``.nbc``) of the filter's and the env's kernels."""
    files: list[Path] = []
    for name in KERNEL_PACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.submodule_search_locations:
            raise ValueError(f"{name} is not importable: install the package first")
        folder = Path(next(iter(spec.submodule_search_locations)))
        files += [p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc")]
    return sorted(files)


def main() -> None:
    """Parse the command line, time the first filtered step and print the seconds of each stage."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clear-cache", action="store_true", help="delete the kernels' compilation cache first")
    parser.add_argument("--preset", default=None, help="filter preset (default: safety_filter.DEFAULT_PRESET)")
    parser.add_argument("--num-obstacles", type=int, default=20, help="obstacles N (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    args = parser.parse_args()
    if args.clear_cache:
        files = kernel_cache_files()
        for path in files:
            path.unlink()
        print(f"deleted {len(files)} kernel cache files")
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start")
    start = time.perf_counter()
    import gymnasium as gym
    import numpy as np

    import crowd_gym
    import safety_filter

    imported = time.perf_counter()
    preset = args.preset or safety_filter.DEFAULT_PRESET
    env = safety_filter.SafetyFilterWrapper(gym.make(crowd_gym.ENV_ID, num_obstacles=args.num_obstacles), preset)
    obs, _ = env.reset(seed=args.seed)
    ready = time.perf_counter()
    env.step(np.zeros(2))
    first = time.perf_counter()
    env.step(np.zeros(2))
    second = time.perf_counter()
    print(f"preset {preset!r}, {args.num_obstacles} obstacles")
    print(f"imports {imported - start:.2f} s, wrapper + reset {ready - imported:.2f} s, "
          f"first step {first - ready:.2f} s, second step {second - first:.3f} s")
    print(f"first filtered step after start: {first - start:.2f} s")


if __name__ == "__main__":
    main()
