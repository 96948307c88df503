"""Calibration of the filter's declared risk levels against the env's true obstacle motion.

    python -m scripts.calibration                       # -> docs/results/calibration.md and calibration.png
    python -m scripts.calibration --episodes 5 --mc-steps 2000 --mc-comparison-steps 500 --out out/calibration

The filter (default presets: ``Proposed`` and, where ``safety_filter.PRESETS`` has it, ``Proposed (sound)``)
runs in front of the go-to-goal controller in seeded episodes (the ``calibration`` seed range, 40000 and up,
on which no design choice was made), deploy
protocol: episodes continue through infeasible steps with the filter's fallback and end at the goal, a
collision or the time limit. At every feasible step and every in-range obstacle ``i`` the filter declares a
level ``beta_i``: on its own samples, ``P(h_{k+1} >= c_i) >= 1 - beta_i`` for the barrier condition (eq. psafe).
After the step the env's TRUE next state (``env.unwrapped.ground_truth()``) says whether

* the condition is violated: the preset's barrier at the true next robot and obstacle states is below the
  right-hand side ``c_i`` (``FilterInfo.rhs`` where reported, else ``(1 - gamma) h_k``), and
* the robot touches obstacle ``i`` (true ``h^D_{k+1} < 0``).

Per declared-level bin the observed frequencies are compared with the level (a reliability diagram): a
calibrated (or conservative) filter has every point on or below the diagonal. Each setting is run with the
default prediction sets (offsets drawn once per episode) and with per-step resampled sets
(``resample_predictions=True``). A Monte Carlo run estimates the contact frequency per feasible step (the
issue's target is <= 1e-4) with an exact (Clopper-Pearson) 95% interval: each Monte Carlo setting runs
episodes on consecutive seeds until it has ``--mc-steps`` feasible steps (the sound preset) or
``--mc-comparison-steps`` (every other preset); with no contact, 30,000 feasible steps put the exact upper
bound at about 3 / 30,000 = 1e-4.
"""

from __future__ import annotations

import argparse
import itertools
import shlex
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowd_bench.seeds import SEED_RANGES
from scripts.fuzz_filter import ROOT, load_checker

LEVEL_EDGES = (0.0, 0.002, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0)
SET_NAMES = {False: "once per episode", True: "resampled per step"}
CONTACT_TARGET = 1e-4
"""The issue's target for the contact frequency per feasible step."""
DEFAULT_NOTE = (
    "The env's default stays once per episode (`resample_predictions=False`): it is the paper's finite "
    "uncertainty set W and what the authors' code does, and the reproduction tables use it; per-step "
    "resampling is the option to choose where the declared levels must mean what they say."
)
SOUND = "Proposed (sound)"
WHY = (
    "Why: with the default sets each obstacle's L offsets are drawn once per episode and reused at every step, "
    "so the true noise of step k is not a fresh draw beside the samples: an obstacle whose set happens to be "
    "narrow (or lopsided) under-covers at every step of the episode, and the errors of a whole episode are "
    "correlated. Resampled sets make the true next position and the L samples exchangeable draws at every step "
    "(up to the samples' 3-sigma truncation), so the chance that the truth falls below the j-th smallest sample "
    "is j / (L + 1) whatever the episode. Neither can be calibrated below a level of about 1 / (L + 1): at "
    "beta < 1 / L the CVaR is the smallest sample, and the truth falls below the smallest of L = 20 exchangeable "
    "samples with probability 1 / 21 ~ 0.05, so levels near 0.001 are only met where the constraint is slack."
)


@dataclass(frozen=True)
class Setting:
    """One experimental cell.

    Attributes:
        preset: filter preset name.
        num_obstacles: N.
        noise_std: sigma [m] of the true motion noise and of the prediction samples.
        resample: per-step resampled prediction sets instead of once per episode.
    """

    preset: str
    num_obstacles: int
    noise_std: float
    resample: bool

    @property
    def label(self) -> str:
        """Short text for tables and legends."""
        return f"{self.preset}, N={self.num_obstacles}, sigma={self.noise_std:g}, {SET_NAMES[self.resample]}"


