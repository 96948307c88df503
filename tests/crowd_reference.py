"""The crowd's pair passes and constant-velocity predictions as they were written in numpy, before the kernels.

A reference for tests only: :mod:`crowd_gym.crowd` and :func:`crowd_gym.prediction.constant_velocity` must
give the same floating-point results bit for bit
(the committed result records depend on the obstacles' exact motion). Shapes as there: positions
(B, N, 2) [m], radii (B, N) [m].
"""

from __future__ import annotations

import numpy as np


def pair_offsets(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise offsets (B, 2, N, N) and distances (B, N, N) [m] of positions ``pos`` (B, N, 2).

    Offset element [b, k, j, i] = p_i[k] - p_j[k] (the summed axis j before i).
    """
    p = np.ascontiguousarray(pos.transpose(0, 2, 1))  # (B, 2, N)
    d = p[:, :, None, :] - p[:, :, :, None]
    return d, np.sqrt((d * d).sum(axis=1))


def sum_over_pairs(weight: np.ndarray, d: np.ndarray) -> np.ndarray:
    """sum_j weight[b, j, i] * (p_i - p_j), shape (B, N, 2), accumulated in the order j = 0, 1, ..."""
    return (weight[:, None] * d).sum(axis=2).transpose(0, 2, 1)


def zero_diagonal(a: np.ndarray) -> None:
    """Set a[b, i, i] = 0 in place for a C-contiguous (B, N, N) array (one strided slice per call)."""
    a.reshape(a.shape[0], -1)[:, :: a.shape[1] + 1] = 0.0


def social_forces(pos: np.ndarray, radii: np.ndarray, strength: float, force_range: float) -> np.ndarray:
    """Sum over j != i of A exp((r_i + r_j - d_ij) / B) n_ij for agents ``pos`` (B, M, 2); (B, M, 2) [m/s^2]."""
    d, dist = pair_offsets(pos)
    magnitude = strength * np.exp((radii[:, :, None] + radii[:, None, :] - dist) / force_range)
    zero_diagonal(magnitude)
    return sum_over_pairs(magnitude / np.maximum(dist, 1e-9), d)


def separate_overlaps(pos: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """One symmetric contact-resolution pass over positions ``pos`` (B, N, 2) [m] with ``radii`` (B, N).

    Each overlapping pair is pushed apart along the line of centres by half the overlap each
    (vectorised over pairs and scenes). Pedestrians do not walk through each other; the SFM alone
    cannot stop two fast obstacles meeting head-on within one step.
    """
    d, dist = pair_offsets(pos)
    overlap = radii[:, :, None] + radii[:, None, :] - dist
    zero_diagonal(overlap)
    touching = overlap > 0
    rows = np.flatnonzero(touching.any(axis=(1, 2)))
    if rows.size == 0:  # the common case: nothing to resolve in any scene
        return pos
    push = np.where(touching[rows], 0.5 * overlap[rows] / np.maximum(dist[rows], 1e-9), 0.0)
    out = pos.copy()
    out[rows] = pos[rows] + sum_over_pairs(push, d[rows])
    return out


_XY = np.tile(np.arange(2), (1000, 1))  # rows of (x, y) indices: tiles a (..., 2) array along its last axis


def constant_velocity(
    positions: np.ndarray, velocities: np.ndarray, offsets: np.ndarray, dt: float, steps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (..., N, L, 2) = p + dt v + offsets and horizon means (..., N, H, 2) = p + t_h v.

    The sums run on (..., N, 2 L) and (..., N, 2 H) views (tiled x, y pairs), which numpy loops over
    far faster than broadcasting over a trailing axis of length 2; each element is the same sum.

    Args:
        positions: (..., N, 2) [m] (any leading batch axes).
        velocities: (..., N, 2) [m/s].
        offsets: (..., N, L, 2) [m].
        dt: step [s].
        steps: (H, 1) look-ahead times t_h = h dt [s].
    """
    lead = positions.shape[:-1]
    num_samples, num_steps = offsets.shape[-2], steps.shape[0]
    centre = positions + dt * velocities
    samples = offsets.reshape(lead + (2 * num_samples,)) + centre.take(_XY[:num_samples].ravel(), axis=-1)
    xy = _XY[:num_steps].ravel()
    times = steps[:, 0].repeat(2)
    horizon = positions.take(xy, axis=-1) + times * velocities.take(xy, axis=-1)
    return samples.reshape(lead + (num_samples, 2)), horizon.reshape(lead + (num_steps, 2))
