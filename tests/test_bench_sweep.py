"""Sweep files: validation, expansion (the committed files equal the paper's experiments), tidy outputs, failures."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from PIL import Image

from crowd_bench import benchmark, runner
from crowd_bench.experiments import experiment_specs
from crowd_bench.methods import get_method
from crowd_bench.paper import EXPERIMENTS
from crowd_bench.seeds import seed_range
from crowd_bench.sweep import load_sweep, parse_sweep, points, sweep_specs

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("file", "experiment"), [("table1", "table1"), ("table2", "table2"), ("figure3", "fig3")])
def test_committed_sweep_files_expand_to_the_paper_experiments(file, experiment):
    sweep = load_sweep(ROOT / "sweeps" / f"{file}.toml")
    exp = EXPERIMENTS[experiment]
    assert sweep.methods == exp.methods and sweep.report == experiment and sweep.configs == 120
    methods = [get_method(m) for m in sweep.methods]
    seeds = seed_range(sweep.seeds, 2)
    from_file = [spec for _, spec in sweep_specs(sweep, methods, seeds)]
    assert len(from_file) == len(set(from_file))
    assert set(from_file) == set(experiment_specs(exp, methods, seeds, sweep.protocols[0]))


@pytest.mark.parametrize(("data", "message"), [
    ({"methods": ["Proposed"], "colour": 1}, "colour"),
    ({"methods": []}, "methods"),
    ({"methods": ["Nope"]}, "Nope"),
    ({"methods": ["Proposed"], "seeds": "train"}, "seeds"),
    ({"methods": ["Proposed"], "protocol": "field"}, "protocol"),
    ({"methods": ["Proposed"], "grid": [{"robot": {"x": [1]}}]}, "robot"),
    ({"methods": ["Proposed"], "grid": [{"env": {"num_obstacles": [5]}}], "plots": [{"metric": "sr", "x": "env.y"}]},
     "env.y"),
    ({"methods": ["Proposed"], "plots": [{"metric": "speed", "x": "protocol"}]}, "speed"),
    ({"methods": ["Proposed"], "configs": 0}, "configs"),
])
def test_bad_sweeps_name_the_key(data, message):
    with pytest.raises(ValueError, match=message):
        parse_sweep(data)


def test_filter_fields_do_not_multiply_unfiltered_methods():
    sweep = parse_sweep({"methods": ["Proposed", "Nominal (no filter)"], "protocol": ["paper", "deploy"],
                         "grid": [{"env": {"num_obstacles": [3, 5]}, "filter": {"beta_u": [0.5, 0.99]}}]})
    pts = points(sweep, [get_method(m) for m in sweep.methods])
    filtered = [p for p in pts if p.method.filter is not None]
    bare = [p for p in pts if p.method.filter is None]
    assert len(filtered) == 2 * 2 * 2 and len(bare) == 2 * 2
    assert {dict(p.method.filter_options)["beta_u"] for p in filtered} == {0.5, 0.99}
    assert all(dict(p.values)["filter.beta_u"] is None for p in bare)
    assert sweep.swept == ["env.num_obstacles", "filter.beta_u", "protocol"]


SWEEP = """
name = "small"
methods = ["Proposed", "Nominal (no filter)"]
seeds = "dev"
configs = 2
[env]
time_limit = 6.0
[[grid]]
env.num_obstacles = [3, 5]
filter.beta_u = [0.5, 0.99]
[[plots]]
metric = "cr"
x = "env.num_obstacles"
"""


def test_sweep_writes_tidy_results_summary_and_plots_and_records_failures(tmp_path, monkeypatch, capsys):
    pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    (tmp_path / "small.toml").write_text(SWEEP)
    real = runner.run_episode

    def flaky(env, policy, seed, *args, **kwargs):
        if seed == 20001:
            raise RuntimeError("injected failure")
        return real(env, policy, seed, *args, **kwargs)

    monkeypatch.setattr(runner, "run_episode", flaky)
    # episode by episode: the injected failure is one episode's (in lockstep it fails its whole group)
    argv = ["--sweep", str(tmp_path / "small.toml"), "--workers", "1", "--no-progress", "--out", str(tmp_path / "o"),
            "--vector-envs", "0"]
    outcomes = benchmark.main(argv)
    points_run = 2 * 2 + 2  # Proposed x N x beta_u, nominal x N
    assert len(outcomes.records) == points_run * 2
    failed = outcomes.failed
    assert len(failed) == points_run and {r.seed for r in failed} == {20001}
    assert all("injected failure" in r.error for r in failed)
    assert "episodes failed" in capsys.readouterr().out

    table = pq.read_table(tmp_path / "o" / "small_results.parquet").to_pylist()
    assert len(table) == points_run * 2
    assert {row["env.num_obstacles"] for row in table} == {3, 5}
    assert {row["filter.beta_u"] for row in table if row["method"] == "Nominal (no filter)"} == {None}
    with open(tmp_path / "o" / "small_summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == points_run and all(row["failed"] == "1" for row in summary)
    assert Image.open(tmp_path / "o" / "small_cr_vs_env_num_obstacles.png").size[0] > 300

    monkeypatch.setattr(runner, "run_episode", real)
    again = benchmark.main(argv)  # failures are reused unless asked
    assert len(again.failed) == points_run
    assert f"reused {points_run * 2} of {points_run * 2}" in capsys.readouterr().out
    retried = benchmark.main(argv + ["--retry-failed"])
    assert not retried.failed
    assert f"rerunning {points_run} failed episodes" in capsys.readouterr().out
    def same(r):
        return (r.key, r.outcome, r.steps, r.path_length)

    assert [same(r) for r in retried.records if r.seed == 20000] == [same(r) for r in outcomes.records
                                                                       if r.seed == 20000]


def test_committed_figure3_sweep_writes_the_paper_report(tmp_path):
    out = tmp_path / "fig3"
    outcomes = benchmark.main(["--sweep", str(ROOT / "sweeps" / "figure3.toml"), "--methods", "CBF(Cone)",
                               "--configs", "1", "--workers", "1", "--no-progress", "--out", str(out)])
    assert len(outcomes.records) == 11  # the distinct settings of Figure 3's three panels
    text = (out / "figure3.md").read_text()
    assert "N=20, sigma=0.05" in text and "<!-- episodes per row: 1; rows: 11 -->" in text
    for name in ("figure3.png", "figure3_sr_vs_env_num_obstacles.png", "figure3_sr_vs_env_noise_std.png"):
        assert Image.open(out / name).size[0] > 300, name


def test_a_report_the_sweep_cannot_fill_is_refused_before_running(tmp_path):
    text = 'methods = ["Proposed"]\nreport = "table1"\nconfigs = 1\n[env]\nnum_obstacles = 3\n'
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(SystemExit, match="needs the settings"):
        benchmark.main(["--sweep", str(tmp_path / "s.toml"), "--no-progress", "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o" / "records.csv").exists()


def test_list_valued_fields_can_be_swept():
    sweep = parse_sweep({"methods": ["Proposed"], "env": {"obstacle_speeds": [0.3, 0.6]},
                         "grid": [{"env": {"obstacle_radii": [[0.3], [0.3, 0.5]]}}]})
    pts = points(sweep, [get_method("Proposed")])
    specs = {runner.EpisodeSpec(p.method, p.env, 20000) for p in pts}
    assert len(specs) == 2
    assert {s.env_config()["obstacle_radii"] for s in specs} == {(0.3,), (0.3, 0.5)}
    assert len({s.key for s in specs}) == 2
