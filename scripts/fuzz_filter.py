"""Fuzz the safety filter: many calls on a broad random mix of scenes, re-checked independently.

    python -m scripts.fuzz_filter                      # 100,000 calls, every preset, -> docs/results/fuzz.md
    python -m scripts.fuzz_filter --calls 5000 --seed 3 --out out/fuzz.md

Scenes are generated in numpy batches (:func:`generate_batch`) from five categories (few, several and
many obstacles in range, near contact, degenerate inputs: coincident samples, one sample, an obstacle
centre on the robot, zero velocities, zero-mass samples), each with some obstacles moving with the
robot (``v_rel = 0``), on both robot models. Every scene goes through every preset of
``safety_filter.PRESETS``. Per preset the script counts calls, feasible, certified (``FilterInfo.certified``
where the filter reports it), feasible but not certified, feasible steps whose own samples predict contact
at the declared levels (``CVaR_level(h^D_{k+1}(u_safe)) < 0``, from the independent checker of
``tests/independent_check.py``), feasible steps whose true (nonlinear) preset constraint fails at ``u_safe``
(the paper presets' constraint, the sound formulation's barrier family), controls outside the box,
non-finite outputs and exceptions.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CATEGORIES = ("few", "several", "many", "near_contact", "degenerate")
CATEGORY_PROBS = (0.3, 0.3, 0.15, 0.1, 0.15)
ROBOTS = ("double_integrator", "holonomic")
SIGMAS = (0.0, 0.025, 0.05, 0.15)
SAMPLE_COUNTS = (1, 2, 5, 20)
SAMPLE_COUNT_PROBS = (0.1, 0.1, 0.2, 0.6)
MAX_ROWS = 20
DT = 0.1
MAX_SPEED = 2.0
MAX_ACCEL = 3.0
ROBOT_RADIUS = 0.38
SENSOR_RANGE = 5.0
HORIZON = 5


def load_checker() -> ModuleType:
    """The independent checker ``tests/independent_check.py`` (imported by path: ``tests`` is no package)."""
    name = "independent_check"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class SceneBatch:
    """``B`` random scenes in padded arrays (R = :data:`MAX_ROWS` obstacle rows, L = 20 sample slots).

    Attributes:
        robot: robot model per scene, shape (B,) of str.
        category: scene category per scene, shape (B,) of str.
        num_rows: obstacle rows of each observation, shape (B,).
        num_samples: L of each observation, shape (B,).
        robot_state: px, py, vx, vy, goal_x, goal_y, radius, shape (B, 7).
        obstacles: px, py, vx, vy, radius (zeros out of range), shape (B, R, 5).
        mask: in range, shape (B, R) int8.
        samples: predicted positions at k+1, shape (B, R, 20, 2).
        weights: sample probabilities (rows sum to 1), shape (B, R, 20).
        u_nominal: nominal control, shape (B, 2).
    """

    robot: np.ndarray
    category: np.ndarray
    num_rows: np.ndarray
    num_samples: np.ndarray
    robot_state: np.ndarray
    obstacles: np.ndarray
    mask: np.ndarray
    samples: np.ndarray
    weights: np.ndarray
    u_nominal: np.ndarray

    def __len__(self) -> int:
        return int(self.num_rows.shape[0])

    def observation(self, i: int) -> dict[str, np.ndarray]:
        """Scene ``i`` as a ``CrowdNav-CVaR-v0`` observation dict (float32, as the env's)."""
        n, L = int(self.num_rows[i]), int(self.num_samples[i])
        obst = self.obstacles[i, :n]
        steps = DT * np.arange(1, HORIZON + 1)[None, :, None]
        horizon = (obst[:, None, 0:2] + steps * obst[:, None, 2:4]) * self.mask[i, :n, None, None]
        weights = self.weights[i, :n, :L]
        return {
            "robot": self.robot_state[i].astype(np.float32),
            "obstacles": obst.astype(np.float32),
            "obstacle_mask": self.mask[i, :n].copy(),
            "prediction_samples": self.samples[i, :n, :L].astype(np.float32),
            "prediction_weights": (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32),
            "predicted_positions": horizon.astype(np.float32),
        }


def _unit(angle: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def generate_batch(
    rng: np.random.Generator, count: int, robot: str | None = None, category: str | None = None
) -> SceneBatch:
    """``count`` random scenes (see the module docstring), all drawn with array operations.

    Args:
        rng: the generator.
        count: B.
        robot: force the robot model ("double_integrator" | "holonomic"); None draws 50/50.
        category: force the category (one of :data:`CATEGORIES`); None draws from :data:`CATEGORY_PROBS`.
    """
    if robot is not None and robot not in ROBOTS:
        raise ValueError(f"robot = {robot!r} is not allowed; choose one of {list(ROBOTS)}")
    if category is not None and category not in CATEGORIES:
        raise ValueError(f"category = {category!r} is not allowed; choose one of {list(CATEGORIES)}")
    B, R, S = count, MAX_ROWS, max(SAMPLE_COUNTS)
    robots = np.full(B, robot) if robot else np.array(ROBOTS)[rng.integers(0, 2, B)]
    cats = np.full(B, category) if category else np.array(CATEGORIES)[rng.choice(len(CATEGORIES), B, p=CATEGORY_PROBS)]
    few, several = cats == "few", cats == "several"
    near, degen = cats == "near_contact", cats == "degenerate"

    # obstacles in range and rows
    n_in = np.where(few, rng.integers(1, 4, B), np.where(several, rng.integers(4, 10, B), rng.integers(10, R + 1, B)))
    n_in = np.where(near | degen, rng.integers(1, 8, B), n_in)
    n_rows = np.minimum(R, n_in + rng.integers(0, 4, B))
    slots = np.arange(R)[None, :]
    # in-range rows among the first n_rows
    rank = np.argsort(rng.uniform(size=(B, R)) + (slots >= n_rows[:, None]) * 2.0, axis=1)
    mask = np.zeros((B, R), np.int8)
    np.put_along_axis(mask, rank, (slots < n_in[:, None]).astype(np.int8), axis=1)

    # robot
    p_robot = rng.uniform(-4.0, 4.0, (B, 2))
    v_robot = rng.uniform(-MAX_SPEED, MAX_SPEED, (B, 2)) * np.where(rng.uniform(size=B) < 0.7, 0.5, 1.0)[:, None]
    corner = rng.uniform(size=B) < 0.1  # at the speed limit on both axes
    v_robot = np.where(corner[:, None], MAX_SPEED * np.sign(v_robot), v_robot)
    still = degen & (rng.uniform(size=B) < 0.4)
    v_robot[still] = 0.0
    goal = p_robot + 6.0 * _unit(rng.uniform(-np.pi, np.pi, B))

    # obstacles: surface gap, bearing, velocity, radius
    radius = rng.choice([0.3, 0.4, 0.5], (B, R))
    r_safe = ROBOT_RADIUS + radius
    gap = rng.uniform(0.2, SENSOR_RANGE - 1.0, (B, R))
    gap = np.where(rng.uniform(size=(B, R)) < 0.2, rng.uniform(0.0, 0.8, (B, R)), gap)
    gap = np.where(near[:, None], rng.uniform(-0.1, 0.2, (B, R)), gap)
    dist = np.clip(r_safe + gap, 0.0, SENSOR_RANGE)
    bearing = rng.uniform(-np.pi, np.pi, (B, R))
    p_obst = p_robot[:, None, :] + dist[..., None] * _unit(bearing)
    speed = rng.uniform(0.0, 1.2, (B, R))
    towards = rng.uniform(size=(B, R)) < 0.3  # head roughly at the robot
    heading = np.where(towards, bearing + np.pi + rng.normal(0.0, 0.4, (B, R)), rng.uniform(-np.pi, np.pi, (B, R)))
    v_obst = speed[..., None] * _unit(heading)
    with_robot = rng.uniform(size=(B, R)) < np.where(rng.uniform(size=B) < 0.15, 0.7, 0.0)[:, None]
    v_obst = np.where(with_robot[..., None], v_robot[:, None, :], v_obst)  # v_rel = 0
    # degenerate inputs: an obstacle centre on the robot, obstacles at rest
    on_robot = degen[:, None] & (rng.uniform(size=(B, R)) < 0.2)
    p_obst = np.where(on_robot[..., None], p_robot[:, None, :], p_obst)
    at_rest = degen[:, None] & (rng.uniform(size=(B, R)) < 0.3)
    v_obst = np.where(at_rest[..., None], 0.0, v_obst)

    # prediction samples
    L = rng.choice(SAMPLE_COUNTS, B, p=SAMPLE_COUNT_PROBS)
    L = np.where(degen & (rng.uniform(size=B) < 0.4), 1, L)
    sigma = rng.choice(SIGMAS, B)
    sigma = np.where(degen & (rng.uniform(size=B) < 0.5), 0.0, sigma)
    z = np.clip(rng.standard_normal((B, R, S, 2)), -3.0, 3.0)
    antithetic = rng.uniform(size=B) < 0.5
    half = S // 2
    z[antithetic, :, half:] = -z[antithetic, :, :half]
    mean_next = p_obst + DT * v_obst
    samples = mean_next[:, :, None, :] + sigma[:, None, None, None] * z
    weights = np.ones((B, R, S))
    skewed = rng.uniform(size=B) < 0.2
    weights[skewed] = rng.uniform(0.0, 1.0, (int(skewed.sum()), R, S)) ** 2
    zero_mass = degen[:, None, None] & (rng.uniform(size=(B, R, S)) < 0.3)
    weights = np.where(zero_mass, 0.0, weights)
    weights[..., 0] = np.maximum(weights[..., 0], 1e-3)  # every row keeps positive mass
    weights = weights * (np.arange(S)[None, None, :] < L[:, None, None])

    m = mask.astype(bool)
    obstacles = np.concatenate([p_obst, v_obst, radius[..., None]], axis=-1) * m[..., None]
    samples = samples * m[..., None, None]
    robot_state = np.concatenate([p_robot, v_robot, goal, np.full((B, 1), ROBOT_RADIUS)], axis=1)
    u_nominal = _nominal(rng, robots, p_robot, v_robot, goal)
    return SceneBatch(robots, cats, n_rows, L, robot_state, obstacles, mask, samples, weights, u_nominal)


def _nominal(
    rng: np.random.Generator, robots: np.ndarray, p: np.ndarray, v: np.ndarray, goal: np.ndarray
) -> np.ndarray:
    """Half go-to-goal (velocity toward the goal; the double integrator tracks it), half random (beyond the box)."""
    B = robots.shape[0]
    v_des = 0.5 * (goal - p)
    norm = np.linalg.norm(v_des, axis=1, keepdims=True)
    v_des = v_des * np.minimum(1.0, np.sqrt(2.0) * MAX_SPEED / np.maximum(norm, 1e-12))
    holo = robots == "holonomic"
    tracking = np.where(holo[:, None], v_des, 2.5 * (v_des - v))
    limit = np.where(holo, MAX_SPEED, MAX_ACCEL)[:, None]
    random = rng.uniform(-1.5, 1.5, (B, 2)) * limit
    return np.where((rng.uniform(size=B) < 0.5)[:, None], tracking, random)


def scenes(
    rng: np.random.Generator, count: int, batch: int = 2000
) -> Iterator[tuple[dict[str, np.ndarray], np.ndarray, str, str]]:
    """``count`` scenes as ``(observation, u_nominal, robot, category)``, generated ``batch`` at a time."""
    done = 0
    while done < count:
        b = generate_batch(rng, min(batch, count - done))
        for i in range(len(b)):
            yield b.observation(i), b.u_nominal[i].copy(), str(b.robot[i]), str(b.category[i])
        done += len(b)


# --------------------------------------------------------------------------- counting
@dataclass
class Counts:
    """Per-preset tallies (see the module docstring)."""

    calls: int = 0
    feasible: int = 0
    certified: int = 0
    certified_reported: bool = False
    constraint_checked: bool = False
    feasible_not_certified: int = 0
    feasible_contact: int = 0
    feasible_contact_clear_now: int = 0
    feasible_constraint_violated: int = 0
    out_of_box: int = 0
    non_finite: int = 0
    exceptions: int = 0
    errors: dict[str, int] = field(default_factory=dict)


def _finite_outputs(u: np.ndarray, info: Any) -> bool:
    """``u`` and every in-range per-obstacle entry of ``info`` are finite."""
    if not np.all(np.isfinite(u)):
        return False
    rows = np.asarray(info.in_range, dtype=bool)
    for name in ("levels", "h_k", "cvar", "r_safe", "delta", "rhs", "cvar_dist"):
        value = getattr(info, name, None)
        if value is not None and not np.all(np.isfinite(np.asarray(value, dtype=float)[rows])):
            return False
    return bool(np.isfinite(info.beta_k))


def tally(
    counts: Counts, checker: ModuleType, obs: dict, u_nom: np.ndarray, sf: Any, robot: Any, constraint: Any
) -> None:
    """One filter call on ``obs`` and its independent re-check, added to ``counts``."""
    counts.calls += 1
    try:
        u, info = sf.filter(obs, u_nom)
    except Exception as exc:  # noqa: BLE001 - counting every failure is the point
        counts.exceptions += 1
        key = f"{type(exc).__name__}: {str(exc)[:80]}"
        counts.errors[key] = counts.errors.get(key, 0) + 1
        return
    if not _finite_outputs(u, info):
        counts.non_finite += 1
        return
    check = checker.check_step(obs, u, robot, info.levels, constraint, margin=sf.config.margin)
    reported = getattr(info, "certified", None)
    certified = bool(reported) if reported is not None else check.certified
    counts.certified_reported = counts.certified_reported or reported is not None
    counts.constraint_checked = constraint is not None
    counts.out_of_box += not check.in_box
    counts.certified += bool(certified)
    if info.feasible:
        counts.feasible += 1
        counts.feasible_not_certified += not certified
        counts.feasible_contact += not check.contact_free
        counts.feasible_contact_clear_now += (not check.contact_free) and check.clear_now
        counts.feasible_constraint_violated += check.constraint_holds is False


def run(
    calls: int, seed: int, presets: list[str] | None = None, progress: bool = False
) -> tuple[dict[str, Counts], float]:
    """Fuzz ``calls`` filter calls, each scene through every preset.

    Args:
        calls: filter calls in total (over all presets).
        seed: seed of the scene generator.
        presets: names in ``safety_filter.PRESETS`` to fuzz; None fuzzes all of them.
        progress: print a progress line to stderr every 1000 scenes.

    Returns:
        The counts per preset, and the CPU seconds of this process (wall time on a shared machine says little).
    """
    import warnings

    from safety_filter import PRESETS, SafetyFilter, make_dynamics

    warnings.simplefilter("ignore")
    checker = load_checker()
    names = list(presets or PRESETS)
    counts = {name: Counts() for name in names}
    env_like = {robot: {"robot": robot, "dt": DT, "max_accel": MAX_ACCEL, "max_speed": MAX_SPEED} for robot in ROBOTS}
    filters = {(n, r): SafetyFilter(n, make_dynamics(env_like[r])) for n in names for r in ROBOTS}
    models = {r: checker.RobotModel(r, DT, MAX_ACCEL, MAX_SPEED) for r in ROBOTS}
    configs = {n: filters[(n, ROBOTS[0])].config for n in names}
    constraints = {n: checker.Constraint.from_config(c) if checker.Constraint.covers(c) else None
                   for n, c in configs.items()}
    rng = np.random.default_rng(seed)
    t0 = time.process_time()
    num_scenes = -(-calls // len(names))
    for k, (obs, u_nom, robot, _) in enumerate(scenes(rng, num_scenes)):
        for name in names:
            if sum(c.calls for c in counts.values()) >= calls:
                break
            tally(counts[name], checker, obs, u_nom, filters[(name, robot)], models[robot], constraints[name])
        if progress and k % 1000 == 0:
            print(f"  {k}/{num_scenes} scenes, {time.process_time() - t0:.0f} s CPU", file=sys.stderr, flush=True)
    return counts, time.process_time() - t0


def table(counts: dict[str, Counts]) -> str:
    """Markdown table of the counts."""
    head = ("| preset | calls | feasible | certified | feasible, not certified | feasible, own samples predict contact "
            "| of which not in contact now | feasible, true constraint violated | outside box | non-finite "
            "| exceptions |")
    lines = [head, "|" + "---|" * 11]
    for name, c in counts.items():
        source = "" if c.certified_reported else "*"
        violated = str(c.feasible_constraint_violated) if c.constraint_checked else "-"
        lines.append(f"| {name} | {c.calls} | {c.feasible} | {c.certified}{source} "
                     f"| {c.feasible_not_certified}{source} | {c.feasible_contact} | {c.feasible_contact_clear_now} "
                     f"| {violated} | {c.out_of_box} | {c.non_finite} | {c.exceptions} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Parse ``argv`` (default: the command line), fuzz, print the table and write it with a legend to ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=100_000, help="filter calls in total")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--presets", nargs="+", default=None, help="default: every preset in safety_filter.PRESETS")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "fuzz.md")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.calls < 1:
        parser.error("--calls must be >= 1")
    counts, seconds = run(args.calls, args.seed, args.presets, progress=not args.no_progress)
    text = table(counts)
    print(text)
    total = sum(c.calls for c in counts.values())
    print(f"{total} calls in {seconds:.0f} s CPU ({total / max(seconds, 1e-9):.0f} calls per CPU second)")
    command = "python -m scripts.fuzz_filter" + (f" --calls {args.calls}" if args.calls != 100_000 else "")
    command += f" --seed {args.seed}" if args.seed else ""
    command += (" --presets " + " ".join(f"\"{p}\"" for p in args.presets)) if args.presets else ""
    default_out = ROOT / "docs" / "results" / "fuzz.md"
    if args.out.resolve() != default_out:
        out = args.out.resolve()
        command += f" --out {out.relative_to(ROOT) if out.is_relative_to(ROOT) else args.out}"
    legend = (
        "Each random scene (few / several / many obstacles in range, near contact, degenerate inputs; both robot "
        "models; some obstacles moving with the robot) goes through every preset. \"Own samples predict contact\": "
        "at the returned control, CVaR at the declared level of the distance barrier on the filter's own samples "
        "is negative (the independent checker in `tests/independent_check.py`); \"not in contact now\": of those, "
        "the steps where the robot does not overlap any obstacle's current position. \"True constraint violated\": "
        "the preset's exact (not linearised) CVaR barrier constraint (for the sound formulation: its barrier family) "
        "fails at the returned control by more than 1e-6 (1 + |rhs|); the contact check's tolerance is 1e-6 m^2."
    )
    notes = [
        f"# Fuzzing the safety filter\n\n`{command}` ({total} calls, {seconds:.0f} s of CPU time, one process)\n\n",
        legend + "\n\n",
        text + "\n",
    ]
    if not all(c.certified_reported for c in counts.values()):
        notes.append("\n\\* the filter reports no `certified` for this preset; the column is the independent "
                     "checker's verdict (true constraint holds and no predicted contact).\n")
    errors = {f"{n}: {e}": k for n, c in counts.items() for e, k in c.errors.items()}
    if errors:
        notes.append("\nExceptions:\n\n" + "\n".join(f"- {e} ({k})" for e, k in sorted(errors.items())) + "\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("".join(notes))


if __name__ == "__main__":
    main()
