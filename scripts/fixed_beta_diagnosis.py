"""Why the fixed-risk zone rows of Table II end so many episodes infeasible (issue 9).

Runs paper-protocol episodes (an episode ends at its first infeasible filter step) of named variants of the
"w/o adaptation" presets and, at every episode's infeasible step, re-evaluates the step on the exact barrier
over a dense control lattice with the plain-numpy code of :mod:`crowd_bench.fixed_beta`. Prints one markdown
table of outcomes (with 95% Wilson intervals) and one of the infeasible steps:

    python -m scripts.fixed_beta_diagnosis --variants "beta=0.01" "beta=0.99" --configs 60
    python -m scripts.fixed_beta_diagnosis --variants "beta=0.01" --configs 40 --no-diagnosis
    python -m scripts.fixed_beta_diagnosis --list
    python -m scripts.fixed_beta_diagnosis --paper-totals

Columns of the infeasible-step table (medians and shares over the infeasible episodes; "worst obstacle":
the one whose constraint alone has the smallest best margin over the lattice):
``step``: median index of the infeasible step (10 steps = 1 s); ``<=1 s``: share within the first second;
``active before``: consecutive steps before it on which the filter changed the nominal control;
``speed``: robot speed [m/s]; ``in zone``: share with h_k < 0 for the worst obstacle (the robot inside its
dynamic zone, so the condition asks h to grow by gamma |h_k|); ``closing``: share with cos(p_rel, v_rel) < 0;
``gap``: surface gap to the worst obstacle [m]; ``Delta``: its Delta_k; ``v_o``: its speed [m/s];
``robot closing``: the robot's own speed toward it [m/s];
``new``: share where it had been in range <= 10 steps; ``lattice feasible``: share of steps that a lattice
control satisfies on the exact barrier (the filter's verdict is an artefact of the linearisation there);
``one alone``: share where some obstacle's constraint is infeasible on its own (else only their conjunction is);
``mean feasible``: share where the worst obstacle's constraint is feasible once every sample is moved onto
the samples' mean (the sample spread, not the noise-free prediction, makes it infeasible); ``joint mean
feasible``: share where every obstacle's constraint holds at one lattice control with the samples on their means;
``budget``,
``approach``, ``spread`` [m^2]: the worst obstacle's best margin split as budget - approach - spread
(:class:`crowd_bench.fixed_beta.ObstacleReport`): the decay budget gamma h_k, the fall of the noise-free barrier
over the step at the best control, and the extra fall the spread of the samples at the filter's level adds;
``deficit``: ``-max_u min_i (CVaR_i(u) - rhs_i)`` over the lattice [m^2], by how much the best control misses;
``within 1e-4``: share of steps whose deficit is within a local solver's default constraint tolerance.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from crowd_bench.fixed_beta import StepDiagnosis, diagnose_step, episode_totals, fraction
from crowd_bench.methods import Method, build, get_method, profiled
from crowd_bench.metrics import wilson_interval
from crowd_bench.profiles import get_profile
from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import run_episode
from crowd_bench.schema import EnvKey, FilterKey, Outcome
from crowd_bench.seeds import seed_range

PAPER_RATES: dict[str, tuple[float, ...]] = {
    "Table I: Proposed": (0.917, 1.000, 0.058), "Table I: CVaR(Dist) beta=0.01": (0.008, 0.008, 0.000),
    "Table I: CVaR(Dist) beta=0.99": (0.575, 0.683, 0.108), "Table I: RCBF(Cone)": (0.267, 0.267, 0.000),
    "Table I: CBF(Cone)": (0.450, 0.750, 0.300), "Table I: ORCA": (0.417, 0.583), "Table I: CrowdNav": (0.642, 0.358),
    "Table I: CrowdNav++": (0.833, 0.167), "Table II: Dist-based": (0.859, 1.000, 0.133),
    "Table II: Cone-based": (0.548, 0.615, 0.067), "Table II: fix beta=0.01": (0.681, 0.689, 0.007),
    "Table II: fix beta=0.99": (0.741, 0.793, 0.052),
}
"""The paper's published SR, FR, CR (SR, CR for the rows without an optimisation)."""
TABLE2_SETTINGS: dict[str, Any] = {"num_obstacles": 5, "noise_std": 0.05}
"""Table II's setting (env overrides of every episode)."""
GAMMAS = (0.2, 0.3, 0.5, 1.0)
"""CBF decay rates of the sensitivity variants (the project's default, from the authors' code, is 0.1)."""
PREDICTION_STDS = (0.0, 0.01, 0.025)
"""Prediction-sample spreads [m] of the sensitivity variants (default: the true noise sigma = 0.05 m)."""
SENSOR_RANGES = (6.0, 7.5, 10.0, 17.0)
"""Sensor ranges [m] of the sensitivity variants (the paper's is 5 m; 17 m covers the 12 m arena's diagonal)."""
SOLVER_TOLERANCE = 1e-4
"""Constraint violation [m^2] a local NLP solver accepts as feasible (IPOPT's default ``constr_viol_tol``)."""
NEW_OBSTACLE_STEPS = 10
"""An obstacle in range for at most this many steps counts as newly sensed."""


