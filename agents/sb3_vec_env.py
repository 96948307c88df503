"""A thin stable-baselines3 ``VecEnv`` over a Gymnasium vector env (the native CrowdNav vector env).

    import gymnasium as gym, crowd_gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor
    from agents.sb3_vec_env import Sb3VecEnv

    venv = gym.make_vec(crowd_gym.ENV_ID, num_envs=64, vectorization_mode="vector_entry_point")
    model = PPO("MultiInputPolicy", VecMonitor(Sb3VecEnv(gym.wrappers.vector.RescaleAction(venv, -1, 1))))

SB3 and Gymnasium 1.x reset finished sub-envs at different times: SB3 expects the step that ends an
episode to return the *next* episode's first observation, with the final one in
``infos[i]["terminal_observation"]``; Gymnasium's ``NEXT_STEP`` autoreset returns the final
observation and resets on the following call. The adapter bridges the two by resetting finished
sub-envs at once through ``reset(options={"reset_mask": done})``, so no step is lost or wasted.
``infos[i]["TimeLimit.truncated"]`` is True when the episode was truncated and not terminated (SB3
then bootstraps the value). Infos come back as one dict per sub-env, as SB3 wants.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)


class Sb3VecEnv(VecEnv):
    """SB3's ``VecEnv`` API (reset, step_async/step_wait, seed, attributes) over ``venv``.

    Args:
        venv: a ``gymnasium.vector.VectorEnv`` (possibly wrapped) with ``AutoresetMode.NEXT_STEP``
            that supports ``options["reset_mask"]``, such as ``CrowdNavVectorEnv``.
    """

    def __init__(self, venv: gym.vector.VectorEnv) -> None:
        mode = venv.metadata.get("autoreset_mode")
        if mode is not AutoresetMode.NEXT_STEP:
            raise ValueError(f"Sb3VecEnv needs a vector env with AutoresetMode.NEXT_STEP, got {mode!r}")
        self.venv = venv
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # ------------------------------------------------------------------ SB3 VecEnv API
    def reset(self) -> VecEnvObs:
        """Reset every sub-env (with the seeds given to :meth:`seed`, if any) and return the observations."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, info = self.venv.reset(seed=seeds, options=self._shared_options())
        self.reset_infos = _split_infos(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the batched actions (num_envs, action_dim) for the next :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every sub-env with the stored actions, resetting finished ones at once (SB3's convention)."""
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        done = np.logical_or(terminated, truncated)
        infos = _split_infos(info, self.num_envs)
        for i in np.flatnonzero(done):
            infos[i]["terminal_observation"] = _row(obs, i)
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        if done.any():
            reset_obs, reset_info = self.venv.reset(options={"reset_mask": done})
            obs = _select(done, reset_obs, obs)
            for i, reset_row in enumerate(_split_infos(reset_info, self.num_envs)):
                if done[i]:
                    self.reset_infos[i] = reset_row
        return obs, np.asarray(reward, dtype=np.float32), done, infos

    def close(self) -> None:
        """Close the underlying vector env."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The vector env's attribute ``attr_name``, once per requested sub-env (shared by all)."""
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Always raise ``AttributeError``: the sub-envs share one batched state."""
        raise AttributeError(f"Sb3VecEnv cannot set {attr_name!r}: the sub-envs share one batched state")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Always raise ``AttributeError``: the sub-envs share one batched state."""
        raise AttributeError(f"Sb3VecEnv cannot call {method_name!r} per sub-env: the sub-envs share one batched state")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No sub-env is wrapped individually (use SB3's ``VecMonitor`` for episode statistics)."""
        return [False for _ in self._get_indices(indices)]

    # ------------------------------------------------------------------ internals
    def _shared_options(self) -> dict[str, Any] | None:
        first = self._options[0]
        if any(o != first for o in self._options[1:]):
            raise ValueError("Sb3VecEnv passes one options dict to the vector env: set the same options for all")
        return dict(first) or None


def _row(obs: dict[str, np.ndarray] | np.ndarray, i: int) -> dict[str, np.ndarray] | np.ndarray:
    """Sub-env ``i``'s observation (a copy) from a batched (dict) observation."""
    if isinstance(obs, dict):
        return {key: value[i].copy() for key, value in obs.items()}
    return obs[i].copy()


def _select(mask: np.ndarray, where_true: Any, where_false: Any) -> Any:
    """Rows of ``where_true`` where ``mask`` (B,) holds, else of ``where_false`` (dicts key by key)."""
    if isinstance(where_true, dict):
        return {key: _select(mask, where_true[key], where_false[key]) for key in where_true}
    m = mask.reshape((-1,) + (1,) * (np.ndim(where_true) - 1))
    return np.where(m, where_true, where_false)


def _split_infos(info: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Gymnasium's vector info layout (arrays plus ``_key`` masks) as one dict per sub-env.

    Each entry is read for the whole batch at once (:func:`_entries`); a key without its mask is every sub-env's.
    """
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in info.items():
        if key.startswith("_"):
            continue
        present = info.get(f"_{key}")
        indices = range(num_envs) if present is None else _indices(present)
        entries = _split_infos(value, num_envs) if isinstance(value, dict) else _entries(value, indices)
        for i in indices:
            out[i][key] = entries[i]
    return out


def _entries(value: Any, indices: Sequence[int]) -> Sequence[Any] | dict[int, Any]:
    """Sub-env i's entry of a batched info ``value`` for each i of ``indices``, as :func:`_item` of ``value[i]``.

    A 1-D numeric array gives its Python scalars at once (``tolist``, the same scalars as ``value[i].item()``); an
    array of more dimensions its rows (views, as ``value[i]``); anything else is read entry by entry.
    """
    if isinstance(value, np.ndarray) and value.ndim >= 1 and value.dtype != object:
        return value.tolist() if value.ndim == 1 else list(value)
    return {i: _item(value[i]) for i in indices}


def _indices(present: Iterable[bool] | np.ndarray) -> Sequence[int]:
    """The sub-envs whose mask entry is set, in order (a range where every entry is: the common case)."""
    mask = np.asarray(present)
    return range(mask.shape[0]) if mask.ndim == 1 and mask.all() else np.flatnonzero(mask).tolist()


def _item(value: Any) -> Any:
    """A numpy scalar as a Python scalar (arrays and other objects unchanged)."""
    return value.item() if isinstance(value, np.generic) else value
