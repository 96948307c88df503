"""Wrong input to every command is one line naming the option, file or entry; outputs are not silently
replaced; a policy's weights set the robot they were trained for; evaluate fails when nothing was measured."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from crowd_bench import benchmark, evaluate, render, train

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(capsys, run, *needles: str) -> str:
    """``run()`` exits with status 2 and a single ``error:`` line holding every needle; returns it."""
    with pytest.raises(SystemExit) as exc:
        run()
    assert exc.value.code == 2 or (isinstance(exc.value.code, str) and "error:" in exc.value.code)
    err = capsys.readouterr().err if exc.value.code == 2 else exc.value.code
    lines = [line for line in err.strip().splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def test_evaluate_names_a_missing_policy_file(capsys, tmp_path):
    pytest.importorskip("stable_baselines3")
    _one_line_error(capsys, lambda: evaluate.main(["--policy", str(tmp_path / "missing.zip"), "--out", str(tmp_path)]),
                    "--policy", "missing.zip")


def test_evaluate_takes_the_robot_and_limits_from_the_weights_json(capsys, tmp_path):
    """crowdnav++-holonomic without --robot runs holonomic at the json's 1.5 m/s; contradicting options are refused."""
    pytest.importorskip("stable_baselines3")
    args = evaluate.build_parser().parse_args(["--policy", "crowdnav++-holonomic"])
    parser = evaluate.build_parser()
    robot, env_options = evaluate.robot_and_env(parser, args)
    assert robot == "holonomic" and dict(env_options) == {"max_speed": 1.5}
    _one_line_error(capsys, lambda: evaluate.main(["--policy", "crowdnav++-holonomic", "--robot", "double_integrator",
                                                   "--out", str(tmp_path)]), "--robot", "holonomic")
    _one_line_error(capsys, lambda: evaluate.main(["--policy", "crowdnav-holonomic", "--env", "max_speed=2.0",
                                                   "--out", str(tmp_path)]), "max_speed", "1.5")


def test_evaluate_exits_non_zero_when_every_episode_failed(capsys):
    assert evaluate.exit_status(SimpleNamespace(episodes=0, failed=3)) == 1
    assert "every one of the 3 episodes failed" in capsys.readouterr().err
    assert evaluate.exit_status(SimpleNamespace(episodes=2, failed=1)) == 0
    assert evaluate.exit_status(SimpleNamespace(episodes=2, failed=0)) == 0


def test_render_names_an_out_of_range_option(capsys, tmp_path):
    _one_line_error(capsys, lambda: render.main(["--num-obstacles", "500", "--out", str(tmp_path)]),
                    "--num-obstacles", "500")


SWEEP = """
name = "s"
methods = ["Proposed"]
configs = 1
[[grid]]
{grid}
"""


@pytest.mark.parametrize("grid, needles", [
    ("env.num_obstacles = [5, 500]", ("grid[0].env.num_obstacles = 500", "[1, 200]")),
    ("filter.beta_u = [0.5, 'high']", ("grid[0].filter.beta_u = 'high'",)),
    ("env.not_a_field = [1]", ("grid[0].env.not_a_field",)),
])
def test_a_bad_sweep_grid_value_is_one_line_naming_the_file_and_entry(capsys, tmp_path, grid, needles):
    path = tmp_path / "bad.toml"
    path.write_text(SWEEP.format(grid=grid))
    _one_line_error(capsys, lambda: benchmark.main(["--sweep", str(path), "--out", str(tmp_path / "o")]),
                    "bad.toml", *needles)


def test_a_grid_point_refused_only_as_a_combination_is_one_line_naming_the_point(capsys, tmp_path):
    # each value is valid with the other field's first value; the point (1.0, "near_clear") is not
    path = tmp_path / "bad.toml"
    path.write_text(SWEEP.replace('"Proposed"', '"Proposed (backup, escape)"').format(
        grid='filter.backup_escape_horizon = [3.0, 1.0]\nfilter.backup_escape_rank = ["margin", "near_clear"]'))
    _one_line_error(capsys, lambda: benchmark.main(["--sweep", str(path), "--out", str(tmp_path / "o")]),
                    "bad.toml", "grid[0] {", "'filter.backup_escape_horizon': 1.0", "'near_clear'")


def test_a_sweep_summary_is_not_replaced_by_a_smaller_one(capsys, tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(SWEEP.format(grid="env.num_obstacles = [3]"))
    out = tmp_path / "o"
    out.mkdir()
    (out / "s_summary.csv").write_text("method,env.num_obstacles,episodes,failed\nProposed,3,100,0\n")
    _one_line_error(capsys, lambda: benchmark.main(["--sweep", str(path), "--out", str(out), "--no-progress"]),
                    "s_summary.csv", "--overwrite", "100 episodes")


def test_training_does_not_overwrite_an_earlier_model(capsys, tmp_path):
    (tmp_path / "model.zip").write_bytes(b"earlier")
    _one_line_error(capsys, lambda: train.main(["--timesteps", "64", "--out", str(tmp_path)]), "--overwrite",
                    "model.zip")
    assert (tmp_path / "model.zip").read_bytes() == b"earlier"


def test_an_unreachable_dask_address_is_one_line(tmp_path):
    """The console entry point turns the cluster's connect timeout into one line and exit status 2."""
    pytest.importorskip("dask.distributed")
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"}
    env.pop("CROWD_CVAR_TRACEBACK", None)
    code = "import sys; from crowd_bench.evaluate import cli; sys.exit(cli())"
    proc = subprocess.run(
        [sys.executable, "-c", code, "--backend", "dask", "--address", "tcp://127.0.0.1:9", "--configs", "1",
         "--no-progress", "--out", str(tmp_path)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("crowd-cvar-evaluate: error:") and "127.0.0.1:9" in lines[0]