@dataclass(frozen=True)
class Variant:
    """A named way of running a preset.

    Attributes:
        name: row label.
        preset: a ``safety_filter.PRESETS`` name.
        filter_options: ``FilterConfig`` overrides as (field, value) pairs.
        env_options: ``CrowdNavConfig`` overrides as (field, value) pairs.
        profile: a ``crowd_bench.profiles`` profile applied first ("paper": none).
        without: items of ``profile`` left out.
    """

    name: str
    preset: str
    filter_options: tuple[tuple[str, Any], ...] = ()
    env_options: tuple[tuple[str, Any], ...] = ()
    profile: str = "paper"
    without: tuple[str, ...] = ()

    def method(self) -> Method:
        """The benchmark :class:`Method` of this variant (profile items first, then the variant's overrides)."""
        items = tuple(n for n in get_profile(self.profile).item_names if n not in self.without)
        base = profiled(get_method(self.preset), self.profile, items=items)
        return dataclasses.replace(
            base, name=self.name,
            filter_options=tuple({**dict(base.filter_options), **dict(self.filter_options)}.items()),
            env_options=tuple({**dict(base.env_options), **dict(self.env_options)}.items()),
        )


PRESETS = {"beta=0.01": "w/o adaptation: beta=0.01", "beta=0.99": "w/o adaptation: beta=0.99",
           "Proposed": "Proposed", "dist beta=0.01": "CVaR(Dist) beta=0.01", "dist beta=0.99": "CVaR(Dist) beta=0.99"}
"""Tag -> preset of the rows the variants are made for."""


def _variants() -> dict[str, Variant]:
    """Every named variant (see ``--list``): each preset of :data:`PRESETS` under each setting."""
    out: list[Variant] = []
    for tag, preset in PRESETS.items():
        out += [
            Variant(tag, preset),
            Variant(f"{tag} authors' code", preset, profile="authors_code"),
            Variant(f"{tag} authors' code exact", preset, profile="authors_code_exact"),
            Variant(f"{tag} authors' code without obstacle_speed", preset, profile="authors_code",
                    without=("obstacle_speed",)),
            Variant(f"{tag} nonlinear", preset, (("nonlinear_solve", True),)),
            Variant(f"{tag} h_k current", preset, (("h_k_obstacle", "current"),)),
            *[Variant(f"{tag} gamma={g:g}", preset, (("gamma", g),)) for g in GAMMAS],
            *[Variant(f"{tag} pred std {s:g}", preset, env_options=(("prediction_std", s),)) for s in PREDICTION_STDS],
            Variant(f"{tag} L=5", preset, env_options=(("num_samples", 5),)),
            Variant(f"{tag} L=100", preset, env_options=(("num_samples", 100),)),
            Variant(f"{tag} pdf samples", preset, env_options=(("prediction_sampling", "pdf_weighted"),
                                                               ("num_samples", 15))),
            Variant(f"{tag} resampled", preset, env_options=(("resample_predictions", True),)),
            Variant(f"{tag} zone speed", preset, (("zone_variant", "obstacle_speed"),)),
            Variant(f"{tag} kappa=5", preset, (("kappa", 5.0),)),
            Variant(f"{tag} margin 0.1", preset, (("margin", 0.1),)),
            Variant(f"{tag} robot r 0.3", preset, env_options=(("robot_radius", 0.3),)),
            Variant(f"{tag} velocity dcbf", preset, (("velocity_bound", "dcbf"),)),
            *[Variant(f"{tag} velocity dcbf pred std {s:g}", preset, (("velocity_bound", "dcbf"),),
                      (("prediction_std", s),)) for s in PREDICTION_STDS if s > 0],
            *[Variant(f"{tag} sensor {r:g} m", preset, env_options=(("sensor_range", r),)) for r in SENSOR_RANGES],
            Variant(f"{tag} max speed 1", preset, env_options=(("max_speed", 1.0),)),
            Variant(f"{tag} cooperative", preset, env_options=(("cooperative", True),)),
            Variant(f"{tag} L=5 sensor 17 m", preset, env_options=(("num_samples", 5), ("sensor_range", 17.0))),
            Variant(f"{tag} authors' code sensor 17 m", preset, env_options=(("sensor_range", 17.0),),
                    profile="authors_code"),
        ]
    return {v.name: v for v in out}


