"""Seeded synthetic ``CrowdNav-CVaR-v0``-style observations, for tests and benchmarks without the env."""

from __future__ import annotations

import numpy as np


def random_observation(
    rng: np.random.Generator,
    num_obstacles: int = 20,
    num_in_range: int | None = None,
    num_samples: int = 20,
    sigma: float = 0.05,
    dt: float = 0.1,
    robot_radius: float = 0.38,
    min_distance: float = 0.5,
    sensor_range: float = 5.0,
    max_obstacle_speed: float = 1.2,
    robot_speed: float = 1.0,
    horizon: int = 5,
) -> dict[str, np.ndarray]:
    """An observation dict with ``num_in_range`` obstacles within ``sensor_range`` of the robot.

    Obstacles are placed uniformly over the annulus from ``R_safe + min_distance`` to
    ``sensor_range`` [m] around the robot (centre to centre; a surface gap of at least
    ``min_distance``), with speeds up to ``max_obstacle_speed`` [m/s] and radii in {0.3, 0.4, 0.5} m; the
    samples are the constant-velocity prediction plus Gaussian noise truncated at 3 sigma.
    """
    n_in = num_obstacles if num_in_range is None else num_in_range
    heading = rng.uniform(-np.pi, np.pi)
    v_robot = robot_speed * rng.uniform(0.3, 1.0) * np.array([np.cos(heading), np.sin(heading)])
    p_robot = rng.uniform(-2.0, 2.0, size=2)
    goal = p_robot + 6.0 * np.array([np.cos(heading), np.sin(heading)])
    robot = np.concatenate([p_robot, v_robot, goal, [robot_radius]]).astype(np.float32)
    obstacles = np.zeros((num_obstacles, 5))
    mask = np.zeros(num_obstacles, dtype=np.int8)
    rad = rng.choice([0.3, 0.4, 0.5], size=n_in)
    d_min = robot_radius + rad + min_distance
    # uniform over the annulus area between d_min and the sensor range
    dist = np.sqrt(rng.uniform(d_min**2, (sensor_range * 0.99) ** 2))
    ang = rng.uniform(-np.pi, np.pi, size=n_in)
    pos = p_robot + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    speed = rng.uniform(0.0, max_obstacle_speed, size=n_in)
    vang = rng.uniform(-np.pi, np.pi, size=n_in)
    vel = speed[:, None] * np.stack([np.cos(vang), np.sin(vang)], axis=1)
    obstacles[:n_in] = np.column_stack([pos, vel, rad])
    mask[:n_in] = 1
    noise = np.clip(rng.normal(0.0, 1.0, size=(num_obstacles, num_samples, 2)), -3.0, 3.0) * sigma
    mean_next = obstacles[:, 0:2] + dt * obstacles[:, 2:4]
    samples = mean_next[:, None, :] + noise
    samples[n_in:] = 0.0
    weights = np.full((num_obstacles, num_samples), 1.0 / num_samples)
    steps = np.arange(1, horizon + 1)[None, :, None] * dt
    predicted = obstacles[:, None, 0:2] + steps * obstacles[:, None, 2:4]
    predicted[n_in:] = 0.0
    return {
        "robot": robot,
        "obstacles": obstacles.astype(np.float32),
        "obstacle_mask": mask,
        "prediction_samples": samples.astype(np.float32),
        "prediction_weights": weights.astype(np.float32),
        "predicted_positions": predicted.astype(np.float32),
    }


def go_to_goal(
    observation: dict[str, np.ndarray], k_v: float = 0.5, k_a: float = 2.5, v_max: float = 2.0
) -> np.ndarray:
    """Proportional go-to-goal acceleration (as the authors' nominal controller), shape (2,).

    One row of :func:`go_to_goal_batch` (the same arithmetic).
    """
    return go_to_goal_batch(np.asarray(observation["robot"], dtype=float)[None], k_v, k_a, v_max)[0]


def go_to_goal_batch(robot: np.ndarray, k_v: float = 0.5, k_a: float = 2.5, v_max: float = 2.0) -> np.ndarray:
    """:func:`go_to_goal` of every row of ``robot`` (B, 7) (a vector env's ``observation["robot"]``), shape (B, 2).

    ``v_des = k_v (goal - p)``, its norm clipped to ``v_max sqrt(2)`` [m/s]; the acceleration ``k_a (v_des - v)``
    [m/s^2], unclipped.
    """
    r = np.asarray(robot, dtype=float)
    v_des = k_v * (r[:, 4:6] - r[:, 0:2])
    speed = np.sqrt(v_des[:, 0] * v_des[:, 0] + v_des[:, 1] * v_des[:, 1])
    limit = v_max * np.sqrt(2)
    fast = speed > limit
    if fast.any():
        v_des[fast] *= (limit / speed[fast])[:, None]
    return k_a * (v_des - r[:, 2:4])


def random_problem(
    rng: np.random.Generator,
    num_obstacles: int = 5,
    num_samples: int = 20,
    rhs_scale: float = 0.3,
    bound: float = 3.0,
    uniform_weights: bool = True,
):
    """A random :class:`~safety_filter.problem.LinearizedProblem` in the style of a crowd step.

    Obstacle ``i`` pushes along a direction within +-90 degrees of +x (gradients ``-s_i d_i`` plus
    noise), offsets ``a_ij`` around 1..5, right-hand sides ``c_i ~ U(0, rhs_scale)`` (large values
    make it infeasible) and a nominal control near (2.5, 0); the box is ``[-bound, bound]^2``.
    """
    from .problem import LinearizedProblem

    n, L = num_obstacles, num_samples
    th = rng.uniform(-np.pi / 2, np.pi / 2, n)
    direction = np.stack([np.cos(th), np.sin(th)], axis=1)
    s = rng.uniform(0.5, 2.0, n)
    g = -s[:, None, None] * direction[:, None, :] + 0.3 * rng.normal(size=(n, L, 2))
    a = np.maximum(rng.uniform(1.0, 5.0, (n, 1)) + 0.5 * rng.normal(size=(n, L)), 0.5)
    if uniform_weights:
        w = np.full((n, L), 1.0 / L)
    else:
        w = rng.uniform(0.0, 1.0, (n, L)) ** 2
        w /= w.sum(axis=1, keepdims=True)
    return LinearizedProblem(
        u_nominal=np.array([2.5, 0.0]) + rng.normal(size=2),
        lower=np.full(2, -bound),
        upper=np.full(2, bound),
        a=a,
        g=g,
        weights=w,
        c=rng.uniform(0.0, rhs_scale, n),
    )
