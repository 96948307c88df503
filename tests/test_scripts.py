"""End-to-end runs of the commands (two episodes each), resume by content key, and the table guard."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from crowd_bench import benchmark, evaluate, render

ROOT = Path(__file__).resolve().parents[1]


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_benchmark_two_episodes_resumes_and_is_reproducible(tmp_path, capsys):
    args = ["--experiments", "table1", "--methods", "Proposed", "CBF(Cone)", "--configs", "2", "--no-progress"]
    benchmark.main(args + ["--out", str(tmp_path / "a"), "--workers", "1"])
    rows = _rows(tmp_path / "a" / "records.csv")
    assert len(rows) == 4 and {r["seed"] for r in rows} == {"10000", "10001"}
    table = (tmp_path / "a" / "table1.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| Proposed |")).split("|")
    successes = sum(r["outcome"] == "success" for r in rows if r["method"] == "Proposed")
    assert float(row[2].split()[0]) == successes / 2  # our SR, from the episode records
    assert "[" in row[2]  # with its interval
    assert row[10].strip() == "0.917"  # beside the paper's
    assert Image.open(tmp_path / "a" / "table1.png").size[0] > 100
    capsys.readouterr()

    benchmark.main(args + ["--out", str(tmp_path / "a"), "--workers", "1"])  # resume: nothing new, and it says so
    assert "reused 4 of 4 episodes" in capsys.readouterr().out
    assert len(_rows(tmp_path / "a" / "records.csv")) == 4

    benchmark.main(args + ["--out", str(tmp_path / "b"), "--workers", "2"])  # other process layout
    key = lambda r: (r["method"], r["seed"])  # noqa: E731
    a = {key(r): (r["key"], r["outcome"], r["steps"], r["path_length"]) for r in rows}
    b = {key(r): (r["key"], r["outcome"], r["steps"], r["path_length"]) for r in _rows(tmp_path / "b" / "records.csv")}
    assert a == b


def test_a_method_in_two_tables_runs_once_and_counts_once(tmp_path, capsys):
    benchmark.main(["--experiments", "table1", "table2", "--methods", "Proposed", "--configs", "2", "--workers", "1",
                    "--no-progress", "--out", str(tmp_path)])
    assert "2 episodes: table1, table2" in capsys.readouterr().out
    assert len(_rows(tmp_path / "records.csv")) == 2
    for name in ("table1.md", "table2.md"):
        assert "<!-- episodes per row: 2; rows: 1 -->" in (tmp_path / name).read_text()


def test_seed_ranges_and_deploy_protocol_write_their_own_tables(tmp_path):
    out = tmp_path / "d"
    benchmark.main(["--experiments", "table1", "--methods", "Proposed", "--configs", "1", "--seeds", "dev",
                    "--protocol", "deploy", "--no-progress", "--workers", "1", "--out", str(out)])
    rows = _rows(out / "records.csv")
    assert [r["seed"] for r in rows] == ["20000"] and rows[0]["protocol"] == "deploy"
    text = (out / "table1_deploy.md").read_text()
    assert "certified steps" in text and "deadlock" in text and "range `dev`" in text
    assert not (out / "table1.md").exists()


def test_rerun_with_another_robot_reuses_nothing(tmp_path, capsys):
    """Regression: evaluate --robot holonomic into the same folder reused the double-integrator rows."""
    common = ["--policy", "nominal", "--configs", "2", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    evaluate.main(common)
    capsys.readouterr()
    evaluate.main(common + ["--robot", "holonomic"])
    assert "reused 0 of 2 episodes" in capsys.readouterr().out
    rows = _rows(tmp_path / "records.csv")
    assert len(rows) == 4 and len({r["key"] for r in rows}) == 4
    evaluate.main(common + ["--robot", "holonomic"])
    assert "reused 2 of 2 episodes" in capsys.readouterr().out


def test_filter_option_changes_the_key(tmp_path, capsys):
    common = ["--filter", "Proposed", "--configs", "1", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    evaluate.main(common)
    capsys.readouterr()
    evaluate.main(common + ["--filter-option", "beta_u=0.99"])
    assert "reused 0 of 1 episodes" in capsys.readouterr().out


def test_a_subset_does_not_overwrite_the_committed_table(tmp_path):
    """Regression: a 4-configuration subset with --out docs/results replaced table1.md by a one-row table."""
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    shutil.copy(ROOT / "docs" / "results" / "table1.md", results / "table1.md")
    before = (results / "table1.md").read_text()
    args = ["--experiments", "table1", "--methods", "Proposed", "--configs", "4", "--workers", "1", "--no-progress",
            "--out", str(results)]
    with pytest.raises(SystemExit) as err:
        benchmark.main(args)
    assert err.value.code == 2
    assert (results / "table1.md").read_text() == before
    assert not (results / "records.csv").exists()  # refused before running anything
    benchmark.main(args[:5] + ["1"] + args[6:] + ["--allow-partial"])
    assert (results / "table1.md").read_text() != before


def test_evaluate_script_prints_rates_from_its_records(tmp_path, capsys):
    evaluate.main(["--policy", "nominal", "--filter", "RCBF(Cone)", "--configs", "2", "--workers", "1",
                   "--no-progress", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    rows = _rows(tmp_path / "records.csv")
    assert len(rows) == 2
    printed_sr = float(out.split("SR ")[1].split()[0])
    assert printed_sr == sum(r["outcome"] == "success" for r in rows) / 2


def test_user_errors_go_through_the_parser(tmp_path, capsys):
    for argv in (["--configs", "0"], ["--methods", "Nope"], ["--backend", "processes", "--address", "tcp://x:1"],
                 ["--out", str(tmp_path / "f.txt")], ["--sweep", str(tmp_path / "missing.toml")],
                 ["--sweep", str(ROOT / "sweeps" / "table1.toml"), "--experiments", "table2"]):
        (tmp_path / "f.txt").write_text("")
        with pytest.raises(SystemExit) as err:
            benchmark.main(argv + ["--no-progress"])
        assert err.value.code == 2, argv
    with pytest.raises(SystemExit):
        evaluate.main(["--filter", "Proposed", "--filter-option", "not_a_field=1", "--out", str(tmp_path / "e")])
    assert "not_a_field" in capsys.readouterr().err


def test_render_episode_writes_animation_and_panel(tmp_path):
    """One rendered episode: the animation has frames and the panel is a full figure."""
    render.main(["--method", "Proposed", "--num-obstacles", "5", "--seed", "1", "--frames-every", "10",
                 "--out", str(tmp_path)])
    gifs = list(tmp_path.glob("*.gif"))
    panels = list(tmp_path.glob("*_panel.png"))
    assert len(gifs) == 1 and len(panels) == 1
    assert Image.open(gifs[0]).n_frames >= 1
    assert Image.open(panels[0]).size[0] > 500


def test_scripts_are_plain_files_that_call_the_package():
    """scripts/ is no package: the command entry files and the speed scripts run as files, none imports scripts.*."""
    assert not (ROOT / "scripts" / "__init__.py").exists()
    names = ("benchmark", "evaluate", "train", "render_episode", "bench_env", "bench_filter")
    for path in (ROOT / "scripts" / f"{n}.py" for n in names):
        text = path.read_text()
        assert "from scripts" not in text and "import scripts" not in text, path.name
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for script, marker in (("benchmark.py", "--sweep"), ("train.py", "--timesteps")):
        done = subprocess.run([sys.executable, str(ROOT / "scripts" / script), "--help"], capture_output=True,
                              text=True, env=env, cwd=ROOT, timeout=120)
        assert done.returncode == 0 and marker in done.stdout, done.stderr


def test_missing_extras_skip_their_rows_with_a_note(tmp_path, monkeypatch, capsys):
    """Without pyrvo (the orca extra) the ORCA row is skipped with a note, as the RL rows without torch."""
    from crowd_bench import methods

    monkeypatch.setattr(methods, "orca_available", lambda: False)
    monkeypatch.setattr(methods, "rl_available", lambda: False)
    benchmark.main(["--experiments", "table1", "--methods", "Proposed", "ORCA", "CrowdNav", "--configs", "1",
                    "--workers", "1", "--no-progress", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "ORCA row skipped (needs the RVO2 binding: pip install 'crowd-cvar[orca]')" in out
    assert "CrowdNav row skipped (needs the rl extra" in out
    table = (tmp_path / "table1.md").read_text()
    assert "| Proposed |" in table and "| ORCA |" not in table and "| CrowdNav |" not in table


def _script_module(name: str):
    """Load ``scripts/<name>.py`` as a module (scripts/ is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_trajectories_tells_the_sign_of_zero_apart(tmp_path, monkeypatch):
    """The trajectory check compares bytes: -0.0 against 0.0 differs; rollouts stack every output per step."""
    import numpy as np

    compare = _script_module("compare_trajectories")
    monkeypatch.setattr(compare, "CASES", {"a": ("vector", {}), "b": ("single", {})})
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    ours.mkdir()
    theirs.mkdir()
    for folder, zero in ((ours, 0.0), (theirs, -0.0)):
        np.savez(folder / "a.npz", x=np.array([1.0, 2.0]))
        np.savez(folder / "b.npz", x=np.array([zero, 1.0]))
    assert not compare.compare(ours, theirs)
    np.savez(theirs / "b.npz", x=np.array([0.0, 1.0]))
    assert compare.compare(ours, theirs)
    vector = compare.rollout("vector", {"num_obstacles": 5}, 3)
    single = compare.rollout("single", {"num_obstacles": 5}, 3)
    assert vector["step/0/prediction_samples"].shape == (3, compare.NUM_ENVS, 5, 20, 2)
    assert single["step/0/prediction_samples"].shape[0] == 3 * compare.NUM_ENVS // 4


def _write_records(path, rows):
    fields = ("method", "seed", "settings", "outcome", "steps", "min_separation", "fallback_steps", "wall_s",
              "step_ms_mean")
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(dict(zip(fields, row, strict=True)) for row in rows)


def test_method_times_and_compare_records_read_a_records_csv(tmp_path, capsys):
    """The time per method sums each method's episodes; the comparison names the differing episode's outcome and
    leaves out the fields the second table lacks and the methods ``--match`` leaves out."""
    ours, theirs = tmp_path / "ours.csv", tmp_path / "theirs.csv"
    _write_records(ours, [("Proposed", 1, "n=5", "success", 10, 0.5, 0, 1.0, 0.2),
                          ("Proposed", 2, "n=5", "collision", 5, 0.0, 0, 3.0, 0.5),
                          ("ORCA", 1, "n=5", "success", 20, 0.7, "nan", 4.0, 0.1)])
    times = _script_module("method_times")
    assert times.read(str(ours)) == {"Proposed": (2, 15, 4.0, pytest.approx(0.3)), "ORCA": (1, 20, 4.0, 0.1)}
    assert times.main([str(ours), "--match", "Prop"]) == 0
    assert "methods containing 'Prop': 1, 2 episodes, 4.0 s (50.0% of 8.0)" in capsys.readouterr().out
    slower = tmp_path / "slower.csv"  # the other tree: Proposed only, 6 s over 10 steps, no step time recorded
    _write_records(slower, [("Proposed", 1, "n=5", "success", 10, 0.5, 0, 6.0, "")])
    assert times.main([str(ours), "--other", str(slower)]) == 0
    proposed = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("Proposed"))
    cells = [c.strip() for c in proposed.split("|")]
    assert cells[5:] == ["266.667", "0.300", "compiled paper", "6.0", "600.000", "nan", "1.50"], proposed
    compare = _script_module("compare_records")
    with open(theirs, "w", newline="") as f:  # an older table: no fallback_steps column, another outcome
        writer = csv.writer(f)
        writer.writerow(("method", "seed", "settings", "outcome", "steps", "min_separation", "wall_s"))
        writer.writerows([("Proposed", 1, "n=5", "success", 10, 0.5, 9.0),
                          ("Proposed", 2, "n=5", "timeout", 5, 0.0, 9.0), ("ORCA", 1, "n=5", "success", 21, 0.7, 9.0)])
    assert compare.main([str(ours), str(theirs), "--list", "outcome"]) == 1
    out = capsys.readouterr().out
    assert "1 of 3 episodes identical" in out and "not compared): fallback_steps" in out
    assert "outcome differs: settings=n=5, method=Proposed, seed=2: collision (was timeout)" in out
    assert "outcome (1), steps (1)" in out
    assert compare.main([str(ours), str(theirs), "--match", "ORCA"]) == 1
    assert "0 of 1 episodes identical" in capsys.readouterr().out
