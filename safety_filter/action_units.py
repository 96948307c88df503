"""Action units: map an agent's actions to the physical control the robot executes, and back.

The safety filter certifies physical controls (acceleration [m/s^2] or velocity [m/s], the units of
the unwrapped ``CrowdNav-CVaR-v0`` action space). An agent may act in other units, because it was
trained on ``RescaleAction(env, -1, 1)`` or because action wrappers sit between it and the env. An
:class:`ActionMap` is the exact per-axis map between such an agent's action ``a`` and the physical
control ``u`` that reaches the unwrapped env:

    u = offset + scale * a        (the filter, and the env, clip u to the physical box),
    a = clip((u - offset) / scale, low, high)        for a physical u inside that box,

with ``scale > 0``; ``[low, high]`` are the agent's bounds that map onto the physical box.
Gymnasium's ``RescaleAction`` (affine) and ``ClipAction`` (a clip) compose to such a map, and so does
the env's own clipping of out-of-box actions; any other ``gym.ActionWrapper``
(``TransformAction``, ``StickyAction``, user wrappers) has no known inverse and is refused
(:func:`env_action_map`), as is an observation wrapper, which would hide the raw observation from
the filter. Plain ``gym.Wrapper`` layers (``TimeLimit``, ``OrderEnforcing``, monitors,
:class:`~safety_filter.wrappers.SafetyFilterWrapper` itself) pass actions through and are skipped.

Vector envs (:func:`vector_action_map`): Gymnasium's vector ``RescaleAction`` and ``ClipAction``
are mapped the same way; any other vector action or observation wrapper is refused, and so are
sub-envs whose actions cannot be seen to be physical (an ``AsyncVectorEnv`` of rescaled sub-envs).
A ``RescaleAction`` layer is read from the affine function it applies, so the map stays exact when
the box below it changed after the wrapper was built (``env.unwrapped.configure(max_accel=...)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorActionWrapper, VectorEnv, VectorObservationWrapper, VectorWrapper
from gymnasium.wrappers import ClipAction, RescaleAction
from gymnasium.wrappers.vector import VectorizeTransformAction

RIGHT_ORDER = "RescaleAction(SafetyFilterWrapper(env, preset), -1, 1)"
"""The wrapper order that always works: action transforms outside the filter."""


@dataclass(frozen=True, eq=False)
class ActionMap:
    """Per-axis map between an agent's action units and physical units (see the module docstring).

    Attributes:
        low, high: bounds of the agent's action, agent units, shape (2,) (finite).
        scale: physical units per agent unit, > 0, shape (2,).
        offset: physical control at agent action 0, shape (2,).
        dtype: dtype of the agent's actions (that of its action space).
    """

    low: np.ndarray
    high: np.ndarray
    scale: np.ndarray
    offset: np.ndarray
    dtype: Any = np.float32

    def __post_init__(self) -> None:
        for name in ("low", "high", "scale", "offset"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (2,) or not np.all(np.isfinite(value)):
                raise ValueError(f"ActionMap.{name} = {value!r} is not allowed; it must be finite, shape (2,)")
            object.__setattr__(self, name, value)
        if np.any(self.scale <= 0) or np.any(self.low > self.high):
            raise ValueError(f"ActionMap needs scale > 0 and low <= high, got {self!r}")
        object.__setattr__(self, "dtype", np.dtype(self.dtype))
        # scale 1: the maps skip the multiplication and the division by 1.0 (exact no-ops)
        object.__setattr__(self, "_unit_scale", bool(np.all(self.scale == 1.0)))
        # offset +0.0: to_agent skips its subtraction (u - 0.0 is u, bit for bit, -0.0 included)
        object.__setattr__(self, "_zero_offset", bool(np.all((self.offset == 0.0) & ~np.signbit(self.offset))))

    @classmethod
    def identity(cls, box: gym.spaces.Box) -> ActionMap:
        """Agent units are physical units; ``box`` (the physical action box) clips."""
        return cls(box.low, box.high, np.ones(2), np.zeros(2), box.dtype)

    @classmethod
    def rescale(cls, agent_box: gym.spaces.Box, physical_box: gym.spaces.Box) -> ActionMap:
        """The affine map of ``agent_box`` onto ``physical_box`` (as ``RescaleAction`` does), both finite."""
        lo, hi = _finite_bounds(agent_box, "the agent's action space")
        plo, phi = _finite_bounds(physical_box, "the physical action space")
        scale = (phi - plo) / (hi - lo)
        return cls(lo, hi, scale, plo - scale * lo, agent_box.dtype)

    @property
    def physical_low(self) -> np.ndarray:
        """Smallest physical control per axis, shape (2,)."""
        return self.offset + self.scale * self.low

    @property
    def physical_high(self) -> np.ndarray:
        """Largest physical control per axis, shape (2,)."""
        return self.offset + self.scale * self.high

    @property
    def is_identity(self) -> bool:
        """Agent units are physical units."""
        return bool(np.all(self.scale == 1.0) and np.all(self.offset == 0.0))

    def to_physical(self, action: np.ndarray) -> np.ndarray:
        """Agent action(s), shape (..., 2), -> physical control(s) ``offset + scale * a``, float64.

        Not clipped: the robot executes this control clipped to the physical box (the env clips, and so
        does the filter, whose objective keeps the unclipped nominal as the plain env would see it).
        """
        a = np.asarray(action, dtype=float)
        return self.offset + a if self._unit_scale else self.offset + self.scale * a

    def to_agent(self, control: np.ndarray, clip: bool = True) -> np.ndarray:
        """Physical control(s), shape (..., 2), -> agent action(s).

        Args:
            control: physical control(s).
            clip: clip to ``[low, high]`` and cast to :attr:`dtype` (an action to send to the env);
                False: the plain inverse ``(u - offset) / scale`` in float64 (a nominal action that
                the filter or the env will clip, as they would clip the physical one).
        """
        a = np.asarray(control, dtype=float)
        if not self._zero_offset:
            a = a - self.offset
        if not self._unit_scale:
            a = a / self.scale
        if not clip:
            return a
        return np.minimum(np.maximum(a, self.low), self.high).astype(self.dtype)  # np.clip, without its overhead

    def then_clip(self, low: np.ndarray, high: np.ndarray) -> ActionMap:
        """This map applied after clipping the agent action to ``[low, high]`` (agent units)."""
        new_low = np.maximum(self.low, np.asarray(low, dtype=float))
        new_high = np.minimum(self.high, np.asarray(high, dtype=float))
        if np.any(new_low > new_high):
            raise ValueError(f"clipping to [{low}, {high}] leaves no action inside [{self.low}, {self.high}]")
        return ActionMap(new_low, new_high, self.scale, self.offset, self.dtype)

    def after_affine(self, alpha: np.ndarray, beta: np.ndarray, low: np.ndarray, high: np.ndarray,
                     dtype: np.dtype) -> ActionMap:
        """Return the map of an outer action ``b`` whose inner action is ``alpha b + beta`` (``alpha > 0``).

        The outer action is bounded by ``[low, high]``; ``alpha``, ``beta``, ``low``, ``high`` are (2,).
        """
        alpha = np.asarray(alpha, dtype=float)
        beta = np.asarray(beta, dtype=float)
        lo = np.maximum((self.low - beta) / alpha, np.asarray(low, dtype=float))
        hi = np.minimum((self.high - beta) / alpha, np.asarray(high, dtype=float))
        return ActionMap(lo, hi, self.scale * alpha, self.offset + self.scale * beta, dtype)


def _finite_bounds(box: gym.spaces.Space, what: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(box, gym.spaces.Box) or box.shape != (2,):
        raise TypeError(f"{what} must be a Box of shape (2,), got {box}")
    lo, hi = np.asarray(box.low, dtype=float), np.asarray(box.high, dtype=float)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError(f"{what} must have finite bounds with high > low, got {box}")
    return lo, hi


def _layers(env: gym.Env) -> list[gym.Env]:
    """The wrappers of ``env`` from the outermost to the innermost (the unwrapped env excluded)."""
    layers = []
    while isinstance(env, gym.Wrapper):
        layers.append(env)
        env = env.env
    return layers


def env_action_map(env: gym.Env, who: str = "the safety filter") -> ActionMap:
    """The exact map from ``env``'s action units to the physical control its unwrapped env executes.

    Args:
        env: a (possibly wrapped) env whose unwrapped action space is the physical Box of shape (2,).
        who: what needs the map, for the error messages.

    Returns:
        The composition of the ``RescaleAction`` / ``ClipAction`` layers of ``env`` (identity if none),
        ending with the unwrapped env's clip to its action box.

    Raises:
        ValueError: an action wrapper other than ``RescaleAction``/``ClipAction`` sits in ``env``; the
            message names the wrapper and the right order (:data:`RIGHT_ORDER`).
        TypeError: an observation wrapper sits in ``env`` (the filter needs the raw observation dict),
            or an action space is not a Box of shape (2,).
    """
    base = env.unwrapped
    _finite_bounds(base.action_space, "the unwrapped env's action space")
    amap = ActionMap.identity(base.action_space)
    for layer in reversed(_layers(env)):
        amap = _through(layer, amap, who)
    return amap


def _through(layer: gym.Wrapper, inner: ActionMap, who: str) -> ActionMap:
    """The map seen from outside ``layer``, given the map ``inner`` seen from its inside."""
    name = type(layer).__name__
    if isinstance(layer, gym.ObservationWrapper):
        raise TypeError(
            f"{who} needs the env's raw observation dict, but the observation wrapper {name} sits below it; "
            f"put observation wrappers outside, e.g. {name}(SafetyFilterWrapper(env, preset))"
        )
    if isinstance(layer, RescaleAction):
        out_lo, out_hi = _finite_bounds(layer.action_space, f"the action space of {name}")
        beta = np.asarray(layer.func(np.zeros(2)), dtype=float)  # the affine map it applies: a -> alpha a + beta
        alpha = np.asarray(layer.func(np.ones(2)), dtype=float) - beta
        if alpha.shape != (2,) or np.any(alpha <= 0) or not np.all(np.isfinite(alpha)):
            raise ValueError(f"{who} cannot map actions through {name} with per-axis scale {alpha}; it must be > 0")
        return inner.after_affine(alpha, beta, out_lo, out_hi, layer.action_space.dtype)
    if isinstance(layer, ClipAction):
        space = layer.env.action_space
        return inner.then_clip(space.low, space.high)
    if isinstance(layer, gym.ActionWrapper):
        raise ValueError(  # noqa: TRY004 (a supported type of wrapper, but not invertible)
            f"{who} cannot map its safe physical action through the action wrapper {name} below it (only "
            f"RescaleAction and ClipAction are mapped exactly); put action wrappers outside the filter, e.g. "
            f"{RIGHT_ORDER}"
        )
    if layer.action_space != layer.env.action_space:
        raise ValueError(
            f"the wrapper {name} changes the action space ({layer.env.action_space} -> {layer.action_space}) "
            f"without being a gym.ActionWrapper; {who} cannot tell what it does to actions; "
            f"put it outside the filter, e.g. {RIGHT_ORDER}"
        )
    return inner


def same_map(a: ActionMap, b: ActionMap) -> bool:
    """The two maps send every agent action to the same physical control (same bounds, scale and offset)."""
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("low", "high", "scale", "offset"))


def _vector_layers(env: VectorEnv) -> tuple[list[VectorWrapper], VectorEnv]:
    """The vector wrappers of ``env`` from the outermost to the innermost, and the innermost vector env."""
    layers = []
    while isinstance(env, VectorWrapper):
        layers.append(env)
        env = env.env
    return layers, env


def _sub_env_map(base: VectorEnv, physical: gym.spaces.Box, who: str) -> ActionMap:
    """The map of the innermost vector env's single action, read from its sub-envs where they are visible."""
    sub_envs = getattr(base, "envs", None)
    if isinstance(sub_envs, (list, tuple)) and sub_envs and all(isinstance(e, gym.Env) for e in sub_envs):
        maps = [env_action_map(e, who) for e in sub_envs]  # SyncVectorEnv: its sub-envs' own wrappers
        if not all(same_map(maps[0], m) for m in maps[1:]):
            raise ValueError(f"the sub-envs of {type(base).__name__} map actions differently; {who} needs one map")
        if not np.allclose(maps[0].physical_low, physical.low) or not np.allclose(maps[0].physical_high, physical.high):
            raise ValueError(f"the sub-envs' physical action box differs from the robot model's {physical}; {who} "
                             "reads the robot model from the sub-envs' config")
        return maps[0]
    space = base.single_action_space
    if not isinstance(space, gym.spaces.Box) or space.shape != (2,) or not (
            np.allclose(space.low, physical.low) and np.allclose(space.high, physical.high)):
        raise ValueError(
            f"the single action space of {type(base).__name__} is {space}, not the robot's physical box {physical}, "
            f"and its sub-envs are not visible from here: {who} cannot tell what they do to actions. Put action "
            "wrappers on the vector env, outside the filter (gymnasium.wrappers.vector.RescaleAction(filtered, -1, 1))"
        )
    return ActionMap.identity(space)


