"""Time the filter's compiled kernels alone, on the inputs real steps hand them, and say where their time goes.

    python -m scripts.bench_kernels                        # "Proposed", "Proposed (sound)", the default; 5 and 20
    python -m scripts.bench_kernels --presets Proposed --obstacles 20 --steps 128
    python -m scripts.bench_kernels --digest               # also one digest of every kernel output (two trees)

The observations are those of ``scripts/bench_filter.py`` (:func:`scripts.bench_filter.env_observations`: a
filtered go-to-goal robot in ``CrowdNav-CVaR-v0``, every obstacle in range, L = 20, sigma 0.05). Each preset
filters them once in batches of ``--batch`` and once step by step; every call of a compiled engine entry
(:func:`safety_filter.kernels.paper.decide`, :func:`safety_filter.kernels.sound_entry.decide`: the functions the
engines call) and of the calibration update
(:func:`safety_filter.kernels.calibration.update`) is recorded with copies of its arguments. The arguments each
entry handed its step kernel (:func:`safety_filter.kernels.step.step`, :func:`safety_filter.kernels.sound.step`)
are rebuilt from them by the entry's own ``step_arguments`` (the code the entry runs before its kernel), and the
kernel's replay must give the entry's controls (else the script stops). Then each recorded call, of the kernels and
of the entries (the kernel and the record columns around it), is replayed ``--repeats`` times on fresh copies of its
arguments and timed with ``--clock`` (the process's CPU time by default: the other processes of a shared machine
are left out); the best of the repeats is kept. A preset whose steps call none of these (the numpy reference
engine, or an engine that no longer calls them through its module) stops the script with exit status 1.

Printed per preset, kernel (then its entry) and obstacle count: the time per env of the batched calls (sum over
the batches / envs; "-" with fewer observations than ``--batch``), the median time of the single-step calls, the
mean solves per env (``num_solves`` of the kernel's record; an entry's row repeats its kernel's) and, for the single
steps, the median time of the steps with 1, 2, 3-4, 5-8 and more solves (their share of the steps): how the time
grows with the solves, the restarts and refinements being the steps with many. With ``--digest`` a SHA-256 digest
of every recorded call's outputs (the argument arrays after the call) is printed: run the script from two checkouts
(``PYTHONPATH`` set to each) to check that their kernels give the same bytes on the same inputs.

With ``--pieces`` the single-step calls of the paper kernel and of the sound kernel are also split into their parts,
each timed alone on the step's own data (repeated ``--piece-repeats`` times inside one compiled loop, the time of the
loop without the repeats subtracted): for ``step.step`` the linearisation about the clipped nominal, ``beta_bar_u``,
the risk search, the CVaR at the chosen control and the certification (evaluating the barriers, as where the control
is not the linearisation point); for ``sound.step`` the gather of the rows, one linearisation, ``beta_bar_u``, one
risk search, the linearised check and the certification with and without the values of the linearisation. The
parts call the kernels' own private functions (this tree's signatures).
"""

from __future__ import annotations

import argparse
import copy
import functools
import hashlib
import inspect
import sys
from collections.abc import Callable

import numpy as np

from safety_filter import DEFAULT_PRESET, SafetyFilter, kernels, make_dynamics
from safety_filter.synthetic import go_to_goal
from scripts.bench_common import CLOCKS
from scripts.bench_filter import env_observations

ENTRIES = (("paper", "decide", "step", "step", 19), ("sound_entry", "decide", "sound", "step", 18),
           ("calibration", "update", "calibration", "update", None))
"""Recorded entries and the kernels they call: (entry module of :mod:`safety_filter.kernels`, function, kernel
module, function, index of the kernel's ``out_i`` argument or None). An entry that is its own kernel (the
calibration update) is timed once."""
SOLVE_BINS = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 10**9))


class NothingRecorded(RuntimeError):
    """A preset's steps called none of the recorded entries: there is nothing to time."""


