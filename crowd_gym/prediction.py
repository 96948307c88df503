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
SAMPLINGS = ("truncated", "pdf_weighted")
"""How the L prediction offsets and their weights are drawn (``CrowdNavConfig.prediction_sampling``):
"truncated" (the paper: truncated Gaussian, antithetic pairs, uniform weights 1/L) or "pdf_weighted" (the
authors' code: untruncated i.i.d. Gaussian draws weighted by their own density)."""
Mixture = tuple[tuple[float, float], ...]
"""A zero-mean isotropic Gaussian mixture: (weight, std [m]) per mode, weights summing to 1."""


class Predictor(Protocol):
    """What the single env needs from a predictor (the vector env uses the constant-velocity one)."""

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


def draw_offsets(rng: np.random.Generator, num_obstacles: int, num_samples: int, std: float) -> np.ndarray:
    """Offsets (num_obstacles, L, 2) [m] in antithetic pairs (w, -w), w ~ N(0, std^2 I) truncated at +-3 std.

    Per axis; plus a zero offset when L is odd, so each obstacle's samples average exactly to the
    constant-velocity prediction.
    """
    offsets = np.zeros((num_obstacles, num_samples, 2))
    half = num_samples // 2
    if std > 0 and half:
        z = std * truncated_normal(rng, (num_obstacles, half, 2))
        offsets[:, :half] = z
        offsets[:, half : 2 * half] = -z
    return offsets


def draw_pdf_weighted(
    rng: np.random.Generator, num_obstacles: int, num_samples: int, std: float
) -> tuple[np.ndarray, np.ndarray]:
    """Untruncated i.i.d. Gaussian offsets weighted by their own density (the authors' sample set).

    Offsets (num_obstacles, L, 2) [m] are w = std z, z ~ N(0, I); the weights (num_obstacles, L) are
    proportional to the density of each draw, normalised per obstacle. Weighting draws from N(0, std^2)
    by their own density makes the weighted set approximate N(0, std^2 / 2): its effective spread is
    std / sqrt(2).
    The draws are made (and the generator advanced) even for ``std = 0``, where every offset is 0.
    """
    z = rng.standard_normal((num_obstacles, num_samples, 2))
    log_density = -0.5 * (z[..., 0] * z[..., 0] + z[..., 1] * z[..., 1])
    weights = np.exp(log_density - log_density.max(axis=1, keepdims=True))
    weights /= weights.sum(axis=1, keepdims=True)
    return std * z, weights


def mixture_index(rng: np.random.Generator, shape: tuple[int, ...], mixture: Mixture) -> np.ndarray:
    """Each draw's mode index, an int array of ``shape``: mode k with probability ``mixture[k][0]``.

    One ``rng.random(shape)`` draw.
    """
    weights = np.array([w for w, _ in mixture])
    index = np.searchsorted(np.cumsum(weights) / weights.sum(), rng.random(shape), side="right")
    return np.minimum(index, len(mixture) - 1)


def mixture_modes(rng: np.random.Generator, shape: tuple[int, ...], mixture: Mixture) -> np.ndarray:
    """Each draw's mode std [m], an array of ``shape``: mode k with probability ``mixture[k][0]``."""
    stds = np.array([s for _, s in mixture])
    return stds[mixture_index(rng, shape, mixture)]


