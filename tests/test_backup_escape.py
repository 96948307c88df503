"""The backup layer's wider escape search (``backup_escape``, safety_filter.backup.wide_escape)."""

from __future__ import annotations

import numpy as np
import pytest

from safety_filter import DEFAULT_PRESET, PRESETS, DoubleIntegrator, SafetyFilter, SingleIntegrator, backup

DT = 0.1
R_SAFE = 0.6  # robot radius 0.3 + obstacle radius 0.3
A_MAX, V_MAX = 3.0, 2.0  # the double integrator's box

# a hand-built crowd (found by a seeded search): six obstacles closing on a robot that moves down-left; the regular
# search finds no control passing both checks, and every control it may execute comes within contact of the
# constant-velocity prediction under any continuation
SCENE = [((0.3, -1.73), (0.64, 1.17)), ((-0.41, -1.89), (0.87, 1.11)), ((1.5, 1.49), (-0.73, -1.02)),
         ((-1.66, -1.15), (1.07, 0.74)), ((-1.1, -0.97), (0.29, 0.51)), ((-1.36, -0.35), (0.44, 0.34))]
SCENE_V = (-0.37, -1.15)
SCENE_NOMINAL = np.array([2.37, -1.47])
BASE = PRESETS["Proposed (sound)"].replace(backup=True)


def observation(robot_v, obstacles, num_samples=4):
    """Obstacles ((x, y), (vx, vy)) of radius 0.3 m, every sample at the constant-velocity prediction."""
    obst = np.array([[*p, *v, 0.3] for p, v in obstacles], dtype=float)
    n = len(obstacles)
    samples = np.repeat((obst[:, 0:2] + DT * obst[:, 2:4])[:, None], num_samples, axis=1)
    return {"robot": np.array([0.0, 0.0, *robot_v, 0.0, 0.0, 0.3]), "obstacles": obst, "obstacle_mask": np.ones(n),
            "prediction_samples": samples, "prediction_weights": np.full((n, num_samples), 1.0 / num_samples)}


def best_continuation(u, v0, obstacles, steps=15):
    """Independent check: the largest, over continuations, of the smallest surface gap [m] over the horizon.

    The robot (at the origin, velocity ``v0``) executes ``u``, then tracks per axis a target velocity: rest, or
    full or half speed along 72 headings; obstacles move at constant velocity. Plain numpy, no filter code.
    """
    ang = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    target = np.concatenate([np.zeros((1, 2)), V_MAX * unit, 0.5 * V_MAX * unit])
    po = np.array([o[0] for o in obstacles], dtype=float)
    vo = np.array([o[1] for o in obstacles], dtype=float)
    v = np.repeat(np.asarray(v0, dtype=float)[None], target.shape[0], axis=0)
    p = np.zeros_like(v)
    low = np.full(target.shape[0], np.inf)
    for j in range(steps + 1):
        a = np.clip(np.asarray(u, dtype=float), -A_MAX, A_MAX) if j == 0 else np.clip((target - v) / DT, -A_MAX, A_MAX)
        v_next = np.clip(v + DT * a, -V_MAX, V_MAX)
        p, v = p + 0.5 * DT * (v + v_next), v_next
        centers = po + (1 + j) * DT * vo
        low = np.minimum(low, (np.linalg.norm(p[:, None] - centers[None], axis=-1) - R_SAFE).min(axis=-1))
    return float(low.max())


def test_escape_keeps_clear_where_the_regular_search_fails():
    obs = observation(SCENE_V, SCENE)
    u_regular, regular = SafetyFilter(BASE).filter(obs, SCENE_NOMINAL)
    assert regular.fallback and not regular.feasible and regular.backup_replaced
    assert best_continuation(u_regular, SCENE_V, SCENE) <= 0.0  # the regular layer's control leads into contact
    u, info = SafetyFilter(BASE.replace(backup_escape=True)).filter(obs, SCENE_NOMINAL)
    assert info.backup_replaced and info.fallback and not info.feasible and info.backup_policy == -1
    assert np.all(np.abs(u) <= A_MAX + 1e-12)
    assert best_continuation(u, SCENE_V, SCENE) > 0.0  # confirmed clear over the horizon by the own rollout
    assert info.backup_margin > 0.0
    assert info.backup_margin <= best_continuation(u, SCENE_V, SCENE) + 1e-9  # its margin is not optimistic


