"""Compiled (numba) loops of the crowd: the pair passes (social forces, contact resolution) and the predictions.

Each kernel visits every unordered pair of agents of a scene once (the pair terms are symmetric) and then
sums the terms of agent i over j = 0, 1, ... in that order, the order of the numpy sum it replaced, so that
every sum is the same floating-point sum as before (tested bit for bit against that numpy reference). The
exponentials of the social force are taken by ``numpy.exp`` between the two social-force kernels, so they
are numpy's on every machine. Shapes: positions (B, M, 2) [m], radii (B, M) [m], pairs (B, M (M - 1) / 2)
in the order (0, 1), (0, 2), ..., (1, 2), ...

:func:`predict` writes the constant-velocity samples and horizon means with the same sums as the numpy
code it replaced. Compiled on first use and cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

MIN_DISTANCE = 1e-9  # m: distances are floored at this before dividing by them


@numba.njit(cache=True)
def _weighted_offsets(w: np.ndarray, pos: np.ndarray, b: int, i: int, m: int) -> tuple[float, float]:
    """``sum_j w[j, i] (p_i - p_j)`` over the first ``m`` agents of scene ``b``, summed in the order j = 0..m-1."""
    sx = w[0, i] * (pos[b, i, 0] - pos[b, 0, 0])
    sy = w[0, i] * (pos[b, i, 1] - pos[b, 0, 1])
    for j in range(1, m):
        sx += w[j, i] * (pos[b, i, 0] - pos[b, j, 0])
        sy += w[j, i] * (pos[b, i, 1] - pos[b, j, 1])
    return sx, sy


@numba.njit(cache=True)
def _floored(dist: float) -> float:
    """``numpy.maximum(dist, MIN_DISTANCE)`` for one value (NaN stays NaN)."""
    return dist if dist >= MIN_DISTANCE or dist != dist else MIN_DISTANCE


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
def force_sums(pos: np.ndarray, dist: np.ndarray, expo: np.ndarray, strength: float, w: np.ndarray,
               out: np.ndarray) -> None:
    """Social force ``out`` (B, M, 2) [m/s^2]: sum over j of A exp(.) / d_ij (p_i - p_j), from ``exp`` of the exponents.

    ``w`` (M, M) is scratch space with a zero diagonal.
    """
    m = pos.shape[1]
    for b in range(pos.shape[0]):
        q = 0
        for i in range(m):
            for j in range(i + 1, m):
                weight = strength * expo[b, q] / _floored(dist[b, q])
                w[i, j] = weight
                w[j, i] = weight
                q += 1
        for i in range(m):
            sx, sy = _weighted_offsets(w, pos, b, i, m)
            out[b, i, 0] = sx
            out[b, i, 1] = sy


@numba.njit(cache=True)
def separate(pos: np.ndarray, radii: np.ndarray, push: np.ndarray, out: np.ndarray) -> bool:
    """One symmetric contact-resolution pass from ``pos`` into ``out`` (B, N, 2); returns whether any pair touched.

    In a scene with an overlapping pair, agent i moves by sum over j of 0.5 overlap_ij / d_ij (p_i - p_j)
    over its overlapping partners j; a scene without one is copied unchanged. ``push`` (N, N) is scratch
    space with a zero diagonal.
    """
    n = radii.shape[1]
    moved = False
    for b in range(radii.shape[0]):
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
            continue
        moved = True
        for i in range(n):
            sx, sy = _weighted_offsets(push, pos, b, i, n)
            out[b, i, 0] = pos[b, i, 0] + sx
            out[b, i, 1] = pos[b, i, 1] + sy
    return moved


@numba.njit(cache=True)
def predict(pos: np.ndarray, vel: np.ndarray, offsets: np.ndarray, dt: float, times: np.ndarray,
            samples: np.ndarray, horizon: np.ndarray) -> None:
    """Samples ``samples`` (K, L, 2) = (p + dt v) + offsets and horizon means ``horizon`` (K, H, 2) = p + t_h v.

    Args:
        pos: (K, 2) positions [m].
        vel: (K, 2) velocities [m/s].
        offsets: (K, L, 2) sample offsets [m].
        dt: step [s].
        times: (H,) look-ahead times [s].
        samples: (K, L, 2) output.
        horizon: (K, H, 2) output.
    """
    for k in range(pos.shape[0]):
        cx = pos[k, 0] + dt * vel[k, 0]
        cy = pos[k, 1] + dt * vel[k, 1]
        for j in range(offsets.shape[1]):
            samples[k, j, 0] = offsets[k, j, 0] + cx
            samples[k, j, 1] = offsets[k, j, 1] + cy
        for h in range(times.shape[0]):
            horizon[k, h, 0] = pos[k, 0] + times[h] * vel[k, 0]
            horizon[k, h, 1] = pos[k, 1] + times[h] * vel[k, 1]
