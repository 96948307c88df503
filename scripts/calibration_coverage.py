"""Coverage of the calibrated prediction sets and the contact frequency per feasible step, in the world.

    python -m scripts.calibration_coverage              # -> docs/results/coverage.md and coverage.png
    python -m scripts.calibration_coverage --settings 20:0.0 --alphas 0.05 --mc-steps 2000 --out out/coverage

The go-to-goal controller behind ``SafetyFilterWrapper(env, preset)`` (default: the calibrated preset,
``safety_filter.calibration``) runs seeded episodes of the deploy protocol (episodes continue through infeasible
steps and end at the goal, a collision or the time limit) on the ``calibration`` seed range (40000 and up), on
which no design choice was made. Per setting (obstacles N, noise sigma, obstacle motion) and target miscoverage
alpha it reports:

* **miscoverage**: over every scored obstacle-step, how often the obstacle's observed position lay outside the
  calibrated prediction set of the step before (``FilterInfo.calibration_miss``); a calibrated set misses at a
  rate near alpha (the issue's band: [0.5 alpha, 1.5 alpha] over at least 10,000 scored steps);
* the mean calibrated radius [m];
* **contact per feasible step**: feasible filter steps whose next state is a collision, with the exact
  (Clopper-Pearson) two-sided 95% interval and the one-sided 95% upper bound (shown <= 1e-4 when that bound is);
  each setting runs episodes until it has ``--mc-steps`` feasible steps (or ``--max-episodes``).

The reliability plot draws the miscoverage against alpha per setting. Every count is recomputed from the env
and the filter's info alone; the miss itself is checked against an own computation in
``tests/test_calibration.py``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from crowd_bench.seeds import SEED_RANGES

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PRESET = "Proposed (calibrated)"
CONTACT_TARGET = 1e-4
BAND = (0.5, 1.5)
"""The issue's band for the miscoverage, as multiples of alpha."""


@dataclass(frozen=True)
class Setting:
    """One cell: obstacles, true noise sigma [m], obstacle motion, target alpha, preset."""

    num_obstacles: int
    noise_std: float
    obstacle_policy: str
    alpha: float
    preset: str
    rates: tuple[float, ...] | None = None

    @property
    def label(self) -> str:
        """A table label."""
        rates = "" if self.rates is None else f", rates {', '.join(f'{r:g}' for r in self.rates)}"
        return f"N={self.num_obstacles}, sigma={self.noise_std:g}, {self.obstacle_policy}{rates}"


