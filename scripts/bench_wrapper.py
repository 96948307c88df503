"""Per-step cost the Gymnasium wrapper adds to an env step, at 5 and 20 obstacles.

    python -m scripts.bench_wrapper                    # "Proposed" and the default preset, 5 and 20 obstacles
    python -m scripts.bench_wrapper --obstacles 20 --steps 300 --repeats 5 --presets Proposed
    python -m scripts.bench_wrapper --clock cpu         # the process's CPU time: less sensitive to a shared machine

Per preset and obstacle count, seeded go-to-goal episodes (sigma 0, the next seed on termination) are run once
behind ``SafetyFilterWrapper(env, preset)`` to record the nominal actions and the safe actions the env executed.
Then, interleaved ``--repeats`` times: the bare ``gym.make("CrowdNav-CVaR-v0", ...)`` env replays the safe actions
and the wrapped env the nominal actions, so that both go through the same states; every ``env.step`` is timed.
Every timing reads ``--clock``: the wall time, or the process's CPU time (less sensitive to a shared machine).
Per step the best of the repeats is kept; the table prints the median per step of the bare step and of the
wrapped step, and their difference, the wrapper-added time [ms]; "added, mean" is the difference of the means, which
also counts the few slow steps a median leaves out (steps the reference engine finishes, backup searches).

The breakdown times the parts of the wrapped step on the recorded observations (median per step, best of the
repeats): "calibration" (:func:`safety_filter.calibration.calibrate_observation`, on a fresh state replayed in
order), "parse" (the compiled engine's input, :func:`safety_filter.engines.single_input`: parsing, validation,
the box, the liveness bias; :meth:`SafetyFilter.prepare` on the reference engine), "engine"
(:func:`safety_filter.engines.decide_single`: the kernel, its glue, the certification and the ``FilterInfo``), "backup"
(:func:`safety_filter.backup.apply`) and "info dict" (``info["safety_filter"]``, the wrapper's report); "other"
is what the wrapper adds beyond those (unit conversion, checks). "kernels" is the part of calibration, parse and
engine spent inside the compiled kernels called from Python (the engines' entries ``kernels.paper.decide`` and
``kernels.sound_entry.decide``, which run the step kernels ``kernels.step.step`` / ``kernels.sound.step`` and pack the
record; the parse's checks ``kernels.parse.check_batch``; ``kernels.calibration.update``; timed around each call), so
"added" minus "kernels" minus "backup" is the Python around them. Kernels are compiled and warmed before timing.

A second table shows the tail a median hides: per step the wrapper-added time (wrapped minus bare, the best of the
repeats each), its median, mean, p95, p99 and max, the mean over the steps the compiled engine decided alone, and
the share of the steps of each route (:data:`ROUTES`), read
from the steps' records (:func:`step_routes`, a replay of the recorded steps): the compiled engine alone; the
compiled engine and the backup layer's search (its engine control failed the horizon check); finished on the
reference engine after the compiled engine left the step pending, where the reference solved the step (the kernel's
solve was inconclusive) or found nothing either (the fallback ran; the backup layer may search after either).
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from crowd_bench.metrics import wilson_interval
from safety_filter import DEFAULT_PRESET, SafetyFilter, SafetyFilterWrapper, backup, engines
from safety_filter.calibration import CalibrationSettings, Calibrator, calibrate_observation
from safety_filter.kernels import calibration as kcalibration
from safety_filter.kernels import paper as kpaper
from safety_filter.kernels import parse as kparse
from safety_filter.kernels import sound as ksound
from safety_filter.kernels import sound_entry as ksound_entry
from safety_filter.kernels import step as kstep
from scripts.bench_common import CLOCKS, print_table

PHASES = ("calibration", "parse", "engine", "backup", "info dict")
clock = time.perf_counter
"""The clock every timing of this module reads (set by :func:`main`)."""


def make_env(num_obstacles: int) -> gym.Env:
    """The bare env of the benchmark (sigma 0)."""
    return gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, noise_std=0.0)


Episodes = list[list[np.ndarray]]


def record(num_obstacles: int, preset: str, steps: int,
           seed: int) -> tuple[Episodes, Episodes, list[dict], list[np.ndarray]]:
    """Episodes behind the wrapper: per episode the nominal and the executed actions; every filtered observation.

    Returns:
        ``(nominal, executed, observations, controls)``: per episode (seeds ``seed, seed + 1, ...``) the action
        lists, then the observations the filter saw and their nominal actions, in order.
    """
    env = SafetyFilterWrapper(make_env(num_obstacles), preset)
    policy = GoToGoal.for_env(env)
    nominal: Episodes = []
    executed: Episodes = []
    observations, controls = [], []
    total = 0
    while total < steps:
        obs, _ = env.reset(seed=seed + len(nominal))
        nominal.append([])
        executed.append([])
        done = False
        while not done and total < steps:
            u = policy.act(obs)
            observations.append(obs)
            controls.append(u)
            obs, _, term, trunc, info = env.step(u)
            nominal[-1].append(u)
            executed[-1].append(np.asarray(info["safety_filter"]["u_safe"], dtype=np.float32))
            done = term or trunc
            total += 1
    return nominal, executed, observations, controls


def replay(env: gym.Env, episodes: Episodes, seed: int) -> np.ndarray:
    """Wall time of every ``env.step`` [s] over the episodes' actions (reset with seeds ``seed, seed + 1, ...``)."""
    times = []
    for k, actions in enumerate(episodes):
        env.reset(seed=seed + k)
        for a in actions:
            t0 = clock()
            env.step(a)
            times.append(clock() - t0)
    return np.array(times)


