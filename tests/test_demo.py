"""The demo: the default filter against the unfiltered policy, its table and its side-by-side GIF."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from PIL import Image

from crowd_bench import demo
from safety_filter import DEFAULT_PRESET

ROOT = Path(__file__).resolve().parents[1]


def test_demo_compares_the_default_preset_with_the_unfiltered_policy():
    plain, filtered = demo.demo_methods()
    assert plain.filter is None and plain.policy == filtered.policy == "nominal"
    assert filtered.filter == DEFAULT_PRESET


def test_demo_writes_its_table_and_a_side_by_side_gif(tmp_path, capsys):
    results = demo.main(["--configs", "1", "--frames-every", "60", "--out", str(tmp_path)])
    plain, filtered = demo.demo_methods()
    assert list(results) == [plain.name, filtered.name]
    assert all(len(records) == 1 and records[0].seed == 30_000 for records in results.values())
    table = (tmp_path / "demo.md").read_text()
    title, body = table.split("\n\n", 1)
    assert title == f"# {filtered.name} filter vs no filter" and body in capsys.readouterr().out
    for name, records in results.items():
        row = next(line for line in table.splitlines() if line.startswith(f"| {name} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        counts = [int(c.split("/")[0]) for c in cells[1:4]]
        assert sum(counts) == 1 and cells[1 + [o.value for o in demo.COLUMNS].index(records[0].outcome)] == "1/1 (100%)"
    gif = Image.open(tmp_path / "demo.gif")
    steps = max(records[0].steps for records in results.values())
    assert gif.n_frames == -(-steps // 60)  # every 60th step, ending on the last one
    assert gif.size[0] == 2 * gif.size[1] - 40  # two half-size 600 px panels under their label strips


def test_demo_refuses_bad_options(tmp_path):
    (tmp_path / "file").write_text("")
    for argv in (["--configs", "0"], ["--frames-every", "0"], ["--out", str(tmp_path / "file")]):
        with pytest.raises(SystemExit):
            demo.main(argv)


def test_demo_episodes_reproduce_the_committed_records_of_the_same_key():
    seeds = [30_001]
    results = demo.run_table(demo.demo_methods(), seeds, demo.SETTINGS)
    records = [r for rs in results.values() for r in rs]
    committed = {}
    for path in sorted((ROOT / "docs" / "results").glob("*/records.csv")):
        with path.open() as f:
            committed.update({row["key"]: row for row in csv.DictReader(f) if row["key"]})
    matched = [r for r in records if r.key in committed]
    if not matched:
        pytest.skip("no committed record has the key of a demo episode (the default preset changed)")
    for r in matched:
        row = committed[r.key]
        assert (r.outcome, r.steps, r.path_length) == (row["outcome"], int(row["steps"]), float(row["path_length"]))
