"""Every ```python block of the README (and of docs/api.md and docs/guide.md) runs as written, on its own,
from an empty temporary directory.

Convention (stated in docs/guide.md, "Documentation"): only blocks fenced as ```python are executed, each in a
fresh interpreter namespace, so every one of them must be self-contained and fast (a few env steps). Shell
commands are fenced ```bash and sweep files ```toml (validated as sweeps, not run); output or long runs use
```text.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/api.md", "docs/guide.md")


def _blocks(name: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", (ROOT / name).read_text(), flags=re.S | re.M)


CASES = [(name, i) for name in DOCS for i in range(len(_blocks(name, "python")))]


@pytest.mark.parametrize("name, index", CASES, ids=[f"{n}#{i}" for n, i in CASES])
def test_python_block_runs_alone_from_a_temporary_directory(name, index, monkeypatch, tmp_path):
    block = _blocks(name, "python")[index]
    if "stable_baselines3" in block or "agents.rl" in block or "agents.sb3_vec_env" in block:
        pytest.importorskip("stable_baselines3")
    monkeypatch.chdir(tmp_path)
    exec(compile(block, f"{name} python block {index}", "exec"), {"__name__": "__readme__"})  # noqa: S102


def test_the_readme_opens_with_use():
    """Description, GIF and the two set-up commands come first; the first Python example is near the top."""
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    first_code = next(i for i, line in enumerate(lines) if line.startswith("```"))
    assert first_code < 12 and "bash scripts/run.sh demo" in lines[first_code + 1]
    assert "bash scripts/run.sh test" in lines[first_code + 2]
    assert ".gif)" in "\n".join(lines[:first_code])
    first_python = next(i for i, line in enumerate(lines) if line == "```python")
    assert first_python < 60
    assert len(_blocks("README.md", "python")) >= 3
    assert len(lines) < 200  # results and reference live in docs/


def test_readme_python_uses_the_default_preset():
    """The README's examples pass no preset name: they show the default every wrapper shares."""
    for block in _blocks("README.md", "python"):
        assert '"Proposed' not in block, block


def test_doc_links_resolve():
    for name in (*DOCS, "docs/results.md"):
        base = (ROOT / name).parent
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", (ROOT / name).read_text()):
            if "://" not in target:
                assert (base / target).exists(), (name, target)


def test_sweep_examples_are_valid_sweeps():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib

    from crowd_bench.sweep import parse_sweep

    blocks = [b for name in DOCS for b in _blocks(name, "toml")]
    assert blocks
    for block in blocks:
        sweep = parse_sweep(tomllib.loads(block))
        assert sweep.swept and all(p.x in sweep.swept for p in sweep.plots)


def test_version_changelog_citation_and_type_markers():
    """One version everywhere; CHANGELOG and CITATION.cff exist; every package ships its PEP 561 marker."""
    import agents
    import crowd_gym
    import safety_filter
    from crowd_bench.sweep import load_toml

    project = load_toml(ROOT / "pyproject.toml")
    version = project["project"]["version"]
    assert safety_filter.__version__ == crowd_gym.__version__ == agents.__version__ == version
    assert f"version: {version}" in (ROOT / "CITATION.cff").read_text()
    assert f"## [{version}]" in (ROOT / "CHANGELOG.md").read_text()
    data = project["tool"]["setuptools"]["package-data"]
    for package in ("safety_filter", "crowd_gym", "agents", "crowd_bench"):
        assert (ROOT / package / "py.typed").is_file() and "py.typed" in data[package], package
