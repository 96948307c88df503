"""Time the safety filter: single steps on the numpy and the compiled path, and batches.

Observations are realistic and seeded: states visited by a go-to-goal robot behind the Proposed
filter in ``CrowdNav-CVaR-v0`` (with the sensor range widened so that exactly the requested number of
obstacles is in range, L = 20 samples), or, with ``--synthetic`` / without ``crowd_gym``, seeded
synthetic crowds (:func:`safety_filter.synthetic.random_observation`). For each obstacle count and
each preset, side by side in the same run:

* ``numpy``: one ``SafetyFilter.filter`` call on the pure-numpy reference path;
* ``compiled``: the same call with the numba kernels (:mod:`safety_filter.kernels`);
* ``B=1``, ``B=16``, ``B=64``: ``SafetyFilter.filter_batch`` on batches of consecutive
  observations, time per env (batch time / B);
* throughput (steps per second over all observations, slow steps included) of the numpy single
  calls and of the batches of 64, and their ratio;
* for every other preset, its median per column divided by the Proposed preset's (same run, so the
  ratio holds on a loaded machine). ``Proposed (sound)`` runs its own compiled kernel
  (:mod:`safety_filter.kernels.sound`) in the compiled and batch columns.

Times are medians (and p95) over the observations (batches) of the best of ``--repeats`` runs.
Then, for the Proposed preset at B=64, the batch's time per phase (parse, linearize, decide, pack,
reference), each qpsolvers backend on the first ``--backend-steps`` observations (next to the exact
solver on the same steps), and the throughput of a vector env of 64 envs with and without
``SafetyFilterVectorWrapper`` (one run per preset of ``--vector-presets``; ``--vector-mode``: "vector_entry_point",
the native vector env, by default, or "sync"), the go-to-goal actions of a batch in one call; with
``--vector-breakdown`` another run per preset times the parts of each step (:func:`vector_breakdown`).

    python scripts/bench_filter.py                            # 5 and 20 obstacles, every preset
    python scripts/bench_filter.py --presets Proposed --steps 200
    python scripts/bench_filter.py --backends piqp clarabel   # only these qpsolvers backends (single steps)
    python scripts/bench_filter.py --vector-presets Proposed "Proposed (backup)"   # the vector env behind each
    python scripts/bench_filter.py --vector-breakdown        # and where each filtered vector env step goes
    python scripts/bench_filter.py --clock cpu                # the process's CPU time (a shared machine)
"""

from __future__ import annotations

import argparse
import contextlib
import time
import warnings
from collections.abc import Callable, Iterator

import numpy as np

from safety_filter import (
    PRESETS,
    SafetyFilter,
    available_solvers,
    compiled,
    kernels,
    make_dynamics,
)
from safety_filter.kernels.__main__ import warm_preset
from safety_filter.synthetic import go_to_goal, go_to_goal_batch, random_observation

BATCH_SIZES = (1, 16, 64)
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
"""The clocks of ``--clock``: wall time, or the CPU time of the process (what other processes take is left out)."""
clock = time.perf_counter
"""The clock the step, batch and vector env timings read (set by :func:`main`)."""


def env_observations(num_obstacles: int, steps: int, seed: int) -> tuple[list[dict], object]:
    """Observations visited by a filtered go-to-goal robot with ``num_obstacles`` all in range."""
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from safety_filter import SafetyFilterWrapper

    env = SafetyFilterWrapper(
        gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, sensor_range=50.0, noise_std=0.05), "Proposed"
    )
    out: list[dict] = []
    episode = 0
    obs, _ = env.reset(seed=seed)
    while len(out) < steps:
        if int(np.sum(obs["obstacle_mask"])) == num_obstacles:
            out.append({k: np.array(v) for k, v in obs.items()})
        obs, _, terminated, truncated, info = env.step(go_to_goal(obs))
        if terminated or truncated or not info["safety_filter"]["feasible"]:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    config = env.unwrapped.config
    env.close()
    return out, config


def synthetic_observations(num_obstacles: int, steps: int, seed: int) -> list[dict]:
    """Seeded synthetic crowds with every obstacle in range."""
    rng = np.random.default_rng(seed)
    return [random_observation(rng, num_obstacles, num_obstacles) for _ in range(steps)]


