"""Empirical risk measures of weighted samples, vectorised over obstacles.

Convention (paper, eqs. cvar and cvar_opt): the random variable is a barrier value ``h`` and the
risk is in its **lower** tail. For a risk level ``beta`` in (0, 1]:

* ``VaR_beta(h) = sup{zeta : P(h >= zeta) >= 1 - beta}``, the beta-quantile of ``h``;
* ``CVaR_beta(h)`` is the mean of the worst (smallest) ``beta`` fraction of the probability mass,
  i.e. ``max_zeta zeta - E[(zeta - h)_+] / beta`` (Rockafellar-Uryasev), computed exactly with
  fractional atoms. Smaller beta is more cautious: ``beta -> 0`` gives ``min h`` over atoms of
  positive mass and ``beta = 1`` gives ``E[h]``; CVaR is non-decreasing in beta.

Equivalently ``CVaR_beta(h) = min_{w in W_beta} sum_j w_j h_j`` over the risk envelope
``W_beta = {0 <= w_j <= p_j / beta, sum_j w_j = 1}``; :func:`cvar_weights` returns the minimising
``w`` (used for cutting planes, see :mod:`safety_filter.solvers.exact`).

Arrays: ``values`` and ``weights`` have shape (..., L) (e.g. (N, L)); ``beta`` is a scalar or has
shape (...). Weights must be non-negative and each row must sum to 1.

:func:`cvar` and :func:`beta_bar` run on compiled kernels (:mod:`safety_filter.kernels.cvar`) unless
the numpy reference is selected (``compiled=False`` or :func:`safety_filter.kernels.use_compiled`);
the numpy code below is the reference both are tested against.
"""

from __future__ import annotations

import numpy as np

from . import kernels


