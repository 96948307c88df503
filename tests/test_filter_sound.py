"""Tests of the sound preset, the certification flag, the min-risk fallback and the liveness rule."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from safety_filter import (
    PRESETS,
    DoubleIntegrator,
    FilterConfig,
    SafetyFilter,
    SafetyFilterWrapper,
    kernels,
    make_config,
)
from safety_filter.fallback import min_risk
from safety_filter.liveness import LivenessMonitor
from safety_filter.problem import BarrierModel, Scene
from safety_filter.synthetic import go_to_goal, random_observation

SOUND = "Proposed (sound)"
CONTRACT = ("certified", "feasible", "levels", "u_safe", "rhs", "cvar_dist", "fallback")


# ---------------------------------------------------------------- independent numpy checker
def own_cvar(values: np.ndarray, weights: np.ndarray, beta: float) -> float:
    """Lower-tail CVaR of one row of weighted samples: mean of the smallest ``beta`` mass."""
    order = np.argsort(values)
    v, w = values[order], weights[order]
    before = np.concatenate([[0.0], np.cumsum(w)[:-1]])
    mass = np.clip(beta - before, 0.0, w)
    return float(np.sum(mass * v) / beta)


def own_contact_cvar(obs: dict, u: np.ndarray, levels: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """CVaR of h^D = ||p_{k+1} - s_j||^2 - R^2 at each in-range row's level (own double-integrator step)."""
    robot = np.asarray(obs["robot"], dtype=float)
    p_next = robot[0:2] + dt * robot[2:4] + 0.5 * dt**2 * np.asarray(u, dtype=float)
    out = []
    for i in np.flatnonzero(obs["obstacle_mask"] > 0):
        r = robot[6] + float(obs["obstacles"][i, 4])
        s = np.asarray(obs["prediction_samples"][i], dtype=float)
        w = np.asarray(obs["prediction_weights"][i], dtype=float)
        h = np.sum((p_next - s) ** 2, axis=1) - r**2
        out.append(own_cvar(h, w / w.sum(), float(levels[i])))
    return np.array(out)


# ---------------------------------------------------------------- the committed collision seed
def _rollout(preset: str, seed: int, steps: int) -> list[dict]:
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", noise_std=0.0), preset, record_time=False)
    policy = GoToGoal.for_env(env)
    obs, _ = env.reset(seed=seed)
    infos = []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        infos.append(info)
        if terminated or truncated:
            break
    return infos


def test_collision_seed_is_feasible_but_not_certified_for_proposed():
    """Proposed, sigma 0, seed 10109, step 39: feasible, yet its own samples predict contact: certified=False."""
    infos = _rollout("Proposed", 10109, 39)
    f = infos[38]["safety_filter"]
    assert f["feasible"] and not f["certified"]
    cd = f["cvar_dist"][f["in_range"]]
    assert np.min(cd) < 0.0
    assert infos[38]["collision"]


def test_collision_seed_has_no_feasible_contact_step_for_the_sound_preset():
    """The same configuration under the sound preset: no feasible step predicts contact, every one certified."""
    infos = _rollout(SOUND, 10109, 500)
    assert not infos[-1]["collision"]
    for info in infos:
        f = info["safety_filter"]
        if f["feasible"]:
            assert f["certified"]
            cd = f["cvar_dist"][f["in_range"]]
            assert cd.size == 0 or np.min(cd) >= -1e-6


# ---------------------------------------------------------------- hypothesis scenes
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.sampled_from([0.0, 0.05, 0.15]))
def test_sound_feasible_steps_are_certified_and_predict_no_contact(seed, sigma):
    """Sound preset: feasible implies certified, and certified implies an own-code CVaR of h^D >= 0."""
    rng = np.random.default_rng(seed)
    n_rows = int(rng.integers(1, 8))
    obs = random_observation(rng, n_rows, int(rng.integers(1, n_rows + 1)), sigma=sigma,
                             min_distance=float(rng.uniform(-0.2, 1.5)))
    u_nom = go_to_goal(obs) if rng.uniform() < 0.5 else rng.uniform(-5, 5, 2)
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False)
    u, info = sf.filter(obs, u_nom)
    assert isinstance(info.certified, bool)
    if info.feasible:
        assert info.certified
    if info.feasible and info.certified:
        assert np.all(own_contact_cvar(obs, u, info.levels) >= -1e-6)
        m = info.in_range
        assert np.all(info.cvar_true[m] - info.rhs[m] >= -1e-6 * (1 + np.abs(info.rhs[m])))


