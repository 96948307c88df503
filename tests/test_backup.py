"""The certified backup horizon (safety_filter.backup): rollouts, the trap escape, batch = single, honesty."""

from __future__ import annotations

import numpy as np
import pytest

from safety_filter import PRESETS, DoubleIntegrator, FilterConfig, SafetyFilter, SingleIntegrator, backup
from safety_filter.certify import certify
from safety_filter.config import BACKUP_RISKS

DT = 0.1
R_SAFE = 0.6  # robot radius 0.3 + obstacle radius 0.3


def observation(robot_v, obstacles, position=(0.0, 0.0), samples_noise=None, rng=None, num_samples=4):
    """A hand-built observation: obstacles ((x, y), (vx, vy)), samples at the constant-velocity prediction."""
    obst = np.array([[*p, *v, 0.3] for p, v in obstacles], dtype=float)
    n = len(obstacles)
    samples = np.repeat((obst[:, 0:2] + DT * obst[:, 2:4])[:, None], num_samples, axis=1)
    if samples_noise:
        samples = samples + rng.normal(0.0, samples_noise, samples.shape)
    return {"robot": np.array([*position, *robot_v, 0.0, 0.0, 0.3]), "obstacles": obst, "obstacle_mask": np.ones(n),
            "prediction_samples": samples, "prediction_weights": np.full((n, num_samples), 1.0 / num_samples)}


def own_rollout(p, v, target, steps, obstacles, start_step=0, a_max=3.0, v_max=2.0):
    """Double-integrator rollout tracking ``target`` per axis; the smallest surface gap to obstacles moving at
    constant velocity (their positions at step 0 = the next state are p_o + dt v_o)."""
    p, v = np.array(p, float), np.array(v, float)
    low = np.inf
    for j in range(steps + 1):
        if j > 0:
            lo = np.maximum(-a_max, (-v_max - v) / DT)
            hi = np.minimum(a_max, (v_max - v) / DT)
            u = np.clip((target - v) / DT, lo, hi)
            p, v = p + DT * v + 0.5 * DT**2 * u, v + DT * u
        for (po, vo) in obstacles:
            center = np.array(po) + (1 + start_step + j) * DT * np.array(vo)
            low = min(low, float(np.linalg.norm(p - center)) - R_SAFE)
    return low


def crowd_of(obs, risk="worst"):
    n = obs["obstacles"].shape[0]
    return backup.Crowd.from_arrays(obs["robot"][None], obs["obstacles"][None], obs["prediction_samples"][None],
                                    obs["prediction_weights"][None], np.full((1, n), R_SAFE), np.ones((1, n), bool),
                                    risk)


@pytest.mark.parametrize("compiled", [False, True])
def test_rollout_matches_own_rollout(compiled):
    rng = np.random.default_rng(3)
    dyn = DoubleIntegrator()
    for _ in range(10):
        obstacles = [(tuple(rng.uniform(-2, 2, 2)), tuple(rng.uniform(-1, 1, 2))) for _ in range(3)]
        v0 = rng.uniform(-1, 1, 2)
        obs = observation(v0, obstacles)
        crowd = crowd_of(obs)
        settings = backup.BackupSettings(12, ("brake", "hold", "away", "left", "right", "gap"), "worst", 9)
        u = rng.uniform(-3, 3, (1, 1, 2))
        got = backup.horizon(dyn, crowd, u, settings, compiled=compiled).clearance[0, 0]
        p1, v1 = v0 * DT + 0.5 * DT**2 * u[0, 0], v0 + DT * u[0, 0]
        # brake and hold by hand
        assert got[0] == pytest.approx(own_rollout(p1, v1, np.zeros(2), 12, obstacles), abs=1e-9)
        assert got[1] == pytest.approx(own_rollout(p1, v1, v1, 12, obstacles), abs=1e-9)
        # the evasive policies: targets from the layer, rollout by hand
        target = backup.targets(dyn, crowd, p1[None, None], v1[None, None], settings.policies, 1.2)[0, 0]
        for k in range(2, 6):
            assert np.linalg.norm(target[k]) == pytest.approx(2.0)
            assert got[k] == pytest.approx(own_rollout(p1, v1, target[k], 12, obstacles), abs=1e-9)


