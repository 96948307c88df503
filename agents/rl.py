"""Trained stable-baselines3 models as navigation policies.

    from agents.rl import load_policy
    policy = load_policy("crowdnav")          # or "crowdnav++", or a path to a model zip
    policy.reset()
    action = policy.act(observation)          # physical units: acceleration [m/s^2] or velocity [m/s]

A model trained by ``scripts/train.py`` acts in [-1, 1] (the env wrapped in ``RescaleAction``);
:class:`SB3Policy` maps that back to the robot's physical limits, read from the metadata json written
next to every model zip (``<model>.json``: its ``env.action_limit`` and ``env.robot``), so that it can
be put in front of a safety filter or an unwrapped env exactly like the other policies (the
``agents.base.Policy`` protocol: ``act(observation) -> np.ndarray``, ``reset()``).

``act`` works for any number of obstacles (both extractors are permutation invariant and pool over
the obstacles present), not only the number the model was trained with.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm

import agents.extractors  # noqa: F401  (the pickled policy_kwargs refer to its classes)

SHIPPED: dict[str, str] = {
    "crowdnav": "crowdnav",
    "crowdnav++": "crowdnav_pp",
    "crowdnav-holonomic": "crowdnav_holonomic",
    "crowdnav++-holonomic": "crowdnav_pp_holonomic",
}
"""Shipped policy name -> file stem in ``agents/weights`` (``<stem>.zip`` + ``<stem>.json``).

"crowdnav" / "crowdnav++": double integrator, trained at sigma = 0.05; "crowdnav-holonomic" /
"crowdnav++-holonomic": holonomic (velocity-controlled) robot, trained at sigma = 0 as in the paper
(``docs/results/rl_holonomic.md``; each json's ``env`` holds the robot model and its ``max_speed``)."""


class SB3Policy:
    """A trained SB3 model behind the ``act(observation) -> physical action`` policy interface.

    :param model: a trained model whose action space is the normalised box [-1, 1]^2.
    :param action_limit: physical per-axis bound the normalised action is scaled to (3 m/s^2 for the
        double integrator, 2 m/s for the holonomic robot by default).
    :param deterministic: act with the mean of the Gaussian (True) or sample from it.
    :param name: label for tables and logs.
    :param metadata: the training metadata (command, seed, budget, env config), if known.
    """

    def __init__(
        self,
        model: BaseAlgorithm,
        action_limit: float,
        deterministic: bool = True,
        name: str = "rl",
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if not action_limit > 0:
            raise ValueError(f"action_limit must be > 0, got {action_limit!r}")
        self.model = model
        self.action_limit = float(action_limit)
        self.deterministic = deterministic
        self.name = name
        self.metadata = metadata or {}
        self._keys = tuple(model.observation_space.spaces)

    @property
    def action_space(self):
        """The model's normalised action space ([-1, 1]^2), i.e. that of :meth:`predict` (not of :meth:`act`)."""
        return self.model.action_space

    def reset(self) -> None:
        """Start of an episode; the policies are feed-forward, so there is nothing to clear."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """One unbatched env observation -> action (2,) float64 in physical units, within +-action_limit."""
        policy = self.model.policy
        batch = {k: th.as_tensor(np.asarray(observation[k]), device=policy.device)[None] for k in self._keys}
        policy.set_training_mode(False)
        with th.no_grad():
            action = policy.get_distribution(batch).get_actions(deterministic=self.deterministic)
        normalised = np.clip(action[0].cpu().numpy().astype(np.float64), -1.0, 1.0)
        return normalised * self.action_limit

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``model.predict`` unchanged (single or batched observations; NORMALISED actions in [-1, 1])."""
        det = self.deterministic if deterministic is None else deterministic
        return self.model.predict(observation, state=state, episode_start=episode_start, deterministic=det)

    def __repr__(self) -> str:
        return f"SB3Policy(name={self.name!r}, action_limit={self.action_limit}, deterministic={self.deterministic})"


def weights_dir() -> Path:
    """Folder of the shipped weights (``agents/weights``)."""
    return Path(__file__).resolve().parent / "weights"


def resolve(name_or_path: str | Path) -> tuple[Path, str]:
    """Shipped name ("crowdnav", "crowdnav++", any case) or a model path -> (zip path, label)."""
    key = str(name_or_path).lower()
    if key in SHIPPED:
        return weights_dir() / f"{SHIPPED[key]}.zip", key
    path = Path(name_or_path)
    if path.suffix != ".zip" and not path.exists():
        path = path.with_name(path.name + ".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no model at {path}; pass a model zip or one of the shipped names {sorted(SHIPPED)}")
    return path, path.stem


def read_metadata(model_path: Path) -> dict[str, Any]:
    """The training metadata json next to a model zip (``<stem>.json``), or {} if there is none."""
    meta = model_path.with_suffix(".json")
    if not meta.is_file():
        return {}
    return json.loads(meta.read_text())


def load_policy(
    name_or_path: str | Path,
    action_limit: float | None = None,
    deterministic: bool = True,
    device: str = "cpu",
) -> SB3Policy:
    """Load a shipped or trained PPO model as an :class:`SB3Policy`.

    :param name_or_path: "crowdnav", "crowdnav++" (shipped weights) or the path of a model zip.
    :param action_limit: physical action bound; by default ``env.action_limit`` from the metadata json.
    :param deterministic: act with the Gaussian mean.
    :param device: torch device of the model.
    :raises FileNotFoundError: no such model.
    :raises ValueError: the action limit is neither given nor in the metadata.
    """
    path, label = resolve(name_or_path)
    if not path.is_file():
        raise FileNotFoundError(f"shipped weights {path} are missing (installed without agents/weights?)")
    metadata = read_metadata(path)
    limit = action_limit if action_limit is not None else metadata.get("env", {}).get("action_limit")
    if limit is None:
        raise ValueError(
            f"{path} has no metadata json with env.action_limit; pass action_limit= (3.0 for the double integrator)"
        )
    model = PPO.load(path, device=device)
    return SB3Policy(model, float(limit), deterministic=deterministic, name=label, metadata=metadata)
