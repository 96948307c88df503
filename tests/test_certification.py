"""Certification of the safety filter, judged by an independent checker (``tests/independent_check.py``).

Three parts:

1. The checker itself against brute force and closed forms (its CVaR by sorting and by the
   Rockafellar-Uryasev minimisation over a fine grid, VaR from its definition, the barriers' known
   values, its robot model against the env's own step).
2. The paper presets on hypothesis-generated scenes and real rollouts: what ``feasible`` does and does
   not imply, and (once the filter reports it) that ``FilterInfo.certified`` agrees with the checker.
   Regression: the committed collisions of ``Proposed`` at sigma = 0 are steps reported feasible whose
   own samples predict contact.
3. The sound preset ``"Proposed (sound)"`` (skipped while ``safety_filter.PRESETS`` has no such name):
   ``certified`` implies no predicted contact at the declared levels and a control in the box, and every
   feasible step is certified, on random scenes and seeded episodes.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import gymnasium as gym
import independent_check as ic
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import PRESETS, SafetyFilter, SafetyFilterWrapper, make_dynamics
from safety_filter.synthetic import go_to_goal, random_observation
from scripts import fuzz_filter

SOUND = "Proposed (sound)"
FAST = settings(max_examples=40, deadline=None)
SCENES = settings(max_examples=25, deadline=None)
TOL = 1e-6  # [m^2]: float64 re-evaluation of the same float32 observation


def _sound_or_skip() -> str:
    if SOUND not in PRESETS:
        pytest.skip(f"preset {SOUND!r} is not in safety_filter.PRESETS yet (have: {list(PRESETS)})")
    return SOUND


# =========================================================================== 1. the checker itself
finite = st.floats(-50.0, 50.0, allow_nan=False)


@st.composite
def distributions(draw, max_size: int = 12):
    """(values, weights or None, beta): a weighted discrete distribution and a level in (0, 1]."""
    n = draw(st.integers(1, max_size))
    values = np.array(draw(st.lists(finite, min_size=n, max_size=n)))
    if draw(st.booleans()):
        weights = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n)))
        weights[draw(st.integers(0, n - 1))] += 0.1  # positive total mass
    else:
        weights = None
    beta = draw(st.one_of(st.floats(1e-4, 1.0), st.sampled_from([1.0, 0.5, 0.05])))
    return values, weights, beta


@FAST
@given(distributions())
@example((np.array([0.0, 1.0, 2.0, 3.0]), None, 0.5))
@example((np.array([1.0, 1.0, -2.0]), np.array([0.0, 0.5, 0.5]), 1.0))
def test_cvar_equals_sorting_and_ru_minimisation(dist):
    """Closed form at zeta = -VaR == mass-walking over the sorted atoms == -min over a zeta grid of
    E[zeta + (-h - zeta)_+ / beta] (the grid objective errs by at most spacing * max(1, 1/beta - 1))."""
    values, weights, beta = dist
    closed = float(ic.cvar(values, weights, beta))
    assert closed == pytest.approx(ic.cvar_by_sorting(values, weights, beta), abs=1e-9, rel=1e-9)
    points = 20001
    spacing = (values.max() - values.min() + 2.0) / (points - 1)
    grid = ic.cvar_by_grid(values, weights, beta, points)
    assert grid <= closed + 1e-9  # the grid never finds a better zeta than the exact minimiser
    assert closed - grid <= spacing * max(1.0, 1.0 / beta) + 1e-9


@FAST
@given(distributions())
def test_var_is_the_supremum_of_its_definition(dist):
    """VaR_beta = sup{zeta : P(h >= zeta) >= 1 - beta}: it satisfies the condition, and any larger atom
    value does not; CVaR_beta <= VaR_beta and CVaR is non-decreasing in beta."""
    values, weights, beta = dist
    p = np.ones_like(values) if weights is None else weights
    p = p / p.sum()
    q = float(ic.var(values, weights, beta))
    assert p[values >= q].sum() >= 1.0 - beta - 1e-9
    larger = values[(values > q) & (p > 0)]
    if larger.size:
        assert p[values >= larger.min()].sum() < 1.0 - beta + 1e-9
    assert float(ic.cvar(values, weights, beta)) <= q + 1e-9
    assert float(ic.cvar(values, weights, beta / 2)) <= float(ic.cvar(values, weights, beta)) + 1e-9


def test_cvar_closed_forms():
    """Uniform atoms at beta = k/L: the mean of the k smallest; beta -> 0: the minimum; beta = 1: the mean;
    a fine quantile grid of N(mu, s^2): mu - s phi(z_beta) / beta."""
    h = np.array([5.0, -1.0, 3.0, 0.5, 2.0])
    assert ic.cvar(h, None, 2 / 5) == pytest.approx(np.mean([-1.0, 0.5]))
    assert ic.cvar(h, None, 1e-9) == pytest.approx(-1.0)
    assert ic.cvar(h, None, 1.0) == pytest.approx(h.mean())
    assert ic.cvar(h, np.array([0, 0, 1, 1, 0]), 0.5) == pytest.approx(0.5)  # zero-mass atoms are ignored
    normal, mu, s = NormalDist(), 2.0, 0.7
    m = 20000
    draws = mu + s * np.array([normal.inv_cdf((j + 0.5) / m) for j in range(m)])
    for beta in (0.01, 0.1, 0.5):
        exact = mu - s * normal.pdf(normal.inv_cdf(beta)) / beta
        assert ic.cvar(draws, None, beta) == pytest.approx(exact, abs=2e-3)
    rows = np.stack([h, -h])  # vectorised over rows with per-row levels
    np.testing.assert_allclose(ic.cvar(rows, None, np.array([1.0, 0.2])), [h.mean(), -5.0])
    with pytest.raises(ValueError, match="beta"):
        ic.cvar(h, None, 0.0)


def test_barriers_known_values():
    """h^D, h^C and h^Z at configurations with known values (paper eqs. hd, cone, hz)."""
    p = np.array([3.0, 0.0])
    assert ic.barrier_distance(p, 1.0) == pytest.approx(8.0)
    toward = np.array([-2.0, 0.0])
    assert ic.barrier_cone(p, toward, 1.0) == pytest.approx(-6.0 + 2.0 * math.sqrt(8.0))
    # v_rel along the cone's edge: <p, v> = -|p||v| cos(phi) gives h^C = 0
    phi = math.asin(1.0 / 3.0)
    edge = np.array([-math.cos(phi), math.sin(phi)])
    assert ic.barrier_cone(p, edge, 1.0) == pytest.approx(0.0, abs=1e-12)
    assert ic.barrier_cone(p, -toward, 1.0) > 0
    # dynamic zone: head-on ~ scale, receding ~ 0, perpendicular ln2 / kappa; exact max without kappa
    assert ic.zone_inflation(p, toward, None) == pytest.approx(1.0)
    assert ic.zone_inflation(p, toward, 10.0) == pytest.approx(1.0 + math.log1p(math.exp(-10.0)) / 10.0)
    assert ic.zone_inflation(p, -toward, 10.0) == pytest.approx(math.log1p(math.exp(-10.0)) / 10.0)
    assert ic.zone_inflation(p, np.array([0.0, 1.0]), 10.0) == pytest.approx(math.log(2.0) / 10.0)
    assert ic.zone_inflation(p, np.zeros(2), 10.0) == pytest.approx(math.log(2.0) / 10.0)  # v_rel = 0: cos = 0
    assert ic.barrier_zone(p, toward, 1.0, None, 0.5) == pytest.approx(9.0 - 1.0 * 1.5)
    # closing-speed zone: Delta = softplus(closing speed / v0); 2 m/s head-on, 0 when v_rel is 0 or tangent
    assert ic.closing_inflation(p, toward, None) == pytest.approx(2.0)
    assert ic.closing_inflation(p, toward, 10.0, v0=2.0) == pytest.approx(1.0 + math.log1p(math.exp(-10.0)) / 10.0)
    assert ic.closing_inflation(p, np.zeros(2), 10.0) == pytest.approx(math.log(2.0) / 10.0)
    assert ic.closing_inflation(p, np.array([0.0, 3.0]), None) == 0.0
    closing = ic.Constraint(barrier="closing_zone", kappa=None, lookahead=0.5)
    # look-ahead: p_rel + T v_rel = (2, 0), still closing at 2 m/s: 4 - 1 * (1 + 2)
    assert closing.evaluate(p, toward, 1.0, np.zeros(2)) == pytest.approx(1.0)
    # closest approach within T = 2 s: at t* = 1.5 s the robot is on the obstacle, 0 - 1 * (1 + 0)
    closest = ic.Constraint(barrier="closing_zone", kappa=None, lookahead=2.0, lookahead_mode="closest")
    assert closest.evaluate(p, toward, 1.0, np.zeros(2)) == pytest.approx(-1.0)
    assert closest.evaluate(p, -toward, 1.0, np.zeros(2)) == pytest.approx(8.0)  # receding: t* = 0


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic"])
def test_robot_model_matches_the_env_step(robot):
    """The checker's model predicts the env's next robot state for controls inside its box."""
    env = gym.make("CrowdNav-CVaR-v0", robot=robot)
    model = ic.RobotModel.from_env_config(env.unwrapped.config)
    rng = np.random.default_rng(0)
    env.reset(seed=20000)
    for _ in range(40):
        state = env.unwrapped.ground_truth()["robot_state"]
        p, v = state[0:2], (state[2:4] if robot == "double_integrator" else np.zeros(2))
        lo, hi = model.control_box(v)
        u = rng.uniform(lo, hi)
        assert model.in_box(v, u) and not model.in_box(v, hi + 1e-3)
        p_next, v_next = model.next_state(p, v, u)
        _, _, terminated, truncated, _ = env.step(u)
        nxt = env.unwrapped.ground_truth()["robot_state"]
        np.testing.assert_allclose(nxt[0:2], p_next, atol=1e-6)
        if robot == "double_integrator":
            np.testing.assert_allclose(nxt[2:4], v_next, atol=1e-6)
        if terminated or truncated:
            env.reset(seed=20001)


def test_binomial_interval_known_values():
    """Clopper-Pearson: 0 of n has upper bound 1 - (alpha/2)^(1/n); 5 of 100 is (0.0164, 0.1128)."""
    lo, hi = ic.binomial_interval(0, 30000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 30000), rel=1e-6)
    lo, hi = ic.binomial_interval(5, 100)
    assert lo == pytest.approx(0.01643, abs=1e-4) and hi == pytest.approx(0.11283, abs=1e-4)
    assert ic.binomial_interval(0, 0) == (0.0, 1.0)


# =========================================================================== scenes
@st.composite
def scenes(draw):
    """A random scene of the fuzz generator: (observation, u_nominal, robot model name, category)."""
    robot = draw(st.sampled_from(fuzz_filter.ROBOTS))
    category = draw(st.sampled_from(fuzz_filter.CATEGORIES))
    seed = draw(st.integers(0, 2**32 - 1))
    batch = fuzz_filter.generate_batch(np.random.default_rng(seed), 1, robot, category)
    return batch.observation(0), batch.u_nominal[0].copy(), robot, category


def _filter_and_check(preset: str, obs, u_nom, robot: str):
    dynamics = make_dynamics({"robot": robot})
    sf = SafetyFilter(preset, dynamics)
    u, info = sf.filter(obs, u_nom)
    model = ic.RobotModel(robot)
    constraint = ic.Constraint.from_config(sf.config) if ic.Constraint.covers(sf.config) else None
    return u, info, ic.check_step(obs, u, model, info.levels, constraint, margin=sf.config.margin)


def test_fuzz_scenes_are_well_formed():
    """The generator covers every category and both models, with in-range rows, finite values and
    normalised weights; out-of-range rows are zero as in the env."""
    batch = fuzz_filter.generate_batch(np.random.default_rng(1), 400)
    assert set(batch.category) == set(fuzz_filter.CATEGORIES) and set(batch.robot) == set(fuzz_filter.ROBOTS)
    for i in range(len(batch)):
        obs = batch.observation(i)
        mask = obs["obstacle_mask"] == 1
        assert mask.any() and all(np.all(np.isfinite(v)) for v in obs.values())
        np.testing.assert_allclose(obs["prediction_weights"][mask].sum(axis=1), 1.0, rtol=1e-5)
        assert not obs["obstacles"][~mask].any() and not obs["prediction_samples"][~mask].any()


# =========================================================================== 2. paper presets
def _assert_agrees(certified: bool, check: ic.StepCheck) -> None:
    """The filter's ``certified`` is the checker's verdict, up to the checker's tolerance at the boundary."""
    scaled = np.concatenate([check.constraint_margin / check.scaled_tol, check.cvar_dist / check.tol])
    margin = scaled.min(initial=np.inf)
    assert (margin >= -1.0) if certified else (margin <= 1.0), (certified, margin)


