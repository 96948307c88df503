"""scripts/bench_wrapper.py's tail table: the added time's tail and the share of the steps of each route."""

from __future__ import annotations

import numpy as np
import pytest

from scripts import bench_wrapper


def _tables(text: str) -> list[list[dict[str, str]]]:
    """The markdown tables of ``text`` as rows of ``{header: cell}``."""
    tables, header = [], None
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = cells
            tables.append([])
        elif not set(line) <= set("|-"):
            tables[-1].append(dict(zip(header, cells, strict=True)))
    return tables


def test_tail_cells_reads_percentiles_and_route_shares():
    added = np.array([1.0, 2.0, 3.0, 4.0, 100.0]) * 1e-3  # [s]
    routes = np.array([0, 0, 1, 3, 3])
    cells = bench_wrapper.tail_cells(added, routes)
    assert [float(c) for c in cells[:6]] == pytest.approx([3.0, 22.0, 80.8, 96.16, 100.0, 1.5])
    assert [float(c.split()[0]) for c in cells[6:]] == [40.0, 20.0, 0.0, 40.0]
    assert cells[8] == "0.0 (0.0-43.4)"  # Wilson, 0 of 5


def test_tail_table_columns_exist_and_agree(capsys):
    assert bench_wrapper.main(["--obstacles", "20", "--presets", "Proposed", "--steps", "40", "--repeats", "1",
                               "--clock", "cpu"]) == 0
    main, tail = _tables(capsys.readouterr().out)
    assert [row["preset"] for row in main] == [row["preset"] for row in tail] == ["Proposed"]
    row = tail[0]
    assert set(bench_wrapper.TAIL_HEADER) == set(row)
    assert int(row["steps"]) == 40
    shares = [float(row[f"{route} [%]"].split()[0]) for route in bench_wrapper.ROUTES]
    assert sum(shares) == pytest.approx(100.0, abs=0.2)
    assert shares[1] == 0.0  # "Proposed" has no backup layer
    for route in bench_wrapper.ROUTES:
        share, interval = row[f"{route} [%]"].split()
        lo, hi = (float(x) for x in interval.strip("()").split("-"))
        assert lo <= float(share) <= hi
    median, p95, p99, peak = (float(row[f"added, {k} [ms]"]) for k in ("median", "p95", "p99", "max"))
    assert median <= p95 <= p99 <= peak
    assert float(row["added, mean of compiled only [ms]"]) <= peak
    assert float(row["added, mean [ms]"]) == pytest.approx(float(main[0]["added, mean [ms]"]), abs=2e-3)


def test_routes_replay_must_execute_the_recorded_controls():
    nominal, executed, observations, controls = bench_wrapper.record(5, "Proposed", 6, 20000)
    wrapped = bench_wrapper.SafetyFilterWrapper(bench_wrapper.make_env(5), "Proposed")
    routes = bench_wrapper.checked_routes(wrapped.safety_filter, executed, observations, controls)
    assert routes.shape == (6,) and set(routes.tolist()) <= set(range(len(bench_wrapper.ROUTES)))
    executed[0][0] = executed[0][0] + np.float32(0.5)
    with pytest.raises(RuntimeError, match="other controls"):
        bench_wrapper.checked_routes(wrapped.safety_filter, executed, observations, controls)


def test_routes_agree_with_the_single_steps_records():
    """"Proposed" at 20 obstacles: the steps routed to the reference engine are its fallback steps, the others not."""
    nominal, executed, observations, controls = bench_wrapper.record(20, "Proposed", 60, 20000)
    sf = bench_wrapper.SafetyFilterWrapper(bench_wrapper.make_env(20), "Proposed").safety_filter
    routes = bench_wrapper.checked_routes(sf, executed, observations, controls)
    assert 3 in routes  # seeds 20000.. reach steps the kernel finds nothing for
    starts = set(np.cumsum([0, *[len(e) for e in executed[:-1]]]).tolist())
    for i, (obs, u) in enumerate(zip(observations, controls, strict=True)):
        if i in starts:
            sf.reset()
        _, info = sf.filter(obs, u)
        assert info.fallback == (routes[i] == 3), i


def test_phase_times_resets_the_filter_and_the_calibrator_at_each_episode_start(monkeypatch):
    """The breakdown replays the steps as the wrapper ran them: a filter reset and a fresh calibrator per episode."""
    preset = bench_wrapper.DEFAULT_PRESET
    _, _, observations, controls = bench_wrapper.record(5, preset, 6, 20000)
    wrapped = bench_wrapper.SafetyFilterWrapper(bench_wrapper.make_env(5), preset)
    resets, calibrators = [], []
    monkeypatch.setattr(wrapped.safety_filter, "reset", lambda: resets.append(1))
    made = bench_wrapper.Calibrator
    monkeypatch.setattr(bench_wrapper, "Calibrator", lambda settings: calibrators.append(made(settings)) or
                        calibrators[-1])
    out = bench_wrapper.phase_times(wrapped.safety_filter, wrapped, [2, 3, 1], observations, controls)
    assert len(resets) == 3 and len(calibrators) == 3 and len(set(map(id, calibrators))) == 3
    assert all(t.shape == (6,) and np.all(t >= 0) for t in out.values())
