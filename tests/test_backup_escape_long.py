"""The wide escape rolled out over 3 s (``backup_escape_horizon = 3.0``) against the default preset's 1.5 s."""

from __future__ import annotations

import numpy as np
import pytest
from filter_equality import assert_same_info, rollout

from safety_filter import PRESETS, SafetyFilter

DT = 0.1
A_MAX, V_MAX = 3.0, 2.0  # the double integrator's box
DEFAULT = PRESETS["Proposed (backup, escape)"]
LONG = DEFAULT.replace(backup_escape_horizon=3.0)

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


def observation(num_samples: int = 4) -> dict[str, np.ndarray]:
    """The scene above, every prediction sample at the constant-velocity prediction (sigma 0)."""
    obst = np.array(CROWD, dtype=float)
    n = obst.shape[0]
    samples = np.repeat((obst[:, 0:2] + DT * obst[:, 2:4])[:, None], num_samples, axis=1)
    return {"robot": np.array(ROBOT), "obstacles": obst, "obstacle_mask": np.ones(n),
            "prediction_samples": samples, "prediction_weights": np.full((n, num_samples), 1.0 / num_samples)}


def best_continuation(u: np.ndarray, steps: int) -> float:
    """Independent check: the largest, over continuations, of the smallest surface gap [m] over ``steps`` steps.

    The robot executes ``u``, then tracks per axis a target velocity: rest, or full or half speed along 72
    headings; the obstacles move at constant velocity. Plain numpy, no filter code.
    """
    ang = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    target = np.concatenate([np.zeros((1, 2)), V_MAX * unit, 0.5 * V_MAX * unit])
    obst = np.array(CROWD, dtype=float)
    reach = obst[:, 4] + ROBOT[6]
    v = np.repeat(np.array(ROBOT[2:4])[None], target.shape[0], axis=0)
    p = np.repeat(np.array(ROBOT[0:2])[None], target.shape[0], axis=0)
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


def test_long_escape_changes_only_the_escape_steps():
    """Along seeded rollouts of the default preset, the 3 s escape executes the same control and reports the same
    fields on every step on which the wide escape does not run (a candidate passes both checks, or the engine's
    control does); the escape horizon touches nothing else."""
    long = SafetyFilter(LONG)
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