def test_compiled_equals_reference_random():
    rng = np.random.default_rng(0)
    for dyn in (DoubleIntegrator(), SingleIntegrator()):
        for _ in range(10):
            b, r, n_samples, g = 3, 6, 5, 4
            robot = np.zeros((b, 7))
            robot[:, 0:4] = rng.normal(0, 1, (b, 4))
            obs = np.zeros((b, r, 5))
            obs[..., 0:2], obs[..., 2:4], obs[..., 4] = rng.normal(0, 2, (b, r, 2)), rng.normal(0, 1, (b, r, 2)), 0.3
            samples = obs[..., None, 0:2] + rng.normal(0, 0.05, (b, r, n_samples, 2))
            active = rng.uniform(size=(b, r)) < 0.7
            settings = backup.BackupSettings(15, backup.POLICIES, "worst", 9)
            crowd = backup.Crowd.from_arrays(robot, obs, samples, rng.uniform(0.1, 1, (b, r, n_samples)),
                                             np.where(active, 0.6, np.nan), active, "worst")
            u = rng.uniform(-3, 3, (b, g, 2))
            a = backup.horizon(dyn, crowd, u, settings, compiled=True)
            c = backup.horizon(dyn, crowd, u, settings, compiled=False)
            np.testing.assert_allclose(a.clearance, c.clearance, atol=1e-9, rtol=0)
            np.testing.assert_array_equal(a.policy, c.policy)


def test_worst_bounds_every_sample():
    """The "worst" clearance is at most the gap to every sample (a lower bound of the worst case)."""
    rng = np.random.default_rng(5)
    dyn = DoubleIntegrator()
    obs = observation((0.5, 0.0), [((1.5, 0.2), (-0.5, 0.0))], samples_noise=0.1, rng=rng, num_samples=8)
    settings = backup.BackupSettings(10, ("hold",), "worst", 9)
    worst = backup.horizon(dyn, crowd_of(obs), np.zeros((1, 1, 2)), settings).clearance[0, 0, 0]
    mean = backup.horizon(dyn, crowd_of(obs, "mean"), np.zeros((1, 1, 2)), settings).clearance[0, 0, 0]
    p, v = np.array([0.05, 0.0]), np.array([0.5, 0.0])
    for j in range(11):
        for s in obs["prediction_samples"][0]:
            assert worst <= np.linalg.norm(p + j * DT * v - (s + j * DT * np.array([-0.5, 0.0]))) - R_SAFE + 1e-12
    assert worst < mean


# a hand-built trap: the robot moves up-right at (0.9, 0.6) m/s toward two obstacles closing from the right, a
# third from below-left; the nominal brakes down-left
TRAP = [((-0.7, -1.3), (0.5, 1.0)), ((0.9, 0.1), (-0.7, -0.1)), ((1.1, 0.7), (-0.6, -0.4))]
TRAP_V = (0.9, 0.6)
TRAP_NOMINAL = np.array([-1.4, -1.3])