def _sorted(values: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sort along the last axis; returns (flat indices of the sorted order, sorted values, sorted weights)."""
    values = np.asarray(values, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if weights.shape != values.shape:
        weights = np.broadcast_to(weights, values.shape)
    L = values.shape[-1]
    v2 = values.reshape(-1, L)
    flat = np.argsort(v2, axis=-1, kind="stable") + (np.arange(v2.shape[0]) * L)[:, None]
    v = v2.ravel()[flat].reshape(values.shape)
    w = np.ascontiguousarray(weights).reshape(-1)[flat].reshape(values.shape)
    return flat, v, w


def _tail_mass(w_sorted: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Mass of each sorted atom inside the lower beta-tail, shape (..., L)."""
    cum_before = np.cumsum(w_sorted, axis=-1) - w_sorted
    return np.clip(beta[..., None] - cum_before, 0.0, w_sorted)


def _beta(beta: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
    b = np.broadcast_to(np.asarray(beta, dtype=float), shape)
    if np.any(~(b > 0.0)) or np.any(b > 1.0):
        raise ValueError(f"beta = {beta!r} is not allowed; every risk level must lie in (0, 1]")
    return b


def cvar(
    values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float, compiled: bool | None = None
) -> np.ndarray:
    """Lower-tail ``CVaR_beta`` of weighted samples, shape (...).

    Args:
        values: sample values, shape (..., L).
        weights: sample weights, shape (..., L) (broadcast to ``values``).
        beta: scalar or shape (...), in (0, 1].
        compiled: compiled kernel (True), numpy reference (False) or the default (None).
    """
    if kernels.use_compiled(compiled):
        return _cvar_compiled(values, weights, beta)
    return cvar_sorted(*sort_samples(values, weights), beta)


def sort_samples(values: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Samples (..., L) sorted along the last axis and their weights (broadcast to them), for :func:`cvar_sorted`."""
    _, v, w = _sorted(values, weights)
    return v, w


def cvar_sorted(v_sorted: np.ndarray, w_sorted: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    """The numpy :func:`cvar` of samples already sorted (:func:`sort_samples`), shape (...): one sort, many levels."""
    b = _beta(beta, v_sorted.shape[:-1])
    return np.sum(_tail_mass(w_sorted, b) * v_sorted, axis=-1) / b


def _cvar_compiled(values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    from .kernels import cvar as kcvar

    values = np.asarray(values, dtype=float)
    lead, L = values.shape[:-1], values.shape[-1]
    w = np.broadcast_to(np.asarray(weights, dtype=float), values.shape)
    b = _beta(beta, lead)
    req = ("C", "W")
    out = kcvar.cvar_rows(
        np.require(values.reshape(-1, L), float, req), np.require(w.reshape(-1, L), float, req),
        np.require(b.reshape(-1), float, req),
    )
    return out.reshape(lead)


def cvar_weights(
    values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """``CVaR_beta`` and the minimising risk-envelope weights.

    Returns:
        ``(cvar, w)`` with shapes (...) and (..., L): ``w`` (in the original sample order) is
        non-negative, sums to 1, satisfies ``w_j <= p_j / beta`` and ``cvar = sum_j w_j h_j``.
    """
    flat, v, w = _sorted(values, weights)
    b = _beta(beta, v.shape[:-1])
    tail = _tail_mass(w, b) / b[..., None]
    out = np.empty(tail.size)
    out[flat.ravel()] = tail.ravel()
    return np.sum(tail * v, axis=-1), out.reshape(tail.shape)


def cvar_upper(values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    """Upper-tail CVaR (mean of the largest beta fraction), ``-CVaR_beta(-values)``."""
    return -cvar(-np.asarray(values, dtype=float), weights, beta)


def var(values: np.ndarray, weights: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    """``VaR_beta(h) = sup{zeta : P(h >= zeta) >= 1 - beta}``, shape (...).

    This is the smallest sample value whose cumulative mass (counting from the smallest value)
    exceeds beta; for ``beta = 1`` it is the largest sample value of positive mass.
    """
    _, v, w = _sorted(values, weights)
    b = _beta(beta, v.shape[:-1])
    cum = np.cumsum(w, axis=-1)
    # first index with cum > beta (ties within 1e-12 count as not exceeding)
    exceeds = cum > b[..., None] + 1e-12
    last_pos = (v.shape[-1] - 1) - np.argmax((w > 0)[..., ::-1], axis=-1)
    idx = np.where(exceeds.any(axis=-1), np.argmax(exceeds, axis=-1), last_pos)
    return np.take_along_axis(v, idx[..., None], -1)[..., 0]


def _inverse_sorted(
    v: np.ndarray, w: np.ndarray, target: np.ndarray, lo: np.ndarray, beta_high: float
) -> np.ndarray:
    """:func:`cvar_profile_inverse` on sorted rows (v, w of shape (N, L)), without the beta_low check."""
    n = v.shape[0]
    cum = np.cumsum(w, axis=-1)
    wv = w * v
    gsum = np.cumsum(wv, axis=-1)  # beta * CVaR_beta at beta = cum
    cvar_at_end = gsum / np.where(cum > 0, cum, 1.0)
    # the crossing lies in the first segment that ends beyond beta_low with CVaR > target
    crossing = (cum > lo[:, None]) & (cvar_at_end > target[:, None]) & (w > 0)
    has = crossing.any(axis=-1)
    k = np.argmax(crossing, axis=-1)
    rows = np.arange(n)
    vk = v[rows, k]
    gb = gsum[rows, k] - wv[rows, k]
    cb = cum[rows, k] - w[rows, k]
    denom = vk - target
    pos = denom > 0
    beta_cross = np.where(pos, (vk * cb - gb) / np.where(pos, denom, 1.0), beta_high)
    out = np.where(has, beta_cross, beta_high)
    return np.minimum(np.maximum(out, lo), beta_high)


def cvar_profile_inverse(
    values: np.ndarray,
    weights: np.ndarray,
    target: np.ndarray,
    beta_low: np.ndarray | float,
    beta_high: float,
) -> np.ndarray:
    """Largest ``beta`` in ``[beta_low, beta_high]`` with ``CVaR_beta(values) <= target``, exactly.

    ``beta * CVaR_beta`` is piecewise linear in beta (breakpoints at the cumulative masses of the
    sorted samples), so the crossing is found segment-wise without iteration. Rows whose CVaR at
    ``beta_high`` is still ``<= target`` return ``beta_high``; rows with ``CVaR_{beta_low} > target``
    return ``beta_low``.

    Args:
        values: sample values, shape (N, L).
        weights: sample weights, shape (N, L).
        target: shape (N,).
        beta_low: shape (N,) or scalar, in (0, 1].
        beta_high: scalar in [beta_low, 1].

    Returns:
        shape (N,).
    """
    _, v, w = _sorted(values, weights)
    n = v.shape[0]
    lo = np.broadcast_to(np.asarray(beta_low, dtype=float), (n,))
    target = np.asarray(target, dtype=float)
    out = _inverse_sorted(v, w, target, lo, beta_high)
    # CVaR at beta_low already above target: nothing larger than beta_low qualifies
    below = np.sum(_tail_mass(w, lo) * v, axis=-1) / lo > target + 1e-12
    return np.where(below, lo, out)


def beta_bar(
    h_dist_next: np.ndarray,
    delta_next: np.ndarray,
    delta_now: np.ndarray,
    weights: np.ndarray,
    r_safe: np.ndarray,
    beta_u: float,
    gamma: float,
    beta_max: float = 0.99,
    delta_tail: str = "lower",
    compiled: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-obstacle upper bound ``beta_bar_u`` of the adaptive risk level (paper eq. cvar_relation).

    ``delta_{k+1} = (CVaR_{beta_u}(Delta_{k+1}) - (1 - gamma) Delta_k) R_safe^2`` and ``beta_bar_u``
    solves ``CVaR_{beta_bar_u}(h^D_{k+1}) = CVaR_{beta_u}(h^D_{k+1}) + delta_{k+1}`` (the largest
    such beta, capped at ``beta_max``); if ``delta_{k+1} <= 0`` then ``beta_bar_u = beta_u``.

    ``delta_tail="lower"`` takes the lower-tail CVaR of Delta (the same operator as everywhere),
    for which superadditivity of the lower-tail CVaR makes the zone constraint at ``beta_bar_u``
    imply the distance constraint at ``beta_u``; ``"upper"`` takes the upper-tail CVaR
    (``>= E[Delta]``, the literal reading of the paper's remark), which gives a larger bound.

    Args:
        h_dist_next: ``h^D_{k+1}`` on the samples, shape (N, L) [m^2].
        delta_next: ``Delta_{k+1}`` on the samples, shape (N, L).
        delta_now: ``Delta_k``, shape (N,).
        weights: shape (N, L).
        r_safe: shape (N,) [m].
        beta_u: the user-defined risk level, in (0, 1].
        gamma: decay rate of the discrete-time CBF condition, in (0, 1].
        beta_max: cap on ``beta_bar_u``, in [beta_u, 1].
        delta_tail: ``"lower"`` or ``"upper"``, the tail of the CVaR of Delta (see above).
        compiled: compiled kernel (True), numpy reference (False) or the default (None).

    Returns:
        ``(beta_bar_u, delta_{k+1})``, both shape (N,).
    """
    n = h_dist_next.shape[0]
    bu = np.full(n, float(beta_u))
    if n == 0:
        return bu, np.zeros(0)
    weights = np.asarray(weights, dtype=float)
    uniform = bool((weights == weights[:, :1]).all())
    if kernels.use_compiled(compiled):
        from .kernels import cvar as kcvar

        def c64(x, dtype=float):
            return np.require(x, dtype=dtype, requirements=("C", "W"))

        return kcvar.beta_bar_rows(
            c64(h_dist_next, dtype=float), c64(delta_next, dtype=float), c64(delta_now, dtype=float),
            c64(weights), c64(r_safe, dtype=float), float(beta_u), float(gamma), float(beta_max),
            delta_tail == "lower", uniform,
        )
    if uniform:
        return _beta_bar_uniform(
            h_dist_next, delta_next, delta_now, weights[:, 0], r_safe, float(beta_u), gamma, beta_max, delta_tail
        )
    if delta_tail == "lower":
        _, dv, dw = _sorted(delta_next, weights)
        tail = np.sum(_tail_mass(dw, bu) * dv, axis=-1) / bu
    else:
        tail = cvar_upper(delta_next, weights, bu)
    delta = (tail - (1.0 - gamma) * np.asarray(delta_now, dtype=float)) * np.asarray(r_safe, dtype=float) ** 2
    pos = delta > 0.0
    if not pos.any():
        return bu, delta
    _, v, w = _sorted(h_dist_next[pos], np.asarray(weights, dtype=float)[pos])
    bp = bu[pos]
    target = np.sum(_tail_mass(w, bp) * v, axis=-1) / bp + delta[pos]
    out = bu.copy()
    out[pos] = np.maximum(_inverse_sorted(v, w, target, bp, max(beta_max, beta_u)), bp)
    return out, delta


def _beta_bar_uniform(
    h_dist_next: np.ndarray,
    delta_next: np.ndarray,
    delta_now: np.ndarray,
    p: np.ndarray,
    r_safe: np.ndarray,
    beta_u: float,
    gamma: float,
    beta_max: float,
    delta_tail: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Compute :func:`beta_bar` when every sample of a row has the same weight ``p`` (shape (N,)).

    The tail masses of the sorted samples then do not depend on the values, so plain sorts suffice.
    """
    n, L = h_dist_next.shape
    pc = p[:, None]
    before = np.arange(L) * pc  # mass before each sorted sample
    mass_u = np.minimum(np.maximum(beta_u - before, 0.0), pc)
    dv = np.sort(delta_next if delta_tail == "lower" else -delta_next, axis=1)
    tail = (mass_u * dv).sum(axis=1) / beta_u
    if delta_tail != "lower":
        tail = -tail
    delta = (tail - (1.0 - gamma) * np.asarray(delta_now, dtype=float)) * np.asarray(r_safe, dtype=float) ** 2
    bu = np.full(n, beta_u)
    pos = delta > 0.0
    if not pos.any():
        return bu, delta
    v = np.sort(h_dist_next[pos], axis=1)
    target = (mass_u[pos] * v).sum(axis=1) / beta_u + delta[pos]
    w = np.broadcast_to(pc[pos], v.shape)
    out = bu.copy()
    out[pos] = np.maximum(_inverse_sorted(v, w, target, bu[pos], max(beta_max, beta_u)), beta_u)
    return out, delta
