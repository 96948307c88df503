"""The diagnosis of the default preset's contacts after fallback steps (scripts/fallback_contact_diagnosis.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from crowd_bench.methods import get_method
from scripts import backup_collision_diagnosis as bcd
from scripts import fallback_contact_diagnosis as script

ROOT = Path(__file__).resolve().parents[1]


def runs_by_walking_forward(feasible: list[bool]) -> tuple[int, int]:
    """Independent check of ``since_first_infeasible``: group the infeasible steps front to back."""
    inf = [i for i, f in enumerate(feasible) if not f]
    if not inf:
        return -1, -1
    start = inf[0]
    for prev, cur in zip(inf, inf[1:], strict=False):
        if cur - prev > script.GAP:
            start = cur
    last = len(feasible) - 1
    return last - start, last - inf[-1]


def test_since_first_infeasible_groups_fallback_steps_within_the_gap():
    g = script.GAP
    steps = [True] * 5 + [False] + [True] * (g + 1) + [False] + [True] * (g - 1) + [False, False] + [True] * 2
    # the first infeasible step is more than GAP steps before the second: the run starts at the second
    second = 5 + 1 + g + 1
    assert script.since_first_infeasible(steps) == (len(steps) - 1 - second, 2)
    assert script.since_first_infeasible([True] * 7) == (-1, -1)
    rng = np.random.default_rng(5)
    for _ in range(300):
        flags = list(rng.random(int(rng.integers(1, 80))) > rng.uniform(0.02, 0.5))
        assert script.since_first_infeasible(flags) == runs_by_walking_forward(flags)


def test_sweep_contacts_are_the_collisions_of_the_results_table():
    pq = pytest.importorskip("pyarrow.parquet")
    sweep = ROOT / "sweeps/dev_backup_after_fallback.toml"
    records = ROOT / "docs/results/dev_backup/records.csv"
    table = pq.read_table(ROOT / "docs/results/dev_backup/dev_backup_after_fallback_results.parquet").to_pylist()
    want = sorted((r["seed"], r["steps"], r["filter.backup_escape_horizon"] or 0.0) for r in table
                  if r["outcome"] == "collision")
    got = script.sweep_contacts(str(sweep), str(records))
    assert sorted((seed, steps, dict(m.filter_options).get("backup_escape_horizon", 0.0))
                  for _, m, _, seed, steps in got) == want
    assert want  # the table holds contacts
    for label, _, env, _, _ in got:
        assert f"env.num_obstacles={env['num_obstacles']}" in label


def test_best_control_is_the_grid_best_against_the_true_future():
    env, logs, feasible, collided = bcd.run_logged(get_method("Proposed (backup, escape)"),
                                                   {"num_obstacles": 10, "noise_std": 0.0}, 20247, 3)
    assert len(feasible) == env.unwrapped.steps and len(logs) == 4
    log = logs[0]
    first, target, gap = script.best_control(env, log)
    model = env.unwrapped._params.robot
    future = bcd.true_future(log.snapshot, bcd.HORIZON_STEPS)
    radii = log.snapshot._state.crowd.radii[0] + float(model.radius)
    best = bcd.rollouts(model, np.asarray(log.obs["robot"], float), bcd.grid(model), future, radii)[:, 1].max()
    assert gap == pytest.approx(best, abs=1e-12)
    assert bcd.avoidable(env, log, predicted=False)[1] == (gap > 0.0)
    assert np.all(np.abs(first) <= np.max(model.action_limit) + 1e-12)
    assert np.linalg.norm(target) <= float(model.max_speed) * np.sqrt(2) + 1e-9


@pytest.mark.parametrize(("results", "last"), [
    ("dev_backup_after_fallback_results.parquet", (3.0, None)),
    ("dev_backup_escape_rank_results.parquet", (3.0, "near_clear")),
])
def test_escape_horizon_report_pairs_every_episode_of_the_points(capsys, results, last):
    pq = pytest.importorskip("pyarrow.parquet")
    from scripts import escape_horizon_report as report

    path = ROOT / "docs/results/dev_backup" / results
    table = pq.read_table(path).to_pylist()
    points = {report.point(r) for r in table}
    changes = report.main(["--results", str(path)])  # the default against the last point
    out = capsys.readouterr().out
    for value, side in (((None, None), 0), (last, 1)):
        per_outcome = {o: sum(n for pair, n in changes.items() if pair[side] == o) for o in ("success", "collision")}
        rows = [r for r in table if report.point(r) == value]
        assert per_outcome == {o: sum(r["outcome"] == o for r in rows) for o in ("success", "collision")}
        assert sum(changes.values()) == len(rows)
    assert out.count("| all | all |") == len(points) and out.count("| outcome at the preset |") == len(points) - 1


def test_escape_horizon_report_reads_several_tables_as_one(capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    from scripts import escape_horizon_report as report

    paths = [ROOT / "docs/results/deploy" / f"{name}_results.parquet"
             for name in ("deploy_backup_escape_figure3_400", "deploy_escape_rank_figure3_400")]
    tables = [pq.read_table(p).to_pylist() for p in paths]
    changes = report.main(["--results", *map(str, paths)])
    assert sum(changes.values()) == len(tables[0]) == len(tables[1])  # every test seed paired across the files
    for side, table in enumerate(tables):
        assert sum(n for pair, n in changes.items() if pair[side] == "collision") == sum(
            r["outcome"] == "collision" for r in table)
    assert capsys.readouterr().out.count("| all | all |") == 2


def test_escape_horizon_report_other_fields_and_metrics_on_the_shared_settings(capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    from scripts import escape_horizon_report as report

    paths = [ROOT / "docs/results/deploy" / f"{name}_results.parquet"
             for name in ("deploy_beta_min_figure3_400", "deploy_escape_rank_figure3_400")]
    tables = [pq.read_table(p).to_pylist() for p in paths]
    settings = [{(r["env.num_obstacles"], r["env.noise_std"]) for r in t} for t in tables]
    assert (30, 0.05) in settings[0] - settings[1]  # the floor's sweep has a setting the other lacks
    changes = report.main(["--results", *map(str, paths), "--fields", "filter.backup_escape_rank",
                           "--metrics", "sr", "fallback_contact", "freeze"])
    out = capsys.readouterr().out
    header = out.splitlines()[0]
    assert header.startswith("| N | sigma | filter.backup_escape_rank | episodes | SR | fallback_contact | freeze |")
    rows = [line for line in out.splitlines() if line.startswith("| ") and line.count("|") == header.count("|")]
    assert len(rows) == 1 + 2 * (len(settings[1]) + 1)  # the header, both points per shared setting and pooled
    assert "| 30 | 0.05 |" not in out and out.count("| all | all |") == 2
    assert sum(changes.values()) == len(tables[1])  # every seed of the shared settings paired


def test_listed_contacts_take_env_overrides_and_a_seed_range():
    args = script.build_parser().parse_args([
        "--setting", "20/0", "--env", "obstacle_policy='linear'", "time_limit=30.0", "--configs", "3",
        "--seed-range", "test", "--filter", "backup_escape_horizon=3.0"])
    jobs = script.listed_contacts(args)
    assert [seed for _, _, _, seed, _ in jobs] == [30000, 30001, 30002]
    for label, method, env, _, recorded in jobs:
        assert env == {"num_obstacles": 20, "noise_std": 0.0, "obstacle_policy": "linear", "time_limit": 30.0}
        assert dict(method.filter_options)["backup_escape_horizon"] == 3.0
        assert "obstacle_policy='linear'" in label and recorded == -1
    args = script.build_parser().parse_args(["--setting", "15/0.05", "--seeds", "20003", "30031"])
    assert [(s, e) for _, _, e, s, _ in script.listed_contacts(args)] == [
        (20003, {"num_obstacles": 15, "noise_std": 0.05}), (30031, {"num_obstacles": 15, "noise_std": 0.05})]


def test_contact_cause_names_the_touched_obstacle_and_its_prediction_error():
    env, logs, feasible, collided = bcd.run_logged(get_method("Proposed (backup, escape)"),
                                                   {"num_obstacles": 10, "noise_std": 0.0}, 20247, 6)
    assert collided
    row = script.diagnose(env, logs, feasible)
    cause = script.contact_cause(env, logs, row["last_ok"])
    state, model = env.unwrapped._state, env.unwrapped._params.robot
    c = state.crowd
    gaps = np.linalg.norm(c.positions[0] - state.robot[0, :2], axis=-1) - c.radii[0] - model.radius
    hit = int(np.argmin(gaps))
    assert gaps[hit] < 0.0  # the touched obstacle overlaps the robot
    toward = (c.positions[0, hit] - state.robot[0, :2]) / np.linalg.norm(c.positions[0, hit] - state.robot[0, :2])
    assert cause["robot_in"] == pytest.approx(float(np.dot(state.robot[0, 2:4], toward)), abs=1e-12)
    assert cause["hit_in"] == pytest.approx(-float(np.dot(c.velocities[0, hit], toward)), abs=1e-12)
    lg = logs[-1 - row["last_ok"]]
    o = np.asarray(lg.obs["obstacles"], float)[hit]
    future = bcd.true_future(lg.snapshot, bcd.HORIZON_STEPS)[:, hit]
    pred = [o[:2] + (j + 1) * float(model.dt) * o[2:4] for j in range(bcd.HORIZON_STEPS)]
    assert cause["hit_err"] == pytest.approx(max(np.linalg.norm(p - f) for p, f in zip(pred, future, strict=True)))
    assert cause["hit_turned"] in (True, False)


def test_parked_future_shows_a_turn_at_the_goal():
    env, logs, _, _ = bcd.run_logged(get_method("Proposed (backup, escape)"),
                                     {"num_obstacles": 10, "noise_std": 0.0, "obstacle_policy": "linear"}, 20003, 1)
    snap = logs[0].snapshot
    crowd = snap._state.crowd
    crowd.goals[0, 0] = crowd.positions[0, 0] + 0.05  # obstacle 0 within the turning distance of its goal
    start = crowd.starts[0, 0].copy()
    positions, after = bcd.parked_future(snap, 3)
    assert np.array_equal(after._state.crowd.goals[0, 0], start)  # it turned back towards its start
    np.testing.assert_array_equal(positions, bcd.true_future(snap, 3))


def test_escape_horizon_report_tells_env_fields_apart(capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    from scripts import escape_horizon_report as report

    path = ROOT / "docs/results/deploy/deploy_escape_rank_out_of_model_results.parquet"
    table = pq.read_table(path).to_pylist()
    report.main(["--results", str(path), "--env-fields", "env.obstacle_policy", "env.cooperative",
                 "--fields", "filter.backup_escape_horizon", "filter.backup_escape_rank", "filter.backup_escape_grid"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("| N | sigma | env.obstacle_policy | env.cooperative | filter.backup_escape_horizon |")
    for n in (5, 20):
        want = sorted(r["seed"] for r in table if r["outcome"] == "collision" and r["env.num_obstacles"] == n
                      and r["env.noise_std"] == 0.0 and r["env.obstacle_policy"] == "linear")
        row = [ln for ln in lines if ln.startswith(f"| {n} | 0.0 | linear | None | 3.0 | near_clear | - | 40 |")]
        assert len(row) == 1 and row[0].endswith(f"| {', '.join(map(str, want)) or '-'} |")
    assert sum(ln.startswith("| all | all | all | all |") for ln in lines) == 1