def test_hypothesis_has_infeasible_and_feasible_examples():
    """The scene generator above produces both feasible steps and fallback steps (the property is not vacuous)."""
    seen = set()
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False)
    for seed in range(60):
        rng = np.random.default_rng(seed)
        obs = random_observation(rng, 6, 6, sigma=0.05, min_distance=float(rng.uniform(-0.2, 1.5)))
        _, info = sf.filter(obs, go_to_goal(obs))
        seen.add(info.feasible)
        assert info.fallback == (not info.feasible)
    assert seen == {True, False}


# ---------------------------------------------------------------- fallback
def _obs(robot_p, robot_v, goal, obstacles, sigma=0.0, num_samples=4):
    """A hand-made observation: obstacles = [(px, py, vx, vy, r), ...], samples at the constant-velocity step."""
    o = np.asarray(obstacles, dtype=float)
    rng = np.random.default_rng(0)
    nxt = o[:, 0:2] + 0.1 * o[:, 2:4]
    samples = nxt[:, None, :] + sigma * rng.standard_normal((len(o), num_samples, 2))
    return {
        "robot": np.array([*robot_p, *robot_v, *goal, 0.38], dtype=np.float32),
        "obstacles": o.astype(np.float32),
        "obstacle_mask": np.ones(len(o), dtype=np.int8),
        "prediction_samples": samples.astype(np.float32),
        "prediction_weights": np.full((len(o), num_samples), 1.0 / num_samples, dtype=np.float32),
    }


def test_fallback_brakes_when_braking_is_safest():
    """Obstacles left, right and ahead of the robot's look-ahead point: maximal braking keeps it farthest away."""
    dyn = DoubleIntegrator()
    # look-ahead point after T = 1 s spans (0, 1.65) +- 0.315 m over the box; braking puts it at (0, 1.335)
    obstacles = [(-1.0, 1.65, 0.0, 0.0, 0.3), (1.0, 1.65, 0.0, 0.0, 0.3), (0.0, 2.6, 0.0, 0.0, 0.3)]
    obs = _obs((0.0, 0.0), (0.0, 1.5), (0.0, 6.0), obstacles)
    scene = Scene.from_observation(obs)
    r = 0.38 + scene.obstacle_radius
    model = BarrierModel("zone", r, 0.1, 10.0, np.ones(scene.num_obstacles))
    box = dyn.control_box(scene.velocity)
    choice = min_risk(model, scene, dyn, box, np.array([0.0, 3.0]), np.full(scene.num_obstacles, 0.5), 1.0, 9)
    np.testing.assert_allclose(choice.u, dyn.brake(scene.velocity), atol=1e-12)
    # and the filter executes it when nothing is feasible
    sf = SafetyFilter(SOUND, dyn, liveness=False)
    u, info = sf.filter(obs, np.array([0.0, 3.0]))
    if info.fallback:
        assert u[1] < 0.0


def test_fallback_never_picks_a_control_predicting_contact_when_one_avoids_it():
    """Among candidates some of which avoid contact at k+1, the chosen one does."""
    dyn = DoubleIntegrator()
    obs = _obs((0.0, 0.0), (0.0, 2.0), (0.0, 6.0), [(0.0, 0.97, 0.0, -1.0, 0.3)])
    assert own_contact_cvar(obs, np.array([0.0, 0.0]), np.full(1, 0.5))[0] < 0.0  # the nominal predicts contact
    scene = Scene.from_observation(obs)
    model = BarrierModel("zone", 0.38 + scene.obstacle_radius, 0.1, 10.0, np.ones(1))
    choice = min_risk(model, scene, dyn, dyn.control_box(scene.velocity), np.zeros(2), np.full(1, 0.5), 1.0, 9)
    assert choice.clearance_next >= 0.0
    assert own_contact_cvar(obs, choice.u, np.full(1, 0.5))[0] >= -1e-9