def test_trap_engine_control_fails_and_layer_escapes():
    obs = observation(TRAP_V, TRAP)
    engine = SafetyFilter("Proposed (sound)")
    u_engine, info_engine = engine.filter(obs, TRAP_NOMINAL)
    assert info_engine.certified and info_engine.feasible  # the engine certifies its one step
    sf = SafetyFilter("Proposed (sound)", backup=True)
    u, info = sf.filter(obs, TRAP_NOMINAL)
    settings = backup.settings_of(sf)
    dyn = sf.dynamics
    trapped = backup.horizon(dyn, crowd_of(obs), u_engine[None, None], settings)
    assert trapped.margin[0, 0] <= 0.0 and trapped.policy[0, 0] == -1  # no backup escapes from its next state
    assert info.backup_replaced and info.feasible and info.certified and not info.fallback
    assert info.backup_policy >= 0 and info.backup_margin > 0.0
    assert np.all(np.abs(u) <= 3.0 + 1e-12)
    # the escape, checked by an own rollout: the executed control, then the reported backup
    v0 = np.array(TRAP_V)
    p1, v1 = v0 * DT + 0.5 * DT**2 * u, v0 + DT * u
    target = backup.targets(dyn, crowd_of(obs), p1[None, None], v1[None, None], settings.policies, 1.5)[0, 0]
    steps = settings.steps
    assert own_rollout(p1, v1, target[info.backup_policy], steps, TRAP) == pytest.approx(info.backup_margin, abs=1e-9)
    # the engine's control, then any backup, comes within contact
    pe, ve = v0 * DT + 0.5 * DT**2 * u_engine, v0 + DT * u_engine
    target_e = backup.targets(dyn, crowd_of(obs), pe[None, None], ve[None, None], settings.policies, 1.5)[0, 0]
    assert max(own_rollout(pe, ve, t, steps, TRAP) for t in target_e) <= 0.0
    # the report is the certificate at the executed control
    model = sf.prepare(obs, TRAP_NOMINAL)
    fams = backup.engine_families(sf, model, info.beta_k, info.beta_bar_u_per_obstacle[model.scene.index])
    cert = certify(model.barrier, fams, model.scene, dyn, u, model.scene.samples, model.scene.weights,
                   fams[0].levels, sf.config.certify_tol)
    assert cert.certified
    np.testing.assert_allclose(info.cvar_dist[model.scene.index], cert.cvar_dist)


def test_off_by_default_and_presets_unchanged():
    assert not FilterConfig().backup
    for name, cfg in PRESETS.items():
        assert cfg.backup == (name in ("Proposed (backup)", "Proposed (backup, escape)", "Proposed (dense)",
                                      "Proposed (backup, near-clear escape)"))
    assert PRESETS["Proposed (backup)"] == PRESETS["Proposed (calibrated)"].replace(backup=True, backup_clearance=0.2)
    obs = observation(TRAP_V, TRAP)
    u, info = SafetyFilter("Proposed (sound)").filter(obs, TRAP_NOMINAL)
    assert info.backup_policy == -1 and info.backup_margin == 0.0 and not info.backup_replaced


def random_scene(rng, n=5, num_samples=6, noise=0.05):
    obstacles = []
    for _ in range(n):
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.7, 2.5)
        p = dist * np.array([np.cos(ang), np.sin(ang)])
        obstacles.append((tuple(p), tuple(-p / dist * rng.uniform(0.2, 1.2) + rng.normal(0, 0.2, 2))))
    return observation(tuple(rng.uniform(-1, 1, 2)), obstacles, samples_noise=noise, rng=rng,
                       num_samples=num_samples)


def test_batch_equals_single():
    rng = np.random.default_rng(11)
    scenes = [random_scene(rng) for _ in range(12)]
    scenes.append(observation((0.0, 0.0), [((9.0, 9.0), (0.0, 0.0))] * 5, num_samples=6))
    scenes[-1]["obstacle_mask"][:] = 0.0  # nothing in range
    nominal = rng.uniform(-3, 3, (len(scenes), 2))
    nominal[:3] = TRAP_NOMINAL
    scenes[0] = observation(TRAP_V, TRAP + [((5.0, 5.0), (0.0, 0.0))] * 2, num_samples=6)
    batch = {key: np.stack([s[key] for s in scenes]) for key in scenes[0]}
    single = SafetyFilter("Proposed (backup)")
    batched = SafetyFilter("Proposed (backup)")
    u_b, info_b = batched.filter_batch(batch, nominal)
    assert info_b.extra["backup_replaced"].any()
    for i, obs in enumerate(scenes):
        single.reset()
        u, info = single.filter(obs, nominal[i])
        np.testing.assert_allclose(u_b[i], u, atol=1e-9)
        env = info_b.env(i)
        for name in ("feasible", "certified", "fallback", "backup_policy", "backup_replaced", "intervened"):
            assert env[name] == getattr(info, name), name
        for name in ("backup_margin", "violation"):
            np.testing.assert_allclose(env[name], getattr(info, name), atol=1e-9, equal_nan=True)
        for name in ("cvar_dist", "cvar_true", "margin", "cvar"):
            np.testing.assert_allclose(env[name], getattr(info, name), atol=1e-9, equal_nan=True, err_msg=name)