@pytest.mark.parametrize("preset", ic.PAPER_PRESETS)
@SCENES
@given(scene=scenes())
def test_paper_presets_against_the_checker(preset, scene):
    """For every paper preset: the checker's right-hand side is the filter's (1 - gamma) h_k; the control
    is in the box; for the convex distance barrier (every linearisation a global lower bound) feasible
    implies the true constraint; and, once reported, ``certified`` is exactly the checker's verdict."""
    obs, u_nom, robot, _ = scene
    _, info, check = _filter_and_check(preset, obs, u_nom, robot)
    assert check.in_box
    gamma = PRESETS[preset].gamma
    np.testing.assert_allclose(check.rhs, (1 - gamma) * info.h_k[info.in_range], rtol=1e-9, atol=1e-9)
    if info.feasible and PRESETS[preset].barrier == "distance":
        assert check.constraint_holds
    certified = getattr(info, "certified", None)
    if certified is not None:
        _assert_agrees(bool(certified), check)
        if getattr(info, "cvar_dist", None) is not None:
            np.testing.assert_allclose(np.asarray(info.cvar_dist)[info.in_range], check.cvar_dist, atol=TOL)
        if getattr(info, "rhs", None) is not None:
            np.testing.assert_allclose(np.asarray(info.rhs)[info.in_range], check.rhs, atol=TOL)


