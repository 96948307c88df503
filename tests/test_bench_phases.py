"""scripts/bench_phases.py: the per-phase CPU split of the benchmark's lockstep tasks."""

from __future__ import annotations

import csv

import pytest

from scripts import bench_phases


def test_phases_add_up_and_the_records_are_the_tasks_records(tmp_path, capsys):
    out = tmp_path / "records.csv"
    label = "noise_std=0.05;num_obstacles=5"
    specs = [s for s in bench_phases.plan(["table1"], 3, [label], "CBF(Cone)") if not s.method.name.startswith("R")]
    assert {s.method.name for s in specs} == {"CBF(Cone)", "CBF(Cone) (authors' code)"}
    assert {s.label for s in specs} == {label} and len(specs) == 6
    times, steps, records = bench_phases.run(specs, 2)
    assert len(records) == 6 and sum(steps.values()) == sum(r.steps for r in records) > 0
    for row in times.values():
        assert row["policy"] > 0 and row["filter"] > 0 and row["env"] > 0 and row["f_kernel"] > 0
        assert row["f_input"] + row["f_kernel"] + row["f_reference"] <= row["filter"]
        assert abs(sum(row[p] for p in bench_phases.TOP) + row["glue"] - row["total"]) < 1e-9
    from agents.nominal import GoToGoal

    assert "act_batch" in vars(GoToGoal) and GoToGoal.act_batch.__name__ == "act_batch"  # timers removed
    assert not hasattr(GoToGoal.act_batch, "__wrapped__")
    assert bench_phases.main(["--experiments", "table1", "--configs", "2", "--settings", label, "--match",
                              "CVaR(Dist) beta=0.01 (authors", "--vector-envs", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "CVaR(Dist) beta=0.01 (authors' code)" in printed and "per scene step [us]" in printed
    with open(out, newline="") as f:
        assert [row["seed"] for row in csv.DictReader(f)] == ["10000", "10001"]


def test_a_renamed_timing_target_is_an_error_naming_it(monkeypatch):
    from agents.nominal import GoToGoal

    monkeypatch.delattr(GoToGoal, "act_batch")
    with pytest.raises(AttributeError, match=r"GoToGoal\.act_batch"), bench_phases.timed({}):
        pass
