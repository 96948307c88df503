"""Seconds to the first filtered step in a fresh process: what a user waits for after installing.

    python scripts/bench_first_step.py [--clear-cache] [--mode background|block] [--until-compiled]
                                       [--preset NAME] [--num-obstacles 20]

Times, in this process: the imports, building ``SafetyFilterWrapper(gym.make(...), preset)`` (the default
preset unless ``--preset``), ``reset`` and the first ``step``, then a second step for comparison, and prints the
CPU seconds of this process up to the first step. ``--clear-cache`` first deletes the on-disk compilation cache
of the filter's and the env's kernels (``*.nbi`` / ``*.nbc`` under ``safety_filter/kernels`` and ``crowd_gym``,
and the filter's ready stamps): the state right after installing.

``--mode`` sets the compile mode (``CROWD_CVAR_COMPILE``, :mod:`safety_filter.kernels.background`): in the
default ``background`` mode a cold cache serves the first steps on the reference engine while a child process
compiles; ``block`` compiles in this process (the behaviour before the background mode). ``--until-compiled``
(background mode) then steps on until the wrapper switches to the compiled engine and prints the seconds to the
switch, the child's wall and CPU seconds (from its ready stamp) and the first step after the switch. Each
process that compiles or serves the reference engine says so on stderr.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import time
from pathlib import Path

KERNEL_FOLDERS = (("safety_filter", "kernels"), ("crowd_gym", ""))
"""The folders (package, sub-folder) whose numba kernels a filtered step compiles."""
CACHE_SUFFIXES = (".nbi", ".nbc", ".ready")
"""numba's cache index and data files, and the filter's ready stamps (``background.STAMP_SUFFIX``)."""


def kernel_cache_files() -> list[Path]:
    """The numba cache files and ready stamps of the filter's and the env's kernels."""
    files: list[Path] = []
    for name, sub in KERNEL_FOLDERS:
        spec = importlib.util.find_spec(name)  # a top-level package: found without importing it
        if spec is None or not spec.submodule_search_locations:
            raise ValueError(f"{name} is not importable: install the package first")
        folder = Path(next(iter(spec.submodule_search_locations))) / sub
        files += [p for p in folder.rglob("*") if p.suffix in CACHE_SUFFIXES]
    return sorted(files)


def cpu_seconds() -> float:
    """User and system CPU seconds of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def until_compiled(env, obs) -> None:
    """Step ``env`` (zero action, reset when done) until the compiled engine runs; print what it took."""
    import numpy as np

    from safety_filter.kernels import background

    start = time.perf_counter()
    steps = 0
    while background.PENDING:
        obs, _, terminated, truncated, _ = env.step(np.zeros(2))
        steps += 1
        if terminated or truncated:
            obs, _ = env.reset()
    switched = time.perf_counter()
    env.step(np.zeros(2))  # the first compiled step: loads the kernels from the cache
    after = time.perf_counter()
    stamp = background.read_stamp(env.safety_filter.config)
    print(f"{steps} more steps on the reference engine until the switch, {switched - start:.2f} s; "
          f"first step after the switch {after - switched:.2f} s")
    if stamp is not None:
        print(f"background compile (its ready stamp): {stamp['wall_s']:.1f} s wall, {stamp['cpu_s']:.1f} s CPU")


def main() -> None:
    """Parse the command line, time the first filtered step and print the seconds of each stage."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clear-cache", action="store_true", help="delete the kernels' compilation cache first")
    parser.add_argument("--mode", choices=("background", "block"), default=None,
                        help="compile mode (default: CROWD_CVAR_COMPILE, else background)")
    parser.add_argument("--until-compiled", action="store_true",
                        help="then step until the compiled engine runs (background mode)")
    parser.add_argument("--preset", default=None, help="filter preset (default: safety_filter.DEFAULT_PRESET)")
    parser.add_argument("--num-obstacles", type=int, default=20, help="obstacles N (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    args = parser.parse_args()
    if args.mode is not None:
        os.environ["CROWD_CVAR_COMPILE"] = args.mode  # before the filter is imported: read there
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
    cpu = cpu_seconds()
    obs, *_ = env.step(np.zeros(2))
    second = time.perf_counter()
    print(f"preset {preset!r}, {args.num_obstacles} obstacles, compile mode {safety_filter.kernels.compile_mode()!r}")
    print(f"imports {imported - start:.2f} s, wrapper + reset {ready - imported:.2f} s, "
          f"first step {first - ready:.2f} s, second step {second - first:.3f} s")
    print(f"first filtered step after start: {first - start:.2f} s ({cpu:.1f} s CPU in this process)")
    if args.until_compiled:
        until_compiled(env, obs)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