VARIANTS: dict[str, Variant] = _variants()
"""The variants by name."""


class ObservationRecorder(gym.Wrapper):
    """Keeps the observation each step was taken from and how long each obstacle row has been in range.

    Attributes:
        before: the observation passed to the filter at the last step.
        steps_in_range: per obstacle row, steps it had been in range before the last step, shape (rows,).
        steps: steps taken in this episode.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.before: dict[str, np.ndarray] | None = None
        self._current: dict[str, np.ndarray] | None = None
        self._count = np.zeros(0, dtype=int)
        self.steps_in_range = np.zeros(0, dtype=int)
        self.steps = 0

    def reset(self, **kwargs: Any):
        """Reset and start counting in-range steps afresh."""
        obs, info = self.env.reset(**kwargs)
        self._current, self.before, self.steps = obs, None, 0
        self._count = np.zeros(np.asarray(obs["obstacle_mask"]).shape[0], dtype=int)
        return obs, info

    def step(self, action: np.ndarray):
        """Step; remember the observation the step started from."""
        assert self._current is not None  # reset() first, as the inner wrapper also requires
        self.before = self._current
        self.steps += 1
        self.steps_in_range = self._count.copy()
        self._count = self._count + (np.asarray(self.before["obstacle_mask"]) == 1)
        result = self.env.step(action)
        self._current = result[0]
        return result


@dataclass(frozen=True)
class EpisodeResult:
    """One episode: its record and, if it ended infeasible, the diagnosis of that step.

    Attributes:
        record: the episode's record.
        diagnosis: the infeasible step's diagnosis (None if the episode never met one).
        active_before: consecutive steps right before the infeasible one on which the filter changed the nominal
            control (0: the constraint was inactive until the step that was infeasible).
    """

    record: EpisodeRecord
    diagnosis: StepDiagnosis | None
    active_before: int = 0


def run_variant(variant: Variant, seeds: Sequence[int], diagnose: bool = True,
                points: int = 161) -> list[EpisodeResult]:
    """Run ``variant`` on Table II's setting for every seed (paper protocol), diagnosing the infeasible steps."""
    built = build(variant.method(), dict(TABLE2_SETTINGS))
    env = ObservationRecorder(built.env)
    sf = built.env.safety_filter
    dt = float(built.env.unwrapped.config.dt)
    results = []
    for seed in seeds:
        found: list[StepDiagnosis] = []
        active: list[int] = [0]

        def on_step(obs: dict[str, np.ndarray], action: np.ndarray, info: dict[str, Any],
                    found: list[StepDiagnosis] = found, active: list[int] = active) -> None:
            report = info[EnvKey.FILTER_INFO]
            if report[FilterKey.FEASIBLE]:
                active[0] = active[0] + 1 if report[FilterKey.INTERVENED] else 0
            if not diagnose or report[FilterKey.FEASIBLE] or found or env.before is None:
                return
            finfo = built.env.last_info
            box = sf.control_box(np.asarray(env.before["robot"], float)[2:4])
            found.append(diagnose_step(env.before, sf.config, box, finfo.levels, dt, env.steps - 1, env.steps_in_range,
                                       points))

        record = run_episode(env, built.policy, seed, method=variant.name, on_step=on_step)
        results.append(EpisodeResult(record, found[0] if found else None, active[0] if found else 0))
    return results


def _rate(results: list[EpisodeResult], outcomes: tuple[str, ...]) -> str:
    n = len(results)
    k = sum(r.record.outcome in outcomes for r in results)
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.3f} [{lo:.3f}, {hi:.3f}]"


def outcome_row(name: str, results: list[EpisodeResult]) -> str:
    """Markdown row: episodes, SR, FR, CR, timeouts (with 95% Wilson intervals)."""
    ok = (Outcome.SUCCESS.value,)
    feasible = (Outcome.SUCCESS.value, Outcome.COLLISION.value, Outcome.TIMEOUT.value)
    return (f"| {name} | {len(results)} | {_rate(results, ok)} | {_rate(results, feasible)} | "
            f"{_rate(results, (Outcome.COLLISION.value,))} | {_rate(results, (Outcome.TIMEOUT.value,))} |")


