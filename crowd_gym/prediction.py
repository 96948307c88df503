"""Obstacle motion predictors that fill the observation's prediction keys.

A predictor maps the current obstacle estimates to (i) L weighted samples of each obstacle's next
position and (ii) the mean predicted positions over a horizon of H steps. Any object with the same
``predict`` signature can replace :class:`ConstantVelocityPredictor` (e.g. a learned predictor):
pass it as ``gym.make("CrowdNav-CVaR-v0", predictor=...)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

TRUNCATION = 3.0  # samples are truncated at +- TRUNCATION sigma per axis


class Predictor(Protocol):
    def predict(
        self, positions: np.ndarray, velocities: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """positions, velocities (N, 2) -> samples (N, L, 2), weights (N, L), horizon means (N, H, 2)."""
        ...


def truncated_normal(rng: np.random.Generator, shape: tuple[int, ...], bound: float = TRUNCATION) -> np.ndarray:
    """Standard normal draws of ``shape`` conditioned on |z| <= bound (exact, by redrawing the rare rejects)."""
    z = rng.standard_normal(shape)
    bad = np.abs(z) > bound
    while bad.any():
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > bound
    return z


class ConstantVelocityPredictor:
    """Samples p_{k+1} = p_k + dt v_k + w, w ~ N(0, std^2 I) truncated at +-3 std per axis, weights 1/L.

    Args:
        dt: step [s]; std: sample std [m]; num_samples: L; horizon: H steps of mean prediction.
    """

    def __init__(self, dt: float, std: float, num_samples: int, horizon: int) -> None:
        self.dt = dt
        self.std = std
        self.num_samples = num_samples
        self._steps = dt * np.arange(1, horizon + 1)[None, :, None]  # (1, H, 1)
        self._weights = None

    def predict(self, positions, velocities, rng):
        n = positions.shape[0]
        mean_next = positions + self.dt * velocities
        if self.std > 0:
            noise = self.std * truncated_normal(rng, (n, self.num_samples, 2))
            samples = mean_next[:, None, :] + noise
        else:
            samples = np.repeat(mean_next[:, None, :], self.num_samples, axis=1)
        if self._weights is None or self._weights.shape[0] != n:
            self._weights = np.full((n, self.num_samples), 1.0 / self.num_samples)
        horizon = positions[:, None, :] + self._steps * velocities[:, None, :]
        return samples, self._weights, horizon
