"""Self-describing weights: the metadata json next to every model zip, read and checked without torch.

``scripts/train.py`` (``crowd-cvar-train``) writes ``<model>.json`` beside ``<model>.zip``. Its ``env``
entry says what the model's normalised [-1, 1] action meant in training::

    {"env": {"robot": "holonomic", "action_limit": 1.5, "max_speed": 1.5, ...}, ...}

``robot`` is the robot model (its actions are accelerations [m/s^2] for ``"double_integrator"``,
velocities [m/s] for ``"holonomic"``), ``action_limit`` the physical value of action 1 (``max_accel``
or ``max_speed``), ``max_speed`` [m/s] the speed limit of the training env when it was not the
default. :func:`training_env` turns that into ``CrowdNavConfig`` overrides (what an env must be made
with to run the model as trained); :func:`check_env_matches` refuses an env that differs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

ROBOT_LIMIT = {"double_integrator": "max_accel", "holonomic": "max_speed"}
"""The ``CrowdNavConfig`` field that is the physical value of action 1, per robot model."""


def read_metadata(model_path: Path) -> dict[str, Any]:
    """The training metadata json next to a model zip (``<stem>.json``), or {} if there is none.

    Raises:
        ValueError: the json exists but does not parse (the message names the file).
    """
    meta = Path(model_path).with_suffix(".json")
    if not meta.is_file():
        return {}
    try:
        data = json.loads(meta.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta}: not valid json ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{meta}: expected a json object, got {type(data).__name__}")
    return data


def training_env(metadata: dict[str, Any]) -> dict[str, Any]:
    """``CrowdNavConfig`` overrides that reproduce the robot the model was trained for.

    Returns:
        ``{"robot": ..., "max_accel" or "max_speed": action_limit, "max_speed": ...}`` with only the
        keys the metadata states (empty without metadata).
    """
    env = metadata.get("env") if isinstance(metadata.get("env"), dict) else {}
    out: dict[str, Any] = {}
    robot = env.get("robot")
    if robot is not None:
        out["robot"] = robot
        limit = env.get("action_limit")
        if isinstance(limit, (int, float)) and robot in ROBOT_LIMIT:
            out[ROBOT_LIMIT[robot]] = float(limit)
    if isinstance(env.get("max_speed"), (int, float)):
        out["max_speed"] = float(env["max_speed"])
    return out


def _field(config: Any, name: str) -> Any:
    return config.get(name) if isinstance(config, dict) else getattr(config, name, None)


def check_env_matches(metadata: dict[str, Any], config: Any, what: str = "the model") -> None:
    """The env config (a ``CrowdNavConfig`` or a dict) must be the robot the weights were trained for.

    Checks the robot model and every limit the metadata states (:func:`training_env`); a dict config
    is only checked on the keys it has.

    Raises:
        ValueError: a mismatch; the message names the field, both values and the fix.
    """
    for name, trained in training_env(metadata).items():
        have = _field(config, name)
        if have is None:
            continue
        same = have == trained if isinstance(trained, str) else math.isclose(float(have), trained, rel_tol=1e-9)
        if not same:
            raise ValueError(
                f"{what} was trained with {name}={trained!r} (its metadata json) but the env has {name}={have!r}; "
                f"its actions would mean something else there. Make the env with {name}={trained!r}"
            )