@dataclass
class Tally:
    """What the episodes of one setting counted."""

    episodes: int = 0
    steps: int = 0
    collisions: int = 0
    successes: int = 0
    feasible_steps: int = 0
    contacts_on_feasible: int = 0
    scored: int = 0
    misses: int = 0
    radius_sum: float = 0.0
    radius_count: int = 0
    seeds: list[int] = field(default_factory=list)

    def add(self, other: Tally) -> None:
        """Accumulate another tally."""
        for name in ("episodes", "steps", "collisions", "successes", "feasible_steps", "contacts_on_feasible",
                     "scored", "misses", "radius_count"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.radius_sum += other.radius_sum
        self.seeds.extend(other.seeds)


def run_episode(setting: Setting, seed: int) -> Tally:
    """One deploy-protocol episode of ``setting`` on ``reset(seed=seed)``."""
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from agents import GoToGoal
    from safety_filter import SafetyFilterWrapper, kernels

    kernels.set_compile_mode("block")  # every step on the compiled engine, whatever the cache holds: reproducible
    env = SafetyFilterWrapper(
        gym.make("CrowdNav-CVaR-v0", num_obstacles=setting.num_obstacles, noise_std=setting.noise_std,
                 obstacle_policy=setting.obstacle_policy),
        setting.preset, record_time=False, calibration_alpha=setting.alpha,
        **({} if setting.rates is None else {"calibration_rates": setting.rates}),
    )
    policy = GoToGoal.for_env(env)
    tally = Tally(episodes=1, seeds=[seed])
    obs, _ = env.reset(seed=seed)
    while True:
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        fi = env.last_info
        tally.steps += 1
        miss = np.asarray(fi.calibration_miss, dtype=float)
        scored = np.asarray(fi.calibration_scored, dtype=bool)
        tally.scored += int(scored.sum())
        tally.misses += int(miss[scored].sum())
        radius = np.asarray(fi.calibration_radius, dtype=float)
        tally.radius_sum += float(np.nansum(radius))
        tally.radius_count += int(np.isfinite(radius).sum())
        if fi.feasible:
            tally.feasible_steps += 1
            tally.contacts_on_feasible += bool(info["collision"])
        if terminated or truncated:
            tally.collisions += bool(info["collision"])
            tally.successes += bool(info["is_success"])
            return tally


def run_setting(setting: Setting, first_seed: int, min_feasible: int, max_episodes: int, workers: int) -> Tally:
    """Episodes on consecutive seeds until ``min_feasible`` feasible steps (in chunks of ``workers``)."""
    from joblib import Parallel, delayed

    total = Tally()
    seed = first_seed
    with Parallel(n_jobs=workers) as parallel:
        while total.feasible_steps < min_feasible and total.episodes < max_episodes:
            chunk = list(range(seed, seed + 2 * workers))
            for t in parallel(delayed(run_episode)(setting, s) for s in chunk):
                total.add(t)
            seed += len(chunk)
    return total


def exact_interval(events: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a binomial proportion."""
    if trials == 0:
        return float("nan"), float("nan")
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if events == 0 else float(stats.beta.ppf(a, events, trials - events + 1))
    hi = 1.0 if events == trials else float(stats.beta.ppf(1.0 - a, events + 1, trials - events))
    return lo, hi


def one_sided_upper(events: int, trials: int) -> float:
    """Exact one-sided 95% upper bound (the upper end of the two-sided 90% interval)."""
    return exact_interval(events, trials, confidence=0.90)[1]


def table(results: dict[Setting, Tally]) -> str:
    """Markdown table of every setting."""
    head = ("| preset | setting | alpha | episodes | SR | CR | scored obstacle-steps | miscoverage | in band "
            "[0.5, 1.5] alpha | mean radius [m] | feasible steps | contacts on feasible steps "
            "| contact per feasible step [95%] | one-sided 95% bound | shown <= 1e-4 |")
    lines = [head, "|" + "---|" * 15]
    for s, t in results.items():
        mis = t.misses / t.scored if t.scored else float("nan")
        band = "yes" if BAND[0] * s.alpha <= mis <= BAND[1] * s.alpha else "no"
        rate = t.contacts_on_feasible / t.feasible_steps if t.feasible_steps else float("nan")
        lo, hi = exact_interval(t.contacts_on_feasible, t.feasible_steps)
        bound = one_sided_upper(t.contacts_on_feasible, t.feasible_steps)
        radius = t.radius_sum / t.radius_count if t.radius_count else float("nan")
        lines.append(
            f"| {s.preset} | {s.label} | {s.alpha:g} | {t.episodes} | {t.successes / t.episodes:.3f} "
            f"| {t.collisions / t.episodes:.3f} | {t.scored} | {mis:.4f} | {band} | {radius:.4f} | {t.feasible_steps} "
            f"| {t.contacts_on_feasible} | {rate:.2e} [{lo:.1e}, {hi:.1e}] | {bound:.2e} "
            f"| {'yes' if bound <= CONTACT_TARGET else 'no'} |"
        )
    return "\n".join(lines)


def plot(results: dict[Setting, Tally], path: Path) -> None:
    """Reliability plot: miscoverage against the target alpha, one line per setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    groups: dict[tuple, list[tuple[float, float]]] = {}
    for s, t in results.items():
        if t.scored:
            groups.setdefault((s.preset, s.label), []).append((s.alpha, t.misses / t.scored))
    alphas = sorted({s.alpha for s in results})
    top = max(alphas) * 1.6
    ax.plot([0, top], [0, top], "k--", lw=1, label="miscoverage = alpha")
    ax.fill_between([0, top], [0, BAND[0] * top], [0, BAND[1] * top], color="0.9", label="[0.5, 1.5] alpha")
    for (preset, label), points in groups.items():
        points.sort()
        name = label if preset == DEFAULT_PRESET else f"{preset}, {label}"
        ax.plot(*zip(*points, strict=True), "o-", ms=4, label=name)
    ax.set_xlabel("target miscoverage alpha")
    ax.set_ylabel("observed miscoverage")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.legend(fontsize=7)
    ax.set_title("Calibrated prediction sets (deploy, go-to-goal)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _setting(text: str) -> tuple[int, float, str]:
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"setting {text!r}: use N:sigma or N:sigma:obstacle_policy")
    try:
        return int(parts[0]), float(parts[1]), parts[2] if len(parts) == 3 else "sfm"
    except ValueError:
        raise argparse.ArgumentTypeError(f"setting {text!r}: N must be an int and sigma a number") from None


def main(argv: list[str] | None = None) -> int:
    """Run the settings, write the table and the plot."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=[DEFAULT_PRESET])
    parser.add_argument("--settings", type=_setting, nargs="+",
                        default=[_setting(s) for s in ("5:0.0", "20:0.0", "5:0.05", "20:0.05")],
                        help="N:sigma[:obstacle_policy] (default: 5 and 20 obstacles at sigma 0 and 0.05, SFM)")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.01, 0.02, 0.05, 0.1])
    parser.add_argument("--rates", type=float, nargs="+", default=None,
                        help="calibration_rates [m per step] instead of the preset's")
    parser.add_argument("--mc-alpha", type=float, default=0.05,
                        help="the alpha whose settings run to --mc-steps feasible steps (default 0.05)")
    parser.add_argument("--mc-steps", type=int, default=32_000)
    parser.add_argument("--steps", type=int, default=4_000, help="feasible steps of the other alphas' settings")
    parser.add_argument("--max-episodes", type=int, default=1_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results: dict[Setting, Tally] = {}
    first = SEED_RANGES["calibration"]
    for preset in args.presets:
        for n, sigma, motion in args.settings:
            for alpha in args.alphas:
                s = Setting(n, sigma, motion, alpha, preset, None if args.rates is None else tuple(args.rates))
                steps = args.mc_steps if alpha == args.mc_alpha else args.steps
                results[s] = run_setting(s, first, steps, args.max_episodes, args.workers)
                print(f"{s.preset} {s.label} alpha={alpha:g}: {results[s].episodes} episodes, "
                      f"{results[s].scored} scored, miss {results[s].misses}", file=sys.stderr, flush=True)
    plot(results, args.out / "coverage.png")
    command = "python -m scripts.calibration_coverage " + shlex.join(argv if argv is not None else sys.argv[1:])
    text = "\n".join([
        "# Coverage of the calibrated prediction sets, in the world",
        "",
        f"`{command.strip()}` ({time.perf_counter() - started:.0f} s wall, {args.workers} workers; seeds "
        f"{first} and up, the calibration range; deploy protocol, go-to-goal behind `SafetyFilterWrapper`)",
        "",
        "![reliability plot](coverage.png)",
        "",
        table(results),
        "",
        "Miscoverage: scored obstacle-steps whose observed position lay outside the calibrated set of the step "
        "before. Contact per feasible step: feasible filter steps whose next state is a collision; exact "
        "(Clopper-Pearson) intervals.",
        "",
    ])
    (args.out / "coverage.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