def test_feasible_implies_certified_on_random_rollouts():
    rng = np.random.default_rng(7)
    sf = SafetyFilter("Proposed (backup)")
    replaced = 0
    for _ in range(6):
        sf.reset()
        obs = random_scene(rng, n=6)
        for _ in range(15):
            u, info = sf.filter(obs, rng.uniform(-3, 3, 2))
            assert not info.feasible or info.certified
            assert info.feasible != info.fallback
            if info.feasible and info.num_in_range:
                assert info.backup_margin > 0.0 and info.backup_policy >= 0
            replaced += info.backup_replaced
            # move the world on: robot by its model, obstacles at constant velocity
            robot = obs["robot"].copy()
            robot[0:2] += DT * robot[2:4] + 0.5 * DT**2 * u
            robot[2:4] += DT * u
            obst = obs["obstacles"].copy()
            obst[:, 0:2] += DT * obst[:, 2:4]
            obs = {**obs, "robot": robot, "obstacles": obst,
                   "prediction_samples": obs["prediction_samples"] + DT * obst[:, None, 2:4]}
    assert replaced > 0


@pytest.mark.parametrize(("field", "value"), [
    ("backup", 1), ("backup_horizon", 0.0), ("backup_horizon", float("nan")), ("backup_horizon", 11.0),
    ("backup_policies", ()), ("backup_policies", ("brake", "brake")), ("backup_policies", ("fly",)),
    ("backup_risk", "cvar"),
])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"FilterConfig.{field} "):
        PRESETS["Proposed (sound)"].replace(**{field: value})


def test_backup_needs_the_sound_formulation():
    with pytest.raises(ValueError, match="FilterConfig.backup "):
        FilterConfig(backup=True)


def test_policies_from_list():
    cfg = PRESETS["Proposed (sound)"].replace(backup=True, backup_policies=["brake", "gap"])
    assert cfg.backup_policies == ("brake", "gap")


def test_crowd_summary_compiled_equals_reference():
    rng = np.random.default_rng(2)
    b, r, n_samples = 4, 7, 9
    robot, obs = rng.normal(0, 1, (b, 7)), rng.normal(0, 1, (b, r, 5))
    samples, weights = rng.normal(0, 1, (b, r, n_samples, 2)), rng.uniform(0.1, 1, (b, r, n_samples))
    active = rng.uniform(size=(b, r)) < 0.6
    r_safe = np.where(active, rng.uniform(0.4, 0.8, (b, r)), np.nan)
    for risk in BACKUP_RISKS:
        a = backup.Crowd.from_arrays(robot, obs, samples, weights, r_safe, active, risk, compiled=True)
        c = backup.Crowd.from_arrays(robot, obs, samples, weights, r_safe, active, risk, compiled=False)
        for name in ("center", "r_safe", "reach"):
            np.testing.assert_allclose(getattr(a, name), getattr(c, name), atol=1e-12, err_msg=name)


