"""Byte-for-byte comparison of the filter's outputs between this checkout and another one.

    python -m scripts.bit_compare --other PATH              # PATH: the root of the other checkout
    python -m scripts.bit_compare --other PATH --obstacles 5 20 --steps 150
    python -m scripts.bit_compare --other PATH --presets "Proposed (backup, escape)" --batch 16
    python -m scripts.bit_compare --other PATH --configs wide --obstacles 8 30 --steps 80  # the options, WIDE

Seeded rollouts (:func:`scripts.bench_common.rollout`, behind "Proposed") give the observations and go-to-goal
controls; both checkouts then filter the same observations, each in a subprocess of its own (``PYTHONPATH`` and
the working directory set to the checkout), for the presets "Proposed", "Proposed (sound)",
"Proposed (calibrated)", "Proposed (backup)" and the default "Proposed (backup, escape)" (:data:`PRESETS`;
``--presets``: some of them), with liveness on and off, one step
at a time (:meth:`SafetyFilter.filter`, in order from a reset filter) and in batches of ``--batch`` consecutive
observations (:meth:`SafetyFilter.filter_batch`). ``--configs wide``: instead, the option cells of :data:`WIDE`
(other paper presets, risk and search modes, fallbacks, barriers, the nonlinear solve, ...; liveness as the preset
sets it), each with the compiled engines on and off (the fallbacks and the first-order cascade run at 30
obstacles). Every returned control and every record field (the
``FilterInfo`` fields, ``FilterInfo.as_dict`` with and without a fill value, ``FilterInfo.problem``'s arrays, the
``BatchInfo`` columns) is compared by dtype, shape and bytes, and every dict with its keys in their order; the wall
times (``solve_time``, ``phase_time``) are left out. Prints one line per cell and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

PRESETS = ("Proposed", "Proposed (sound)", "Proposed (calibrated)", "Proposed (backup)", "Proposed (backup, escape)")
"""The presets compared (the last is the default preset)."""

_TIMES = ("solve_time", "phase_time")

WIDE: dict[str, tuple[str, dict[str, Any]]] = {
    "paper dist beta=0.01": ("CVaR(Dist) beta=0.01", {}),
    "paper RCBF(Cone)": ("RCBF(Cone)", {}),
    "paper CBF(Cone)": ("CBF(Cone)", {}),
    "w/o zone: Dist-based": ("w/o zone: Dist-based", {}),
    "beta_bar_scope shared": ("Proposed", {"beta_bar_scope": "shared"}),
    "grid search": ("Proposed", {"adaptive_search": "grid"}),
    "beta_min 0.35": ("Proposed", {"beta_min": 0.35}),
    "fallback brake": ("Proposed", {"fallback": "brake"}),
    "fallback min_risk": ("Proposed", {"fallback": "min_risk"}),
    "max_obstacles 3": ("Proposed", {"max_obstacles": 3}),
    "closing_zone": ("Proposed", {"barrier": "closing_zone"}),
    "nonlinear_solve": ("Proposed", {"nonlinear_solve": True}),
    "relinearize 2": ("Proposed", {"relinearize_iters": 2}),
    "sound": ("Proposed (sound)", {}),
    "sound first_order": ("Proposed (sound)", {"fallback": "first_order"}),
    "sound brake": ("Proposed (sound)", {"fallback": "brake"}),
    "sound first order only": ("Proposed (sound)", {"second_order": False}),
    "risk mean": ("Proposed", {"risk": "mean"}),
    "risk worst": ("Proposed", {"risk": "worst"}),
    "risk fixed": ("Proposed", {"risk": "fixed", "beta": 0.35}),
    "sound risk fixed": ("Proposed (sound)", {"risk": "fixed", "beta": 0.35}),
    "sound shared grid": ("Proposed (sound)", {"beta_bar_scope": "shared", "adaptive_search": "grid"}),
    "sound max_obstacles 3": ("Proposed (sound)", {"max_obstacles": 3}),
    "sound nonlinear_solve": ("Proposed (sound)", {"nonlinear_solve": True}),
    "dense": ("Proposed (dense)", {}),
}
"""``--configs wide``: label -> (preset, overrides)."""


def encode(value: Any) -> Any:
    """A value as comparable plain data: arrays as ``(dtype, shape, bytes)``, containers element-wise."""
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, np.generic):
        return ("scalar", value.dtype.str, value.tobytes())
    if isinstance(value, dict):  # the keys in their order: a report's key order is part of it
        return ("dict", [(key, encode(v)) for key, v in value.items() if key not in _TIMES])
    if isinstance(value, (list, tuple)):
        return [encode(v) for v in value]
    if isinstance(value, float):
        return ("float", np.float64(value).tobytes())
    if hasattr(value, "__dataclass_fields__"):
        return (type(value).__name__, encode({k: getattr(value, k) for k in value.__dataclass_fields__}))
    return (type(value).__name__, repr(value))


def _cells(presets: tuple[str, ...]) -> list[tuple[str, str, dict[str, Any], bool | None]]:
    """``(label, preset, overrides, compiled)`` per cell.

    The presets with liveness off and on, or (``("wide",)``) the :data:`WIDE` cells with the compiled engines on and
    off.
    """
    if presets == ("wide",):
        return [(f"{label} | compiled={on}", preset, kw, on) for label, (preset, kw) in WIDE.items()
                for on in (True, False)]
    return [(f"{p} | liveness={live}", p, {"liveness": live}, None) for p in presets for live in (False, True)]


def _run_cells(observations: list[dict], controls: list[np.ndarray], batch: int,
               presets: tuple[str, ...] = PRESETS) -> dict[str, list]:
    """Every cell's encoded outputs in this process (the checkout on ``sys.path``; the env's robot model)."""
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from safety_filter import SafetyFilter, kernels, make_config

    kernels.set_compile_mode("block")
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=observations[0]["obstacles"].shape[0], noise_std=0.0)
    out: dict[str, list] = {}
    default = kernels.use_compiled()
    for name, preset, overrides, compiled in _cells(presets):
        kernels.set_compiled(default if compiled is None else compiled)
        sf = SafetyFilter.for_env(env, make_config(preset, **overrides))
        rows = []
        for obs, u in zip(observations, controls, strict=True):
            u_safe, info = sf.filter(obs, u)
            fields = {k: getattr(info, k) for k in info.__dataclass_fields__}
            rows.append(encode([u_safe, fields, info.as_dict(), info.as_dict(fill_value=0.0)]))
        out[f"{name} | single"] = rows
        sf = SafetyFilter.for_env(env, make_config(preset, **overrides))
        rows = []
        for start in range(0, len(observations) - batch + 1, batch):
            obs = {k: np.stack([o[k] for o in observations[start:start + batch]]) for k in observations[0]}
            u_safe, binfo = sf.filter_batch(obs, np.stack(controls[start:start + batch]))
            rows.append(encode([u_safe, binfo.as_dict(), [binfo.env(i) for i in range(len(binfo))]]))
        out[f"{name} | batch {batch}"] = rows
    kernels.set_compiled(default)
    return out


def _in_checkout(root: Path, data: Path, result: Path, batch: int, presets: tuple[str, ...]) -> None:
    """Run :func:`_run_cells` in a subprocess with ``root`` as its checkout (this file loaded by its path)."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    code = ("import sys, pickle, importlib.util as u; s = u.spec_from_file_location('bit_compare', sys.argv[1]); "
            "m = u.module_from_spec(s); s.loader.exec_module(m); d = pickle.load(open(sys.argv[2], 'rb')); "
            "pickle.dump(m._run_cells(d[0], d[1], int(sys.argv[4]), tuple(sys.argv[5:])), open(sys.argv[3], 'wb'))")
    args = [str(Path(__file__).resolve()), str(data), str(result), str(batch), *presets]
    subprocess.run([sys.executable, "-c", code, *args], cwd=root, env=env, check=True)