# ---------------------------------------------------------------- liveness
def _monitor() -> LivenessMonitor:
    return LivenessMonitor(dt=0.1, stall_speed=0.05, stall_time=2.0, goal_distance=0.5, bias=2.0, hold=1.0)


def test_liveness_monitor_triggers_after_the_stall_time_and_resets_on_a_jump():
    """No bias before 2 s without progress; then a bias perpendicular to the goal direction; a jump resets it."""
    mon = _monitor()
    p, goal = np.zeros(2), np.array([0.0, 5.0])
    biases = [mon.update(p, goal) for _ in range(25)]
    first = next(i for i, b in enumerate(biases) if np.any(b))
    assert first == 20  # the 21st distance closes a 2.0 s window
    np.testing.assert_allclose(biases[first], [-2.0, 0.0])
    assert abs(float(biases[first] @ goal)) < 1e-12
    assert not np.any(mon.update(p + 3.0, goal))  # new episode: history cleared
    near = _monitor()
    assert not any(np.any(near.update(goal - 0.1, goal)) for _ in range(40))


def test_liveness_monitor_counts_progress_not_speed():
    """Steady progress at 0.5 m/s never triggers; circling at 1 m/s around a point without progress does."""
    goal = np.array([0.0, 50.0])
    steady = _monitor()
    assert not any(np.any(steady.update(np.array([0.0, 0.05 * k]), goal)) for k in range(80))
    circling = _monitor()
    angles = 0.1 * np.arange(80)
    fired = [np.any(circling.update(0.5 * np.array([np.cos(a), np.sin(a)]), goal)) for a in angles]
    assert any(fired)


WALL = [(x, 1.2, 0.0, 0.0, 0.5) for x in np.arange(-3.0, 3.01, 0.75)]


def _push_into_wall(sf: SafetyFilter, steps: int = 60) -> tuple[list, np.ndarray]:
    """A robot at rest 1.2 m below a wall of static obstacles, nominal straight into it; (infos, final position)."""
    dyn = sf.dynamics
    p, v = np.array([0.0, 0.0]), np.zeros(2)
    infos = []
    for _ in range(steps):
        u, info = sf.filter(_obs(p, v, (0.0, 6.0), WALL), np.array([0.0, 3.0]))
        infos.append(info)
        x = dyn.step(dyn.state(p, v), u)
        p, v = x[0:2], x[2:4]
    return infos, p


def test_deadlock_rule_biases_the_nominal_and_keeps_every_step_certified():
    """A robot pushed into a wall of static obstacles stalls; the bias switches on and certification holds."""
    infos, p = _push_into_wall(SafetyFilter(SOUND, DoubleIntegrator()))
    biased = [i for i in infos if np.any(i.liveness_bias)]
    assert biased
    assert all(i.certified for i in infos if i.feasible)
    assert all(i.feasible and i.certified for i in biased)
    assert np.linalg.norm(p) > 0.05  # the robot moved


def test_the_papers_zone_cannot_start_moving_beside_obstacles_under_the_chain():
    """Under the first-order chain, with the paper's angular Delta the same robot stays frozen despite the bias
    of the earlier deadlock rule (why the sound formulation uses the closing-speed zone): Delta jumps with the
    direction of an arbitrarily small velocity."""
    from crowd_bench.methods import EARLIER_NOMINAL_RULES

    infos, p = _push_into_wall(SafetyFilter(SOUND, DoubleIntegrator(), barrier="zone", second_order=False,
                                            **dict(EARLIER_NOMINAL_RULES)))
    assert any(np.any(i.liveness_bias) for i in infos)
    assert np.linalg.norm(p) < 1e-9
    assert all(i.certified for i in infos)