@pytest.mark.parametrize("preset", ["Proposed", "CBF(Cone)", "CVaR(Dist) beta=0.01"])
def test_batch_certification_agrees_with_the_checker(preset):
    """The batch path's ``certified`` (compiled kernel on the fused path) is the checker's verdict at the
    returned control for every env of a batch, and the batches contain uncertified feasible steps too."""
    rng = np.random.default_rng(7)
    sf = SafetyFilter(preset)
    constraint = ic.Constraint.from_config(sf.config)
    model = ic.RobotModel()  # the default double integrator, as the filter's
    verdicts = []
    for _ in range(8):
        obs = [random_observation(rng, 6, int(rng.integers(1, 7)), num_samples=20,
                                              min_distance=float(rng.uniform(-0.3, 1.0))) for _ in range(16)]
        u_nom = np.array([go_to_goal(o) + rng.normal(0.0, 1.5, 2) for o in obs])
        batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        u, info = sf.filter_batch(batch, u_nom)
        for i, o in enumerate(obs):
            check = ic.check_step(o, u[i], model, info.levels[i], constraint, margin=sf.config.margin)
            _assert_agrees(bool(info.extra["certified"][i]), check)
            if info.feasible[i]:
                verdicts.append(bool(info.extra["certified"][i]))
    assert len(verdicts) > 50 and (sf.config.barrier == "distance" or not all(verdicts))