class Recorder:
    """Replace the recorded entries by wrappers that keep a copy of each call's arguments (then call them)."""

    def __init__(self) -> None:
        self.calls: dict[str, list[tuple]] = {}
        self.originals: dict[tuple[str, str], Callable] = {}

    def __enter__(self) -> Recorder:
        for mod_name, fn_name, *_ in ENTRIES:
            module = kernels.module(mod_name)
            original = getattr(module, fn_name)
            self.originals[(mod_name, fn_name)] = original

            def wrapper(*args, _key=mod_name, _fn=original):
                self.calls.setdefault(_key, []).append(copy.deepcopy(args))
                return _fn(*args)

            setattr(module, fn_name, wrapper)
        return self

    def __exit__(self, *exc: object) -> None:
        for (mod_name, fn_name), original in self.originals.items():
            setattr(kernels.module(mod_name), fn_name, original)


def replay(fn: Callable, calls: list[tuple], repeats: int, clock: Callable[[], float]) -> tuple[np.ndarray, list]:
    """Best time [s] of each call over ``repeats`` runs on fresh copies; the arguments after the last run."""
    times = np.full(len(calls), np.inf)
    after: list = []
    for _ in range(repeats):
        after = []
        for i, args in enumerate(calls):
            fresh = copy.deepcopy(args)
            t0 = clock()
            fn(*fresh)
            times[i] = min(times[i], clock() - t0)
            after.append(fresh)
    return times, after


def digest(arguments: list) -> str:
    """SHA-256 (first 12 hex digits) of every array and scalar of ``arguments`` (dtype, shape and bytes)."""
    h = hashlib.sha256()
    for args in arguments:
        for a in args:
            arr = np.asarray(a)
            h.update(arr.dtype.str.encode())
            h.update(str(arr.shape).encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:12]


def solves_of(calls: list[tuple], out_index: int | None, after: list) -> np.ndarray:
    """Solves per env of every recorded call (envs with obstacles in range), concatenated."""
    if out_index is None:
        return np.zeros(0)
    column = 2  # num_solves: kernels.step out_i[:, 2], kernels.sound R_SOLVES
    if out_index == 18:
        column = kernels.module("sound").R_SOLVES
    rows = [args[out_index][np.asarray(args[3]) > 0, column] for args in after]
    return np.concatenate(rows) if rows else np.zeros(0)


def record(preset: str, observations: list[dict], nominal: list[np.ndarray], dynamics,
           batch: int) -> tuple[dict[str, list[tuple]], dict[str, list[tuple]]]:
    """The entry calls of ``preset`` on the observations: ``(batched calls, single-step calls)`` per entry module.

    Raises:
        NothingRecorded: the single steps called no entry, or the batches (where there are any: ``batch`` observations
            or more) not the same ones.
    """
    sf = SafetyFilter(preset, dynamics)
    with Recorder() as rec:
        for start in range(0, len(observations) - batch + 1, batch):
            chunk = observations[start:start + batch]
            sf.filter_batch({k: np.stack([o[k] for o in chunk]) for k in chunk[0]},
                            np.array(nominal[start:start + batch]))
    batched = rec.calls
    sf = SafetyFilter(preset, dynamics)
    with Recorder() as rec:  # each step as the batch of one it is: the single-step entry of the paper engine
        for o, u in zip(observations, nominal, strict=True):  # (kernels.single) calls the same kernel unseen
            sf.filter_batch({k: np.asarray(v)[None] for k, v in o.items()}, np.asarray(u)[None])
    single = rec.calls
    if not single or (len(observations) >= batch and set(batched) != set(single)):
        names = ", ".join(f"kernels.{m}.{f}" for m, f, *_ in ENTRIES)
        raise NothingRecorded(
            f"preset {preset!r} recorded no call of {names} (batched: {sorted(batched) or 'none'}, single steps: "
            f"{sorted(single) or 'none'}): its steps ran no compiled entry, or the engines no longer call them "
            f"through their modules; there is nothing to time")
    return batched, single


