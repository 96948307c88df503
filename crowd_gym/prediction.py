"""Obstacle motion predictors that fill the observation's prediction keys.

A predictor maps the current obstacle estimates to (i) L weighted samples of each obstacle's next
position and (ii) the mean predicted positions over a horizon of H steps. Any object with the same
``reset`` and ``predict`` signatures can replace :class:`ConstantVelocityPredictor` (e.g. a learned
predictor): pass it as ``gym.make("CrowdNav-CVaR-v0", predictor=...)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

TRUNCATION = 3.0  # samples are truncated at +- TRUNCATION sigma per axis


class Predictor(Protocol):
    def reset(self, num_obstacles: int, rng: np.random.Generator) -> None:
        """Start an episode with ``num_obstacles`` obstacles."""
        ...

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
    """Samples p_{k+1} = p_k + dt v_k + w^(j), w^(j) ~ N(0, std^2 I) truncated at +-3 std per axis, weights 1/L.

    The offsets come in antithetic pairs (w, -w) (and one zero offset if L is odd): every sample is
    still a truncated-Gaussian draw, and the samples' mean is exactly the constant-velocity
    prediction, so a barrier evaluated at the mean prediction and the CVaR over the samples refer to
    the same centre.

    By default each obstacle's uncertainty set W = {w^(1), ..., w^(L)} is drawn once per episode (at
    ``reset``) and applied to every step's constant-velocity prediction: the paper's finite set of
    noise realisations with their probabilities, as in the authors' code. With ``resample=True`` a
    fresh set is drawn every step.

    Args:
        dt: step [s]; std: sample std [m]; num_samples: L; horizon: H steps of mean prediction;
        resample: draw new offsets every step instead of once per episode.
    """

    def __init__(self, dt: float, std: float, num_samples: int, horizon: int, resample: bool = False) -> None:
        self.dt = dt
        self.std = std
        self.num_samples = num_samples
        self.resample = resample
        self._steps = dt * np.arange(1, horizon + 1)[None, :, None]  # (1, H, 1)
        self._offsets = np.zeros((0, num_samples, 2))
        self._weights = np.zeros((0, num_samples))

    def reset(self, num_obstacles: int, rng: np.random.Generator) -> None:
        self._offsets = self._draw(num_obstacles, rng)
        self._weights = np.full((num_obstacles, self.num_samples), 1.0 / self.num_samples)

    def _draw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Offsets (n, L, 2) in antithetic pairs (w, -w), plus a zero offset when L is odd, so that
        each obstacle's samples average exactly to the constant-velocity prediction."""
        offsets = np.zeros((n, self.num_samples, 2))
        half = self.num_samples // 2
        if self.std > 0 and half:
            z = self.std * truncated_normal(rng, (n, half, 2))
            offsets[:, :half] = z
            offsets[:, half : 2 * half] = -z
        return offsets

    def predict(self, positions, velocities, rng):
        n = positions.shape[0]
        if n != self._offsets.shape[0]:
            self.reset(n, rng)
        offsets = self._draw(n, rng) if self.resample else self._offsets
        samples = (positions + self.dt * velocities)[:, None, :] + offsets
        horizon = positions[:, None, :] + self._steps * velocities[:, None, :]
        return samples, self._weights, horizon