def _rollout_to(preset: str, seed: int, step: int, **env_options):
    """Replay ``preset`` + go-to-goal on ``reset(seed)`` up to 1-based step ``step``; returns that step's
    FilterInfo, the env's info and the checker's verdict on the observation the filter saw."""
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", **env_options), preset)
    policy = GoToGoal.for_env(env)
    obs, _ = env.reset(seed=seed)
    for k in range(1, step + 1):
        seen = obs
        obs, _, terminated, truncated, env_info = env.step(policy.act(obs))
        assert not (terminated or truncated) or k == step, f"episode ended at step {k}"
    info = env.last_info
    config = env.safety_filter.config
    constraint = ic.Constraint.from_config(config) if ic.Constraint.covers(config) else None
    model = ic.RobotModel.from_env_config(env.unwrapped.config)
    check = ic.check_step(seen, info.u_safe, model, info.levels, constraint, margin=env.safety_filter.config.margin)
    return info, env_info, check


# (seed, 1-based step of the collision) of committed Proposed collisions, sigma = 0, 5 obstacles
PROPOSED_COLLISIONS = [(10109, 39), (10023, 33), (10048, 28), (10093, 33)]


@pytest.mark.parametrize(("seed", "step"), PROPOSED_COLLISIONS)
def test_proposed_feasible_is_not_certified_where_it_collides(seed, step):
    """Regression (issue: ``Proposed``, ``noise_std=0``): at the colliding step the filter reports
    feasible, yet its own samples at its own level put the robot in contact; ``certified`` must say so."""
    info, env_info, check = _rollout_to("Proposed", seed, step, noise_std=0.0)
    assert env_info["collision"]
    assert info.feasible  # the bug: feasible does not imply safe
    assert not check.contact_free
    assert check.certified is False
    if seed == 10109:  # the numbers quoted in the issue
        hit = int(np.argmin(check.cvar_dist))
        assert check.levels[hit] == pytest.approx(0.001, abs=1e-3)
        assert info.h_k[check.rows[hit]] == pytest.approx(-0.614, abs=1e-3)
        assert check.min_gap[hit] == pytest.approx(-0.022, abs=1e-3)
    certified = getattr(info, "certified", None)
    if certified is not None:
        assert not certified


