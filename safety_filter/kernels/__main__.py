"""Compile (or load from the on-disk cache) the kernels a filter preset needs, ahead of its first use.

    python -m safety_filter.kernels                      # the default preset (safety_filter.DEFAULT_PRESET)
    python -m safety_filter.kernels --preset Proposed --preset "CBF(Cone)"
    python -m safety_filter.kernels --all                # every kernel: the engines' on tiny inputs, then the
                                                         # default preset's layers (backup, escape, calibration)

Each preset runs a few filtered steps of a ``CrowdNav-CVaR-v0`` env with obstacles close to the robot,
which compiles exactly the kernels (and argument types) that preset calls, plus the CVaR kernel that only
hard steps reach (the fallback, the certificates); the cache then serves every later process. A batch of two
envs follows (the vector wrappers' kernels). Prints one line per preset with its seconds, and writes each
warmed config's ready stamp (:mod:`.background`: a wrapper of that config then runs compiled from its first
step).

    python -m safety_filter.kernels --config-file F      # the config pickled in F (the background child)
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path
from typing import Any

from . import background

WARM_STEPS = 3
"""Filtered steps per preset (the first compiles; the others run the compiled code)."""


def warm_preset(preset: str, steps: int = WARM_STEPS) -> float:
    """Run ``steps`` filtered steps of the preset on a dense scene; returns the seconds they took.

    Raises:
        ValueError: ``preset`` is not a name of :data:`safety_filter.PRESETS`.
    """
    from safety_filter import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"preset = {preset!r} is unknown; valid names: {list(PRESETS)}")
    return warm_config(PRESETS[preset], steps)


def warm_config(config: Any, steps: int = WARM_STEPS) -> float:
    """:func:`warm_preset` for a ``FilterConfig``; writes the ready stamps of the configs it ran.

    Returns:
        The seconds the steps took.
    """
    import gymnasium as gym
    import numpy as np

    import crowd_gym
    from safety_filter import SafetyFilter, SafetyFilterWrapper, backup, risk

    start = time.perf_counter()
    background.fingerprint()  # of the sources as they are now, as the process that waits for the stamp saw them
    with background.recording() as configs:
        env = SafetyFilterWrapper(gym.make(crowd_gym.ENV_ID, num_obstacles=20), config)
        obs, _ = env.reset(seed=0)
        for _ in range(steps):
            goal = obs["robot"][4:6] - obs["robot"][:2]  # towards the goal: the filter has work to do
            obs, _, terminated, truncated, _ = env.step(np.clip(goal, -1.0, 1.0))
            if terminated or truncated:
                obs, _ = env.reset(seed=1)
        pair = {key: np.stack([value, value]) for key, value in obs.items()}
        env.safety_filter.filter_batch(pair, np.zeros((2, 2)))  # the batch path of the vector wrappers
        env.close()
        risk.cvar(np.zeros((1, 2)), np.full((1, 2), 0.5), 0.5)  # the CVaR of the fallback and the certificates
        backup.warm(SafetyFilter(config))  # the backup layer's searches (hard steps only), where it is on
        seconds = time.perf_counter() - start
        background.write_stamps([config, *configs], seconds)
    return seconds


def main(argv: list[str] | None = None) -> None:
    """Parse the command line and warm the requested presets (or every kernel)."""
    from safety_filter import DEFAULT_PRESET, PRESETS, kernels

    parser = argparse.ArgumentParser(prog="python -m safety_filter.kernels", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", action="append", choices=list(PRESETS), metavar="NAME",
                        help=f"a preset to warm (repeatable; default {DEFAULT_PRESET!r})")
    parser.add_argument("--all", action="store_true",
                        help="every kernel instead (tiny inputs, then the default preset's layers)")
    parser.add_argument("--config-file", default=None, help="warm the FilterConfig pickled in this file instead")
    args = parser.parse_args(argv)
    background.set_mode("block")  # this process compiles (it is the one the others wait for)
    if not kernels.NUMBA_AVAILABLE:
        print("numba is not installed: the filter runs its numpy path, nothing to compile")
        return
    if args.all:
        start = time.perf_counter()
        kernels.warmup()
        warm_preset(DEFAULT_PRESET)  # the kernels only a preset's layers call, some only on hard steps
        print(f"every kernel ready ({time.perf_counter() - start:.1f} s)")
        return
    if args.config_file is not None:
        try:
            with open(args.config_file, "rb") as f:
                config = pickle.load(f)
            print(f"kernels of {config!r} ready ({warm_config(config):.1f} s)")
        finally:
            background.release_lock()
            Path(args.config_file).unlink(missing_ok=True)
        return
    for preset in args.preset or [DEFAULT_PRESET]:
        print(f"kernels of {preset!r} ready ({warm_preset(preset):.1f} s)")


if __name__ == "__main__":
    main()