def time_single(sf: SafetyFilter, observations: list[dict], nominal: list[np.ndarray], repeats: int) -> np.ndarray:
    """Per-step wall times [s] of ``sf.filter`` (best of ``repeats`` for each step)."""
    times = np.full(len(observations), np.inf)
    for _ in range(repeats):
        for i, (o, u) in enumerate(zip(observations, nominal, strict=True)):
            t0 = clock()
            sf.filter(o, u)
            times[i] = min(times[i], clock() - t0)
    return times


def stack(observations: list[dict], nominal: list[np.ndarray], size: int) -> list[tuple[dict, np.ndarray]]:
    """Consecutive batches of ``size`` observations (dicts of arrays with a leading axis)."""
    out = []
    for start in range(0, len(observations) - size + 1, size):
        chunk = observations[start : start + size]
        out.append(({k: np.stack([o[k] for o in chunk]) for k in chunk[0]}, np.array(nominal[start : start + size])))
    return out


def time_batches(sf: SafetyFilter, batches: list[tuple[dict, np.ndarray]], repeats: int) -> tuple[np.ndarray, dict]:
    """Per-env wall time [s] of each batch (best of ``repeats``) and the summed phase times of the last run."""
    times = np.full(len(batches), np.inf)
    phases: dict[str, float] = {}
    for _ in range(repeats):
        phases = {}
        for i, (obs, u) in enumerate(batches):
            t0 = clock()
            _, info = sf.filter_batch(obs, u)
            times[i] = min(times[i], (clock() - t0) / u.shape[0])
            for key, value in info.phase_time.items():
                phases[key] = phases.get(key, 0.0) + value
    return times, phases


def vector_throughput(num_envs: int, num_obstacles: int, steps: int, mode: str, preset: str | None) -> float:
    """Env-steps per second of ``gym.make_vec`` (optionally behind SafetyFilterVectorWrapper), go-to-goal actions.

    The actions of the whole batch come from one :func:`~safety_filter.synthetic.go_to_goal_batch` call (the
    controller's time is part of the timing).
    """
    import gymnasium as gym

    import crowd_gym  # noqa: F401
    from safety_filter import SafetyFilterVectorWrapper

    envs = gym.make_vec("CrowdNav-CVaR-v0", num_envs=num_envs, vectorization_mode=mode, num_obstacles=num_obstacles)
    if preset is not None:
        envs = SafetyFilterVectorWrapper(envs, preset)
    obs, _ = envs.reset(seed=0)
    envs.step(go_to_goal_batch(obs["robot"]))  # one untimed warm-up step
    t0 = clock()
    for _ in range(steps):
        obs, *_ = envs.step(go_to_goal_batch(obs["robot"]))
    elapsed = clock() - t0
    envs.close()
    return num_envs * steps / elapsed


BREAKDOWN_KERNELS = (("paper", "decide"), ("sound_entry", "decide"), ("parse", "check_batch"),
                     ("calibration", "update"), ("backup", "check"), ("backup", "search"), ("backup", "wide"),
                     ("backup", "candidates"), ("backup", "horizon"))
"""The compiled kernels the vector breakdown times: (module of :mod:`safety_filter.kernels`, entry)."""
PARTS = ("controller", "env step", "filter kernels", "reference finishes", "Python around them")
"""The parts of a filtered vector env step in the breakdown (``--vector-breakdown``)."""


class Spent:
    """Exclusive time per part [s] of the calls :meth:`timed` wraps (a nested timed call counts to its own part)."""

    def __init__(self) -> None:
        self.total = dict.fromkeys(PARTS, 0.0)
        self._stack: list[float] = []

    def timed(self, part: str, fn: Callable) -> Callable:
        """``fn`` with its time, less that of the timed calls inside it, added to ``part``."""
        def call(*args, **kwargs):
            self._stack.append(0.0)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = clock() - t0
                inner = self._stack.pop()
                self.total[part] += elapsed - inner
                if self._stack:
                    self._stack[-1] += elapsed
        return call