@dataclass
class Records:
    """What the episodes of one setting produced.

    Attributes:
        levels: declared level of each (feasible step, in-range obstacle) pair, shape (P,).
        violated: the condition failed at the true next state, shape (P,).
        contact: the robot touched that obstacle at the true next state, shape (P,).
        outside: the obstacle's true next position lies outside the bounding box of its samples, shape (P,).
        condition_checked: the checker knows the preset's barrier (else ``violated`` is all False and unused).
        steps, feasible_steps, contacts_on_feasible, episodes, collisions: counts.
        first_seed, last_seed: the seeds of the first and the last episode run (None before any).
    """

    levels: np.ndarray
    violated: np.ndarray
    contact: np.ndarray
    outside: np.ndarray
    condition_checked: bool = True
    steps: int = 0
    feasible_steps: int = 0
    contacts_on_feasible: int = 0
    episodes: int = 0
    collisions: int = 0
    first_seed: int | None = None
    last_seed: int | None = None


def _true_condition(checker, constraint, gt, robot_next, rows, r_safe, rhs) -> tuple[np.ndarray, np.ndarray]:
    """(violated, contact) of the in-range ``rows`` at the true next state ``gt`` (env ground truth)."""
    p_rel = robot_next[0:2] - gt["obstacle_positions"][rows]
    v_obst = gt["obstacle_velocities"][rows]
    v_rel = robot_next[2:4] - v_obst
    h_true = constraint.evaluate(p_rel, v_rel, r_safe, v_obst)
    contact = checker.barrier_distance(p_rel, r_safe) < 0.0
    return h_true < rhs, contact


def run_setting(setting: Setting, seeds: Iterable[int], max_steps: int | None = None,
                min_feasible_steps: int | None = None) -> Records:
    """Run the episodes of ``setting`` (one per seed) and record every feasible (step, obstacle) pair.

    Args:
        setting: the experimental cell.
        seeds: reset seeds, one episode each, in order (may be an endless iterator if ``min_feasible_steps``
            is given).
        max_steps: cap on the steps of an episode (None: the env's time limit).
        min_feasible_steps: stop after the first episode that brings the feasible steps to at least this many
            (None: run every seed).

    Returns:
        The setting's records.
    """
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from agents import GoToGoal
    from safety_filter import SafetyFilterWrapper

    checker = load_checker()
    env = SafetyFilterWrapper(
        gym.make("CrowdNav-CVaR-v0", num_obstacles=setting.num_obstacles, noise_std=setting.noise_std,
                 resample_predictions=setting.resample),
        setting.preset, record_time=False,
    )
    config = env.safety_filter.config
    known = checker.Constraint.covers(config)
    constraint = checker.Constraint.from_config(config) if known else checker.Constraint(barrier="distance")
    policy = GoToGoal.for_env(env)
    levels, violated, contact, outside = [], [], [], []
    rec = Records(np.zeros(0), np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, bool), condition_checked=known)
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        rec.episodes += 1
        if rec.first_seed is None:
            rec.first_seed = seed
        for _ in range(max_steps or env.unwrapped.config.max_steps):
            seen = obs
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            rec.steps += 1
            fi = env.last_info
            if fi.feasible:
                rec.feasible_steps += 1
                rec.contacts_on_feasible += bool(info["collision"])
                rows = np.flatnonzero(fi.in_range)
                if rows.size:
                    rhs = getattr(fi, "rhs", None)
                    rhs = (1.0 - config.gamma) * fi.h_k[rows] if rhs is None else np.asarray(rhs)[rows]
                    gt = env.unwrapped.ground_truth()
                    bad, touch = _true_condition(checker, constraint, gt, gt["robot_state"], rows, fi.r_safe[rows], rhs)
                    bad = bad & known
                    levels.append(fi.levels[rows])
                    violated.append(bad)
                    contact.append(touch)
                    outside.append(_outside_samples(seen["prediction_samples"][rows], gt["obstacle_positions"][rows]))
            if terminated or truncated:
                rec.collisions += bool(info["collision"])
                break
        rec.last_seed = seed
        if min_feasible_steps is not None and rec.feasible_steps >= min_feasible_steps:
            break
    if levels:
        rec.levels, rec.violated = np.concatenate(levels), np.concatenate(violated)
        rec.contact, rec.outside = np.concatenate(contact), np.concatenate(outside)
    return rec