# ---------------------------------------------------------------- every preset
@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_preset_reports_the_contract_fields(preset):
    """Each preset fills the contract fields of FilterInfo with the documented types and shapes."""
    rng = np.random.default_rng(7)
    obs = random_observation(rng, 5, 3, sigma=0.05, min_distance=0.2)
    sf = SafetyFilter(preset, DoubleIntegrator())
    _, info = sf.filter(obs, go_to_goal(obs))
    d = info.as_dict()
    if sf.config.risk == "mean":  # the filter's own samples are the mean prediction, one atom
        w, smp = (np.asarray(obs[k], dtype=float) for k in ("prediction_weights", "prediction_samples"))
        mean = np.einsum("nl,nlk->nk", w / w.sum(axis=1, keepdims=True), smp)
        obs = {**obs, "prediction_samples": mean[:, None, :], "prediction_weights": np.ones((5, 1))}
    for key in CONTRACT:
        assert key in d
    assert isinstance(d["certified"], bool) and isinstance(d["fallback"], bool)
    assert d["rhs"].shape == d["cvar_dist"].shape == d["levels"].shape == (5,)
    m = d["in_range"]
    assert np.all(np.isfinite(d["cvar_dist"][m])) and np.all(np.isnan(d["cvar_dist"][~m]))
    np.testing.assert_allclose(d["cvar_dist"][m], own_contact_cvar(obs, d["u_safe"], d["levels"]), atol=1e-9)
    if d["certified"]:
        assert np.min(d["cvar_dist"][m]) >= -1e-6


def test_sound_config_validation_names_the_field():
    """The sound formulation needs the chained h_k and a supported risk policy."""
    with pytest.raises(ValueError, match="h_k_obstacle"):
        FilterConfig(formulation="sound", h_k_obstacle="predicted")
    with pytest.raises(ValueError, match="risk"):
        make_config(SOUND, risk="mean")
    with pytest.raises(ValueError, match="formulation"):
        FilterConfig(formulation="other")
    assert make_config(SOUND).fallback == "min_risk"


# ---------------------------------------------------------------- the study script
def test_study_script_counts_one_deploy_episode_consistently():
    """One deploy-protocol episode: exactly one outcome, rates in [0, 1], the sound preset certified."""
    from scripts.sound_filter_study import study

    tally = study("n5_s0.05", "sound", episodes=1, seed_start=20000)
    row = tally.row()
    assert tally.episodes == 1 and tally.steps > 0
    assert row["SR"] + row["CR"] + row["TO"] == pytest.approx(1.0)
    assert tally.feasible + tally.infeasible == tally.steps
    assert row["cert/feas"] == 1.0 and row["feas_contact"] == 0


# ---------------------------------------------------------------- dense-crowd options (opt-in)
def own_braking_position(p: np.ndarray, v: np.ndarray, horizon: float, decel: float) -> np.ndarray:
    """Own reference of the braking look-ahead, one relative state at a time (loops, no vectorisation)."""
    out = np.zeros_like(p)
    for i in range(p.shape[0]):
        r = float(np.hypot(*p[i]))
        s = -float(p[i] @ v[i]) / r  # closing speed [m/s]
        if s <= 0.0:
            d = 0.0
        elif s / decel <= horizon:
            d = s * s / (2.0 * decel)
        else:
            d = s * horizon - 0.5 * decel * horizon**2
        out[i] = max(r - d, 0.0) * p[i] / r
    return out


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), horizon=st.sampled_from([0.2, 1.0, 3.0]))
def test_braking_lookahead_matches_an_own_reference_and_its_jacobians(seed, horizon):
    """The braking look-ahead equals an own loop implementation, and its Jacobians finite differences."""
    from safety_filter import barriers

    rng = np.random.default_rng(seed)
    p = rng.uniform(-4.0, 4.0, (40, 2))
    p = p[np.hypot(p[:, 0], p[:, 1]) > 0.1]
    v = rng.uniform(-3.0, 3.0, p.shape)
    ref = own_braking_position(p, v, horizon, barriers.BRAKING_DECEL)
    p_new, jp, jv = barriers.lookahead(p, v, horizon, "braking")
    np.testing.assert_allclose(p_new, ref, atol=1e-12)
    np.testing.assert_allclose(barriers.lookahead_position(p, v, horizon, "braking"), ref, atol=1e-12)
    gap = np.hypot(ref[:, 0], ref[:, 1])
    smooth = gap > 1e-3  # away from the clamp at p' = 0
    eps = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = eps
        fd_p = (own_braking_position(p + e, v, horizon, barriers.BRAKING_DECEL)
                - own_braking_position(p - e, v, horizon, barriers.BRAKING_DECEL)) / (2 * eps)
        fd_v = (own_braking_position(p, v + e, horizon, barriers.BRAKING_DECEL)
                - own_braking_position(p, v - e, horizon, barriers.BRAKING_DECEL)) / (2 * eps)
        np.testing.assert_allclose(jp[smooth, :, k], fd_p[smooth], atol=1e-5)
        np.testing.assert_allclose(jv[smooth, :, k], fd_v[smooth], atol=1e-5)