# ---------------------------------------------------------------------------- compiled check and search = reference
def same(a, b) -> bool:
    """Exactly equal: arrays (NaN equal to NaN), floats, everything else by ``==``."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a):
        return bool(np.isnan(b))
    return type(a) is type(b) and a == b


def assert_identical(got: dict, want: dict) -> None:
    """Two infos' entries identical, wall times aside."""
    assert set(got) == set(want)
    for key, value in want.items():
        if key not in ("solve_time", "phase_time"):
            assert same(got[key], value), key


def random_crowd(rng, b, r, n_samples, spread=0.05):
    robot = np.zeros((b, 7))
    robot[:, 0:4] = rng.normal(0, 1, (b, 4))
    obs = np.zeros((b, r, 5))
    obs[..., 0:2], obs[..., 2:4], obs[..., 4] = rng.normal(0, 2, (b, r, 2)), rng.normal(0, 1, (b, r, 2)), 0.3
    samples = obs[..., None, 0:2] + rng.normal(0, spread, (b, r, n_samples, 2))
    active = rng.uniform(size=(b, r)) < 0.7
    return robot, obs, samples, rng.uniform(0.1, 1, (b, r, n_samples)), np.where(active, 0.6, np.nan), active


@pytest.mark.parametrize("dyn", [DoubleIntegrator(), SingleIntegrator()])
def test_check_kernel_equals_horizon(dyn):
    """The check kernel (each rollout stopped once it cannot decide) gives the full horizon's margins and backups."""
    from safety_filter.kernels import backup as kbackup

    rng = np.random.default_rng(4)
    for trial in range(20):
        b, r, n_samples = 16, int(rng.integers(1, 9)), 5
        arrays = random_crowd(rng, b, r, n_samples)
        risk = BACKUP_RISKS[trial % len(BACKUP_RISKS)]
        settings = backup.BackupSettings(15, backup.POLICIES, risk, 9, clearance=float(rng.choice([0.0, 0.2, 1.0])))
        u = rng.uniform(-3, 3, (b, 2))
        crowd = backup.Crowd.from_arrays(*arrays, risk)
        full = backup.horizon(dyn, crowd, u[:, None], settings, compiled=True)
        margin, policy = backup.check(_Dyn(dyn), settings, *arrays[:4], arrays[5], arrays[4], u, compiled=True)
        np.testing.assert_array_equal(policy, full.policy[:, 0])
        passed = policy >= 0
        np.testing.assert_array_equal(margin[passed], full.margin[passed, 0])
        ref_margin, ref_policy = backup.check(_Dyn(dyn), settings, *arrays[:4], arrays[5], arrays[4], u, compiled=False)
        np.testing.assert_array_equal(ref_policy, policy)
        np.testing.assert_array_equal(ref_margin[passed], margin[passed])
        # no floor: every margin exact
        codes, hz_i, hz_f = backup._kernel_settings(dyn, settings)
        m, p = np.empty(b), np.empty(b, dtype=np.intp)
        kbackup.margins(crowd.position, crowd.velocity, u, crowd.obstacle_velocity, crowd.center, crowd.r_safe,
                        crowd.reach, crowd.active, codes, backup._HEADINGS, hz_i, hz_f, -np.inf, m, p)
        np.testing.assert_array_equal(m, full.margin[:, 0])
        np.testing.assert_array_equal(p, full.clearance[:, 0].argmax(axis=-1))


class _Dyn:
    """The part of a filter :func:`safety_filter.backup.check` reads: its robot model."""

    def __init__(self, dynamics):
        self.dynamics = dynamics


def crowd_observations(num_obstacles, steps, seed, **env_options):
    """Observations and go-to-goal controls of seeded episodes behind "Proposed (backup)" (reset on termination)."""
    import gymnasium as gym

    import crowd_gym  # noqa: F401  (registers the env)
    from agents import GoToGoal

    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, **env_options)
    policy = GoToGoal.for_env(env)
    sf = SafetyFilter.for_env(env, "Proposed (backup)")
    obs, _ = env.reset(seed=seed)
    observations, controls = [], []
    while len(observations) < steps:
        u = policy.act(obs)
        observations.append(obs)
        controls.append(u)
        obs, _, term, trunc, _ = env.step(sf.filter(obs, u)[0])
        if term or trunc:
            sf.reset()
            obs, _ = env.reset(seed=seed + len(observations))
    return env, observations, controls