KERNELS = ((kstep, "step"), (ksound, "step"), (kpaper, "decide"), (ksound_entry, "decide"), (kparse, "check_batch"),
           (kcalibration, "update"))
"""The compiled kernels of a filter step the breakdown times: (module, function name)."""


@contextlib.contextmanager
def timed_kernels(spent: list[float]) -> Iterator[None]:
    """While active, every call of a :data:`KERNELS` function adds its wall time [s] to ``spent[0]``."""
    saved = [getattr(module, name) for module, name in KERNELS]

    def timed(fn: Callable) -> Callable:
        def call(*args):
            t0 = clock()
            out = fn(*args)
            spent[0] += clock() - t0
            return out
        return call

    for (module, name), fn in zip(KERNELS, saved, strict=True):
        setattr(module, name, timed(fn))
    try:
        yield
    finally:
        for (module, name), fn in zip(KERNELS, saved, strict=True):
            setattr(module, name, fn)


ROUTES = ("compiled only", "compiled, backup search", "reference, solved", "reference, not solved")
"""The routes of a filter step the tail table counts (each step takes exactly one; :func:`step_routes`)."""


def step_routes(sf: SafetyFilter, lengths: list[int], observations: list[dict],
                controls: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The route of every recorded step (an index into :data:`ROUTES`), read from its record.

    The steps are replayed in order, an episode of ``lengths[k]`` steps after a reset, as batches of one
    (:meth:`SafetyFilter.filter_batch`, equal to :meth:`SafetyFilter.filter` per env), whose record says which
    engine decided the step (``BatchInfo.reference``: a step the compiled engine left pending, finished on the
    reference engine), the engine's status (the reference "solved" it: the kernel's solve was inconclusive; else
    nothing was found and the fallback ran) and whether the backup layer searched (``backup_replaced``).

    Returns:
        ``(routes (S,), u_safe (S, 2))``: the route index and the executed control of each step.
    """
    routes = np.zeros(len(observations), dtype=np.int64)
    u_safe = np.zeros((len(observations), 2))
    starts = set(np.cumsum([0, *lengths[:-1]]).tolist())
    for i, (obs, u) in enumerate(zip(observations, controls, strict=True)):
        if i in starts:
            sf.reset()
        u_i, info = sf.filter_batch({key: np.asarray(value)[None] for key, value in obs.items()},
                                    np.asarray(u, dtype=float)[None])
        u_safe[i] = u_i[0]
        if info.reference[0]:
            routes[i] = 2 if info.status[0] in SOLVED else 3
        else:
            routes[i] = 1 if info.extra["backup_replaced"][0] else 0
    return routes, u_safe


SOLVED = ("solved", "grid")
"""The statuses of a step the engine solved (the sound engine's "grid": found on its grid of controls)."""


def tail_cells(added: np.ndarray, routes: np.ndarray) -> list[str]:
    """The tail columns of one preset and obstacle count: the added time's statistics, then the routes' shares.

    Args:
        added: (S,) the wrapper-added time of each step [s].
        routes: (S,) each step's route (an index into :data:`ROUTES`).

    Returns:
        The median, mean, p95, p99 and max of ``added`` [ms], the mean over the steps of the first route alone (the
        compiled engine only; NaN without one) [ms], then the share of the steps of each route [%] with its 95% Wilson
        interval (over steps, which an episode's neighbours make dependent: an optimistic interval).
    """
    ms = 1e3 * added
    alone = ms[routes == 0]
    stats = (np.median(ms), np.mean(ms), *np.percentile(ms, [95, 99]), np.max(ms),
             np.mean(alone) if alone.size else np.nan)
    counts = np.bincount(routes, minlength=len(ROUTES))
    shares = [f"{100.0 * k / len(routes):.1f} ({100.0 * lo:.1f}-{100.0 * hi:.1f})"
              for k, (lo, hi) in ((k, wilson_interval(int(k), len(routes))) for k in counts)]
    return [*(f"{x:.3f}" for x in stats), *shares]


def phase_times(sf: SafetyFilter, wrapper: SafetyFilterWrapper, lengths: list[int], observations: list[dict],
                controls: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Wall time [s] of each part of the filter step (:data:`PHASES`) on every recorded observation, in order.

    The steps are replayed as the wrapper runs them: an episode of ``lengths[k]`` steps after a reset of the filter
    (its liveness monitor) and a fresh calibrator, so that every step sees the state it saw in the timed episodes.
    """
    out = {name: np.zeros(len(observations)) for name in (*PHASES, "kernels")}
    starts = set(np.cumsum([0, *lengths[:-1]]).tolist())
    cal = None
    spent = [0.0]
    with timed_kernels(spent):
        for i, (obs, u) in enumerate(zip(observations, controls, strict=True)):
            if i in starts:
                sf.reset()
                cal = Calibrator(CalibrationSettings.from_config(sf.config)) if sf.config.calibration else None
            spent[0] = 0.0
            _phases(sf, wrapper, cal, obs, u, out, i)
            out["kernels"][i] = spent[0]
    return out


def _phases(sf: SafetyFilter, wrapper: SafetyFilterWrapper, cal: Calibrator | None, obs: dict, u: np.ndarray,
            out: dict[str, np.ndarray], i: int) -> None:
    """Time the :data:`PHASES` of one step into entry ``i`` of ``out``."""
    t0 = clock()
    seen = calibrate_observation(cal, obs, batched=False)[0] if cal is not None else obs
    t1 = clock()
    engine = engines.select(sf.config)
    if engine.decide is None:
        model = sf.prepare(seen, u)
        t2 = clock()
        _, info = sf.decide_reference(model)
    else:  # the compiled engine's batch of one, as SafetyFilter.step runs it
        data = engines.single_input(sf, seen, u)
        t2 = clock()
        _, info = engines.decide_single(sf, engine, data, time.perf_counter())
    t3 = clock()
    if sf.config.backup:
        backup.apply(sf, seen, info)
    t4 = clock()
    wrapper._info_dict(info)
    t5 = clock()
    for name, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
        out[name][i] = dt


def time_cells(n: int, args: argparse.Namespace, tails: dict[int, list[str]] | None = None) -> list[str]:
    """The table rows of ``n`` obstacles: one per preset; with ``tails``, ``tails[n]`` gets the tail table's rows."""
    rows = []
    for preset in args.presets:
        nominal, executed, observations, controls = record(n, preset, args.steps, args.seed)
        bare, wrapped = make_env(n), SafetyFilterWrapper(make_env(n), preset)
        replay(wrapped, nominal[:1], args.seed)  # warm the kernels and the env
        replay(bare, executed[:1], args.seed)
        best_bare = best_wrapped = None
        best_phase: dict[str, np.ndarray] = {}
        for _ in range(args.repeats):  # interleaved
            t_bare = replay(bare, executed, args.seed)
            t_wrapped = replay(wrapped, nominal, args.seed)
            phases = phase_times(wrapped.safety_filter, wrapped, [len(e) for e in executed], observations, controls)
            best_bare = t_bare if best_bare is None else np.minimum(best_bare, t_bare)
            best_wrapped = t_wrapped if best_wrapped is None else np.minimum(best_wrapped, t_wrapped)
            for name, t in phases.items():
                best_phase[name] = t if name not in best_phase else np.minimum(best_phase[name], t)
        m_bare, m_wrapped = 1e3 * np.median(best_bare), 1e3 * np.median(best_wrapped)
        added = m_wrapped - m_bare
        mean_added = 1e3 * float(np.mean(best_wrapped) - np.mean(best_bare))
        parts = [1e3 * float(np.median(best_phase[name])) for name in PHASES]
        other = added - sum(parts)
        cells = " | ".join(f"{p:.3f}" for p in (*parts, other, 1e3 * float(np.median(best_phase["kernels"]))))
        rows.append(f"| {n} | {preset} | {m_bare:.3f} | {m_wrapped:.3f} | {added:.3f} | {cells} | {mean_added:.3f} |")
        if tails is not None:
            routes = checked_routes(wrapped.safety_filter, executed, observations, controls)
            tail = " | ".join(tail_cells(best_wrapped - best_bare, routes))
            tails.setdefault(n, []).append(f"| {n} | {preset} | {len(routes)} | {tail} |")
    return rows


def checked_routes(sf: SafetyFilter, executed: Episodes, observations: list[dict],
                   controls: list[np.ndarray]) -> np.ndarray:
    """:func:`step_routes` of the recorded steps, checked against the controls the recorded episodes executed.

    Raises:
        RuntimeError: the replay executed other controls (its routes would not be those of the timed steps).
    """
    routes, u_safe = step_routes(sf, [len(e) for e in executed], observations, controls)
    flat = np.array([u for episode in executed for u in episode], dtype=np.float32).reshape(-1, 2)
    if not np.array_equal(u_safe.astype(np.float32), flat):
        raise RuntimeError("the replay of the recorded steps executed other controls than the recorded episodes")
    return routes


TAIL_HEADER = ["N", "preset", "steps", "added, median [ms]", "added, mean [ms]", "added, p95 [ms]",
               "added, p99 [ms]", "added, max [ms]", f"added, mean of {ROUTES[0]} [ms]",
               *(f"{route} [%]" for route in ROUTES)]
"""The tail table's header: per step ``wrapped - bare`` (best of the repeats each), then the share of each route
(:func:`tail_cells`)."""


def main(argv: list[str] | None = None) -> int:
    """Time and print."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--presets", nargs="+", default=["Proposed", DEFAULT_PRESET])
    parser.add_argument("--steps", type=int, default=300, help="env steps per preset and obstacle count")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (best of, per step)")
    parser.add_argument("--seed", type=int, default=20000, help="first reset seed")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall time, or the process's CPU time (less sensitive to other processes)")
    args = parser.parse_args(argv)
    global clock
    clock = CLOCKS[args.clock]
    header = ["N", "preset", "bare step [ms]", "wrapped step [ms]", "added [ms]",
              *(f"{name} [ms]" for name in PHASES), "other [ms]", "kernels [ms]", "added, mean [ms]"]
    tails: dict[int, list[str]] = {}
    print_table(header, args.obstacles, lambda n: time_cells(n, args, tails))
    print()
    return print_table(TAIL_HEADER, args.obstacles, lambda n: tails.get(n, []))


if __name__ == "__main__":
    raise SystemExit(main())
