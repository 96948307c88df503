"""The README's Python snippets run as written, in order, from the repository root."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_readme_snippets_run(monkeypatch):
    pytest.importorskip("stable_baselines3")
    monkeypatch.chdir(ROOT)
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert len(blocks) >= 3
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own documentation
    assert "safety_filter" in namespace["info"]
    action = np.asarray(namespace["action"])
    assert action.shape == (2,) and np.all(np.abs(action) <= 3.0 + 1e-9)


def test_readme_sweep_example_is_a_valid_sweep():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib

    from crowd_bench.sweep import parse_sweep

    blocks = re.findall(r"```toml\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert blocks
    for block in blocks:
        sweep = parse_sweep(tomllib.loads(block))
        assert sweep.swept and all(p.x in sweep.swept for p in sweep.plots)