@pytest.fixture(scope="module")
def crowd_runs():
    """Seeded crowd episodes with searches: 20 obstacles at sigma 0 (double integrator, holonomic), 10 at 0.025."""
    return [crowd_observations(20, 500, 20000, noise_std=0.0), crowd_observations(10, 300, 21000, noise_std=0.025),
            crowd_observations(20, 200, 22000, noise_std=0.0, robot="holonomic")]


def random_runs(seed, episodes=6, steps=15):
    """Hand-built scenes moved on at constant velocity (many steps search): observations and nominals."""
    rng = np.random.default_rng(seed)
    observations, controls = [], []
    for _ in range(episodes):
        obs = random_scene(rng, n=6)
        for _ in range(steps):
            u = rng.uniform(-3, 3, 2)
            observations.append(obs)
            controls.append(u)
            robot = obs["robot"].copy()
            robot[0:2] += DT * robot[2:4] + 0.5 * DT**2 * u
            robot[2:4] = np.clip(robot[2:4] + DT * u, -2.0, 2.0)
            obst = obs["obstacles"].copy()
            obst[:, 0:2] += DT * obst[:, 2:4]
            obs = {**obs, "robot": robot, "obstacles": obst,
                   "prediction_samples": obs["prediction_samples"] + DT * obst[:, None, 2:4]}
    return observations, controls


def searches(sf, observations, controls):
    """The arguments of every search the layer runs on the sequence (``backup.escape`` recorded)."""
    calls = []
    original = backup.escape

    def record(*args, **kwargs):
        calls.append(args[2:7])  # observation, nominal, engine control, level, caps
        return original(*args, **kwargs)

    backup.escape = record
    try:
        sf.reset()
        for obs, u in zip(observations, controls, strict=True):
            sf.filter(obs, u)
    finally:
        backup.escape = original
    return calls


def test_search_compiled_equals_reference(crowd_runs, monkeypatch):
    """The compiled search chooses the reference's control and reports the same, on every search of the runs;
    also where every first-step verdict is left to the numpy check (a band wider than any margin)."""
    runs = [(SafetyFilter.for_env(env, "Proposed (backup)"), obs, u) for env, obs, u in crowd_runs]
    runs.append((SafetyFilter("Proposed (backup)"), *random_runs(13)))
    count = found = 0
    for sf, observations, controls in runs:
        settings = backup.settings_of(sf)
        for args in searches(sf, observations, controls):
            ref_inputs = backup.search_inputs(sf, settings, *args, compiled=False)
            inputs = backup.search_inputs(sf, settings, *args, compiled=True)
            np.testing.assert_array_equal(inputs.candidates, ref_inputs.candidates)
            want = backup.escape_reference(sf, settings, ref_inputs)
            got = backup.escape_compiled(sf, settings, inputs)
            assert got is not None
            for name in want.__dataclass_fields__:
                assert same(getattr(got, name), getattr(want, name)), name
            with monkeypatch.context() as m:
                m.setattr(backup, "BAND", 1e6)
                wide = backup.escape_compiled(sf, settings, inputs)
            for name in want.__dataclass_fields__:
                assert same(getattr(wide, name), getattr(want, name)), name
            count += 1
            found += want.passed
    assert count >= 60 and 0 < found < count  # both outcomes: a control passing both checks, and none


def _reference_layer(monkeypatch):
    """Route the filter's layer calls to the reference check and search."""
    import functools

    monkeypatch.setattr(backup, "apply", functools.partial(backup.apply, compiled=False))
    monkeypatch.setattr(backup, "apply_batch", functools.partial(backup.apply_batch, compiled=False))