def test_braking_distance_barrier_is_the_safe_radius_grown_by_the_stopping_distance():
    """Head-on at closing speed s: h^D(p') >= 0 exactly when the gap exceeds R + s^2 / (2 a_b)."""
    from safety_filter import barriers

    r_safe, s = 0.7, 2.0
    stop = s * s / (2.0 * barriers.BRAKING_DECEL)
    for gap, safe in ((r_safe + stop + 0.01, True), (r_safe + stop - 0.01, False), (r_safe + 0.05, False)):
        p = np.array([[gap, 0.0]])
        p_b = barriers.lookahead_position(p, np.array([[-s, 0.0]]), 2.0, "braking")
        assert (float(np.sum(p_b**2)) - r_safe**2 >= 0.0) == safe
        receding = barriers.lookahead_position(p, np.array([[s, 0.0]]), 2.0, "braking")
        np.testing.assert_allclose(receding, p)  # no stopping distance when the gap opens


def own_second_order(obs: dict, u: np.ndarray, gamma: float, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Own second-order distance CBF (no look-ahead): per in-range obstacle, the samples' ``psi`` at x_{k+1}
    (N, L) and the right-hand side ``psi(x_k)`` (N,), ``psi(x) = h^D(drift step of x) - (1 - gamma) h^D(x)``."""
    robot = np.asarray(obs["robot"], dtype=float)
    p, v = robot[0:2], robot[2:4]
    p1, v1 = p + dt * v + 0.5 * dt**2 * np.asarray(u, dtype=float), v + dt * np.asarray(u, dtype=float)
    psi_next, psi_now = [], []
    for i in np.flatnonzero(obs["obstacle_mask"] > 0):
        o = np.asarray(obs["obstacles"][i], dtype=float)
        r2 = (robot[6] + o[4]) ** 2
        s = np.asarray(obs["prediction_samples"][i], dtype=float)
        h1 = np.sum((p1 - s) ** 2, axis=1) - r2
        h2 = np.sum((p1 + dt * v1 - s - dt * o[2:4]) ** 2, axis=1) - r2
        psi_next.append(h2 - (1.0 - gamma) * h1)
        h0 = float(np.sum((p - o[0:2]) ** 2) - r2)
        h0_drift = float(np.sum((p + dt * v - o[0:2] - dt * o[2:4]) ** 2) - r2)
        psi_now.append(h0_drift - (1.0 - gamma) * h0)
    return np.array(psi_next), np.array(psi_now)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), gamma2=st.sampled_from([0.1, 0.3, 1.0]))
def test_second_order_feasible_steps_hold_an_own_second_order_condition(seed, gamma2):
    """second_order=True (distance barrier, no look-ahead): feasible implies certified, no predicted contact
    (own CVaR), and the own CVaR of psi(x_{k+1}) >= (1 - gamma_2) psi(x_k) at the returned control."""
    rng = np.random.default_rng(seed)
    n_rows = int(rng.integers(1, 7))
    obs = random_observation(rng, n_rows, int(rng.integers(1, n_rows + 1)), sigma=0.05,
                             min_distance=float(rng.uniform(0.0, 1.5)))
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, second_order=True, second_order_gamma=gamma2,
                      barrier="distance", lookahead=0.0)
    u, info = sf.filter(obs, go_to_goal(obs))
    if not info.feasible:
        return
    assert info.certified
    assert np.all(own_contact_cvar(obs, u, info.levels) >= -1e-6)
    psi_next, psi_now = own_second_order(obs, u, sf.config.gamma)
    rows = np.flatnonzero(obs["obstacle_mask"] > 0)
    w = np.asarray(obs["prediction_weights"], dtype=float)
    for j, i in enumerate(rows):
        rhs = (1.0 - gamma2) * psi_now[j]
        np.testing.assert_allclose(info.rhs[i], rhs, rtol=1e-5, atol=1e-6)
        assert own_cvar(psi_next[j], w[i] / w[i].sum(), float(info.levels[i])) >= rhs - 1e-5 * (1 + abs(rhs))


@pytest.mark.parametrize("overrides", [{"lookahead_mode": "braking"}, {"second_order": False},
                                       {"second_order": False, "lookahead_mode": "braking"}])
def test_dense_crowd_options_keep_every_feasible_step_certified(overrides):
    """Random scenes and a short real rollout: with each opt-in option every feasible step is certified
    and predicts no contact by an own CVaR, and the scenes include feasible steps."""
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, **overrides)
    feasible = 0
    for seed in range(25):
        rng = np.random.default_rng(seed)
        obs = random_observation(rng, 6, int(rng.integers(1, 7)), sigma=0.05,
                                 min_distance=float(rng.uniform(-0.2, 1.5)))
        u, info = sf.filter(obs, go_to_goal(obs))
        feasible += info.feasible
        if info.feasible:
            assert info.certified and np.all(own_contact_cvar(obs, u, info.levels) >= -1e-6)
    assert feasible > 0
    env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", num_obstacles=10), SOUND, record_time=False, **overrides)
    policy = GoToGoal.for_env(env)
    obs, _ = env.reset(seed=20003)
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        f = info["safety_filter"]
        assert not f["feasible"] or f["certified"]
        if terminated or truncated:
            break


def test_dense_crowd_options_are_validated_and_the_preset_is_second_order():
    """The dense-crowd fields are validated with their names; the preset is second order (gamma_2 = 0.15) with
    the closest-approach look-ahead; a plain sound config and the paper formulation are first order."""
    cfg = make_config(SOUND)
    assert cfg.second_order is True and cfg.second_order_gamma == 0.15 and cfg.lookahead_mode == "closest"
    assert FilterConfig().second_order is False
    with pytest.raises(ValueError, match="second_order"):
        FilterConfig(second_order=True)  # the paper formulation
    with pytest.raises(ValueError, match="second_order_gamma"):
        make_config(SOUND, second_order=True, second_order_gamma=0.0)
    with pytest.raises(ValueError, match="second_order"):
        make_config(SOUND, second_order=1)
    with pytest.raises(ValueError, match="lookahead_mode"):
        make_config(SOUND, lookahead_mode="stop")
    assert make_config(SOUND, lookahead_mode="braking").lookahead_mode == "braking"


# ---------------------------------------------------------------- the first-order cascade fallback
def _cascade_scenes(seeds: tuple[int, ...] = (20128, 20013, 20107), steps: int = 60):
    """Observations and go-to-goal nominals of rollouts (5 obstacles, sigma 0.05) whose fast approaches make
    the second-order condition infeasible, driven by the cascade filter itself."""
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=5, noise_std=0.05)
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0, fallback="first_order")
    policy = GoToGoal.for_env(env)
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            u_nom = policy.act(obs)
            yield obs, u_nom
            obs, _, terminated, truncated, _ = env.step(sf.filter(obs, u_nom)[0])
            if terminated or truncated:
                break


@pytest.mark.parametrize("compiled", [False, True])
def test_first_order_cascade_returns_the_first_order_steps_certified_control(compiled):
    """Where the second-order step is infeasible, fallback="first_order" returns the first-order step's control
    if that step certifies one (status "first_order", an own CVaR predicts no contact at its levels), else the
    min-risk action; feasible steps are those of the preset. Both cases occur in the scenes."""
    saved = kernels.use_compiled()
    kernels.set_compiled(compiled)
    try:
        cascade = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0, fallback="first_order")
        plain = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0)
        first = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0, second_order=False)
        used = not_used = 0
        for obs, u_nom in _cascade_scenes():
            u, info = cascade.filter(obs, u_nom)
            u_plain, info_plain = plain.filter(obs, u_nom)
            assert info.feasible == info_plain.feasible
            if info.feasible:
                np.testing.assert_array_equal(u, u_plain)
                continue
            assert info.fallback
            u_first, info_first = first.filter(obs, u_nom)
            if info_first.feasible and info_first.certified:
                used += 1
                assert info.status == "first_order"
                np.testing.assert_allclose(u, u_first, atol=1e-12)
                assert np.all(own_contact_cvar(obs, u, info_first.levels) >= -1e-6)
            else:
                not_used += 1
                assert info.status != "first_order"
                np.testing.assert_allclose(u, u_plain, atol=1e-12)
        assert used > 0 and not_used > 0
    finally:
        kernels.set_compiled(saved)


def test_first_order_cascade_is_validated():
    """The cascade needs a second-order sound config; the error names the field."""
    with pytest.raises(ValueError, match="fallback"):
        make_config(SOUND, second_order=False, fallback="first_order")
    with pytest.raises(ValueError, match="fallback"):
        FilterConfig(fallback="first_order")
    assert make_config(SOUND, fallback="first_order").fallback == "first_order"


def test_fallback_lookahead_mode_reaches_the_min_risk_fallback(monkeypatch):
    """``fallback_lookahead_mode`` (validated by name) is the mode the min-risk fallback scores with; unset, the
    filter's ``lookahead_mode``."""
    from safety_filter import fallback

    with pytest.raises(ValueError, match="fallback_lookahead_mode"):
        make_config(SOUND, fallback_lookahead_mode="stop")
    modes = []
    original = fallback.min_risk

    def spy(*args, **kwargs):
        modes.append(kwargs.get("mode", args[-1] if len(args) > 8 else None))
        return original(*args, **kwargs)

    monkeypatch.setattr(fallback, "min_risk", spy)
    plain = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0)
    obs, u_nom = next(o for o in _cascade_scenes((20128,), 60) if not plain.filter(*o)[1].feasible)
    for mode, expected in ((None, "closest"), ("braking", "braking"), ("endpoint", "endpoint"), ("hold", "hold")):
        sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0, fallback_lookahead_mode=mode)
        _, info = sf.filter(obs, u_nom)
        assert info.fallback and modes[-1] == expected