def test_proposed_rollout_feasible_steps_include_uncertified_ones():
    """In a seeded episode (5 obstacles, sigma = 0) the Proposed filter reports feasible steps whose true
    zone constraint fails at the returned control (the linearisation is not checked): feasible is not
    certified; once reported, ``certified`` agrees with the checker on every step."""
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", noise_std=0.0), "Proposed")
    policy = GoToGoal.for_env(env)
    model = ic.RobotModel.from_env_config(env.unwrapped.config)
    constraint = ic.Constraint.from_config(env.safety_filter.config)
    feasible = uncertified = 0
    obs, _ = env.reset(seed=10109)
    for _ in range(60):
        seen = obs
        obs, _, terminated, truncated, _ = env.step(policy.act(obs))
        info = env.last_info
        check = ic.check_step(seen, info.u_safe, model, info.levels, constraint)
        if info.feasible and info.num_in_range:
            feasible += 1
            uncertified += not check.certified
            certified = getattr(info, "certified", None)
            if certified is not None:
                _assert_agrees(bool(certified), check)
        if terminated or truncated:
            break
    assert feasible > 20 and uncertified >= 5


# =========================================================================== 3. the sound preset
@SCENES
@given(scene=scenes())
def test_sound_preset_certified_means_no_predicted_contact(scene):
    """Sound preset, random scenes: certified => no predicted contact at the declared levels (checker) and
    the control in the box; feasible => certified; certified steps declare a level for every obstacle."""
    preset = _sound_or_skip()
    obs, u_nom, robot, _ = scene
    u, info, check = _filter_and_check(preset, obs, u_nom, robot)
    assert check.in_box and np.all(np.isfinite(u))
    assert hasattr(info, "certified"), "the sound preset must report FilterInfo.certified"
    if info.feasible:
        assert info.certified
    if info.certified:
        assert np.all((check.levels > 0) & (check.levels <= 1))
        assert check.contact_free, check.cvar_dist
        if check.constraint_holds is not None:  # the barrier family, re-evaluated at u_safe
            assert check.constraint_holds, check.constraint_margin
        if getattr(info, "rhs", None) is not None and getattr(info, "cvar_dist", None) is not None:
            np.testing.assert_allclose(np.asarray(info.cvar_dist)[info.in_range], check.cvar_dist, atol=TOL)