def _run(sf, observations, controls, batch):
    """Every step's (control, info entries): single steps, or consecutive batches of ``batch`` envs."""
    sf.reset()
    out = []
    if batch is None:
        for obs, u in zip(observations, controls, strict=True):
            u_safe, info = sf.filter(obs, u)
            out.append((u_safe, info.as_dict()))
        return out
    for start in range(0, len(observations) - batch + 1, batch):
        obs = {key: np.stack([o[key] for o in observations[start:start + batch]]) for key in observations[0]}
        u_safe, info = sf.filter_batch(obs, np.stack(controls[start:start + batch]))
        out.append((u_safe, info.as_dict()))
    return out


@pytest.mark.parametrize(("batch", "preset"), [(None, "Proposed (backup)"), (64, "Proposed (backup)"),
                                               (5, "Proposed (backup)"), (None, "Proposed (backup, escape)"),
                                               (5, "Proposed (backup, escape)")])
def test_layer_compiled_equals_reference(crowd_runs, monkeypatch, batch, preset):
    """The backup presets' controls and records are those of the reference layer (the numpy check, search and wide
    escape), single steps and batches."""
    runs = [(env, obs, u) for env, obs, u in crowd_runs] + [(None, *random_runs(17))]
    replaced = 0
    for env, observations, controls in runs:
        def make(env=env):
            return SafetyFilter(preset) if env is None else SafetyFilter.for_env(env, preset)

        got = _run(make(), observations, controls, batch)
        with monkeypatch.context() as m:
            _reference_layer(m)
            want = _run(make(), observations, controls, batch)
        for (u_got, info_got), (u_want, info_want) in zip(got, want, strict=True):
            assert same(u_got, u_want)
            assert_identical(info_got, info_want)
            replaced += int(np.sum(info_want["backup_replaced"]))
    assert replaced >= 30


def test_batched_search_inputs_equal_per_env(crowd_runs):
    """In a batch, the search inputs built for all the envs that search at once (the families from one pass over
    their rows, the backups' first controls from the batch arrays) are each env's own, to the bit, and so is its
    escape, on random batches where several envs search."""
    runs = [(SafetyFilter.for_env(env, preset), obs, u) for env, obs, u in crowd_runs
            for preset in ("Proposed (backup)", "Proposed (backup, escape)")]
    runs.append((SafetyFilter("Proposed (backup)"), *random_runs(19)))
    rng = np.random.default_rng(5)
    several = count = 0
    for sf, observations, controls in runs:
        settings = backup.settings_of(sf)
        calls = []
        original = backup.escape

        def record(*args, original=original, calls=calls):
            out = original(*args)
            calls[-1].append((args, out))
            return out

        backup.escape = record
        try:
            for _ in range(6):
                pick = rng.choice(len(observations), 16, replace=False)
                batch = {key: np.stack([observations[i][key] for i in pick]) for key in observations[0]}
                calls.append([])
                sf.reset()
                sf.filter_batch(batch, np.stack([controls[i] for i in pick]))
        finally:
            backup.escape = original
        for batch_calls in calls:
            several += len(batch_calls) >= 2
            for args, got in batch_calls:
                assert args[8] is not None  # built for the batch's searching envs at once
                batched = backup.search_inputs(sf, settings, *args[2:7], True, args[8])
                own = backup.search_inputs(sf, settings, *args[2:7], True)
                assert same(batched.candidates, own.candidates)
                assert len(batched.families) == len(own.families)
                for a, b in zip(batched.families, own.families, strict=True):
                    for name in a.__dataclass_fields__:
                        assert same(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name
                want = original(*args[:8])
                for name in want.__dataclass_fields__:
                    assert same(getattr(got, name), getattr(want, name)), name
                count += 1
    assert several >= 5 and count >= 40