def test_the_preset_deadlock_rule_and_the_rows_that_keep_the_earlier_one():
    """The preset's deadlock rule is the one chosen on development configurations; the holonomic RL + sound
    filter rows keep the earlier rule they were measured with."""
    from crowd_bench.methods import EARLIER_NOMINAL_RULES, get_method

    cfg = make_config(SOUND)
    assert (cfg.stall_speed, cfg.stall_time, cfg.liveness_bias, cfg.liveness_hold) == (0.15, 1.0, 6.0, 1.0)
    assert cfg.recovery_hold == 0.6
    for name in ("CrowdNav + sound filter", "CrowdNav++ + sound filter",
                 "CrowdNav (trained with sound filter) + sound filter"):
        m = get_method(name)
        row = make_config(m.filter, **dict(m.filter_options))
        assert {k: getattr(row, k) for k, _ in EARLIER_NOMINAL_RULES} == dict(EARLIER_NOMINAL_RULES)
    first = get_method("Proposed (sound, first order)")
    assert make_config(first.filter, **dict(first.filter_options)).liveness_bias == 6.0


def test_recovery_monitor_brakes_for_the_hold_after_an_infeasible_step():
    """``notify(False)`` starts ``recovery`` seconds of braking; feasible steps do not; a jump resets it."""
    m = LivenessMonitor(dt=0.1, stall_speed=0.05, stall_time=2.0, goal_distance=0.5, bias=0.0, hold=1.0,
                        recovery=0.3)
    goal, p = np.array([0.0, 10.0]), np.zeros(2)
    m.update(p, goal)
    assert not m.braking
    m.notify(True)
    m.update(p, goal)
    assert not m.braking
    m.notify(False)
    flags = []
    for k in range(5):
        m.update(p + [0.0, 0.01 * k], goal)
        flags.append(m.braking)
    assert flags == [True, True, True, False, False]
    m.notify(False)
    m.update(p + [5.0, 0.0], goal)  # a new episode
    assert not m.braking


