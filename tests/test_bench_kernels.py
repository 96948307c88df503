"""scripts/bench_kernels.py times the kernels the engines' compiled entries run, and stops where it records nothing."""

from __future__ import annotations

import inspect

import pytest

from safety_filter import kernels, make_dynamics
from safety_filter.synthetic import go_to_goal

pytest.importorskip("numba")

from scripts import bench_kernels  # noqa: E402  (after the skip: the script needs the compiled kernels)
from scripts.bench_filter import env_observations  # noqa: E402

TINY = ["--obstacles", "3", "--steps", "4", "--batch", "2", "--repeats", "1"]


def table(out: str) -> dict[tuple[str, str], list[str]]:
    """The printed table's rows by (preset, kernel): their cells after the kernel's name."""
    rows = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) > 3 and cells[2].isdigit():
            rows[(cells[0], cells[1])] = cells[2:]
    return rows


def test_every_step_kernel_and_entry_gets_a_timed_row(capsys):
    """Both step kernels and their entries are recorded, replayed and timed; the kernels' solves are counted."""
    assert bench_kernels.main([*TINY, "--presets", "Proposed", "Proposed (sound)"]) == 0
    rows = table(capsys.readouterr().out)
    assert set(rows) == {("Proposed", "step.step"), ("Proposed", "paper.decide"),
                         ("Proposed (sound)", "sound.step"), ("Proposed (sound)", "sound_entry.decide")}
    for cells in rows.values():
        obstacles, per_env, single, solves = cells[:4]
        assert obstacles == "3" and float(per_env) > 0 and float(single) > 0 and float(solves) >= 1


def test_the_kernel_replay_must_give_the_entry_controls():
    """The kernel replayed on its entry's ``step_arguments`` gives the entry's controls; others stop the script."""
    observations, config = env_observations(3, 2, 0)
    nominal = [go_to_goal(o) for o in observations]
    _, single = bench_kernels.record("Proposed (sound)", observations, nominal, make_dynamics(config), 2)
    calls = single["sound_entry"]
    spec = next(s for s in bench_kernels.ENTRIES if s[0] == "sound_entry")
    rows, kernel_calls = bench_kernels.timed_rows(spec, calls, calls, 1, bench_kernels.CLOCKS["cpu"])
    assert [r[0] for r in rows] == ["sound.step", "sound_entry.decide"] and len(kernel_calls) == len(calls) == 2
    entry, kernel = kernels.module("sound_entry").decide, kernels.module("sound").step
    kernel_after, entry_after = rows[0][6], rows[1][6]
    bench_kernels.check_controls("sound", entry, entry_after, kernel, kernel_after)
    out_f = list(inspect.signature(kernel.py_func).parameters).index("out_f")
    tampered = [list(a) for a in kernel_after]
    tampered[1][out_f] = tampered[1][out_f] + 1e-12
    with pytest.raises(RuntimeError, match="call 1: the kernel replayed on the rebuilt arguments gives other controls"):
        bench_kernels.check_controls("sound", entry, entry_after, kernel, [tuple(a) for a in tampered])


def test_a_preset_that_records_nothing_stops_the_script(capsys):
    """The numpy reference engine calls no compiled entry: no table row, exit status 1 and the reason on stderr."""
    before = kernels.compiled_default()
    kernels.set_compiled(False)
    try:
        assert bench_kernels.main([*TINY, "--presets", "Proposed"]) == 1
    finally:
        kernels.set_compiled(before)
    captured = capsys.readouterr()
    assert table(captured.out) == {}
    assert "preset 'Proposed' recorded no call of kernels.paper.decide" in captured.err


def test_fewer_observations_than_a_batch_time_the_single_steps(capsys):
    """No batch to record (``--steps`` under ``--batch``): the single steps are timed, the batch column is "-"."""
    assert bench_kernels.main(["--obstacles", "3", "--steps", "2", "--batch", "4", "--repeats", "1",
                               "--presets", "Proposed"]) == 0
    rows = table(capsys.readouterr().out)
    assert set(rows) == {("Proposed", "step.step"), ("Proposed", "paper.decide")}
    assert all(cells[1] == "-" and float(cells[2]) > 0 for cells in rows.values())