def named(fn: Callable, args: tuple) -> dict[str, object]:
    """The positional ``args`` of the compiled function ``fn`` by its parameter names."""
    return dict(zip(inspect.signature(fn.py_func).parameters, args, strict=True))


def kernel_calls(entry_module: str, entry: Callable, calls: list[tuple]) -> list[tuple]:
    """The arguments the recorded ``calls`` of ``entry`` handed its step kernel (by the entry's ``step_arguments``)."""
    build = kernels.module(entry_module).step_arguments
    params = inspect.signature(build.py_func).parameters
    out = []
    for args in calls:
        by_name = named(entry, copy.deepcopy(args))
        out.append(build(*(by_name[p] for p in params)))
    return out


def check_controls(name: str, entry: Callable, entry_after: list, kernel: Callable, kernel_after: list) -> None:
    """Stop unless every replayed kernel call gave the control its entry call recorded (envs with obstacles in range).

    Raises:
        RuntimeError: the rebuilt kernel arguments are not those the entry ran.
    """
    u_safe = kernels.module("paper").C_U_SAFE
    for i, (e, k) in enumerate(zip(entry_after, kernel_after, strict=True)):
        ctl, got = named(entry, e)["ctl"], named(kernel, k)
        rows = np.asarray(got["count"]) > 0
        if not np.array_equal(ctl[u_safe][rows], got["out_f"][rows, :2], equal_nan=True):
            raise RuntimeError(f"{name}: call {i}: the kernel replayed on the rebuilt arguments gives other controls "
                               "than its entry: the benchmark would time something else than a step runs")


def _paper_harness():
    """The compiled harness of the paper kernel's parts (``--pieces``; compiled on first use, not cached)."""
    import numba

    from safety_filter.kernels import batch as kb
    from safety_filter.kernels import cvar as kc
    from safety_filter.kernels import exact as ke
    from safety_filter.kernels import search as kse
    from safety_filter.kernels import step as kp

    @numba.njit
    def paper(reps, which, robot, obstacles, index, count, samples, weights, obstacle_now, r_safe, scale, p0, v0, bp,
              bv, box, u_nominal, caps, fparams, iparams, out_f, out_i, out_obstacle):
        b, L = 0, weights.shape[2]
        code, kappa, gamma = iparams[kp.I_BARRIER], fparams[kp.F_KAPPA], fparams[kp.F_GAMMA]
        n = count[b]
        rows = index[b, :n]
        lo, hi, target = box[0, :2].copy(), box[0, 2:].copy(), u_nominal[0].copy()
        u0, u1 = min(max(target[0], lo[0]), hi[0]), min(max(target[1], lo[1]), hi[1])
        a, gx, gy, w = np.empty((n, L)), np.empty((n, L)), np.empty((n, L)), np.empty((n, L))
        hd, dn, hv = np.empty((n, L)), np.empty((n, L)), np.empty((n, L))
        c, dk, rs = np.empty(n), np.empty(n), np.empty(n)
        for _ in range(reps if which == 0 else 1):
            kp._linearize_env(code, b, rows, samples, weights, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, u0, u1,
                              a, gx, gy, w, hd, dn, hv)
        for q in range(n):
            r = rows[q]
            bx = kp.barrier_xy(code, robot[b, 0] - obstacle_now[b, r, 0], robot[b, 1] - obstacle_now[b, r, 1],
                               robot[b, 2] - obstacles[b, r, 2], robot[b, 3] - obstacles[b, r, 3],
                               r_safe[b, r] ** 2, kappa, scale[b, r])
            c[q], dk[q], rs[q] = (1.0 - gamma) * bx[0], bx[6], r_safe[b, r]
        uniform = kb._uniform_rows(w)
        for _ in range(reps if which == 1 else 1):
            bb, _ = kc.beta_bar_rows(hd, dn, dk, w, rs, fparams[kp.F_BETA_U], gamma, fparams[kp.F_BETA_MAX],
                                     iparams[kp.I_LOWER_TAIL] != 0, uniform)
        pool_ob, pool_fl = np.empty(32, dtype=np.intp), np.empty((32, L), dtype=np.intp)
        for _ in range(reps if which == 2 else 1):
            res = kse.search(a, gx, gy, w, uniform, c, lo, hi, target, fparams[kp.F_TOL], 50 + 4 * n, bb,
                             iparams[kp.I_KIND], fparams[kp.F_BISECTION_TOL], iparams[kp.I_NUM_CANDIDATES],
                             fparams[kp.F_BETA_MIN], pool_ob, pool_fl, np.intp(0))
        levels, cv = np.minimum(res[5], bb), np.empty(n)
        for _ in range(reps if which == 3 else 1):
            ke.cvar_at(a, gx, gy, w, uniform, c, levels, res[0][0], res[0][1], cv)
        for _ in range(reps if which == 4 else 1):
            kp._certify_env(code, b, rows, samples, w, obstacles, r_safe, scale, p0, v0, bp, bv, kappa, res[0][0],
                            res[0][1], c, levels, fparams[kp.F_CERTIFY_TOL], out_obstacle, hv, hd, False)
        return res[7]

    return paper