def main(argv: list[str] | None = None) -> int:
    """Roll out, run both checkouts, compare."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--other", type=Path, required=True, help="root of the checkout to compare against")
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--steps", type=int, default=150, help="observations per obstacle count")
    parser.add_argument("--batch", type=int, default=8, help="envs per batch")
    parser.add_argument("--seed", type=int, default=20000, help="first reset seed of the rollouts")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), help="the presets to compare")
    parser.add_argument("--configs", choices=["presets", "wide"], default="presets",
                        help="the presets (liveness off and on), or the option cells of WIDE (compiled on and off)")
    args = parser.parse_args(argv)
    if args.configs == "wide":
        args.presets = ["wide"]
    from scripts.bench_common import rollout

    observations, controls = [], []
    for n in args.obstacles:
        obs, us = rollout(n, args.steps, args.seed, "Proposed")
        observations.append(obs)
        controls.append(us)
    here = Path(__file__).resolve().parent.parent
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        results = {}
        for k, (obs, us) in enumerate(zip(observations, controls, strict=True)):
            data = Path(tmp) / f"data{k}.pkl"
            data.write_bytes(pickle.dumps((obs, us)))
            for name, root in (("this", here), ("other", args.other.resolve())):
                result = Path(tmp) / f"{name}{k}.pkl"
                _in_checkout(root, data, result, args.batch, tuple(args.presets))
                results[name, k] = pickle.loads(result.read_bytes())
        for k, n in enumerate(args.obstacles):
            mine, theirs = results["this", k], results["other", k]
            for cell in mine:
                same = sum(a == b for a, b in zip(mine[cell], theirs[cell], strict=True))
                ok = same == len(mine[cell])
                failed += not ok
                print(f"N={n} | {cell} | {same}/{len(mine[cell])} identical | {'OK' if ok else 'DIFFERENT'}")
    print("all identical" if not failed else f"{failed} cells differ")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