def _outside_samples(samples: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Whether each true position (N, 2) lies outside the axis-aligned box of its samples (N, L, 2)."""
    s = np.asarray(samples, dtype=float)
    return np.any((truth < s.min(axis=1)) | (truth > s.max(axis=1)), axis=1)


@dataclass(frozen=True)
class BinRow:
    """One declared-level bin of a reliability diagram."""

    low: float
    high: float
    pairs: int
    mean_level: float
    violations: int
    contacts: int


def reliability(rec: Records, edges: tuple[float, ...] = LEVEL_EDGES) -> list[BinRow]:
    """Bins of the declared level (``low < level <= high``) with their observed counts; empty bins dropped."""
    rows = []
    for lo, hi in itertools.pairwise(edges):
        m = (rec.levels > lo) & (rec.levels <= hi)
        if m.any():
            rows.append(BinRow(lo, hi, int(m.sum()), float(rec.levels[m].mean()), int(rec.violated[m].sum()),
                               int(rec.contact[m].sum())))
    return rows


def _freq(events: int, trials: int) -> str:
    lo, hi = load_checker().binomial_interval(events, trials)
    return f"{events / trials:.4f} [{lo:.4f}, {hi:.4f}]"


def calibration_table(results: dict[Setting, Records]) -> str:
    """Markdown: per setting and level bin, the pairs, mean level and observed frequencies (95% interval)."""
    lines = ["| setting | declared level | pairs | mean level | P(condition violated) [95%] | P(contact) [95%] |",
             "|---|---|---|---|---|---|"]
    for setting, rec in results.items():
        for b in reliability(rec):
            violations = _freq(b.violations, b.pairs) if rec.condition_checked else "n/a"
            lines.append(f"| {setting.label} | ({b.low:g}, {b.high:g}] | {b.pairs} | {b.mean_level:.4f} "
                         f"| {violations} | {_freq(b.contacts, b.pairs)} |")
    return "\n".join(lines)


def summary_table(results: dict[Setting, Records]) -> str:
    """Markdown: per setting, the pair-weighted excess of the violation frequency over the declared level."""
    lines = [("| setting | episodes | collisions | feasible steps | pairs | mean declared level "
              "| violation frequency | excess over the level | truth outside the samples' box | contact frequency |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for setting, rec in results.items():
        n = rec.levels.size
        nan = float("nan")
        lines.append(
            f"| {setting.label} | {rec.episodes} | {rec.collisions} | {rec.feasible_steps} | {n} "
            f"| {rec.levels.mean() if n else nan:.4f} "
            f"| {rec.violated.mean() if n and rec.condition_checked else nan:.4f} "
            f"| {excess(rec):.4f} | {rec.outside.mean() if n else nan:.3f} | {rec.contact.mean() if n else nan:.5f} |"
        )
    return "\n".join(lines)


def excess(rec: Records) -> float:
    """Pair-weighted excess of the observed violation frequency over the declared level, over the bins.

    ``sum_b pairs_b max(0, f_b - mean_level_b) / sum_b pairs_b`` (0 for a calibrated or conservative
    filter; NaN when there are no pairs or the condition was not checked).
    """
    rows = reliability(rec)
    total = sum(b.pairs for b in rows)
    if not total or not rec.condition_checked:
        return float("nan")
    return sum(b.pairs * max(0.0, b.violations / b.pairs - b.mean_level) for b in rows) / total


def comparison(results: dict[Setting, Records]) -> str:
    """Markdown: per preset, N and sigma, which prediction set has the smaller :func:`excess`."""
    lines = ["| preset, N, sigma | excess, once per episode | excess, resampled per step | better calibrated |",
             "|---|---|---|---|"]
    wins = {False: 0, True: 0}
    for setting, rec in results.items():
        if setting.resample:
            continue
        other = results.get(Setting(setting.preset, setting.num_obstacles, setting.noise_std, True))
        if other is None:
            continue
        a, b = excess(rec), excess(other)
        if not (np.isfinite(a) and np.isfinite(b)):
            continue
        better = a > b
        wins[better] += 1
        lines.append(f"| {setting.preset}, {setting.num_obstacles}, {setting.noise_std:g} | {a:.4f} | {b:.4f} "
                     f"| {SET_NAMES[better]} |")
    lines.append(f"\nResampled sets calibrate better in {wins[True]} of {wins[True] + wins[False]} settings.")
    return "\n".join(lines)


def upper_bound(events: int, trials: int) -> float:
    """Exact one-sided 95% upper confidence bound of a binomial proportion.

    The ``p`` with ``P(X <= events | p) = 0.05``: the upper end of the two-sided 90% Clopper-Pearson interval
    (~3.0 / trials at 0 events).
    """
    return load_checker().binomial_interval(events, trials, confidence=0.90)[1]


def bound_verdict(events: int, trials: int, target: float = CONTACT_TARGET) -> str:
    """Whether ``events / trials`` is shown to be <= ``target`` at 95% confidence.

    Returns:
        "yes" (the one-sided 95% upper bound, :func:`upper_bound`, is <= target; "yes, also two-sided" where
        the two-sided 95% interval's upper end is too), "no" (the two-sided interval lies above the target)
        or "not resolved".
    """
    lo, hi = load_checker().binomial_interval(events, trials)
    if hi <= target:
        return "yes, also two-sided"
    if upper_bound(events, trials) <= target:
        return "yes"
    return "no" if lo > target else "not resolved"


def monte_carlo_table(results: dict[Setting, Records], target: float = CONTACT_TARGET) -> str:
    """Markdown table of the Monte Carlo settings.

    Per setting: contacts per feasible step with the exact (Clopper-Pearson) two-sided 95% interval and the
    exact one-sided 95% upper bound, and whether the frequency is shown to be <= ``target``; collisions over
    all steps beside it.
    """
    lines = [("| setting | seeds | episodes | feasible steps | contacts on feasible steps "
              "| contacts per feasible step [two-sided 95%] | one-sided 95% upper bound "
              f"| shown <= {target:g} | steps | collisions (any step) |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for setting, rec in results.items():
        k, n = rec.contacts_on_feasible, rec.feasible_steps
        lo, hi = load_checker().binomial_interval(k, n)
        seeds = f"{rec.first_seed}-{rec.last_seed}" if rec.episodes else "-"
        lines.append(f"| {setting.label} | {seeds} | {rec.episodes} | {n} | {k} "
                     f"| {k / max(n, 1):.2e} [{lo:.2e}, {hi:.2e}] | {upper_bound(k, n):.2e} "
                     f"| {bound_verdict(k, n, target)} | {rec.steps} | {rec.collisions} |")
    return "\n".join(lines)


def plot(results: dict[Setting, Records], path: Path) -> None:
    """Reliability diagram (log-log) saved to ``path``, one row per preset.

    Observed violation and contact frequency (95% intervals) against the mean declared level per
    bin; colour = (N, sigma), marker = prediction set; bins with no event are drawn as open
    triangles on the floor.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    checker = load_checker()
    floor = 1e-5
    presets = list(dict.fromkeys(s.preset for s in results))
    cells = list(dict.fromkeys((s.num_obstacles, s.noise_std) for s in results))
    colors = {c: plt.get_cmap("tab10")(i % 10) for i, c in enumerate(cells)}
    fig, axes = plt.subplots(len(presets), 2, figsize=(11, 4.2 * len(presets) + 1.0), squeeze=False, sharey=True)
    for row, preset in enumerate(presets):
        for col, (kind, title) in enumerate((("violations", "barrier condition violated"), ("contacts", "contact"))):
            ax = axes[row, col]
            ax.plot([1e-4, 1], [1e-4, 1], color="0.5", lw=1, ls="--", label="observed = declared")
            for setting, rec in results.items():
                bins = reliability(rec)
                if setting.preset != preset or not bins or (kind == "violations" and not rec.condition_checked):
                    continue
                x = np.array([b.mean_level for b in bins])
                k = np.array([getattr(b, kind) for b in bins])
                n = np.array([b.pairs for b in bins])
                ci = np.array([checker.binomial_interval(int(a), int(b)) for a, b in zip(k, n, strict=True)])
                y = k / n
                hit = k > 0
                color = colors[(setting.num_obstacles, setting.noise_std)]
                style = {"marker": "o", "ls": "-"} if setting.resample else {"marker": "s", "ls": ":"}
                ax.errorbar(x[hit], y[hit], yerr=np.stack([y - ci[:, 0], ci[:, 1] - y])[:, hit], color=color,
                            ms=4, capsize=2, label=f"N={setting.num_obstacles}, sigma={setting.noise_std:g}, "
                            f"{SET_NAMES[setting.resample]}", **style)
                ax.scatter(x[~hit], np.full((~hit).sum(), floor), marker="^", facecolors="none", edgecolors=[color])
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(5e-4, 1.2)
            ax.set_ylim(floor / 2, 1.2)
            ax.set_xlabel("declared risk level (bin mean)")
            ax.set_title(f"{preset}: {title}")
            ax.grid(True, which="both", alpha=0.2)
        axes[row, 0].set_ylabel("observed frequency per (step, obstacle)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.text(0.99, 0.005, f"open triangles: no event in the bin (drawn at {floor:g})", ha="right", fontsize=7)
    fig.tight_layout(rect=(0, 0.04 + 0.02 * ((len(labels) + 2) // 3), 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


MC_NOTE = (
    "Deploy protocol with the true noise (sigma = {sigma:g}, the env's own motion noise; the robot's next state "
    "and every obstacle's come from the env, not from the filter's samples): contacts on steps the filter "
    "reported feasible, over those steps, with an exact (Clopper-Pearson) 95% interval. Each setting runs "
    "episodes on consecutive seeds from {first} (the calibration range, on which no design choice was made) until "
    "it has {steps} feasible steps (the sound preset) or "
    "{comparison} (other presets), at most {max_episodes} episodes. With no contact the exact one-sided 95% upper "
    "bound is 1 - 0.05^(1/n) ~ 3.0 / n (30,000 contact-free feasible steps show <= {target:g}) and the upper end "
    "of the two-sided 95% interval is 1 - 0.025^(1/n) ~ 3.7 / n (about 37,000 steps). A collision ends the "
    "episode, so a setting has at most one contact per episode."
)


def default_presets() -> list[str]:
    """``Proposed`` and, where it exists, ``Proposed (sound)``."""
    from safety_filter import PRESETS

    return ["Proposed"] + ([SOUND] if SOUND in PRESETS else [])


MC_SETS = {"once": (False,), "resampled": (True,), "both": (False, True)}
"""``--mc-sets`` choices: which prediction sets the Monte Carlo run uses (``resample_predictions`` values)."""


def _positive(text: str) -> int:
    """Parse a command-line integer >= 1 (an argparse ``type``)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed; it must be an integer >= 1")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=None,
                        help="default: Proposed (and Proposed (sound) if present)")
    parser.add_argument("--obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.05, 0.15])
    parser.add_argument("--episodes", type=_positive, default=16, help="episodes per calibration setting")
    parser.add_argument("--mc-obstacles", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--mc-sigma", type=float, default=0.05)
    parser.add_argument("--mc-sets", choices=list(MC_SETS), default="both",
                        help="prediction sets of the Monte Carlo run (default: both)")
    parser.add_argument("--mc-steps", type=_positive, default=80_000,
                        help=f"feasible steps per Monte Carlo setting of {SOUND!r} (default 80000)")
    parser.add_argument("--mc-comparison-steps", type=_positive, default=10_000,
                        help="feasible steps per Monte Carlo setting of every other preset (default 10000)")
    parser.add_argument("--mc-max-episodes", type=_positive, default=2000,
                        help="cap on the episodes of a Monte Carlo setting (default 2000)")
    parser.add_argument("--seed", type=int, default=SEED_RANGES["calibration"],
                        help="first seed (default: the calibration range, 40000; 20000 and up allowed)")
    parser.add_argument("--max-steps", type=_positive, default=None, help="cap on the steps of an episode")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args(argv)
    if args.seed < 20000:
        parser.error("--seed must be >= 20000 (development seeds; 10000+ are the benchmark's)")
    return args


def _progress(text: str, t0: float) -> None:
    print(f"  {text}, {time.process_time() - t0:.0f} s", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> None:
    """Run the calibration and Monte Carlo settings and write ``calibration.md`` and ``calibration.png``."""
    args = parse_args(argv)
    presets = args.presets or default_presets()
    t0 = time.process_time()
    calib: dict[Setting, Records] = {}
    seeds = [args.seed + i for i in range(args.episodes)]
    for preset in presets:
        for n in args.obstacles:
            for sigma in args.sigmas:
                for resample in (False, True):
                    s = Setting(preset, n, sigma, resample)
                    calib[s] = run_setting(s, seeds, args.max_steps)
                    _progress(f"{s.label}: {calib[s].levels.size} pairs", t0)
    mc: dict[Setting, Records] = {}
    mc_first = args.seed + args.episodes
    for preset in presets:
        target_steps = args.mc_steps if preset == SOUND else args.mc_comparison_steps
        for n in args.mc_obstacles:
            for resample in MC_SETS[args.mc_sets]:
                s = Setting(preset, n, args.mc_sigma, resample)
                mc_seeds = range(mc_first, mc_first + args.mc_max_episodes)
                mc[s] = run_setting(s, mc_seeds, args.max_steps, min_feasible_steps=target_steps)
                _progress(f"MC {s.label}: {mc[s].feasible_steps} feasible steps, {mc[s].episodes} episodes", t0)
    seconds = time.process_time() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    plot(calib, args.out / "calibration.png")
    given = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python -m scripts.calibration", *map(shlex.quote, given)])
    seeds_note = (f"seeds {args.seed}-{args.seed + args.episodes - 1} for the reliability diagram, "
                  f"{mc_first} and up for the Monte Carlo run")
    mc_note = MC_NOTE.format(sigma=args.mc_sigma, target=CONTACT_TARGET, first=mc_first, steps=args.mc_steps,
                             comparison=args.mc_comparison_steps, max_episodes=args.mc_max_episodes)
    text = "\n\n".join([
        f"# Calibration of the declared risk levels\n\n`{command}` ({seconds:.0f} s of CPU time, one process; "
        f"{seeds_note})",
        "![reliability diagram](calibration.png)",
        "## Per setting\n\n" + summary_table(calib),
        "## Once-per-episode against per-step resampled prediction sets\n\n" + comparison(calib) + "\n\n" + WHY
        + "\n\n" + DEFAULT_NOTE,
        "## Reliability diagram (per declared-level bin)\n\n" + calibration_table(calib),
        "## Monte Carlo: contact frequency per feasible step\n\n" + mc_note + "\n\n" + monte_carlo_table(mc),
    ]) + "\n"
    (args.out / "calibration.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
