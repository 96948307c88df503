"""The wide escape rolled out over 3 s (``backup_escape_horizon = 3.0``) against the default preset's 1.5 s, and
ranked by its 3 s margin only among the first controls clear over 1.5 s (``backup_escape_rank = "near_clear"``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from filter_equality import assert_same_info, rollout
from test_backup_escape import BASE, random_scenes, recorded_searches

from crowd_bench.runner import KEY_NEUTRAL_FILTER
from safety_filter import DEFAULT_PRESET, PRESETS, FilterConfig, SafetyFilter, backup

DT = 0.1
A_MAX, V_MAX = 3.0, 2.0  # the double integrator's box
DEFAULT = PRESETS["Proposed (backup, escape)"]
LONG = DEFAULT.replace(backup_escape_horizon=3.0)
NEAR = LONG.replace(backup_escape_rank="near_clear")

# step 176 of development configuration 20168 (Social-Force obstacles, 20, sigma 0) under the default preset, the
# 16 obstacles in the observation (x, y, vx, vy, radius), rounded: the 18th fallback step in a row; the 1.5 s escape
# still sees a clear rollout (it waits), while every continuation of its control meets the crowd within 3 s
ROBOT = (-2.3731, 0.7292, 0.2895, -0.1694, 0.0, 6.0, 0.38)
CROWD = [
    (-0.6935, 1.1588, -0.2177, 0.1786, 0.4), (1.0757, 2.3419, -0.5477, -1.0066, 0.3),
    (-3.1184, 2.3142, 0.4237, -0.5441, 0.5), (-1.0814, -0.245, 0.0186, 0.0037, 0.5),
    (0.8529, -1.5078, 0.162, -0.0697, 0.3), (0.2581, 0.1082, -0.3092, -0.2283, 0.3),
    (-1.5073, 3.4522, 0.2132, 0.1337, 0.3), (-4.513, 0.4956, 0.0899, -0.0322, 0.4),
    (0.24, 4.4483, -0.1548, -0.0605, 0.4), (1.8053, -0.3106, -0.1187, 0.3108, 0.5),
    (-3.1234, -0.9149, 0.4525, 0.3167, 0.4), (-1.1897, -3.5355, 0.1222, -0.1016, 0.3),
    (-1.9712, -1.9547, 0.4563, 0.3079, 0.4), (-2.5993, 5.2366, 0.0701, -0.0971, 0.4),
    (-0.3263, -1.6223, 0.1474, -0.0528, 0.5), (-1.4356, 1.9871, -0.2298, -0.1136, 0.4),
]
NOMINAL = np.array([1.2653, 4.0496])

# the 9th wide-escape step of development configuration 20235 (Social-Force obstacles, 20, sigma 0) under the 3 s
# escape, the 14 obstacles in the observation, rounded: the 3 s escape's control is not clear over 1.5 s, the
# 1.5 s escape's is not the one of largest 3 s margin among those that are
ROBOT_2 = (-0.4001, -1.8005, -0.8762, -0.885, 0.0, 6.0, 0.38)
CROWD_2 = [
    (-0.2967, 1.8932, -0.1151, -0.2767, 0.3063), (-4.441, 0.7055, 0.034, -0.0573, 0.3063),
    (-0.8138, -0.2232, -0.0896, 0.674, 0.5048), (4.0861, 0.1595, -0.0201, -0.2859, 0.4063),
    (-1.6852, -0.341, 0.2806, -0.2976, 0.3063), (2.9979, 1.2223, 0.0351, -0.4747, 0.4055),
    (-3.4389, -1.0897, -0.1121, -0.2595, 0.3038), (-0.2756, -2.7932, 0.133, 0.1407, 0.302),
    (1.1449, -1.8677, -0.2746, -0.1458, 0.4017), (0.0339, 0.7041, 0.0965, 0.1554, 0.5094),
    (1.2156, 0.8285, -0.2524, 0.3826, 0.4047), (0.689, -0.7323, -0.1017, 0.0384, 0.4049),
    (-2.8926, 1.1312, -0.8154, -0.4575, 0.4094), (-1.4212, -1.7101, 0.455, -0.4044, 0.3044),
]
NOMINAL_2 = np.array([1.108, 4.0954])


def observation(num_samples: int = 4, robot: tuple = ROBOT, crowd: list = CROWD) -> dict[str, np.ndarray]:
    """A scene (the first above by default), every prediction sample at the constant-velocity prediction (sigma 0)."""
    obst = np.array(crowd, dtype=float)
    n = obst.shape[0]
    samples = np.repeat((obst[:, 0:2] + DT * obst[:, 2:4])[:, None], num_samples, axis=1)
    return {"robot": np.array(robot), "obstacles": obst, "obstacle_mask": np.ones(n),
            "prediction_samples": samples, "prediction_weights": np.full((n, num_samples), 1.0 / num_samples)}


def best_continuation(u: np.ndarray, steps: int, robot: tuple = ROBOT, crowd: list = CROWD) -> float:
    """Independent check: the largest, over continuations, of the smallest surface gap [m] over ``steps`` steps.

    The robot executes ``u``, then tracks per axis a target velocity: rest, or full or half speed along 72
    headings; the obstacles move at constant velocity. Plain numpy, no filter code.
    """
    ang = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    target = np.concatenate([np.zeros((1, 2)), V_MAX * unit, 0.5 * V_MAX * unit])
    obst = np.array(crowd, dtype=float)
    reach = obst[:, 4] + robot[6]
    v = np.repeat(np.array(robot[2:4])[None], target.shape[0], axis=0)
    p = np.repeat(np.array(robot[0:2])[None], target.shape[0], axis=0)
    low = np.full(target.shape[0], np.inf)
    for j in range(steps + 1):
        a = np.clip(u, -A_MAX, A_MAX) if j == 0 else np.clip((target - v) / DT, -A_MAX, A_MAX)
        v_next = np.clip(v + DT * a, -V_MAX, V_MAX)
        p, v = p + 0.5 * DT * (v + v_next), v_next
        centers = obst[:, 0:2] + (1 + j) * DT * obst[:, 2:4]
        low = np.minimum(low, (np.linalg.norm(p[:, None] - centers[None], axis=-1) - reach).min(axis=-1))
    return float(low.max())


def test_long_escape_flees_where_the_short_one_waits():
    obs = observation()
    u_short, short = SafetyFilter(DEFAULT).filter(obs, NOMINAL)
    u_long, long = SafetyFilter(LONG).filter(obs, NOMINAL)
    for info in (short, long):  # both on the wide escape: no candidate passes both checks
        assert info.backup_replaced and info.fallback and not info.feasible and info.backup_policy == -1
    assert np.max(np.abs(u_long - u_short)) > 0.5
    assert best_continuation(u_short, 15) > 0.0  # clear over the layer's 1.5 s ...
    assert best_continuation(u_short, 30) < 0.0  # ... but every continuation meets the crowd within 3 s
    assert best_continuation(u_long, 30) > 0.0  # the 3 s escape's control keeps clear over 3 s
    assert long.backup_margin > 0.0
    assert long.backup_margin <= best_continuation(u_long, 30) + 1e-9  # its margin is not optimistic


def test_near_clear_keeps_the_near_clearance_the_long_escape_gives_up():
    """At a step where the 3 s escape's control is not clear over 1.5 s, the near-clear rank executes another, which
    an own rollout confirms clear over 1.5 s, and not the 1.5 s escape's (a smaller 3 s margin)."""
    obs = observation(robot=ROBOT_2, crowd=CROWD_2)
    done = {name: SafetyFilter(cfg).filter(obs, NOMINAL_2) for name, cfg in
            (("short", DEFAULT), ("long", LONG), ("near", NEAR))}
    for _, info in done.values():  # all on the wide escape
        assert info.backup_replaced and info.fallback and not info.feasible and info.backup_policy == -1
    (u_short, _), (u_long, long), (u_near, near) = done["short"], done["long"], done["near"]
    assert np.max(np.abs(u_near - u_long)) > 0.5 and np.max(np.abs(u_near - u_short)) > 0.5
    assert best_continuation(u_near, 15, ROBOT_2, CROWD_2) > 0.0  # clear over 1.5 s by the own rollout
    assert near.backup_margin <= long.backup_margin  # the 3 s margin, the largest only among the near-clear ones
    assert near.backup_margin <= best_continuation(u_near, 30, ROBOT_2, CROWD_2) + 1e-9  # not optimistic