@contextlib.contextmanager
def patched(spent: Spent, envs: object) -> Iterator[None]:
    """While active, the filter's kernels, its reference-engine steps and ``envs``'s step are timed into ``spent``."""
    targets = [(kernels.module(m), name, "filter kernels") for m, name in BREAKDOWN_KERNELS]
    targets += [(SafetyFilter, name, "reference finishes") for name in ("prepare", "decide_reference")]
    targets.append((compiled, "not_found", "reference finishes"))
    targets.append((envs, "step", "env step"))
    saved = [(obj, name, obj.__dict__.get(name)) for obj, name, _ in targets]
    for obj, name, part in targets:
        setattr(obj, name, spent.timed(part, getattr(obj, name)))
    try:
        yield
    finally:
        for obj, name, own in saved:
            if own is None:
                delattr(obj, name)  # an instance attribute shadowed the class's method
            else:
                setattr(obj, name, own)


def vector_breakdown(num_envs: int, num_obstacles: int, steps: int, mode: str, preset: str) -> dict[str, float]:
    """Where a step of :func:`vector_throughput`'s filtered run goes: ms per batch step per part of :data:`PARTS`.

    The same run, with the kernels, the envs the compiled engine leaves pending (their reference-engine step:
    :meth:`SafetyFilter.prepare`, :meth:`SafetyFilter.decide_reference` or the sound engine's
    :func:`safety_filter.compiled.not_found`, the fallback) and the vector env's step timed; "Python around
    them" is the rest of the wrapper's step (parsing, validation, the info, the glue), "controller" the go-to-goal
    actions.
    """
    import gymnasium as gym

    import crowd_gym  # noqa: F401
    from safety_filter import SafetyFilterVectorWrapper

    inner = gym.make_vec("CrowdNav-CVaR-v0", num_envs=num_envs, vectorization_mode=mode, num_obstacles=num_obstacles)
    envs = SafetyFilterVectorWrapper(inner, preset)
    obs, _ = envs.reset(seed=0)
    envs.step(go_to_goal_batch(obs["robot"]))  # one untimed warm-up step
    spent = Spent()
    controller = spent.timed("controller", go_to_goal_batch)
    wrapper = spent.timed("Python around them", envs.step)
    with patched(spent, inner):
        for _ in range(steps):
            obs, *_ = wrapper(controller(obs["robot"]))
    envs.close()
    return {part: spent.total[part] / steps * 1e3 for part in PARTS}


