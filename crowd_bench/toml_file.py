"""TOML files: one reader for sweeps and the project's pyproject.toml (tomllib, or tomli on Python 3.10)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any


def load_toml(path: Path | str) -> dict[str, Any]:
    """Parse a TOML file (tomllib on Python >= 3.11, else the tomli package)."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    with Path(path).open("rb") as f:
        return tomllib.load(f)
