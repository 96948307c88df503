"""Sweeps: a TOML file describing a grid over env fields, filter fields, methods, seeds and protocols.

A sweep file::

    name = "figure3"                       # stem of the output files
    report = "fig3"                        # optional: also write this paper experiment's report
    methods = ["Proposed", "CBF(Cone)"]    # method names (crowd_bench.methods.METHODS)
    protocol = "paper"                     # or a list: ["paper", "deploy"] (then swept)
    seeds = "paper"                        # named seed range: paper, dev, test
    configs = 120                          # configurations per point
    [env]                                  # fixed CrowdNavConfig overrides
    time_limit = 50.0
    [filter]                               # fixed FilterConfig overrides (filtered methods only)
    [[grid]]                               # the sweep is the union of every grid's product
    env.num_obstacles = [5, 10, 15, 20]
    env.noise_std = [0.0, 0.05]
    filter.beta_u = [0.5, 0.99]
    [[plots]]                              # metric against a swept field, one line per other combination
    metric = "sr"
    x = "env.num_obstacles"

Outputs under ``--out``: ``records.csv`` (the resumable log), ``NAME_results.parquet`` (one tidy row per
episode with the swept fields as columns; ``NAME_results.csv`` without pyarrow), ``NAME_summary.md`` and
``NAME_summary.csv`` (aggregates with 95% Wilson intervals) and ``NAME_METRIC_vs_FIELD.png``.
"""

from __future__ import annotations

import argparse
import csv
import itertools
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowd_bench.engine import Engine
from crowd_bench.experiments import write_experiment
from crowd_bench.harness import Outcomes, execute
from crowd_bench.methods import Method, get_method, split_available
from crowd_bench.metrics import Metrics, aggregate, metric_value
from crowd_bench.paper import EXPERIMENTS
from crowd_bench.records import EpisodeRecord
from crowd_bench.reports import PlotPoint, accounting_metrics, fmt_metric, plot_metric
from crowd_bench.runner import EpisodeSpec, freeze
from crowd_bench.schema import METRIC_NAMES, Protocol
from crowd_bench.seeds import SEED_RANGES, seed_range
from crowd_bench.toml_file import load_toml

SWEEP_KEYS = ("name", "report", "methods", "protocol", "seeds", "configs", "env", "filter", "grid", "plots")
GRID_SCOPES = ("env", "filter")
SUMMARY_METRICS = ("sr", "fr", "cr", "timeout", "infeasible_steps", "certified_steps", "deadlock",
                   "fallback_contact", "atl", "att", "step_ms_mean")


@dataclass(frozen=True)
class Plot:
    """A plot of ``metric`` (one of :data:`crowd_bench.schema.METRIC_NAMES`) against swept field ``x``."""

    metric: str
    x: str


@dataclass(frozen=True)
class Sweep:
    """A validated sweep (see the module docstring for the file format).

    Attributes:
        name: stem of the output files.
        report: a paper experiment whose report is also written (or None).
        methods: method names.
        protocols: protocols (swept when more than one).
        seeds: named seed range.
        configs: configurations per point.
        env, filter: fixed overrides as sorted (field, value) pairs.
        grids: each grid as sorted ("env.FIELD" or "filter.FIELD", values) pairs.
        plots: plots to draw.
    """

    name: str
    report: str | None
    methods: tuple[str, ...]
    protocols: tuple[Protocol, ...]
    seeds: str
    configs: int
    env: tuple[tuple[str, Any], ...]
    filter: tuple[tuple[str, Any], ...]
    grids: tuple[tuple[tuple[str, tuple[Any, ...]], ...], ...]
    plots: tuple[Plot, ...]

    @property
    def swept(self) -> list[str]:
        """Swept field names in order ("env.x", "filter.y", then "protocol" when several)."""
        names = list(dict.fromkeys(field for grid in self.grids for field, _ in grid))
        return names + (["protocol"] if len(self.protocols) > 1 else [])


