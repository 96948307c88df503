"""Seeded env trajectories of this tree against those of another checkout of the project, bit for bit.

    python scripts/compare_trajectories.py --reference-tree ../other-checkout [--steps 500]

Each case (below) steps a seeded env under seeded random actions: the native vector env (8 scenes) where the
obstacle policy allows it, else the single env (ORCA and mixed crowds), and every output of every step
(observations, rewards, terminations, truncations, infos) is saved. The same cases run in a subprocess with
``PYTHONPATH`` set to the reference tree; the script prints one line per case and exits with status 1 unless
every saved array is equal (``numpy.array_equal``) and has the same bytes (so +0.0 and -0.0 differ).
``--dump DIR`` (used for the subprocess) only writes this tree's arrays.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "default": ("vector", {}),
    "default-single": ("single", {}),
    "n5": ("vector", {"num_obstacles": 5}),
    "n20": ("vector", {"num_obstacles": 20}),
    "n20-sigma0": ("vector", {"num_obstacles": 20, "noise_std": 0.0}),
    "n20-square": ("vector", {"num_obstacles": 20, "scenario": "square_crossing", "time_limit": 5.0}),
    "n20-sigma0.1": ("vector", {"num_obstacles": 20, "noise_std": 0.1}),
    "n5-sigma0": ("vector", {"num_obstacles": 5, "noise_std": 0.0}),
    "n5-sigma0.1": ("vector", {"num_obstacles": 5, "noise_std": 0.1}),
    "sfm-cooperative": ("vector", {"num_obstacles": 20, "cooperative": True, "resample_predictions": True}),
    "linear": ("vector", {"num_obstacles": 20, "obstacle_policy": "linear", "robot": "holonomic"}),
    "linear-sigma0": ("vector", {"num_obstacles": 5, "obstacle_policy": "linear", "noise_std": 0.0}),
    "orca": ("single", {"num_obstacles": 10, "obstacle_policy": "orca"}),
    "orca-sigma0.1": ("single", {"num_obstacles": 5, "obstacle_policy": "orca", "noise_std": 0.1}),
    "mixed": ("single", {"num_obstacles": 10, "obstacle_policy": "mixed"}),
    "mixed-sigma0": ("single", {"num_obstacles": 10, "obstacle_policy": "mixed", "noise_std": 0.0}),
    "diffcvar": ("vector", {"preset": "diffcvar"}),
    "diffcvar-sigma0": ("vector", {"preset": "diffcvar", "noise_mixture": ((1.0, 0.0),),
                                    "noise_mixture_rotations": (0.0,)}),
    "diffcvar-single": ("single", {"preset": "diffcvar"}),
    "diffcvar-unicycle": ("vector", {"preset": "diffcvar-unicycle"}),
    "near-contact-mixture": ("vector", {"num_obstacles": 20, "cost_mode": "near_contact",
                                        "noise_mixture": ((0.7, 0.05), (0.3, 0.2)), "time_limit": 6.0}),
    "pdf-weighted": ("vector", {"num_obstacles": 5, "prediction_sampling": "pdf_weighted", "sensor_range": 3.0}),
}
NUM_ENVS = 8


def _flatten(prefix: str, value: Any, out: dict[str, list[np.ndarray]]) -> None:
    """Append every array of ``value`` (nested dicts and tuples) to ``out`` under a path key."""
    if isinstance(value, dict):
        for key in sorted(value):
            _flatten(f"{prefix}/{key}", value[key], out)
        return
    if isinstance(value, tuple):
        for k, item in enumerate(value):
            _flatten(f"{prefix}/{k}", item, out)
        return
    out.setdefault(prefix, []).append(np.asarray(value))


def rollout(kind: str, overrides: dict[str, Any], steps: int, seed: int = 11) -> dict[str, np.ndarray]:
    """Every output of ``steps`` seeded steps of one case, stacked per key (step first)."""
    import crowd_gym

    out: dict[str, list[np.ndarray]] = {}
    rng = np.random.default_rng(seed)
    if kind == "vector":
        env = gym.make_vec(crowd_gym.ENV_ID, num_envs=NUM_ENVS, vectorization_mode="vector_entry_point", **overrides)
        _flatten("reset", env.reset(seed=seed), out)
        for _ in range(steps):
            _flatten("step", env.step(rng.uniform(-4.0, 4.0, (NUM_ENVS, 2))), out)
    else:
        env = gym.make(crowd_gym.ENV_ID, **overrides)
        _flatten("reset", env.reset(seed=seed), out)
        episode = 0
        for _ in range(steps * NUM_ENVS // 4):
            step = env.step(rng.uniform(-4.0, 4.0, 2))
            _flatten("step", step, out)
            if step[2] or step[3]:
                episode += 1
                _flatten("reset", env.reset(seed=seed + episode), out)
    env.close()
    return {key: np.stack(values) for key, values in out.items()}


def dump(directory: Path, steps: int) -> None:
    """Write every case's arrays to ``directory/<case>.npz``."""
    import crowd_gym

    print(f"arrays of {Path(crowd_gym.__file__).parent}", flush=True)
    for name, (kind, overrides) in CASES.items():
        np.savez(directory / f"{name}.npz", **rollout(kind, overrides, steps))


def compare(ours: Path, theirs: Path) -> bool:
    """Print one line per case; True when every array of every case has the same values and bytes."""
    ok = True
    for name in CASES:
        a, b = np.load(ours / f"{name}.npz"), np.load(theirs / f"{name}.npz")
        bad = [key for key in sorted(set(a.files) | set(b.files))
               if key not in a.files or key not in b.files or a[key].shape != b[key].shape
               or a[key].dtype != b[key].dtype or not np.array_equal(a[key], b[key])
               or a[key].tobytes() != b[key].tobytes()]
        size = sum(a[key].size for key in a.files)
        print(f"{name:>22}: {len(a.files)} arrays, {size:,} values: " + ("identical" if not bad else f"DIFFER {bad}"))
        ok &= not bad
    return ok


def main() -> None:
    """Parse the command line; dump, or dump both trees and compare."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference-tree", type=Path, help="checkout whose crowd_gym gives the reference arrays")
    parser.add_argument("--steps", type=int, default=500, help="vector-env steps per case (default 500)")
    parser.add_argument("--dump", type=Path, help="only write this tree's arrays into this folder")
    args = parser.parse_args()
    if args.dump is not None:
        dump(args.dump, args.steps)
        return
    if args.reference_tree is None:
        parser.error("give --reference-tree (or --dump)")
    here = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        ours, theirs = Path(tmp, "ours"), Path(tmp, "theirs")
        for folder, tree in ((ours, here), (theirs, args.reference_tree.resolve())):
            folder.mkdir()
            env = dict(os.environ, PYTHONPATH=str(tree))
            subprocess.run([sys.executable, str(Path(__file__).resolve()), "--dump", str(folder), "--steps",
                            str(args.steps)], env=env, check=True, cwd=tree)
        ok = compare(ours, theirs)
    print("all identical" if ok else "DIFFERENCES FOUND")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
