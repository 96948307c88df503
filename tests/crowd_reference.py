"""The crowd's pair passes as they were written in numpy, before the compiled pair kernels.

A reference for tests only: :mod:`crowd_gym.crowd` must give the same floating-point results bit for bit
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