def velocity_noise(
    rng: np.random.Generator, num_obstacles: int, mixture: Mixture, rotations: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """One step's velocity noise of each obstacle: its mode's rotation (N,) [rad] and offset (N, 2) [m/s].

    Mode k (probability ``mixture[k][0]``) rotates the velocity by ``rotations[k]`` and adds N(0, std_k^2 I)
    (:func:`crowd_gym.crowd.move`). Draws, in this order, ``rng.random(N)`` and ``rng.standard_normal((N, 2))``,
    so the single and the vector env give a scene the same noise from the same generator.
    """
    index = mixture_index(rng, (num_obstacles,), mixture)
    stds = np.array([s for _, s in mixture])[index]
    return np.asarray(rotations, dtype=float)[index], stds[:, None] * rng.standard_normal((num_obstacles, 2)) + 0.0


def draw_velocity_set(
    rng: np.random.Generator, num_obstacles: int, num_samples: int, mixture: Mixture, rotations: tuple[float, ...],
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Prediction samples of the velocity-noise mixture: offsets (N, L, 2) [m], weights (N, L), angles (N, L) [rad].

    Sample j of an obstacle is ``p + dt R(angle_j) v + offset_j`` (:func:`velocity_offsets`): one mode per
    antithetic pair, both members rotated by the mode's angle, offsets ``+-dt w``, w ~ N(0, std_k^2 I)
    truncated at +-3 std_k per axis (plus a zero offset, angle 0, when L is odd); weights 1/L. Draws
    ``rng.random((N, L // 2))`` then the truncated normals.
    """
    offsets = np.zeros((num_obstacles, num_samples, 2))
    angles = np.zeros((num_obstacles, num_samples))
    half = num_samples // 2
    if half:
        index = mixture_index(rng, (num_obstacles, half), mixture)
        std = np.array([s for _, s in mixture])[index]
        z = (dt * std)[..., None] * truncated_normal(rng, (num_obstacles, half, 2))
        offsets[:, :half], offsets[:, half : 2 * half] = z, -z
        angle = np.asarray(rotations, dtype=float)[index]
        angles[:, :half], angles[:, half : 2 * half] = angle, angle
    return offsets, np.full((num_obstacles, num_samples), 1.0 / num_samples), angles


def velocity_offsets(velocities: np.ndarray, angles: np.ndarray, offsets: np.ndarray, dt: float) -> np.ndarray:
    """Offsets (..., N, L, 2) [m] from the constant-velocity prediction ``p + dt v`` of ``p + dt R(angle) v + offset``.

    Args:
        velocities: (..., N, 2) [m/s].
        angles: (..., N, L) sample rotations [rad].
        offsets: (..., N, L, 2) [m] (:func:`draw_velocity_set`).
        dt: step [s].
    """
    c, s = np.cos(angles), np.sin(angles)
    vx, vy = velocities[..., None, 0], velocities[..., None, 1]
    out = offsets.copy()
    out[..., 0] += dt * (c * vx - s * vy - vx)
    out[..., 1] += dt * (s * vx + c * vy - vy)
    return out


def mixture_noise(rng: np.random.Generator, num_obstacles: int, mixture: Mixture) -> np.ndarray:
    """Position noise (num_obstacles, 2) [m] from the mixture: one mode per obstacle, both axes N(0, std_k^2).

    Draws, in this order, ``rng.random(num_obstacles)`` (the modes) and ``rng.standard_normal((num_obstacles, 2))``,
    so the single and the vector env give a scene the same noise from the same generator.
    """
    std = mixture_modes(rng, (num_obstacles,), mixture)
    return std[:, None] * rng.standard_normal((num_obstacles, 2)) + 0.0


def mixture_density(z: np.ndarray, mixture: Mixture) -> np.ndarray:
    """Density of the 2-D mixture at offsets ``z`` (..., 2) [m] (modes of std 0 are left out)."""
    r2 = z[..., 0] * z[..., 0] + z[..., 1] * z[..., 1]
    out = np.zeros(r2.shape)
    for weight, std in mixture:
        if std > 0:
            out += weight * np.exp(-0.5 * r2 / (std * std)) / (2.0 * np.pi * std * std)
    return out


def draw_mixture_set(
    rng: np.random.Generator, num_obstacles: int, num_samples: int, mixture: Mixture, sampling: str
) -> tuple[np.ndarray, np.ndarray]:
    """Prediction offsets (N, L, 2) [m] and weights (N, L) drawn from the mixture.

    "truncated": one mode per antithetic pair (w, -w), w ~ N(0, std_k^2 I) truncated at +-3 std_k per axis
    (plus a zero offset when L is odd), weights 1/L. "pdf_weighted": i.i.d. mixture draws weighted by the
    mixture's density at each draw, normalised per obstacle.
    """
    if sampling == "truncated":
        offsets = np.zeros((num_obstacles, num_samples, 2))
        half = num_samples // 2
        if half:
            std = mixture_modes(rng, (num_obstacles, half), mixture)
            z = std[..., None] * truncated_normal(rng, (num_obstacles, half, 2))
            offsets[:, :half] = z
            offsets[:, half : 2 * half] = -z
        return offsets, np.full((num_obstacles, num_samples), 1.0 / num_samples)
    std = mixture_modes(rng, (num_obstacles, num_samples), mixture)
    z = std[..., None] * rng.standard_normal((num_obstacles, num_samples, 2))
    density = mixture_density(z, mixture)
    if not (density > 0).all():  # a zero-std mode: fall back to uniform weights
        density = np.ones_like(density)
    return z, density / density.sum(axis=1, keepdims=True)


def draw_sample_set(
    rng: np.random.Generator, num_obstacles: int, num_samples: int, std: float, sampling: str = "truncated",
    mixture: Mixture | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One episode's (or step's) prediction offsets (N, L, 2) [m] and weights (N, L) for ``sampling``.

    Args:
        rng: the generator to draw from.
        num_obstacles: N.
        num_samples: L.
        std: sample std [m].
        sampling: one of :data:`SAMPLINGS`; "truncated" is :func:`draw_offsets` with weights 1/L,
            "pdf_weighted" is :func:`draw_pdf_weighted`.
        mixture: draw from this Gaussian mixture instead of N(0, std^2 I) (:func:`draw_mixture_set`).

    Raises:
        ValueError: ``sampling`` is not one of :data:`SAMPLINGS`.
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"prediction sampling = {sampling!r} is not allowed; choose one of {list(SAMPLINGS)}")
    if mixture is not None:
        return draw_mixture_set(rng, num_obstacles, num_samples, mixture, sampling)
    if sampling == "truncated":
        uniform = np.full((num_obstacles, num_samples), 1.0 / num_samples)
        return draw_offsets(rng, num_obstacles, num_samples, std), uniform
    return draw_pdf_weighted(rng, num_obstacles, num_samples, std)


def constant_velocity(
    positions: np.ndarray, velocities: np.ndarray, offsets: np.ndarray, dt: float, steps: np.ndarray,
    observed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Samples (..., N, L, 2) = p + dt v + offsets and horizon means (..., N, H, 2) = p + t_h v.

    One compiled loop over the obstacles (:func:`crowd_gym.kernels.predict`). With ``observed`` the two come
    out as the observation holds them (:func:`crowd_gym.simulation.masked_float32` of the float64 ones).

    Args:
        positions: (..., N, 2) [m] (any leading batch axes).
        velocities: (..., N, 2) [m/s].
        offsets: (..., N, L, 2) [m].
        dt: step [s].
        steps: (H, 1) look-ahead times t_h = h dt [s].
        observed: None (float64 outputs), or the observation mask (..., N) bool: float32 outputs, zero where False.
    """
    from crowd_gym import kernels

    lead = positions.shape[:-1]
    num_samples, num_steps = offsets.shape[-2], steps.shape[0]
    dtype = np.float64 if observed is None else np.float32
    scale = np.ones(lead, dtype) if observed is None else observed.astype(dtype)
    samples = np.empty(lead + (num_samples, 2), dtype)
    horizon = np.empty(lead + (num_steps, 2), dtype)
    kernels.predict(_rows(positions, (-1, 2)), _rows(velocities, (-1, 2)), _rows(offsets, (-1, num_samples, 2)),
                    float(dt), np.ascontiguousarray(steps[:, 0], dtype=np.float64), scale.reshape(-1),
                    samples.reshape(-1, num_samples, 2), horizon.reshape(-1, num_steps, 2))
    return samples, horizon


def _rows(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` as a C-contiguous float64 array of ``shape``."""
    return np.ascontiguousarray(a, dtype=np.float64).reshape(shape)


def biased_velocity(velocities: np.ndarray, speed_bias: float) -> np.ndarray:
    """Velocities (..., 2) [m/s] with their speed lowered by ``speed_bias`` [m/s] (at least to zero)."""
    speed = np.linalg.norm(velocities, axis=-1, keepdims=True)
    scale = np.maximum(speed - speed_bias, 0.0) / np.where(speed > 0.0, speed, 1.0)
    return velocities * scale


def horizon_times(dt: float, horizon: int) -> np.ndarray:
    """Look-ahead times (H, 1) [s] of the mean predictions: dt, 2 dt, ..., H dt."""
    return dt * np.arange(1, horizon + 1)[:, None]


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

    With ``sampling="pdf_weighted"`` the offsets are untruncated i.i.d. Gaussian draws weighted by
    their density instead (the authors' code, :func:`draw_pdf_weighted`); their weighted mean is then
    not exactly the constant-velocity prediction.

    Args:
        dt: step [s]; std: sample std [m]; num_samples: L; horizon: H steps of mean prediction;
        resample: draw new offsets every step instead of once per episode;
        sampling: one of :data:`SAMPLINGS`;
        speed_bias: a biased predictor: every obstacle's speed is under-estimated by this much [m/s]
            (the velocity estimate shrinks toward zero, never past it; 0: unbiased);
        mixture: draw the offsets from this Gaussian mixture instead of N(0, std^2 I) (std is then unused).
        rotations: with ``mixture``, the velocity-noise samples (:func:`draw_velocity_set`): the mixture's stds
            are velocity stds [m/s] and mode k rotates the velocity by ``rotations[k]`` [rad].
    """

    def __init__(
        self, dt: float, std: float, num_samples: int, horizon: int, resample: bool = False,
        sampling: str = "truncated", speed_bias: float = 0.0, mixture: Mixture | None = None,
        rotations: tuple[float, ...] | None = None,
    ) -> None:
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling = {sampling!r} is not allowed; choose one of {list(SAMPLINGS)}")
        self.dt = dt
        self.std = std
        self.num_samples = num_samples
        self.resample = resample
        self.sampling = sampling
        self.speed_bias = float(speed_bias)
        self.mixture = mixture
        self.rotations = rotations if mixture is not None else None
        self._angles: np.ndarray | None = None
        self._steps = horizon_times(dt, horizon)
        self._offsets = np.zeros((0, num_samples, 2))
        self._weights = np.zeros((0, num_samples))

    def reset(self, num_obstacles: int, rng: np.random.Generator) -> None:
        """Draw the episode's sample offsets and weights for ``num_obstacles`` obstacles from ``rng``."""
        self._offsets, self._weights = self._draw(num_obstacles, rng)

    def _draw(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        if self.rotations is not None:
            offsets, weights, self._angles = draw_velocity_set(rng, n, self.num_samples, self.mixture,
                                                               self.rotations, self.dt)
            return offsets, weights
        return draw_sample_set(rng, n, self.num_samples, self.std, self.sampling, self.mixture)

    def predict(
        self, positions: np.ndarray, velocities: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """positions, velocities (N, 2) -> samples (N, L, 2), weights (N, L), horizon means (N, H, 2)."""
        n = positions.shape[0]
        if n != self._offsets.shape[0]:
            self.reset(n, rng)
        if self.resample:
            self._offsets, self._weights = self._draw(n, rng)
        if self.speed_bias > 0.0:
            velocities = biased_velocity(velocities, self.speed_bias)
        offsets = self._offsets
        if self._angles is not None:
            offsets = velocity_offsets(velocities, self._angles, offsets, self.dt)
        samples, horizon = constant_velocity(positions, velocities, offsets, self.dt, self._steps)
        return samples, self._weights, horizon