@pytest.mark.parametrize(("robot", "num_obstacles", "noise_std", "seed"), [
    ("double_integrator", 5, 0.05, 20000),
    ("double_integrator", 10, 0.0, 20001),
    ("double_integrator", 5, 0.15, 20002),
    ("holonomic", 10, 0.05, 20003),
])
def test_sound_preset_rollouts_are_certified_on_every_feasible_step(robot, num_obstacles, noise_std, seed):
    """Sound preset + go-to-goal, seeded episodes (at most 120 steps): every feasible step is certified and
    every certified step is confirmed by the checker (no predicted contact, control in the box)."""
    preset = _sound_or_skip()
    env = SafetyFilterWrapper(
        gym.make("CrowdNav-CVaR-v0", robot=robot, num_obstacles=num_obstacles, noise_std=noise_std), preset
    )
    assert _certified_rollout(env, seed, 120) > 0


def _certified_rollout(env: SafetyFilterWrapper, seed: int, steps: int) -> int:
    """Go-to-goal behind ``env``'s filter for at most ``steps`` steps from ``reset(seed=seed)``: asserts that every
    feasible step is certified and that the checker confirms every certified step (control in the box, no predicted
    contact at the declared levels); returns the number of certified steps."""
    policy = GoToGoal.for_env(env)
    model = ic.RobotModel.from_env_config(env.unwrapped.config)
    obs, _ = env.reset(seed=seed)
    certified_steps = 0
    for _ in range(steps):
        seen = obs
        obs, _, terminated, truncated, step_info = env.step(policy.act(obs))
        sf = step_info["safety_filter"]
        if sf["feasible"]:
            assert sf["certified"]
        if sf["certified"]:
            certified_steps += 1
            check = ic.check_step(seen, sf["u_safe"], model, sf["levels"], margin=env.safety_filter.config.margin)
            assert check.in_box and check.contact_free, check.cvar_dist
        if terminated or truncated:
            break
    return certified_steps


