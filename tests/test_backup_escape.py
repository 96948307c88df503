"""The backup layer's wider escape search (``backup_escape``, safety_filter.backup.wide_escape)."""

from __future__ import annotations

import numpy as np
import pytest

from safety_filter import PRESETS, SafetyFilter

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
    for name, cfg in PRESETS.items():
        assert cfg.backup_escape == (name in ("Proposed (backup, escape)", "Proposed (dense)"))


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