def main() -> None:
    """Time every preset per step (numpy, compiled, batches), the QP backends and the vector env; print tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--steps", type=int, default=384, help="observations per obstacle count")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (best of)")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), help="default: every preset")
    parser.add_argument("--backends", nargs="*", default=None,
                        help="qpsolvers backends to time on single Proposed steps (default: every installed one)")
    parser.add_argument("--backend-steps", type=int, default=100, help="observations timed per QP backend")
    parser.add_argument("--vector-mode", default="vector_entry_point", help="gym.make_vec vectorization_mode")
    parser.add_argument("--vector-steps", type=int, default=50, help="vector env steps timed")
    parser.add_argument("--vector-presets", nargs="+", default=["Proposed"],
                        help="presets of SafetyFilterVectorWrapper timed on the vector env")
    parser.add_argument("--vector-breakdown", action="store_true",
                        help="then time the parts of each filtered vector env step (another run, timers on)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--synthetic", action="store_true", help="synthetic crowds instead of env rollouts")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="the timings' clock: wall time or the process's CPU time")
    args = parser.parse_args()
    global clock
    clock = CLOCKS[args.clock]
    kernels.set_compile_mode("block")  # no timing may straddle the switch from the reference to the compiled engine
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    kernels.warmup()
    for preset in dict.fromkeys([*args.presets, *args.vector_presets]):
        warm_preset(preset)  # the layers' kernels (backup search, escape, calibration) that only hard steps reach
    print(f"kernel warm-up (compile or load from cache): {time.perf_counter() - t0:.2f} s")
    print("time per filter step [ms], median (p95); batches: per env; L = 20 samples")
    for n in args.obstacles:
        config, source = None, "synthetic"
        if not args.synthetic:
            try:
                obs, config = env_observations(n, args.steps, args.seed)
                source = "CrowdNav-CVaR-v0 rollouts"
            except ImportError:
                obs = synthetic_observations(n, args.steps, args.seed)
        else:
            obs = synthetic_observations(n, args.steps, args.seed)
        dynamics = make_dynamics(config if config is not None else {})
        nominal = [go_to_goal(o) for o in obs]
        batches = {size: stack(obs, nominal, size) for size in BATCH_SIZES}
        print(f"\n{n} obstacles in range ({len(obs)} observations, {source})")
        header = f"  {'preset':28s} {'numpy':>16s} {'compiled':>16s}"
        header += "".join(f" {f'B={s}':>16s}" for s in BATCH_SIZES)
        header += f" {'numpy steps/s':>14s} {'B=64 steps/s':>13s} {'speed-up':>9s}"
        print(header)
        phases_proposed: dict[str, float] = {}
        medians: dict[str, list[float]] = {}
        infeasible: dict[str, float] = {}
        solves: dict[str, float] = {}
        for preset in args.presets:
            sf = SafetyFilter(preset, dynamics)
            cells = []
            kernels.set_compiled(False)
            t_np = time_single(sf, obs, nominal, args.repeats)
            kernels.set_compiled(True)
            t_c = time_single(sf, obs, nominal, args.repeats)
            cells += [t_np, t_c]
            t_last = t_c
            for size in BATCH_SIZES:
                t_last, phases = time_batches(sf, batches[size], args.repeats)
                cells.append(t_last)
                if preset == "Proposed" and size == 64:
                    phases_proposed = phases
            row = f"  {preset:28s}" + "".join(
                f" {np.median(t) * 1e3:7.4f} ({np.percentile(t, 95) * 1e3:6.3f})" for t in cells
            )
            # throughput = steps / total time (slow steps included), numpy single calls vs batches of 64
            row += f" {1.0 / np.mean(t_np):14,.0f} {1.0 / np.mean(t_last):13,.0f}"
            row += f" {np.mean(t_np) / np.mean(t_last):8.1f}x"
            print(row)
            medians[preset] = [float(np.median(t)) for t in cells]
            infos = [sf.filter(o, u)[1] for o, u in zip(obs, nominal, strict=True)]
            infeasible[preset] = 1.0 - float(np.mean([i.feasible for i in infos]))
            solves[preset] = float(np.mean([i.num_solves for i in infos]))
        print("  infeasible steps (the fallback runs, on the numpy path): "
              + ", ".join(f"{p} {share:.1%}" for p, share in infeasible.items()))
        print("  backend solves per step, mean (search, re-linearisation, restarts): "
              + ", ".join(f"{p} {mean:.2f}" for p, mean in solves.items()))
        for preset, cells_median in medians.items():
            if preset != "Proposed" and "Proposed" in medians:
                ratios = " ".join(f"{m / p:6.2f}" for m, p in zip(cells_median, medians["Proposed"], strict=True))
                print(f"  {preset} / Proposed, median per column (same run): {ratios}")
        if phases_proposed:
            total = sum(phases_proposed.values())
            parts = ", ".join(f"{k} {v / total:.0%}" for k, v in phases_proposed.items())
            print(f"  Proposed, B=64, where the time goes: {parts}")
        backends = [b for b in available_solvers() if b != "exact"] if args.backends is None else args.backends
        sub_obs, sub_nom = obs[: args.backend_steps], nominal[: args.backend_steps]
        for backend in ["exact", *backends] if backends else []:
            sf = SafetyFilter("Proposed", dynamics, solver=backend)
            t = time_single(sf, sub_obs, sub_nom, 1)
            print(f"  Proposed, solver {backend!r} ({len(sub_obs)} steps, compiled path): "
                  f"median {np.median(t) * 1e3:.3f} ms, p95 {np.percentile(t, 95) * 1e3:.3f} ms")
    print(f"\nvector env, 64 envs, {args.vector_mode!r} mode, go-to-goal actions, env-steps/s:")
    for n in args.obstacles:
        try:
            raw = vector_throughput(64, n, args.vector_steps, args.vector_mode, None)
            filt = {p: vector_throughput(64, n, args.vector_steps, args.vector_mode, p) for p in args.vector_presets}
        except ImportError:
            break
        print(f"  {n:2d} obstacles: env alone {raw:10,.0f}" + "".join(
            f"   behind SafetyFilterVectorWrapper({p}) {v:10,.0f}" for p, v in filt.items()))
        for preset in args.vector_presets if args.vector_breakdown else ():
            parts = vector_breakdown(64, n, args.vector_steps, args.vector_mode, preset)
            total = sum(parts.values())
            print(f"    {preset}, ms per batch step (timers on: {64 / total * 1e3:,.0f} env-steps/s): " + ", ".join(
                f"{part} {ms:.3f} ({ms / total:.0%})" for part, ms in parts.items()))


if __name__ == "__main__":
    main()