def test_near_clear_takes_the_long_escape_where_it_is_clear_over_the_near_horizon():
    obs = observation()
    u_long, long = SafetyFilter(LONG).filter(obs, NOMINAL)
    u_near, near = SafetyFilter(NEAR).filter(obs, NOMINAL)
    np.testing.assert_array_equal(u_near, u_long)
    assert near.backup_margin == long.backup_margin > 0.0


def test_near_clear_without_a_near_clear_control_is_the_near_escape():
    """Where no first control is clear over 1.5 s, the near-clear rank executes the 1.5 s escape's control and reports
    its margin (the ranking over the near horizon), on every such search of random closing crowds."""
    cfg = BASE.replace(backup_escape=True, backup_escape_horizon=3.0, backup_escape_rank="near_clear")
    sf = SafetyFilter(cfg)
    settings = backup.settings_of(sf)
    short = dataclasses.replace(settings, escape_rank="margin", escape_steps=0)
    none = some = 0
    for args in recorded_searches(sf, random_scenes(8, 40, 2.0)):
        inputs = backup.search_inputs(sf, settings, *args, compiled=True)
        cand, flee = backup.escape_controls(sf.dynamics, settings, inputs)
        near = backup.horizon_reference(sf.dynamics, inputs.crowd, cand[None], settings, extra=flee)[0].max(axis=-1)
        got, want = backup.wide_escape(sf, settings, inputs), backup.wide_escape(sf, short, inputs)
        if not np.any(near > 0.0):
            none += 1
            np.testing.assert_array_equal(got.u, want.u)
            assert got.margin == want.margin <= 0.0
        else:  # the executed control is clear over the near horizon
            some += 1
            assert near[int(np.flatnonzero(np.all(cand == got.u, axis=1))[0])] > 0.0
    assert none >= 3 and some >= 3