def _sound_harness():
    """The compiled harness of the sound kernel's parts (``--pieces``; compiled on first use, not cached)."""
    import numba

    from safety_filter.kernels import sound as ks

    @numba.njit
    def sound(reps, which, robot, obstacles, index, count, samples, weights, r_safe, scale_all, p0_all, v0_all, bp,
              bv, box, u_target, fam, fparams, iparams):
        b = 0
        rows_b = index[0, :count[0]]
        n, L, k = rows_b.shape[0], weights.shape[2], fam.shape[0]
        for _ in range(reps if which == 0 else 1):
            smp, w, ov, r2, rs, scale, h_k, delta_k, c, uniform = ks._gather(
                b, rows_b, robot, obstacles, samples, weights, r_safe, scale_all, fam, fparams, iparams)
        lo, hi = np.array([box[b, 0], box[b, 1]]), np.array([box[b, 2], box[b, 3]])
        target = np.array([u_target[b, 0], u_target[b, 1]])
        p0, v0 = np.array([p0_all[b, 0], p0_all[b, 1]]), np.array([v0_all[b, 0], v0_all[b, 1]])
        wk = np.empty((k * n, L))
        for f in range(k):
            wk[f * n:(f + 1) * n] = w
        code, T, mode = iparams[ks.I_BARRIER], fparams[ks.F_LOOKAHEAD], iparams[ks.I_MODE]
        shift, bw, kappa = fparams[ks.F_SHIFT], fparams[ks.F_BASE_WEIGHT], fparams[ks.F_KAPPA]
        a, gx, gy, hv = np.empty((k * n, L)), np.empty((k * n, L)), np.empty((k * n, L)), np.empty((k * n, L))
        hd, dl = np.empty((n, L)), np.empty((n, L))
        u0, u1 = min(max(target[0], lo[0]), hi[0]), min(max(target[1], lo[1]), hi[1])
        for _ in range(reps if which == 1 else 1):
            ks._linearise(u0, u1, fam, code, T, mode, shift, bw, kappa, smp, ov, r2, scale, p0, v0, bp, bv, a, gx, gy,
                          hd, dl, hv)
        for _ in range(reps if which == 2 else 1):
            bb = ks._derive_bb(hd, dl, delta_k, w, rs, fparams, iparams, uniform)
        for _ in range(reps if which == 3 else 1):
            res = ks._search(a, gx, gy, wk, uniform, c, lo, hi, target, fam, bb, fparams, iparams)
        levels = np.empty(k * n)
        ks._row_levels(fam, res[3], bb, iparams[ks.I_FIXED] != 0, fparams[ks.F_BETA], fparams[ks.F_BETA_U], levels)
        declared = levels[:n].copy()
        for _ in range(reps if which == 4 else 1):
            ks._holds(a, gx, gy, wk, c, levels, declared, u0, u1, fparams[ks.F_CERTIFY_TOL],
                      iparams[ks.I_CONTACT] != 0, smp, ov, r2, p0, v0, bp, bv, mode)
        cvt, cvd, mg = np.empty(n), np.empty(n), np.empty(n)
        for at_lin in (False, True):
            for _ in range(reps if which == 5 + at_lin else 1):
                ks._certify(u0, u1, fam, code, T, mode, shift, bw, kappa, smp, w, ov, r2, scale, p0, v0, bp, bv, c,
                            levels, declared, fparams[ks.F_CERTIFY_TOL], cvt, cvd, mg, hv, at_lin)
        return res[4]

    return sound


