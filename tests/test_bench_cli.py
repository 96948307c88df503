"""Command lines: help texts, user errors through the parser, train's budget-sized evaluation, lint, entry points."""

from __future__ import annotations

import importlib
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from crowd_bench import benchmark, evaluate, render, train
from crowd_bench.toml_file import load_toml

ROOT = Path(__file__).resolve().parents[1]


def _help(module, capsys) -> str:
    with pytest.raises(SystemExit) as err:
        module.main(["--help"])
    assert err.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_help_shows_defaults_and_the_lists(capsys):
    text = _help(train, capsys)
    assert "(default: 2000000)" in text and "(default: crowdnav)" in text
    assert "w/o zone: Dist-based" in text and "crowdnav++" in text
    text = _help(benchmark, capsys)
    assert "(default: processes)" in text and "CrowdNav++ + filter" in text and "paper = 10000.." in text
    assert "Proposed" in _help(evaluate, capsys)
    assert "(default: 20)" in _help(render, capsys)


@pytest.mark.parametrize(("argv", "message"), [
    (["--timesteps", "0"], "--timesteps"),
    (["--env", "bogus_field=1"], "bogus_field"),
    (["--filter", "Nope"], "Nope"),
    (["--eval-episodes", "0"], "--eval-episodes"),
])
def test_train_user_errors_go_through_the_parser(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        train.main(argv + ["--out", str(tmp_path)])
    assert err.value.code == 2 and message in capsys.readouterr().err


def test_train_out_must_be_a_folder(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit):
        train.main(["--out", str(tmp_path / "file")])
    assert "folder" in capsys.readouterr().err


def test_final_evaluation_size_follows_the_budget():
    assert train.auto_sizes(2048) == (2, 2)
    assert train.auto_sizes(1_500_000) == (50, 100)
    assert train.auto_sizes(10**9) == (50, 100)


def test_train_records_steps_per_second_before_the_final_evaluations(tmp_path):
    pytest.importorskip("stable_baselines3")
    meta = train.main(["--timesteps", "128", "--n-envs", "2", "--n-steps", "64", "--batch-size", "64",
                       "--n-epochs", "1", "--final-noise-std", "0", "--net-arch", "16", "--env", "time_limit=3",
                       "--no-progress", "--out", str(tmp_path)])
    assert 0 < meta["steps_per_s"] <= meta["steps_per_s_without_eval"] < 1e6  # was 2e12: divisor read too late
    assert meta["seeds"]["test"] == [30000, 30001]
    assert meta["final_eval"]["sigma=0"]["episodes"] == 2


def test_ruff_passes_on_the_harness():
    ruff = shutil.which("ruff") or str(Path(__import__("sys").executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (dev extra)")
    own = ["crowd_bench", *(f"scripts/{n}.py" for n in ("benchmark", "evaluate", "train", "render_episode"))]
    done = subprocess.run([ruff, "check", *own], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_readme_commands_are_console_entry_points():
    scripts = load_toml(ROOT / "pyproject.toml")["project"]["scripts"]
    named = set(re.findall(r"crowd-cvar-[a-z]+", (ROOT / "README.md").read_text()))
    assert {"crowd-cvar-benchmark", "crowd-cvar-evaluate", "crowd-cvar-train", "crowd-cvar-render"} <= named
    for name in named:
        assert name in scripts, name
        module, func = scripts[name].split(":")
        assert callable(getattr(importlib.import_module(module), func))


def test_extras_name_the_optional_engines_and_orca():
    extras = load_toml(ROOT / "pyproject.toml")["project"]["optional-dependencies"]
    assert any(d.startswith("pyrvo") for d in extras["orca"])
    assert any(d.startswith("dask") for d in extras["dask"]) and any(d.startswith("ray") for d in extras["ray"])


def test_train_evaluation_runs_the_benchmark_loop():
    """Regression: train.py's evaluation had its own loop that disagreed with the benchmark on infeasible steps."""
    import gymnasium as gym

    from agents import GoToGoal
    from crowd_bench.metrics import aggregate
    from crowd_bench.runner import run_episode
    from crowd_gym import ENV_ID
    from safety_filter import SafetyFilterWrapper

    overrides = {"num_obstacles": 8, "time_limit": 6.0}
    seeds = [30000, 30001, 30002]
    policy = GoToGoal(max_accel=3.0)
    result = train.evaluate(policy, overrides, seeds, "CBF(Cone)")
    env = SafetyFilterWrapper(gym.make(ENV_ID, **overrides), "CBF(Cone)")
    records = [run_episode(env, policy, s, "deploy") for s in seeds]
    m = aggregate(records)
    assert result["episodes"] == 3 and result["other_rate"] == 0.0
    assert (result["success_rate"], result["collision_rate"], result["timeout_rate"]) == (
        m.sr.value, m.cr.value, m.timeout.value)


def test_console_entry_points_exit_zero(monkeypatch):
    """Every console script of pyproject.toml exits 0: its ``main`` returns records for Python callers,
    which ``sys.exit`` would print and turn into exit status 1."""
    scripts = load_toml(ROOT / "pyproject.toml")["project"]["scripts"]
    assert set(scripts) == {"crowd-cvar-benchmark", "crowd-cvar-evaluate", "crowd-cvar-train", "crowd-cvar-render",
                            "crowd-cvar-demo"}
    for target in scripts.values():
        module_name, func = target.split(":")
        module = importlib.import_module(module_name)
        monkeypatch.setattr(module, "main", lambda: {"records": [1, 2, 3]})
        assert getattr(module, func)() == 0, target


def test_sweep_with_methods_outside_it_is_refused_by_name(tmp_path, capsys):
    """``--methods`` that match none of a sweep's methods: a clear parser error before anything runs."""
    with pytest.raises(SystemExit) as err:
        benchmark.main(["--sweep", str(ROOT / "sweeps" / "table2.toml"), "--methods", "ORCA", "--out", str(tmp_path)])
    assert err.value.code == 2
    assert "none of them is in the sweep's methods" in capsys.readouterr().err
