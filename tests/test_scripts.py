"""End-to-end smoke runs of the benchmark, evaluation and rendering scripts (two episodes each)."""

from __future__ import annotations

import csv

from PIL import Image

from scripts import benchmark, evaluate, render_episode


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_benchmark_two_episodes_resumes_and_is_reproducible(tmp_path):
    args = ["--experiments", "table1", "--methods", "Proposed", "CBF(Cone)", "--configs", "2", "--no-progress"]
    benchmark.main(args + ["--out", str(tmp_path / "a"), "--workers", "1"])
    rows = _rows(tmp_path / "a" / "episodes.csv")
    assert len(rows) == 4
    table = (tmp_path / "a" / "table1.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| Proposed |")).split("|")
    successes = sum(r["outcome"] == "success" for r in rows if r["method"] == "Proposed")
    assert float(row[2]) == successes / 2  # our SR, from the episode records
    assert row[10].strip() == "0.917"  # beside the paper's
    assert Image.open(tmp_path / "a" / "table1.png").size[0] > 100

    benchmark.main(args + ["--out", str(tmp_path / "a"), "--workers", "1"])  # resume: nothing new
    assert len(_rows(tmp_path / "a" / "episodes.csv")) == 4

    benchmark.main(args + ["--out", str(tmp_path / "b"), "--workers", "2"])  # other process layout
    key = lambda r: (r["method"], r["seed"])  # noqa: E731
    a = {key(r): (r["outcome"], r["steps"], r["path_length"]) for r in rows}
    b = {key(r): (r["outcome"], r["steps"], r["path_length"]) for r in _rows(tmp_path / "b" / "episodes.csv")}
    assert a == b


def test_evaluate_script(tmp_path, capsys):
    evaluate.main(["--policy", "nominal", "--filter", "RCBF(Cone)", "--configs", "2", "--workers", "1",
                   "--out", str(tmp_path / "e.csv")])
    out = capsys.readouterr().out
    rows = _rows(tmp_path / "e.csv")
    assert len(rows) == 2
    printed_sr = float(out.split("SR ")[1].split()[0])
    assert printed_sr == sum(r["outcome"] == "success" for r in rows) / 2


def test_render_episode_writes_animation_and_panel(tmp_path):
    """One rendered episode: the animation has frames and the panel is a full figure."""
    render_episode.main(["--method", "Proposed", "--num-obstacles", "5", "--seed", "1", "--frames-every", "10",
                         "--out", str(tmp_path)])
    gifs = list(tmp_path.glob("*.gif"))
    panels = list(tmp_path.glob("*_panel.png"))
    assert len(gifs) == 1 and len(panels) == 1
    assert Image.open(gifs[0]).n_frames >= 1
    assert Image.open(panels[0]).size[0] > 500