@functools.cache
def _piece_harnesses() -> dict:
    """``{kernel: (harness, number of its arguments, part names)}`` of ``--pieces``."""
    return {"step": (_paper_harness(), 21, ("linearise", "beta_bar", "search", "cvar at u", "certify")),
            "sound": (_sound_harness(), 17, ("gather", "linearise", "beta_bar", "search", "holds", "certify",
                                  "certify at the linearisation"))}


def pieces(single: dict[str, list[tuple]], repeats: int, clock: Callable[[], float]) -> dict[str, dict[str, float]]:
    """Median time [ms] of each part of the single-step calls of the paper and sound kernels (see ``--pieces``)."""
    out: dict[str, dict[str, float]] = {}
    for name, (fn, nargs, parts) in _piece_harnesses().items():
        calls = [c[:nargs] for c in single.get(name, []) if np.asarray(c[3])[0] > 0]
        if not calls:
            continue
        times = np.zeros((len(calls), len(parts)))
        for i, args in enumerate(calls):
            base = np.inf
            best = np.full(len(parts), np.inf)
            for _ in range(3):
                fresh = copy.deepcopy(args)
                t0 = clock()
                fn(repeats, -1, *fresh)
                base = min(base, clock() - t0)
                for k in range(len(parts)):
                    fresh = copy.deepcopy(args)
                    t0 = clock()
                    fn(repeats, k, *fresh)
                    best[k] = min(best[k], clock() - t0)
            times[i] = (best - base) / max(repeats - 1, 1)
        out[name] = {part: float(np.median(times[:, k])) * 1e3 for k, part in enumerate(parts)}
    return out


def timed_rows(entry_spec: tuple, batched: list[tuple], single: list[tuple], repeats: int,
               clock: Callable[[], float]) -> tuple[list[tuple], list[tuple]]:
    """Replay one entry's recorded calls and its kernel's: ``(rows, the kernel's single-step calls)``.

    Each row is ``(name, batched times, single-step times, envs of the batched calls, solves per env, whether each
    single step had obstacles in range, outputs)``: the kernel's row, then the entry's (where it is not the kernel).
    """
    entry_module, entry_fn, kernel_module, kernel_fn, out_index = entry_spec
    entry = getattr(kernels.module(entry_module), entry_fn)
    kernel = getattr(kernels.module(kernel_module), kernel_fn)
    targets = [(f"{kernel_module}.{kernel_fn}", kernel, batched, single)]
    if kernel is not entry:
        targets = [(targets[0][0], kernel, kernel_calls(entry_module, entry, batched),
                    kernel_calls(entry_module, entry, single)), (f"{entry_module}.{entry_fn}", entry, batched, single)]
    rows, solves, with_rows, kernel_after = [], np.zeros(0), [], []
    for name, fn, calls_b, calls_s in targets:
        t_b, after_b = replay(fn, calls_b, repeats, clock)
        t_s, after_s = replay(fn, calls_s, repeats, clock)
        if fn is kernel:
            solves = solves_of(calls_s, out_index, after_s)
            with_rows = args_with_rows(calls_s, out_index)
            kernel_after = after_b + after_s
        else:
            check_controls(name, entry, after_b + after_s, kernel, kernel_after)
        envs = sum(np.asarray(c[0]).shape[0] for c in calls_b)
        rows.append((name, t_b, t_s, envs, solves, with_rows, after_b + after_s))
    return rows, targets[0][3]