@pytest.mark.parametrize("compiled", [False, True])
def test_recovery_hold_turns_the_nominal_into_braking_after_an_infeasible_step(compiled):
    """With ``recovery_hold`` the ``round(hold / dt)`` steps after an infeasible one filter maximal braking instead
    of the nominal (``u_nominal + liveness_bias``); the batch path does the same per env."""
    saved = kernels.use_compiled()
    kernels.set_compiled(compiled)
    try:
        single = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.3)
        batched = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.3)
        dyn = DoubleIntegrator()
        left, braked = 0, 0
        for obs, u_nom in _cascade_scenes((20128,), 60):
            _, info = single.filter(obs, u_nom)
            _, binfo = batched.filter_batch({k: np.asarray(v)[None] for k, v in obs.items()}, u_nom[None])
            np.testing.assert_allclose(binfo.extra["liveness_bias"][0], info.liveness_bias, atol=1e-12)
            v = np.asarray(obs["robot"], dtype=float)[2:4]
            target = info.u_nominal + info.liveness_bias
            if left > 0:
                lo, hi = dyn.control_box(v)
                np.testing.assert_allclose(target, np.clip(dyn.brake(v), lo, hi), atol=1e-12)
                braked += 1
                left -= 1
            else:
                np.testing.assert_allclose(target, info.u_nominal, atol=1e-12)
            if not info.feasible:
                left = 3
        assert braked > 0
    finally:
        kernels.set_compiled(saved)