def _flatten_grid(grid: dict[str, Any], where: str) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    out = []
    for scope, fields in grid.items():
        if scope not in GRID_SCOPES or not isinstance(fields, dict):
            raise ValueError(f"{where}: {scope!r} is not allowed; grid keys are env.FIELD or filter.FIELD")
        for field, values in fields.items():
            values = values if isinstance(values, list) else [values]
            if not values:
                raise ValueError(f"{where}: {scope}.{field} has no values")
            out.append((f"{scope}.{field}", tuple(freeze(v) for v in values)))
    return tuple(sorted(out))


def parse_sweep(data: dict[str, Any], source: str = "sweep") -> Sweep:
    """Validate a parsed sweep file; errors name the key and the allowed values."""
    unknown = sorted(set(data) - set(SWEEP_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}; allowed: {list(SWEEP_KEYS)}")
    methods = data.get("methods")
    if not methods or not isinstance(methods, list):
        raise ValueError("methods must be a non-empty list of method names")
    for name in methods:
        get_method(name)
    report = data.get("report")
    if report is not None and report not in EXPERIMENTS:
        raise ValueError(f"report = {report!r} is not allowed; choose one of {list(EXPERIMENTS)}")
    protocols = data.get("protocol", Protocol.PAPER.value)
    protocols = tuple(Protocol.parse(p) for p in (protocols if isinstance(protocols, list) else [protocols]))
    seeds = data.get("seeds", "paper")
    if seeds not in SEED_RANGES:
        raise ValueError(f"seeds = {seeds!r} is not allowed; choose one of {list(SEED_RANGES)}")
    configs = data.get("configs", 120)
    seed_range(seeds, configs)  # validates configs
    grids = tuple(_flatten_grid(g, f"grid[{i}]") for i, g in enumerate(data.get("grid", [{}])))
    plots = []
    for i, p in enumerate(data.get("plots", [])):
        if set(p) != {"metric", "x"}:
            raise ValueError(f"plots[{i}] needs exactly the keys 'metric' and 'x', got {sorted(p)}")
        if p["metric"] not in METRIC_NAMES:
            raise ValueError(f"plots[{i}].metric = {p['metric']!r} is not allowed; choose one of {list(METRIC_NAMES)}")
        plots.append(Plot(p["metric"], p["x"]))
    sweep = Sweep(
        name=str(data.get("name", Path(source).stem)), report=report, methods=tuple(methods), protocols=protocols,
        seeds=seeds, configs=configs,
        env=tuple(sorted((k, freeze(v)) for k, v in data.get("env", {}).items())),
        filter=tuple(sorted((k, freeze(v)) for k, v in data.get("filter", {}).items())),
        grids=grids, plots=tuple(plots),
    )
    for p in sweep.plots:
        if p.x not in sweep.swept:
            raise ValueError(f"plots: x = {p.x!r} is not a swept field; swept: {sweep.swept}")
    check_values(sweep)
    return sweep


def check_values(sweep: Sweep) -> None:
    """Every fixed override and every grid value must be a valid env / filter field value on its own.

    Each ``env.FIELD`` value is checked in a ``CrowdNavConfig`` with the fixed ``[env]`` overrides and the first
    value of the grid's other ``env`` fields (a field that needs another, as ``noise_mixture_rotations`` a preset's
    velocity noise, can be swept with it), each
    ``filter.FIELD`` value likewise in the ``FilterConfig`` of every filtered method with the fixed ``[filter]``
    overrides and the first value of the grid's other ``filter`` fields (``backup_escape_rank`` with a
    ``backup_escape_horizon``), so that a typo or an out-of-range value is one error naming the entry before any
    episode; then every point of a grid's ``env`` fields and of its ``filter`` fields (a combination of values,
    each valid on its own, that is refused together is one error naming the point).

    Raises:
        ValueError: ``"env: ..."``, ``"filter: ..."``, ``"grid[i].env.FIELD = VALUE: ..."`` or ``"grid[i] {point}:
            ..."`` with the reason.
    """
    from crowd_gym import CrowdNavConfig
    from safety_filter import make_config

    env = dict(sweep.env)
    filtered = [m for m in (get_method(n) for n in sweep.methods) if m.filter is not None]

    def filters(options: dict[str, Any]) -> None:
        for m in filtered:
            make_config(m.filter, **{**dict(m.filter_options), **options})

    for where, check in (("env", lambda: CrowdNavConfig.from_kwargs(**env)),
                         ("filter", lambda: filters(dict(sweep.filter)))):
        try:
            check()
        except (ValueError, TypeError) as err:
            raise ValueError(f"{where}: {err}") from None
    for i, grid in enumerate(sweep.grids):
        firsts = {scope: {f.split(".", 1)[1]: v[0] for f, v in grid if f.startswith(f"{scope}.") and len(v)}
                  for scope in ("env", "filter")}
        for field, values in grid:
            scope, name = field.split(".", 1)
            for value in values:
                try:
                    if scope == "env":
                        CrowdNavConfig.from_kwargs(**{**env, **firsts["env"], name: value})
                    else:
                        filters({**dict(sweep.filter), **firsts["filter"], name: value})
                except (ValueError, TypeError) as err:
                    raise ValueError(f"grid[{i}].{field} = {value!r}: {err}") from None
        _check_points(i, grid, lambda point: CrowdNavConfig.from_kwargs(**{**env, **point}), "env")
        _check_points(i, grid, lambda point: filters({**dict(sweep.filter), **point}), "filter")


def _check_points(i: int, grid: Any, check: Any, scope: str) -> None:
    """Every combination of grid ``i``'s ``scope`` fields (the grid is their product) passes ``check``.

    A value valid with the others' first values can still be refused with another one (``backup_escape_rank =
    "near_clear"`` with a ``backup_escape_horizon`` below ``backup_horizon``); each point is checked, so that such
    a combination is one error before any episode.

    Raises:
        ValueError: ``"grid[i] {FIELD: VALUE, ...}: ..."`` with the reason.
    """
    fields = [(f.split(".", 1)[1], list(v)) for f, v in grid if f.startswith(f"{scope}.")]
    if len(fields) < 2:  # one field: every value was checked on its own
        return
    names = [name for name, _ in fields]
    for values in itertools.product(*(v for _, v in fields)):
        point = dict(zip(names, values, strict=True))
        try:
            check(point)
        except (ValueError, TypeError) as err:
            shown = {f"{scope}.{name}": value for name, value in point.items()}
            raise ValueError(f"grid[{i}] {shown}: {err}") from None


def check_summary(path: Path, episodes: int, rows: int, overwrite: bool) -> None:
    """Refuse to replace a sweep summary that holds more episodes or rows than the run about to write it.

    Args:
        path: the existing ``NAME_summary.csv`` (nothing to check when it does not exist).
        episodes: episodes the new summary will count (failed ones included).
        rows: rows (points x methods) of the new summary.
        overwrite: replace it anyway (``--overwrite``).

    Raises:
        SystemExit: one line naming the file, both sizes and the options.
    """
    if overwrite or not path.is_file():
        return
    with path.open(newline="") as f:
        old = list(csv.DictReader(f))
    try:
        old_episodes = sum(int(r["episodes"]) + int(r["failed"]) for r in old)
    except (KeyError, ValueError):
        old_episodes = 0
    if old_episodes > episodes or len(old) > rows:
        raise SystemExit(
            f"crowd-cvar-benchmark: error: {path} holds {old_episodes} episodes in {len(old)} rows; this run would "
            f"replace it with {episodes} in {rows}: pass --overwrite to replace it, or choose another --out"
        )


def load_sweep(path: Path | str) -> Sweep:
    """Read and validate a sweep file."""
    return parse_sweep(load_toml(path), str(path))


@dataclass(frozen=True)
class Point:
    """One point of a sweep: a method with its filter overrides, env overrides, protocol, swept values."""

    method: Method
    env: tuple[tuple[str, Any], ...]
    protocol: Protocol
    values: tuple[tuple[str, Any], ...]


def points(sweep: Sweep, methods: list[Method]) -> list[Point]:
    """Every distinct point of ``sweep`` for ``methods`` (filter fields do not apply to unfiltered methods)."""
    out: dict[tuple, Point] = {}
    for grid in sweep.grids:
        fields = [f for f, _ in grid]
        for combo in itertools.product(*(v for _, v in grid)):
            chosen = dict(zip(fields, combo, strict=True))
            env = {**dict(sweep.env), **{f[4:]: v for f, v in chosen.items() if f.startswith("env.")}}
            options = {**dict(sweep.filter), **{f[7:]: v for f, v in chosen.items() if f.startswith("filter.")}}
            for method in methods:
                m = method.with_filter_options(**options)
                vals = {f: (None if f.startswith("filter.") and m.filter is None else v) for f, v in chosen.items()}
                for protocol in sweep.protocols:
                    if len(sweep.protocols) > 1:
                        vals["protocol"] = protocol.value
                    key = (m.name, tuple(sorted(env.items())), protocol, tuple(sorted(vals.items(), key=str)))
                    out.setdefault(key, Point(m, tuple(sorted(env.items())), protocol, tuple(vals.items())))
    return list(out.values())


def sweep_specs(sweep: Sweep, methods: list[Method], seeds: list[int]) -> list[tuple[Point, EpisodeSpec]]:
    """(point, episode) for every point and seed."""
    return [(p, EpisodeSpec(p.method, p.env, seed, p.protocol)) for p in points(sweep, methods) for seed in seeds]


def write_tidy(rows: list[dict[str, Any]], out: Path, stem: str) -> Path:
    """One row per episode as Parquet (pyarrow) or, without pyarrow, CSV; returns the path written."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        path = out / f"{stem}_results.csv"
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        return path
    path = out / f"{stem}_results.parquet"
    columns = {k: [_cell(r[k]) for r in rows] for k in rows[0]}
    pq.write_table(pa.table(columns), path)
    return path


def _cell(value: Any) -> Any:
    return value if value is None or isinstance(value, (bool, int, float, str)) else str(value)


def summarize(sweep: Sweep, pairs: list[tuple[Point, EpisodeSpec]], records: list[EpisodeRecord], out: Path) -> str:
    """Write ``NAME_summary.md`` / ``.csv`` (aggregates with 95% intervals) and the plots; returns the markdown.

    The columns are :data:`SUMMARY_METRICS`, then the collision, freeze and coverage metrics
    (:data:`crowd_bench.reports.ACCOUNTING_COLUMNS`) that some row's records have (``-`` in the other rows).
    """
    groups: dict[tuple[str, tuple], list[EpisodeRecord]] = defaultdict(list)
    for (point, _), record in zip(pairs, records, strict=True):
        groups[(point.method.name, point.values)].append(record)
    swept = sweep.swept
    summary = {group: aggregate(recs) for group, recs in groups.items()}
    extras = accounting_metrics(summary.values())
    head = ["method", *swept, "episodes", "failed", *SUMMARY_METRICS, *extras]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    table_rows = []
    for (method, values), m in summary.items():
        vals = dict(values)
        cells = [fmt_metric(m, k) for k in (*SUMMARY_METRICS, *extras)]
        row_cells = [method, *(str(vals.get(f, "-")) for f in swept), str(m.episodes), str(m.failed), *cells]
        lines.append("| " + " | ".join(row_cells) + " |")
        table_rows.append(_summary_row(method, vals, swept, m, extras))
    text = "\n".join(lines) + "\n"
    (out / f"{sweep.name}_summary.md").write_text(
        f"# Sweep {sweep.name}\n\n{sweep.configs} configurations per point (seeds `{sweep.seeds}`); rates with "
        f"their 95% Wilson intervals.\n\n{text}")
    with (out / f"{sweep.name}_summary.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table_rows[0]))
        writer.writeheader()
        writer.writerows(table_rows)
    for plot in sweep.plots:
        draw(summary, swept, plot, out / f"{sweep.name}_{plot.metric}_vs_{plot.x.replace('.', '_')}.png")
    return text


def _summary_row(method: str, vals: dict[str, Any], swept: list[str], m: Metrics, extras: list[str]) -> dict[str, Any]:
    """One row of ``NAME_summary.csv``: value, low and high of every metric (miscoverage: value, scored count)."""
    row: dict[str, Any] = {"method": method, **{f: vals.get(f) for f in swept}, "episodes": m.episodes,
                           "failed": m.failed}
    for k in (*SUMMARY_METRICS, *extras):
        e = metric_value(m, k)
        if k == "miscoverage":
            row.update({k: e.value, f"{k}_scored": m.miscoverage.total if m.miscoverage is not None else 0})
        else:
            row.update({k: e.value, f"{k}_low": e.low, f"{k}_high": e.high})
    return row


def draw(summary: dict, swept: list[str], plot: Plot, path: Path) -> None:
    """``plot.metric`` against ``plot.x``, one line per method and combination of the other swept fields."""
    series: dict[str, list[PlotPoint]] = defaultdict(list)
    for (method, values), m in summary.items():
        vals = dict(values)
        x = vals.get(plot.x)
        if x is None:
            continue
        rest = ", ".join(f"{f}={vals[f]}" for f in swept if f != plot.x and vals.get(f) is not None)
        label = method + (f" ({rest})" if rest else "")
        series[label].append(PlotPoint(float(x), metric_value(m, plot.metric)))
    plot_metric({k: sorted(v, key=lambda p: p.x) for k, v in series.items()}, plot.metric, plot.x, path)


def run_sweep(sweep: Sweep, args: argparse.Namespace, engine: Engine) -> Outcomes:
    """Run ``sweep`` (command-line ``--configs``, ``--seeds``, ``--protocol`` override the file's values)."""
    from dataclasses import replace

    if args.configs is not None:
        sweep = replace(sweep, configs=args.configs)
    if args.seeds is not None:
        sweep = replace(sweep, seeds=args.seeds)
    if args.protocol is not None:
        sweep = replace(sweep, protocols=(Protocol.parse(args.protocol),))
    found = split_available([m for m in sweep.methods if args.methods is None or m in args.methods])
    for name, reason in found.skipped.items():
        print(f"note: {name} row skipped ({reason})")
    methods = found.methods
    seeds = seed_range(sweep.seeds, sweep.configs)
    pairs = sweep_specs(sweep, methods, seeds)
    specs = [s for _, s in pairs]
    try:
        keys = {s.key for s in specs}
    except (ValueError, TypeError) as err:  # a combination of grid values that is invalid together
        raise SystemExit(f"crowd-cvar-benchmark: error: --sweep {sweep.name}: {err}") from None
    print(f"sweep {sweep.name}: {len(keys)} episodes, {len(pairs) // len(seeds)} points x "
          f"{len(seeds)} configurations (seeds {sweep.seeds})")
    n_rows = len({(p.method.name, p.values) for p, _ in pairs})
    check_summary(args.out / f"{sweep.name}_summary.csv", len(pairs), n_rows, getattr(args, "overwrite", False))
    if sweep.report is not None:
        _check_report(sweep, methods, args, {p.env for p, _ in pairs})
    outcomes = execute(specs, args.out, engine, args.retry_failed, not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [{**{f: dict(p.values).get(f) for f in sweep.swept}, **r.as_row()} for (p, _), r in
            zip(pairs, outcomes.records, strict=True)]
    tidy = write_tidy(rows, args.out, sweep.name)
    print(summarize(sweep, pairs, outcomes.records, args.out))
    if sweep.report is not None:
        _write_report(sweep, methods, outcomes.records, args)
    print(f"tidy results in {tidy}; summary in {args.out / (sweep.name + '_summary.md')}")
    return outcomes


def _check_report(sweep: Sweep, methods: list[Method], args: argparse.Namespace, envs: set) -> None:
    """Refuse, before running, a report the sweep cannot fill or one that would shrink a committed table."""
    from crowd_bench.store import PartialTableError, check_table

    exp = EXPERIMENTS[sweep.report]
    missing = [dict(s) for s in exp.settings if s not in envs]
    if missing:
        raise SystemExit(f"crowd-cvar-benchmark: error: report = {sweep.report!r} needs the settings {missing}, "
                         "which the sweep does not run")
    for protocol in sweep.protocols:
        try:
            check_table(args.out / f"{exp.report_stem(protocol)}.md", sweep.configs, len(methods) * len(exp.settings),
                        args.allow_partial)
        except PartialTableError as err:
            raise SystemExit(f"crowd-cvar-benchmark: error: {err}") from None


def _write_report(sweep: Sweep, methods: list[Method], records: list[EpisodeRecord], args) -> None:
    exp = EXPERIMENTS[sweep.report]
    for protocol in sweep.protocols:
        recs = [r for r in records if r.protocol == protocol.value]
        write_experiment(exp, recs, [m.name for m in methods], args.out, sweep.seeds, protocol, args.allow_partial)

