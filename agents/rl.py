"""Trained stable-baselines3 models as navigation policies.

    from agents.rl import load_policy
    policy = load_policy("crowdnav", env=env) # or "crowdnav++", or a path; env= checks robot and layout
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

from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import BaseModel

import agents.extractors  # noqa: F401  (the pickled policy_kwargs refer to its classes)
from agents.metadata import check_env_matches, read_metadata, training_env

__all__ = ["SHIPPED", "SB3Policy", "check_observation_layout", "check_robot", "gaussian_mean", "load_policy",
           "read_metadata",
           "resolve", "training_env", "weights_dir"]

SHIPPED: dict[str, str] = {
    "crowdnav": "crowdnav",
    "crowdnav++": "crowdnav_pp",
    "crowdnav-holonomic": "crowdnav_holonomic",
    "crowdnav++-holonomic": "crowdnav_pp_holonomic",
    "crowdnav-filter-trained": "crowdnav_filter_trained",
    "crowdnav-holonomic-sound-trained": "crowdnav_holonomic_sound",
    "crowdnav++-holonomic-sound-trained": "crowdnav_pp_holonomic_sound",
    "crowdnav-diffcvar": "crowdnav_diffcvar",
}
"""Shipped policy name -> file stem in ``agents/weights`` (``<stem>.zip`` + ``<stem>.json``).

