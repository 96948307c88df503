"""Small helpers shared by the command-line scripts."""

from __future__ import annotations

import argparse
import json
from typing import Any


def key_value(text: str) -> tuple[str, Any]:
    """``"KEY=VALUE"`` -> (key, value); the value is parsed as JSON when it can be (numbers, booleans
    as ``true``/``false``, lists), else kept as text. For ``argparse``'s ``type=``."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value