def test_escape_changes_nothing_where_a_candidate_passes():
    rng = np.random.default_rng(4)
    plain, wide = SafetyFilter(BASE), SafetyFilter(BASE.replace(backup_escape=True))
    passed = 0
    for _ in range(30):
        obstacles = []
        for _ in range(4):
            ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 2.5)
            p = dist * np.array([np.cos(ang), np.sin(ang)])
            obstacles.append((tuple(p), tuple(-p / dist * rng.uniform(0.2, 1.2))))
        obs = observation(tuple(rng.uniform(-1, 1, 2)), obstacles)
        nominal = rng.uniform(-3, 3, 2)
        plain.reset()
        wide.reset()
        u0, i0 = plain.filter(obs, nominal)
        u1, i1 = wide.filter(obs, nominal)
        if i0.feasible:
            passed += 1
            np.testing.assert_array_equal(u0, u1)
            assert (i1.feasible, i1.backup_policy, i1.backup_margin) == (True, i0.backup_policy, i0.backup_margin)
    assert passed > 0


def test_batch_equals_single_with_escape():
    cfg = BASE.replace(backup_escape=True)
    scenes = [observation(SCENE_V, SCENE), observation((0.5, 0.0), [((1.2, 0.1), (-0.6, 0.0))] * 6)]
    nominal = np.stack([SCENE_NOMINAL, np.array([1.0, 0.0])])
    batch = {key: np.stack([s[key] for s in scenes]) for key in scenes[0]}
    u_b, info_b = SafetyFilter(cfg).filter_batch(batch, nominal)
    for i, obs in enumerate(scenes):
        u, info = SafetyFilter(cfg).filter(obs, nominal[i])
        np.testing.assert_allclose(u_b[i], u, atol=1e-12)
        env = info_b.env(i)
        for name in ("feasible", "fallback", "backup_policy", "backup_replaced"):
            assert env[name] == getattr(info, name), name
        np.testing.assert_allclose(env["backup_margin"], info.backup_margin, atol=1e-12)


def test_preset_and_defaults():
    assert PRESETS["Proposed (backup, escape)"] == PRESETS["Proposed (backup)"].replace(backup_escape=True)
    # the default runs the escape over 3 s ranked near-clear first, the configuration of the test sweeps
    # sweeps/deploy_escape_rank_*.toml; "Proposed (backup)" and "Proposed (backup, escape)" are pinned
    assert DEFAULT_PRESET == "Proposed (backup, near-clear escape)"
    assert PRESETS[DEFAULT_PRESET] == PRESETS["Proposed (backup, escape)"].replace(
        backup_escape_horizon=3.0, backup_escape_rank="near_clear")
    assert PRESETS["Proposed (backup)"] == PRESETS["Proposed (calibrated)"].replace(backup=True, backup_clearance=0.2)
    for name, cfg in PRESETS.items():
        assert cfg.backup_escape == (name in ("Proposed (backup, escape)", "Proposed (dense)", DEFAULT_PRESET))


@pytest.mark.parametrize(("field", "value"), [
    ("backup_escape", 1), ("backup_escape_grid", 1), ("backup_escape_grid", 42), ("backup_escape_grid", 5.0),
    ("backup_escape_headings", 3), ("backup_escape_headings", 129), ("backup_escape_headings", True),
])
def test_bad_escape_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"FilterConfig.{field} "):
        BASE.replace(**{field: value})


def test_escape_needs_the_layer():
    with pytest.raises(ValueError, match="FilterConfig.backup_escape "):
        PRESETS["Proposed (sound)"].replace(backup_escape=True)