@pytest.mark.parametrize("config", [LONG, NEAR], ids=["long", "near_clear"])
def test_long_escape_changes_only_the_escape_steps(config):
    """Along seeded rollouts of the default preset, the 3 s escape (ranked either way) executes the same control and
    reports the same fields on every step on which the wide escape does not run (a candidate passes both checks, or
    the engine's control does); the escape horizon and its rank touch nothing else."""
    long = SafetyFilter(config)
    escapes = 0
    for seed in (3, 11):
        long.reset()
        for obs, u, info in rollout(SafetyFilter(DEFAULT), seed, 200, num_obstacles=20, noise_std=0.05):
            u_long, info_long = long.filter(obs, info.u_nominal)
            if info.backup_replaced and not info.feasible:
                escapes += 1
                assert info_long.backup_replaced and not info_long.feasible
                continue
            np.testing.assert_array_equal(u_long, u)
            assert_same_info(info_long, info)
    assert escapes > 0


@pytest.mark.parametrize("value", [-0.1, 10.5, float("nan")])
def test_bad_escape_horizon_names_the_field(value):
    with pytest.raises(ValueError, match="FilterConfig.backup_escape_horizon "):
        DEFAULT.replace(backup_escape_horizon=value)


@pytest.mark.parametrize(("overrides", "needed"), [
    ({"backup_escape_rank": "near"}, "choose one of"),
    ({"backup_escape_rank": 1}, "choose one of"),
    ({"backup_escape_rank": "near_clear"}, "backup_escape_horizon above backup_horizon"),
    ({"backup_escape_rank": "near_clear", "backup_escape_horizon": 1.5}, "backup_escape_horizon above backup_horizon"),
    ({"backup_escape_rank": "near_clear", "backup_escape_horizon": 3.0, "backup_horizon": 3.5},
     "backup_escape_horizon above backup_horizon"),
    ({"backup_escape_rank": "near_clear", "backup_escape_horizon": 3.0, "backup_escape": False},
     "use backup_escape=True"),
])
def test_bad_escape_rank_names_the_field(overrides, needed):
    with pytest.raises(ValueError, match="FilterConfig.backup_escape_rank ") as err:
        DEFAULT.replace(**overrides)
    assert needed in str(err.value)


def test_escape_rank_off_by_default_and_key_neutral():
    assert FilterConfig().backup_escape_rank == KEY_NEUTRAL_FILTER["backup_escape_rank"] == "margin"
    # only the default ranks near-clear first; every earlier preset keeps the margin rank
    assert {name for name, cfg in PRESETS.items() if cfg.backup_escape_rank != "margin"} == {DEFAULT_PRESET}
    assert DEFAULT_PRESET == "Proposed (backup, near-clear escape)"
    assert backup.settings_of(SafetyFilter(DEFAULT)).near_steps == 0
    assert backup.settings_of(SafetyFilter(NEAR)).near_steps == 15  # the layer's 1.5 s at dt 0.1 s
    assert NEAR.describe(DEFAULT) == "backup: backup_escape_horizon=3.0, backup_escape_rank=near_clear"