def vector_action_map(env: VectorEnv, physical: gym.spaces.Box, who: str = "the safety filter") -> ActionMap:
    """The exact map from ``env``'s single action units to the physical control its sub-envs execute.

    Args:
        env: a (possibly wrapped) Gymnasium vector env of ``CrowdNav-CVaR-v0``.
        physical: the robot model's physical action box (``[-limit, limit]^2``).
        who: what needs the map, for the error messages.

    Returns:
        The composition of the vector ``RescaleAction`` / ``ClipAction`` layers of ``env`` with the
        sub-envs' own map (a ``SyncVectorEnv``'s sub-env wrappers are read like :func:`env_action_map`).

    Raises:
        ValueError: another vector action wrapper, a wrapper that changes the action space, or
            sub-envs whose action units cannot be seen to be physical.
        TypeError: a vector observation wrapper sits in ``env``.
    """
    layers, base = _vector_layers(env)
    amap = _sub_env_map(base, physical, who)
    for layer in reversed(layers):
        name = type(layer).__name__
        if isinstance(layer, VectorObservationWrapper):
            raise TypeError(f"{who} needs the raw observation dict, but the vector observation wrapper {name} sits "
                            f"below it; put it outside, e.g. {name}(SafetyFilterVectorWrapper(envs, preset))")
        if isinstance(layer, VectorizeTransformAction) and isinstance(layer.wrapper, (RescaleAction, ClipAction)):
            amap = _through(layer.wrapper, amap, who)
        elif isinstance(layer, VectorActionWrapper):
            raise ValueError(  # noqa: TRY004 (a supported type of wrapper, but not invertible)
                f"{who} cannot map its safe physical action through the vector action wrapper {name} below it (only "
                "RescaleAction and ClipAction are mapped exactly); put action wrappers outside the filter, e.g. "
                "gymnasium.wrappers.vector.RescaleAction(SafetyFilterVectorWrapper(envs, preset), -1, 1)"
            )
        elif layer.single_action_space != layer.env.single_action_space:
            raise ValueError(f"the vector wrapper {name} changes the single action space without being a "
                             f"VectorActionWrapper; {who} cannot tell what it does to actions; put it outside")
    return amap