# ------------------------------------------------------------------ the compiled wide escape = the numpy reference
def same(a, b) -> bool:
    """Exactly equal: arrays (NaN equal to NaN), floats, everything else by ``==`` and type."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    return type(a) is type(b) and a == b


def closing_scene(rng, n, robot_v):
    """``n`` obstacles around the robot, each heading for it (a closing crowd: the regular search often fails)."""
    obstacles = []
    for _ in range(n):
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.7, 1.8)
        p = dist * np.array([np.cos(ang), np.sin(ang)])
        aim = -p / dist + rng.normal(0.0, 0.25, 2)
        obstacles.append((tuple(p), tuple(aim * rng.uniform(0.3, 1.3))))
    return observation(robot_v, obstacles)


def recorded_searches(sf, scenes):
    """The arguments of every search the layer runs on the scenes (observation, nominal, engine control, ...)."""
    calls = []
    original = backup.escape

    def record(*args, **kwargs):
        calls.append(args[2:7])
        return original(*args, **kwargs)

    backup.escape = record
    try:
        for obs, nominal in scenes:
            sf.reset()
            sf.filter(obs, nominal)
    finally:
        backup.escape = original
    return calls


def random_scenes(seed, count, max_speed):
    rng = np.random.default_rng(seed)
    scenes = [(observation(SCENE_V, SCENE), SCENE_NOMINAL)]
    for _ in range(count):
        obs = closing_scene(rng, int(rng.integers(3, 9)), tuple(rng.uniform(-0.8, 0.8, 2) * max_speed))
        scenes.append((obs, rng.uniform(-3, 3, 2)))
    return scenes


ESCAPE_SETTINGS = [
    {},
    {"backup_escape_grid": 2, "backup_escape_headings": 4, "backup_escape_horizon": 0.5},
    {"backup_escape_grid": 7, "backup_escape_headings": 13, "backup_escape_horizon": 2.5},
    {"backup_escape_grid": 16, "backup_escape_headings": 40, "backup_policies": ("brake", "gap"),
     "backup_risk": "mean", "backup_clearance": 0.1, "backup_horizon": 1.0},
    {"backup_escape_grid": 9, "backup_escape_horizon": 3.0, "backup_escape_rank": "near_clear"},
    {"backup_escape_grid": 7, "backup_escape_headings": 13, "backup_escape_horizon": 2.5, "backup_horizon": 1.0,
     "backup_policies": ("brake", "away", "gap"), "backup_risk": "mean", "backup_clearance": 0.1,
     "backup_escape_rank": "near_clear"},
]


@pytest.mark.parametrize("robot", ["double", "holonomic"])
@pytest.mark.parametrize("overrides", ESCAPE_SETTINGS, ids=lambda o: ",".join(map(str, o.values())) or "default")
def test_wide_escape_compiled_equals_reference(robot, overrides, monkeypatch):
    """On every search of random closing crowds (and the constructed scene), the compiled wide escape chooses the
    reference's control and reports the same fields, to the bit; also where every certificate verdict is left to the
    numpy check (a band wider than any margin)."""
    dyn = DoubleIntegrator() if robot == "double" else SingleIntegrator()
    sf = SafetyFilter(BASE.replace(backup_escape=True, **overrides), dyn)
    settings = backup.settings_of(sf)
    count = needed = 0
    branches = set()  # near-clear rank: some first control clear over the near horizon, or none
    for args in recorded_searches(sf, random_scenes(len(overrides) + 7, 40, dyn.max_speed)):
        inputs = backup.search_inputs(sf, settings, *args, compiled=True)
        if settings.near_steps:
            cand, flee = backup.escape_controls(dyn, settings, inputs)
            near = backup.horizon_reference(dyn, inputs.crowd, cand[None], settings, extra=flee)[0].max(axis=-1)
            branches.add(bool(np.any(near > 0.0)))
        np.testing.assert_array_equal(inputs.candidates, backup.search_inputs(sf, settings, *args).candidates)
        want = backup.wide_escape_reference(sf, settings, inputs)
        got = backup.wide_escape_compiled(sf, settings, inputs)
        assert got is not None
        for name in want.__dataclass_fields__:
            assert same(getattr(got, name), getattr(want, name)), name
        with monkeypatch.context() as m:
            m.setattr(backup, "BAND", 1e6)
            banded = backup.wide_escape_compiled(sf, settings, inputs)
        for name in want.__dataclass_fields__:
            assert same(getattr(banded, name), getattr(want, name)), name
        count += 1
        needed += not backup.escape_compiled(sf, settings, inputs).passed
    assert count >= 10 and needed >= 5  # the escape runs where the regular search fails: at least those
    assert branches == ({True, False} if settings.near_steps else set())


def test_wide_escape_reference_where_the_kernel_does_not_serve(monkeypatch):
    """Families without a compiled case: the compiled path declines and the dispatch runs the reference."""
    sf = SafetyFilter(BASE.replace(backup_escape=True))
    settings = backup.settings_of(sf)
    args = recorded_searches(sf, [(observation(SCENE_V, SCENE), SCENE_NOMINAL)])[0]
    inputs = backup.search_inputs(sf, settings, *args, compiled=True)
    want = backup.wide_escape_reference(sf, settings, inputs)
    monkeypatch.setattr(backup, "_kernel_families", lambda *a: None)
    assert backup.wide_escape_compiled(sf, settings, inputs) is None
    got = backup.wide_escape(sf, settings, inputs, compiled=True)
    for name in want.__dataclass_fields__:
        assert same(getattr(got, name), getattr(want, name)), name


def test_wide_escape_ties_go_to_the_first_candidate():
    """Repeated first controls (the regular candidates, the grid and the flee controls share the box's corners):
    the chosen index is the first of largest margin, as the reference's argmax."""
    from safety_filter.kernels import backup as kbackup

    sf = SafetyFilter(BASE.replace(backup_escape=True))
    settings = backup.settings_of(sf)
    args = recorded_searches(sf, [(observation(SCENE_V, SCENE), SCENE_NOMINAL)])[0]
    inputs = backup.search_inputs(sf, settings, *args, compiled=True)
    cand, flee = backup.escape_controls(sf.dynamics, settings, inputs)
    (position, velocity, *crowd), first = backup._kernel_inputs(sf, backup._rollout_settings(settings), inputs)
    n = inputs.model.scene.num_obstacles
    for doubled in (cand, np.concatenate([cand, cand]), np.concatenate([cand[::-1], cand])):
        out_i, out_f = np.zeros(2, dtype=np.intp), np.zeros(1)
        kbackup.wide(position, velocity, np.ascontiguousarray(doubled), flee, 0, *crowd, *first, out_i, out_f,
                     np.empty(n), np.empty(n), np.empty(n))
        low = backup.horizon_reference(sf.dynamics, inputs.crowd, doubled[None], settings, extra=flee)[0]
        margin = low.max(axis=-1)
        assert out_i[0] == int(np.argmax(margin)) and out_f[0] == margin.max()


def test_near_clear_ties_go_to_the_first_candidate(monkeypatch):
    """The near-clear rank on repeated first controls: the compiled escape executes the reference's control (the
    first of largest margin among the near-clear ones) and reports the same, to the bit."""
    sf = SafetyFilter(BASE.replace(backup_escape=True, backup_escape_horizon=3.0, backup_escape_rank="near_clear"))
    settings = backup.settings_of(sf)
    scenes = [(observation(SCENE_V, SCENE), SCENE_NOMINAL)] + random_scenes(8, 12, 2.0)[1:]
    original = backup.escape_controls
    count = 0
    for args in recorded_searches(sf, scenes):
        inputs = backup.search_inputs(sf, settings, *args, compiled=True)
        cand, flee = original(sf.dynamics, settings, inputs)
        for doubled in (np.concatenate([cand, cand]), np.concatenate([cand[::-1], cand])):
            monkeypatch.setattr(backup, "escape_controls", lambda *a, doubled=doubled, flee=flee: (doubled, flee))
            want = backup.wide_escape_reference(sf, settings, inputs)
            got = backup.wide_escape_compiled(sf, settings, inputs)
            for name in want.__dataclass_fields__:
                assert same(getattr(got, name), getattr(want, name)), name
            count += 1
    assert count >= 10


def test_clearest_first_is_the_stable_descending_order():
    from safety_filter.kernels import backup as kbackup

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 7, 64, 258, 1000):
        for trial in range(6):
            key = rng.integers(0, 4, n).astype(float) if trial % 2 else rng.normal(size=n)
            np.testing.assert_array_equal(kbackup._clearest_first(key), np.argsort(-key, kind="mergesort"))


def test_warm_compiles_the_signatures_the_layer_calls(monkeypatch):
    """``backup.warm`` (run by ``python -m safety_filter.kernels``) calls the searches with the argument types of real
    hard steps (one and six obstacles in range): no later compile."""
    import numba

    from safety_filter.kernels import backup as kbackup

    seen = {"search": set(), "wide": set()}

    def recorder(name, inner):
        def record(*args):
            seen[name].add(tuple(str(numba.typeof(a)) for a in args))
            return inner(*args)

        return record

    for name in seen:
        monkeypatch.setattr(kbackup, name, recorder(name, getattr(kbackup, name)))
    sf = SafetyFilter(BASE.replace(backup_escape=True, backup_clearance=0.2))
    backup.warm(sf)
    warmed = {name: set(types) for name, types in seen.items()}
    assert all(len(types) == 1 for types in warmed.values())
    _, info = sf.filter(observation(SCENE_V, SCENE), SCENE_NOMINAL)
    assert info.backup_replaced and info.fallback  # the wide escape ran
    sf.filter(observation((0.0, 0.0), [((0.7, 0.0), (-1.5, 0.0))]), np.array([3.0, 0.0]))
    assert seen == warmed