OUTCOME_HEADER = ("| variant | episodes | SR [95% CI] | FR [95% CI] | CR [95% CI] | timeout [95% CI] |\n"
                  "|---|---|---|---|---|---|")
DIAGNOSIS_HEADER = ("| variant | infeasible | step | <=1 s | active before | speed | robot closing | in zone | "
                    "closing | gap | Delta | v_o | new | lattice feasible | one alone | mean feasible | "
                    "joint mean feasible | budget | approach | spread | deficit | within 1e-4 |\n"
                    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def _median(values: list[float]) -> str:
    return f"{float(np.median(values)):.2f}" if values else "-"


def diagnosis_row(name: str, results: list[EpisodeResult]) -> str:
    """Markdown row of the infeasible steps' diagnosis (see the module docstring)."""
    d = [r.diagnosis for r in results if r.diagnosis is not None]
    w = [x.worst for x in d]
    active = [r.active_before for r in results if r.diagnosis is not None]

    def share(flags: list[bool]) -> str:
        value = fraction(flags)
        return "-" if math.isnan(value) else f"{value:.2f}"

    return (f"| {name} | {len(d)} | {_median([x.step for x in d])} | {share([x.step < 10 for x in d])} | "
            f"{_median(active)} | "
            f"{_median([x.speed for x in d])} | {_median([o.robot_closing_speed for o in w])} | "
            f"{share([o.h_k < 0 for o in w])} | {share([o.cos_k < 0 for o in w])} | "
            f"{_median([o.gap for o in w])} | {_median([o.delta_k for o in w])} | "
            f"{_median([o.obstacle_speed for o in w])} | "
            f"{share([o.steps_in_range <= NEW_OBSTACLE_STEPS for o in w])} | "
            f"{share([x.lattice_feasible for x in d])} | {share([x.infeasible_alone > 0 for x in d])} | "
            f"{share([o.best_margin_mean >= 0 for o in w])} | {share([x.lattice_feasible_mean for x in d])} | "
            f"{_median([o.budget for o in w])} | {_median([o.approach_cost for o in w])} | "
            f"{_median([o.spread_cost for o in w])} | {_median([-x.best_joint_margin for x in d])} | "
            f"{share([x.best_joint_margin >= -SOLVER_TOLERANCE for x in d])} |")


def main(argv: Sequence[str] | None = None) -> None:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="+", default=["beta=0.01", "beta=0.99"], help="names from --list")
    parser.add_argument("--configs", type=int, default=60, help="configurations reset(seed=base + i)")
    parser.add_argument("--seeds", default="paper", help="named seed range (paper, dev, test)")
    parser.add_argument("--points", type=int, default=161, help="lattice points per control axis")
    parser.add_argument("--no-diagnosis", action="store_true", help="outcomes only")
    parser.add_argument("--list", action="store_true", help="list the variants and exit")
    parser.add_argument("--paper-totals", action="store_true",
                        help="print the episode totals (100..300) each published row of Tables I and II fits, and exit")
    args = parser.parse_args(argv)
    if args.paper_totals:
        print("| row | published rates | totals N in 100..300 that every rate fits (k/N to 3 decimals) | 120 fits |")
        print("|---|---|---|---|")
        for row, rates in PAPER_RATES.items():
            totals = episode_totals(rates, 100, 300)
            shown = ", ".join(map(str, totals[:8])) + (", ..." if len(totals) > 8 else "")
            print(f"| {row} | {' / '.join(f'{r:.3f}' for r in rates)} | {shown} | {'yes' if 120 in totals else 'no'} |")
        return
    if args.list:
        for v in VARIANTS.values():
            print(f"{v.name}: preset {v.preset!r}, profile {v.profile}, filter {dict(v.filter_options)}, "
                  f"env {dict(v.env_options)}")
        return
    unknown = [n for n in args.variants if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant(s) {unknown}; see --list")
    seeds = seed_range(args.seeds, args.configs)
    runs = {n: run_variant(VARIANTS[n], seeds, not args.no_diagnosis, args.points) for n in args.variants}
    print(f"{args.configs} configurations of range {args.seeds!r}, 5 obstacles, sigma 0.05, paper protocol\n")
    print(OUTCOME_HEADER)
    for name, results in runs.items():
        print(outcome_row(name, results))
    if not args.no_diagnosis:
        print("\n" + DIAGNOSIS_HEADER)
        for name, results in runs.items():
            print(diagnosis_row(name, results))


if __name__ == "__main__":
    main()