def test_fuzz_script_counts_add_up(tmp_path, capsys):
    """A short fuzz run: every preset gets its share of the calls, the sub-counts never exceed their
    totals, and the markdown written to --out holds the command and the printed table."""
    out = tmp_path / "fuzz.md"
    fuzz_filter.main(["--calls", "45", "--seed", "4", "--out", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    rows = [line.split("|")[1:-1] for line in printed.splitlines() if line.startswith("| ") and "preset" not in line]
    assert [r[0].strip() for r in rows] == list(PRESETS)
    numbers = [[int(x.strip().rstrip("*")) if x.strip() != "-" else 0 for x in r[1:]] for r in rows]
    assert sum(n[0] for n in numbers) == 45
    for calls, feasible, certified, not_cert, contact, contact_now, violated, box, nonfinite, exc in numbers:
        assert feasible <= calls and certified <= calls and not_cert <= feasible
        assert contact_now <= contact <= feasible and violated <= feasible
        assert box == nonfinite == exc == 0
    text = out.read_text()
    assert "python -m scripts.fuzz_filter --calls 45 --seed 4" in text and rows[0][0] in text


def test_calibration_script_records_and_outputs(tmp_path):
    """A tiny calibration run: the bins partition the recorded pairs, every frequency is a count over
    pairs, the contact records agree with the env's collision flag, and the script writes its files."""
    from scripts import calibration

    setting = calibration.Setting("Proposed", 5, 0.05, resample=True)
    rec = calibration.run_setting(setting, [20000], max_steps=40)
    assert rec.levels.size == rec.violated.size == rec.contact.size > 0
    assert np.all((rec.levels > 0) & (rec.levels <= 1))
    bins = calibration.reliability(rec)
    assert sum(b.pairs for b in bins) == rec.levels.size
    assert sum(b.violations for b in bins) == int(rec.violated.sum())
    assert rec.contacts_on_feasible <= rec.collisions <= rec.episodes == 1
    assert int(rec.contact.sum()) >= rec.contacts_on_feasible  # a contact step has a touching pair
    calibration.main(["--presets", "Proposed", "--episodes", "1", "--mc-comparison-steps", "50", "--obstacles", "5",
                      "--sigmas", "0.05", "--mc-obstacles", "5", "--mc-sets", "once", "--max-steps", "30",
                      "--seed", "20000", "--out", str(tmp_path)])
    text = (tmp_path / "calibration.md").read_text()
    assert "python -m scripts.calibration --presets Proposed --episodes 1" in text and "once per episode" in text
    mc_rows = [line for line in text.splitlines() if line.startswith("| Proposed, N=5") and "20001-20002" in line]
    assert len(mc_rows) == 1  # two episodes of <= 30 steps reach 50 feasible steps; only the once-per-episode set
    assert (tmp_path / "calibration.png").stat().st_size > 10_000


def test_monte_carlo_stops_at_the_requested_feasible_steps():
    """A Monte Carlo setting runs whole episodes until it has the requested feasible steps, and no more."""
    from scripts import calibration

    setting = calibration.Setting("Proposed", 5, 0.05, resample=False)
    rec = calibration.run_setting(setting, iter(range(20000, 20100)), max_steps=25, min_feasible_steps=60)
    assert rec.feasible_steps >= 60 and rec.feasible_steps - 25 < 60  # the last episode was needed
    assert (rec.first_seed, rec.last_seed) == (20000, 20000 + rec.episodes - 1)


def test_contact_bounds_are_exact_binomial_bounds():
    """One-sided bound at 0 events is 1 - 0.05^(1/n); 30,000 clean steps show 1e-4 one-sided only, 40,000
    also two-sided; 10 contacts in 21,437 steps lie above the target."""
    from scripts import calibration

    for n in (10, 3000, 30_000):
        assert calibration.upper_bound(0, n) == pytest.approx(1.0 - 0.05 ** (1.0 / n), rel=1e-6)
    assert calibration.upper_bound(3, 1000) > calibration.upper_bound(2, 1000) > calibration.upper_bound(0, 1000)
    assert calibration.bound_verdict(0, 30_000) == "yes"
    assert calibration.bound_verdict(0, 40_000) == "yes, also two-sided"
    assert calibration.bound_verdict(0, 20_000) == "not resolved"
    assert calibration.bound_verdict(10, 21_437) == "no"


@pytest.mark.parametrize(("num_obstacles", "noise_std", "seed"), [(15, 0.15, 20004), (30, 0.05, 20005)])
def test_a_floored_risk_search_keeps_every_feasible_step_certified(num_obstacles, noise_std, seed):
    """The default preset with ``beta_min = 0.4`` + go-to-goal, dense seeded episodes (at most 150 steps): every
    feasible step is certified, and every certified step is confirmed by the checker at its declared levels."""
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, noise_std=noise_std),
                              beta_min=0.4)
    assert _certified_rollout(env, seed, 150) > 0
