"""Compiled (numba) loops of the simulation: crowd, robot, outcome, predictions and observation rows.

Every kernel computes the same floating-point expressions, in the same order, as the numpy code it replaced
(``tests/crowd_reference.py`` keeps that code; the tests compare bit for bit): no sum is reassociated, no
product fused, and ``numpy.minimum`` / ``numpy.maximum`` keep their NaN rule (:func:`_minimum`, :func:`_maximum`).
The pair kernels visit every unordered pair of agents of a scene once (the pair terms are symmetric) and then
sum the terms of agent i over j = 0, 1, ... in that order, the order of the numpy sum they replaced. The
exponentials of the social force are taken by ``numpy.exp`` between :func:`force_exponents` and the kernels
that use them, so they are numpy's on every machine (the cosines and sines of the velocity noise likewise).
Shapes: positions (B, M, 2) [m], radii (B, M) [m], pairs (B, M (M - 1) / 2) in the order (0, 1), (0, 2), ...,
(1, 2), ...

Compiled on first use and cached on disk (``cache=True``); a process that compiles (rather than loads) one
says so once, in one line on stderr (:data:`COMPILE_NOTICE`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowd_gym import compile_notice

COMPILE_NOTICE = ("crowd_gym: compiling the simulation's numba kernels (once, then cached on disk; seconds on an "
                  "empty cache)")
"""The one line written to stderr, once per process, when an env kernel is compiled rather than loaded."""
compile_notice.install(__name__, COMPILE_NOTICE)

MIN_DISTANCE = 1e-9  # m: distances are floored at this before dividing by them


@numba.njit(cache=True)
def _weighted_offsets(w: np.ndarray, pos: np.ndarray, b: int, i: int, m: int) -> tuple[float, float]:
    """``sum_j w[j, i] (p_i - p_j)`` over the first ``m`` agents of scene ``b``, summed in the order j = 0..m-1.

    ``w`` is symmetric: its row i is read (the same numbers as its column, contiguous).
    """
    sx = w[i, 0] * (pos[b, i, 0] - pos[b, 0, 0])
    sy = w[i, 0] * (pos[b, i, 1] - pos[b, 0, 1])
    for j in range(1, m):
        sx += w[i, j] * (pos[b, i, 0] - pos[b, j, 0])
        sy += w[i, j] * (pos[b, i, 1] - pos[b, j, 1])
    return sx, sy


@numba.njit(cache=True)
def _floored(dist: float) -> float:
    """``numpy.maximum(dist, MIN_DISTANCE)`` for one value (NaN stays NaN)."""
    return dist if dist >= MIN_DISTANCE or dist != dist else MIN_DISTANCE


@numba.njit(cache=True)
def _minimum(a: float, b: float) -> float:
    """``numpy.minimum(a, b)`` for two values (NaN propagates; ``b`` when they compare equal)."""
    return a if a < b or a != a else b


@numba.njit(cache=True)
def _maximum(a: float, b: float) -> float:
    """``numpy.maximum(a, b)`` for two values (NaN propagates; ``b`` when they compare equal)."""
    return a if a > b or a != a else b


@numba.njit(cache=True)
def force_exponents(pos: np.ndarray, radii: np.ndarray, force_range: float, dist: np.ndarray,
                    exponent: np.ndarray) -> None:
    """Pair distances ``dist`` (B, P) [m] and social-force exponents (r_i + r_j - d_ij) / B ``exponent`` (B, P)."""
    m = radii.shape[1]
    for b in range(radii.shape[0]):
        q = 0
        for i in range(m):
            for j in range(i + 1, m):
                dx = pos[b, i, 0] - pos[b, j, 0]
                dy = pos[b, i, 1] - pos[b, j, 1]
                d = math.sqrt(dx * dx + dy * dy)
                dist[b, q] = d
                exponent[b, q] = (radii[b, j] + radii[b, i] - d) / force_range
                q += 1


@numba.njit(cache=True)
def _force_weights(dist: np.ndarray, expo: np.ndarray, strength: float, w: np.ndarray, b: int, m: int) -> None:
    """Pair weights A exp(.) / d_ij of scene ``b`` into the symmetric ``w`` (M, M) (its diagonal stays zero)."""
    q = 0
    for i in range(m):
        for j in range(i + 1, m):
            weight = strength * expo[b, q] / _floored(dist[b, q])
            w[i, j] = weight
            w[j, i] = weight
            q += 1


@numba.njit(cache=True)
def force_sums(pos: np.ndarray, dist: np.ndarray, expo: np.ndarray, strength: float, w: np.ndarray,
               out: np.ndarray) -> None:
    """Social force ``out`` (B, M, 2) [m/s^2]: sum over j of A exp(.) / d_ij (p_i - p_j), from ``exp`` of the exponents.

    ``w`` (M, M) is scratch space with a zero diagonal.
    """
    m = pos.shape[1]
    for b in range(pos.shape[0]):
        _force_weights(dist, expo, strength, w, b, m)
        for i in range(m):
            sx, sy = _weighted_offsets(w, pos, b, i, m)
            out[b, i, 0] = sx
            out[b, i, 1] = sy


@numba.njit(cache=True)
def sfm_command(pos: np.ndarray, dist: np.ndarray, expo: np.ndarray, strength: float, w: np.ndarray,
                goals: np.ndarray, max_speeds: np.ndarray, vel: np.ndarray, relaxation: float, dt: float,
                out: np.ndarray) -> None:
    """The Social Force Model's commanded velocities ``out`` (B, N, 2) [m/s] of the first N of the M agents ``pos``.

    ``v + dt ((v_pref - v) / relaxation + F)`` with the social force F of :func:`force_sums` and the preferred
    velocity of :func:`crowd_gym.crowd.preferred_velocity` (towards ``goals`` (B, N, 2) at ``max_speeds`` (B, N),
    slowing within 1 m), each the same expression as there; ``vel`` (B, N, 2) [m/s].
    """
    m = pos.shape[1]
    n = goals.shape[1]
    for b in range(pos.shape[0]):
        _force_weights(dist, expo, strength, w, b, m)
        for i in range(n):
            fx, fy = _weighted_offsets(w, pos, b, i, m)
            ox = goals[b, i, 0] - pos[b, i, 0]
            oy = goals[b, i, 1] - pos[b, i, 1]
            d = math.sqrt(ox * ox + oy * oy)
            scale = max_speeds[b, i] * _minimum(d, 1.0) / _maximum(d, MIN_DISTANCE)
            vx, vy = vel[b, i, 0], vel[b, i, 1]
            out[b, i, 0] = vx + dt * ((ox * scale - vx) / relaxation + fx)
            out[b, i, 1] = vy + dt * ((oy * scale - vy) / relaxation + fy)


@numba.njit(cache=True)
def _separate_scene(pos: np.ndarray, radii: np.ndarray, b: int, push: np.ndarray, out: np.ndarray) -> bool:
    """The contact pass of scene ``b`` (:func:`separate`) from ``pos`` into ``out``; whether a pair touched."""
    n = radii.shape[1]
    touching = False
    for i in range(n):
        for j in range(i + 1, n):
            dx = pos[b, i, 0] - pos[b, j, 0]
            dy = pos[b, i, 1] - pos[b, j, 1]
            d = math.sqrt(dx * dx + dy * dy)
            overlap = radii[b, j] + radii[b, i] - d
            p = 0.0
            if overlap > 0:
                p = 0.5 * overlap / _floored(d)
                touching = True
            push[i, j] = p
            push[j, i] = p
    if not touching:
        for i in range(n):
            out[b, i, 0] = pos[b, i, 0]
            out[b, i, 1] = pos[b, i, 1]
        return False
    for i in range(n):
        sx, sy = _weighted_offsets(push, pos, b, i, n)
        out[b, i, 0] = pos[b, i, 0] + sx
        out[b, i, 1] = pos[b, i, 1] + sy
    return True


@numba.njit(cache=True)
def separate(pos: np.ndarray, radii: np.ndarray, push: np.ndarray, out: np.ndarray) -> bool:
    """One symmetric contact-resolution pass from ``pos`` into ``out`` (B, N, 2); returns whether any pair touched.

    In a scene with an overlapping pair, agent i moves by sum over j of 0.5 overlap_ij / d_ij (p_i - p_j)
    over its overlapping partners j; a scene without one is copied unchanged. ``push`` (N, N) is scratch
    space with a zero diagonal.
    """
    moved = False
    for b in range(radii.shape[0]):
        moved |= _separate_scene(pos, radii, b, push, out)
    return moved


@numba.njit(cache=True)
def _capped(vx: float, vy: float, limit: float, norm: bool) -> tuple[float, float]:
    """One velocity [m/s] within ``limit``: per axis, or scaled down to it in norm (``numpy.where`` of the two)."""
    if not norm:
        return _minimum(_maximum(vx, -limit), limit), _minimum(_maximum(vy, -limit), limit)
    speed = math.sqrt(vx * vx + vy * vy)
    if speed > limit:
        f = limit / _maximum(speed, 1e-12)
        return vx * f, vy * f
    return vx, vy


NO_NOISE, POSITION_NOISE, VELOCITY_NOISE = 0, 1, 2


@numba.njit(cache=True)
def move(pos: np.ndarray, commanded: np.ndarray, max_speeds: np.ndarray, radii: np.ndarray, goals: np.ndarray,
         noise_kind: int, noise: np.ndarray, cos_r: np.ndarray, sin_r: np.ndarray, quiet2: np.ndarray, dt: float,
         speed_norm: bool, resolve: bool, outer: bool, bound: float, turn2: float, push: np.ndarray,
         moved: np.ndarray, out_pos: np.ndarray, out_vel: np.ndarray, turned: np.ndarray) -> bool:
    """The crowd one step later (:func:`crowd_gym.crowd.move`, each expression as its numpy code had it).

    Velocities ``out_vel`` = the capped ``commanded`` (B, N, 2) (with ``noise_kind`` VELOCITY_NOISE: rotated by
    the angle of ``cos_r``, ``sin_r`` (B, N), plus ``noise`` (B, N, 2), capped again, except where the squared
    distance to the goal is below ``quiet2`` (B, N)); positions ``moved`` = p + dt v (+ ``noise`` with
    POSITION_NOISE), the contact pass if ``resolve``, then ``out_pos`` within +-``bound`` (``outer``) or within
    the walls at ``bound`` less a radius, where ``turned`` (B, N) marks the obstacles within sqrt(``turn2``) of
    their goal (not with ``outer``). Returns whether any turned. ``push`` (N, N) is scratch with a zero diagonal.
    """
    n = radii.shape[1]
    any_turned = False
    for b in range(radii.shape[0]):
        for i in range(n):
            limit = max_speeds[b, i]
            vx, vy = _capped(commanded[b, i, 0], commanded[b, i, 1], limit, speed_norm)
            if noise_kind == VELOCITY_NOISE:
                gx = goals[b, i, 0] - pos[b, i, 0]
                gy = goals[b, i, 1] - pos[b, i, 1]
                if not gx * gx + gy * gy < quiet2[b, i]:
                    c, s = cos_r[b, i], sin_r[b, i]
                    vx, vy = c * vx - s * vy + noise[b, i, 0], s * vx + c * vy + noise[b, i, 1]
                vx, vy = _capped(vx, vy, limit, speed_norm)
            out_vel[b, i, 0] = vx
            out_vel[b, i, 1] = vy
            mx = pos[b, i, 0] + dt * vx
            my = pos[b, i, 1] + dt * vy
            if noise_kind == POSITION_NOISE:
                mx += noise[b, i, 0]
                my += noise[b, i, 1]
            moved[b, i, 0] = mx
            moved[b, i, 1] = my
        if resolve:
            _separate_scene(moved, radii, b, push, out_pos)
        else:
            for i in range(n):
                out_pos[b, i, 0] = moved[b, i, 0]
                out_pos[b, i, 1] = moved[b, i, 1]
        for i in range(n):
            wall = bound if outer else bound - radii[b, i]
            for k in range(2):
                out_pos[b, i, k] = _minimum(_maximum(out_pos[b, i, k], -wall), wall)
            if not outer:
                gx = goals[b, i, 0] - out_pos[b, i, 0]
                gy = goals[b, i, 1] - out_pos[b, i, 1]
                turned[b, i] = gx * gx + gy * gy < turn2
                any_turned |= turned[b, i]
    return any_turned


@numba.njit(cache=True)
def predict(pos: np.ndarray, vel: np.ndarray, offsets: np.ndarray, dt: float, times: np.ndarray, scale: np.ndarray,
            samples: np.ndarray, horizon: np.ndarray) -> None:
    """Samples ``samples`` (K, L, 2) = (p + dt v) + offsets and horizon means ``horizon`` (K, H, 2) = p + t_h v.

    Each value is stored in the outputs' dtype (float32 outputs round it as ``astype`` does) and then multiplied
    by its row's ``scale``: ones keep it, the observation's mask zeroes unobserved rows as a float32 product.

    Args:
        pos: (K, 2) positions [m].
        vel: (K, 2) velocities [m/s].
        offsets: (K, L, 2) sample offsets [m].
        dt: step [s].
        times: (H,) look-ahead times [s].
        scale: (K,) factor of each row, in the outputs' dtype.
        samples: (K, L, 2) output.
        horizon: (K, H, 2) output.
    """
    for k in range(pos.shape[0]):
        cx = pos[k, 0] + dt * vel[k, 0]
        cy = pos[k, 1] + dt * vel[k, 1]
        f = scale[k]
        for j in range(offsets.shape[1]):
            samples[k, j, 0] = offsets[k, j, 0] + cx
            samples[k, j, 1] = offsets[k, j, 1] + cy
            samples[k, j, 0] *= f
            samples[k, j, 1] *= f
        for h in range(times.shape[0]):
            horizon[k, h, 0] = pos[k, 0] + times[h] * vel[k, 0]
            horizon[k, h, 1] = pos[k, 1] + times[h] * vel[k, 1]
            horizon[k, h, 0] *= f
            horizon[k, h, 1] *= f


@numba.njit(cache=True)
def scaled_rows(values: np.ndarray, scale: np.ndarray, out: np.ndarray) -> None:
    """``out`` (K, M) = ``values`` (K, M) stored in ``out``'s dtype, times its row's ``scale`` (K,) in that dtype."""
    for k in range(values.shape[0]):
        f = scale[k]
        for j in range(values.shape[1]):
            out[k, j] = values[k, j]
            out[k, j] *= f


@numba.njit(cache=True)
def place(starts: np.ndarray, goals: np.ndarray, radii: np.ndarray, count: int, r: float, clearance: float,
          sx: float, sy: float, gx: float, gy: float) -> bool:
    """Write a candidate start (sx, sy) and goal (gx, gy) [m] at row ``count``; whether it is clear of the others.

    Clear: its centre distances to the first ``count`` placed ``starts`` and ``goals`` (M, 2) [m] are all strictly
    greater than ``radii[j] + r + clearance`` (the obstacle's radius ``r`` [m]).
    """
    starts[count, 0], starts[count, 1] = sx, sy
    goals[count, 0], goals[count, 1] = gx, gy
    for j in range(count):
        need = radii[j] + r + clearance
        dx, dy = starts[j, 0] - sx, starts[j, 1] - sy
        if not math.sqrt(dx * dx + dy * dy) > need:
            return False
        dx, dy = goals[j, 0] - gx, goals[j, 1] - gy
        if not math.sqrt(dx * dx + dy * dy) > need:
            return False
    return True


@numba.njit(cache=True)
def outcome(robot: np.ndarray, old_robot: np.ndarray, goal: np.ndarray, positions: np.ndarray, radii: np.ndarray,
            steps: np.ndarray, path_length: np.ndarray, goal_distance: np.ndarray, min_separation: np.ndarray,
            constants: np.ndarray, max_steps: int, dist2: np.ndarray, values: np.ndarray, flags: np.ndarray) -> None:
    """One step's episode statistics, flags, reward terms and cost (:func:`crowd_gym.simulation.step`).

    Args:
        robot: (B, >=2) robot states after the step [m].
        old_robot: (B, >=2) robot states (positions) before it [m].
        goal: (B, 2) robot goals [m].
        positions: (B, N, 2) obstacle positions after the step [m].
        radii: (B, N) obstacle radii [m].
        steps: (B,) steps taken so far (this one included).
        path_length: (B,) path lengths before the step [m].
        goal_distance: (B,) goal distances before the step [m].
        min_separation: (B,) smallest surface gaps before the step [m].
        constants: robot radius, goal tolerance, terminate on collision (1/0), success reward, collision
            penalty, discomfort distance, discomfort factor, dt, progress factor, near-contact cost (1/0), cost
            distance (:attr:`crowd_gym.simulation.SimParams.outcome_constants`).
        max_steps: the step limit.
        dist2: (B, N) output, squared robot-obstacle centre distances [m^2].
        values: (9, B) output rows: path length, goal distance, min separation, reward, the reward terms success,
            collision, discomfort and progress, cost.
        flags: (4, B) bool output rows: collision, success, terminated, timeout.
    """
    robot_radius, tolerance, stop_on_collision = constants[0], constants[1], constants[2] != 0.0
    success_reward, collision_penalty, comfort, comfort_factor = constants[3], constants[4], constants[5], constants[6]
    dt, progress_factor, near_contact, cost_distance = constants[7], constants[8], constants[9] != 0.0, constants[10]
    n = radii.shape[1]
    for b in range(radii.shape[0]):
        dx = robot[b, 0] - old_robot[b, 0]
        dy = robot[b, 1] - old_robot[b, 1]
        values[0, b] = path_length[b] + math.sqrt(dx * dx + dy * dy)
        gap = math.inf
        near = 0
        for i in range(n):
            dx = positions[b, i, 0] - robot[b, 0]
            dy = positions[b, i, 1] - robot[b, 1]
            d2 = dx * dx + dy * dy
            dist2[b, i] = d2
            g = math.sqrt(d2) - radii[b, i] - robot_radius
            gap = _minimum(gap, g) if i else g
            near += g < cost_distance
        gx = goal[b, 0] - robot[b, 0]
        gy = goal[b, 1] - robot[b, 1]
        distance = math.sqrt(gx * gx + gy * gy)
        values[1, b] = distance
        values[2, b] = _minimum(min_separation[b], gap)
        collision = gap < 0.0
        success = distance < tolerance and not collision
        terminated = (collision or success) if stop_on_collision else success
        flags[0, b], flags[1, b], flags[2, b] = collision, success, terminated
        flags[3, b] = steps[b] >= max_steps and not terminated
        terms_success = success_reward if success else 0.0
        terms_collision = collision_penalty if collision else 0.0
        terms_comfort = (gap - comfort) * comfort_factor * dt if gap >= 0.0 and gap < comfort else 0.0
        terms_progress = progress_factor * (goal_distance[b] - distance)
        values[3, b] = terms_success + terms_collision + terms_comfort + terms_progress
        values[4, b], values[5, b], values[6, b], values[7, b] = terms_success, terms_collision, terms_comfort, \
            terms_progress
        values[8, b] = float(near) if near_contact else (1.0 if collision else 0.0)


@numba.njit(cache=True)
def observation_rows(positions: np.ndarray, velocities: np.ndarray, radii: np.ndarray, scale: np.ndarray,
                     robot: np.ndarray, goal: np.ndarray, robot_radius: float, weights: np.ndarray,
                     obstacles: np.ndarray, robot_row: np.ndarray, weights32: np.ndarray) -> None:
    """The observation's float32 rows of B scenes (:func:`crowd_gym.simulation.masked_observation`).

    ``obstacles`` (B, N, 5) = [p, v, r] stored as float32 times ``scale`` (B, N) float32 (the mask); ``robot_row``
    (B, 7) = [robot state (B, 4), goal (B, 2), radius] as float32; ``weights32`` (B, N, L) = ``weights`` as float32.
    """
    for b in range(radii.shape[0]):
        for i in range(radii.shape[1]):
            f = scale[b, i]
            for k in range(2):
                obstacles[b, i, k] = positions[b, i, k]
                obstacles[b, i, 2 + k] = velocities[b, i, k]
            obstacles[b, i, 4] = radii[b, i]
            for k in range(5):
                obstacles[b, i, k] *= f
            for j in range(weights.shape[2]):
                weights32[b, i, j] = weights[b, i, j]
        for k in range(4):
            robot_row[b, k] = robot[b, k]
        robot_row[b, 4] = goal[b, 0]
        robot_row[b, 5] = goal[b, 1]
        robot_row[b, 6] = robot_radius


@numba.njit(cache=True)
def robot_step(state: np.ndarray, action: np.ndarray, double_integrator: bool, limit: float, max_speed: float,
               dt: float, out: np.ndarray) -> None:
    """Next robot states ``out`` (B, 4) from ``state`` (B, 4) [m, m/s] and ``action`` (B, 2) (:mod:`crowd_gym.robot`).

    The action is clipped to +-``limit``; the double integrator's v' = clip(v + dt a, +-``max_speed``) and
    p' = p + (0.5 dt) (v + v'); the holonomic robot's p' = p + dt u and v' = u.
    """
    for b in range(state.shape[0]):
        for k in range(2):
            u = _minimum(_maximum(action[b, k], -limit), limit)
            if double_integrator:
                v = state[b, 2 + k]
                v_next = _minimum(_maximum(v + dt * u, -max_speed), max_speed)
                out[b, k] = state[b, k] + 0.5 * dt * (v + v_next)
                out[b, 2 + k] = v_next
            else:
                out[b, k] = state[b, k] + dt * u
                out[b, 2 + k] = u