"crowdnav" / "crowdnav++": double integrator, trained at sigma = 0.05; "crowdnav-holonomic" /
"crowdnav++-holonomic": holonomic (velocity-controlled) robot, trained at sigma = 0 as in the paper
(``docs/results/rl_holonomic.md``; each json's ``env`` holds the robot model and its ``max_speed``);
"crowdnav-filter-trained": double integrator, "crowdnav" fine-tuned with the Proposed filter (adaptive
beta) in the training loop (``docs/results/learned_risk.md``); "crowdnav-holonomic-sound-trained" /
"crowdnav++-holonomic-sound-trained": the holonomic policies fine-tuned at sigma = 0.05 with the
"Proposed (sound)" filter in the training loop (``docs/results/rl_holonomic.md``); "crowdnav-diffcvar":
"crowdnav-holonomic" fine-tuned on the env preset "diffcvar" with "Proposed (backup)" in the training loop
(``docs/results/diffcvar.md``; the json's ``command`` regenerates it)."""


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
        self._rowwise: Any = None  # the row-independent copy of the policy (act_batch), False if unsupported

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
        return self._act(policy, batch)[0]

    def act_batch(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        """A batch of B env observations (each key with a leading axis B) -> actions (B, 2) float64, physical units.

        Row i is, bit for bit, ``act`` of observation i alone, whatever the other rows: a deterministic policy
        runs one forward pass of :func:`agents.batch_forward.rowwise_policy` (a policy it cannot make
        row-independent, or a stochastic one, acts row by row).
        """
        rowwise = self._rowwise_policy() if self.deterministic else None
        if rowwise is None:
            count = len(observations[self._keys[0]])
            return np.stack([self.act({k: observations[k][i] for k in self._keys}) for i in range(count)])
        device = rowwise.device
        return self._act(rowwise, {k: th.as_tensor(np.asarray(observations[k]), device=device) for k in self._keys})

    def _act(self, policy: Any, batch: dict[str, th.Tensor]) -> np.ndarray:
        """SB3's forward of ``policy`` (in eval mode) on observations (B, ...) -> physical actions (B, 2) float64.

        A deterministic Gaussian policy's action is the mean, the output of its action head: it is computed without
        building the distribution (:func:`gaussian_mean`, the same operations as SB3's ``get_distribution``).
        """
        with th.no_grad():
            if self.deterministic and type(getattr(policy, "action_dist", None)) is DiagGaussianDistribution:
                action = gaussian_mean(policy, batch)
            else:
                action = policy.get_distribution(batch).get_actions(deterministic=self.deterministic)
        normalised = np.clip(action.cpu().numpy().astype(np.float64), -1.0, 1.0)
        return normalised * self.action_limit

    def _rowwise_policy(self) -> Any:
        """The row-independent copy of the model's policy (built once; None where it cannot be built)."""
        if self._rowwise is None:
            from agents.batch_forward import rowwise_policy

            try:
                self._rowwise = rowwise_policy(self.model.policy)
            except ValueError:
                self._rowwise = False
            else:
                self._rowwise.set_training_mode(False)  # the copy only ever serves act_batch
        return self._rowwise or None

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


def gaussian_mean(policy: Any, batch: dict[str, th.Tensor]) -> th.Tensor:
    """The mean action (B, 2) of an SB3 actor-critic ``policy`` with a diagonal Gaussian on observations (B, ...).

    SB3's ``get_distribution(batch).mode()`` without the distribution: the actor's features, its latent and the
    action head, the tensor the distribution's mean is.
    """
    features = BaseModel.extract_features(policy, batch, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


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


PER_OBSTACLE_KEYS = ("obstacles", "obstacle_mask", "prediction_samples", "prediction_weights", "predicted_positions")
"""Observation keys with one row per obstacle: their first axis (N) may differ between training and use."""


def load_policy(
    name_or_path: str | Path,
    action_limit: float | None = None,
    deterministic: bool = True,
    device: str = "cpu",
    env: Any = None,
) -> SB3Policy:
    """Load a shipped or trained PPO model as an :class:`SB3Policy`.

    Args:
        name_or_path: "crowdnav", "crowdnav++" (shipped weights) or the path of a model zip.
        action_limit: physical action bound; by default ``env.action_limit`` from the metadata json.
        deterministic: act with the Gaussian mean.
        device: torch device of the model.
        env: the env the policy will act in (any wrapping; its ``unwrapped.config`` is read), or its
            ``CrowdNavConfig`` / a dict with ``robot``. When given, the weights must have been trained
            for that robot model (:func:`check_robot`) and its limits (``action_limit``, ``max_speed``
            of the json: :func:`agents.metadata.check_env_matches`), and for the observation layout
            (:func:`check_observation_layout`). Make the env from the json with
            ``gym.make("CrowdNav-CVaR-v0", **training_env(read_metadata(path)))``.

    Raises:
        FileNotFoundError: no such model.
        ValueError: the action limit is neither given nor in the metadata, or the weights do not match
            ``env`` (robot model, limits, observation keys or per-obstacle feature shapes).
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
    if env is not None:
        check_robot(metadata, env, str(path))
        check_env_matches(metadata, _env_config(env), str(path))
    model = PPO.load(path, device=device)
    if env is not None and hasattr(env, "observation_space"):
        check_observation_layout(model.observation_space, env.observation_space, str(path))
    return SB3Policy(model, float(limit), deterministic=deterministic, name=label, metadata=metadata)


def _env_config(env: Any) -> Any:
    """``env.unwrapped.config`` of an env, or the argument (a config or a dict)."""
    unwrapped = getattr(env, "unwrapped", None)
    return getattr(unwrapped, "config", None) if unwrapped is not None else env


def check_robot(metadata: dict[str, Any], env: Any, what: str = "the model") -> None:
    """The weights' robot model (metadata ``env.robot``) must be the env's.

    Args:
        metadata: the training metadata (:func:`read_metadata`).
        env: an env, its ``CrowdNavConfig`` or a dict with ``robot``.
        what: the model's name or path, for the message.

    Raises:
        ValueError: the env's robot is unreadable, the metadata has no robot, or it names another one.
    """
    config = _env_config(env)
    robot = config.get("robot") if isinstance(config, dict) else getattr(config, "robot", None)
    if robot is None:
        raise ValueError(f"cannot read the env's robot model from {env!r}; pass the env or its CrowdNavConfig")
    trained = metadata.get("env", {}).get("robot")
    if trained is None:
        raise ValueError(
            f"{what} has no metadata json with env.robot, so its robot model cannot be checked against the env's "
            f"({robot!r}); write <model>.json with {{'env': {{'robot': ..., 'action_limit': ...}}}} next to the zip"
        )
    if trained != robot:
        raise ValueError(
            f"{what} was trained for robot={trained!r} but the env's robot is {robot!r}; its actions mean "
            f"{'accelerations' if trained == 'double_integrator' else 'velocities'} there. Load weights trained "
            f"for {robot!r} or make the env with robot={trained!r}"
        )


def check_observation_layout(trained: Any, current: Any, what: str = "the model") -> None:
    """The model's observation keys and per-obstacle feature shapes must be the env's.

    The number of obstacles (first axis of :data:`PER_OBSTACLE_KEYS`) may differ: the extractors pool
    over obstacles. Every other axis (robot features, obstacle features, samples, horizon) must agree.

    Args:
        trained: the model's ``observation_space`` (a ``gymnasium.spaces.Dict``).
        current: the env's ``observation_space``.
        what: the model's name or path, for the message.

    Raises:
        ValueError: the env's observation is not a Dict, a key of the model is missing, or a shape differs.
    """
    want = getattr(trained, "spaces", {})
    have = getattr(current, "spaces", None)
    if have is None:
        raise ValueError(f"{what} needs a Dict observation with keys {sorted(want)}; the env's is {current}")
    for key, space in want.items():
        if key not in have:
            raise ValueError(f"{what} reads observation[{key!r}], which the env does not provide (keys {sorted(have)})")
        a, b = tuple(space.shape), tuple(have[key].shape)
        if key in PER_OBSTACLE_KEYS:
            a, b = a[1:], b[1:]
        if a != b:
            raise ValueError(
                f"{what} was trained with observation[{key!r}] of shape {tuple(space.shape)}, the env gives "
                f"{tuple(have[key].shape)} (only the number of obstacles may differ)"
            )