def test_hold_clearance_matches_an_own_rollout_of_the_held_control():
    """``hold_clearance`` against an own double-integrator rollout: the control held (clipped to the speed
    limit), the obstacle samples moving at the observed velocity, the smallest own CVaR over steps 2..m."""
    from safety_filter.fallback import hold_clearance

    rng = np.random.default_rng(5)
    obs = random_observation(rng, 3, 3, sigma=0.05, robot_speed=1.5)
    sf = SafetyFilter(SOUND, DoubleIntegrator(), liveness=False, recovery_hold=0.0)
    model = sf.prepare(obs, go_to_goal(obs))
    scene, dyn = model.scene, sf.dynamics
    controls = np.array([[3.0, 0.0], [0.0, -3.0], [-1.0, 2.0]])
    levels = np.array([0.05, 0.3, 1.0])
    got = hold_clearance(model.barrier, scene, dyn, controls, levels, 1.0)
    robot = np.asarray(obs["robot"], dtype=float)
    rows = np.flatnonzero(obs["obstacle_mask"] > 0)
    for g, u in enumerate(controls):
        p, v, best = robot[0:2].copy(), robot[2:4].copy(), np.inf
        for j in range(1, 11):
            a = np.clip(u, np.maximum(-3.0, (-2.0 - v) / 0.1), np.minimum(3.0, (2.0 - v) / 0.1))
            p, v = p + 0.1 * v + 0.005 * a, v + 0.1 * a
            if j == 1:
                continue
            for i, row in enumerate(rows):
                vel = np.asarray(obs["obstacles"][row, 2:4], dtype=float)
                s = np.asarray(obs["prediction_samples"][row], dtype=float) + (j - 1) * 0.1 * vel
                w = np.asarray(obs["prediction_weights"][row], float)
                r = robot[6] + float(obs["obstacles"][row, 4])
                best = min(best, own_cvar(np.sum((p - s) ** 2, axis=1) - r**2, w / w.sum(), float(levels[i])))
        assert got[g] == pytest.approx(best, abs=1e-9)