def table_row(preset: str, n: int, row: tuple, with_digest: bool) -> str:
    """One printed table row of :func:`timed_rows`'s ``row`` (times in ms)."""
    name, t_b, t_s, envs, solves, with_rows, after = row
    cells = []
    for lo, hi in SOLVE_BINS:
        pick = (solves >= lo) & (solves <= hi)
        steps_t = t_s[np.asarray(with_rows, dtype=bool)][pick] if solves.size else []
        cells.append(f"{np.median(steps_t) * 1e3:.4f} ({pick.mean():.0%})" if len(steps_t) else "-")
    mean_solves = f"{solves.mean():.2f}" if solves.size else "-"
    per_env = f"{t_b.sum() / envs * 1e3:.4f}" if envs else "-"
    text = (f"| {preset} | {name} | {n} | {per_env} | {np.median(t_s) * 1e3:.4f} | "
            f"{mean_solves} | " + " | ".join(cells) + " |")
    return text + (f" {digest(after)} |" if with_digest else "")


def main(argv: list[str] | None = None) -> int:
    """Record, replay and time the kernels of every preset; print one table row per kernel and obstacle count.

    Returns:
        0; 1 where a preset recorded nothing (the message on stderr, no table row for it).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--steps", type=int, default=128, help="observations per obstacle count")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (best of)")
    parser.add_argument("--presets", nargs="+", default=["Proposed", "Proposed (sound)", DEFAULT_PRESET])
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--digest", action="store_true", help="print a digest of every kernel's outputs")
    parser.add_argument("--pieces", action="store_true", help="time the parts of the single-step kernels too")
    parser.add_argument("--piece-repeats", type=int, default=50)
    args = parser.parse_args(argv)
    kernels.set_compile_mode("block")
    kernels.warmup()
    clock = CLOCKS[args.clock]
    bins = " | ".join(f">{lo - 1}" if hi >= 10**9 else f"{lo}-{hi}" if hi > lo else f"{lo}" for lo, hi in SOLVE_BINS)
    print(f"kernel times [ms], {args.clock} clock, best of {args.repeats}; single steps by solves: median ms (share)")
    print(f"| preset | kernel | obstacles | B={args.batch} per env | single median | solves/env | {bins} |"
          + (" digest |" if args.digest else ""))
    print("|---" * (7 + len(SOLVE_BINS) - 1 + args.digest) + "|")
    for n in args.obstacles:
        observations, config = env_observations(n, args.steps, args.seed)
        dynamics = make_dynamics(config)
        nominal = [go_to_goal(o) for o in observations]
        for preset in args.presets:
            try:
                batched, single = record(preset, observations, nominal, dynamics, args.batch)
            except NothingRecorded as err:
                print(f"bench_kernels: error: {err}", file=sys.stderr)
                return 1
            kernel_single: dict[str, list[tuple]] = {}
            for spec in ENTRIES:
                if spec[0] not in single:
                    continue
                rows, kernel_single[spec[2]] = timed_rows(spec, batched.get(spec[0], []), single[spec[0]],
                                                          args.repeats, clock)
                for row in rows:
                    print(table_row(preset, n, row, args.digest), flush=True)
            if args.pieces:
                for name, parts in pieces(kernel_single, args.piece_repeats, clock).items():
                    print(f"  {preset}, {n} obstacles, {name} kernel parts, median ms per single step: "
                          + ", ".join(f"{p} {t:.4f}" for p, t in parts.items()), flush=True)
    return 0


def args_with_rows(calls: list[tuple], out_index: int | None) -> list[bool]:
    """Whether each single-step call had obstacles in range (the calls :func:`solves_of` reads a row of)."""
    if out_index is None:
        return [True] * len(calls)
    return [bool(np.asarray(c[3])[0] > 0) for c in calls]


if __name__ == "__main__":
    raise SystemExit(main())
