"""The paper's experiments as reports: their episodes, and Tables I and II and Figure 3 written from records.

:func:`experiment_specs` lists the episodes of an experiment (:data:`crowd_bench.paper.EXPERIMENTS`) and
:func:`write_experiment` writes its report (markdown with 95% Wilson intervals, and a PNG) from the records,
refusing to replace a larger table (:func:`crowd_bench.store.write_table`).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from crowd_bench.methods import Method
from crowd_bench.metrics import Metrics, aggregate
from crowd_bench.paper import Experiment
from crowd_bench.records import EpisodeRecord
from crowd_bench.reports import grid_markdown, markdown_table, plot_figure3, plot_table
from crowd_bench.runner import EpisodeSpec, settings_label
from crowd_bench.schema import Protocol
from crowd_bench.store import write_table


def experiment_specs(exp: Experiment, methods: list[Method], seeds: list[int], protocol: Protocol) -> list[EpisodeSpec]:
    """Every episode of ``exp`` for ``methods``."""
    return [EpisodeSpec.make(m, s, seed, protocol) for m in methods for s in exp.setting_dicts() for seed in seeds]


def group(records: list[EpisodeRecord]) -> dict[tuple[str, str], list[EpisodeRecord]]:
    """Records by (method, settings label)."""
    out: dict[tuple[str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        out[(r.method, r.settings)].append(r)
    return out


def _header(exp: Experiment, configs: int, seeds: str, first: int, protocol: Protocol) -> str:
    return (f"# {exp.title} ({protocol.value} protocol)\n\n{configs} seeded configurations per method (seeds {first}.."
            f"{first + configs - 1}, range `{seeds}`). Rates with their 95% Wilson intervals. "
            "ms/step: policy + filter compute time per step; p95*: median over episodes of each episode's 95th "
            "percentile.\n\n")


def write_experiment(exp: Experiment, records: list[EpisodeRecord], methods: list[str], out: Path, seeds: str,
                     protocol: Protocol, allow_partial: bool) -> str:
    """Write the report of ``exp`` (markdown + PNG) from ``records`` (one per key); returns the markdown.

    Raises:
        PartialTableError: the report would replace a larger one and ``allow_partial`` is False.
    """
    by = group(list({r.key: r for r in records}.values()))
    seed_list = sorted({r.seed for r in records})
    header = _header(exp, len(seed_list), seeds, seed_list[0], protocol)
    path = out / f"{exp.report_stem(protocol)}.md"
    if exp.is_table:
        return _write_table(exp, by, methods, path, header, protocol, allow_partial)
    return _write_grid(exp, by, methods, path, header, allow_partial)


def _write_table(exp: Experiment, by: dict, methods: list[str], path: Path, header: str, protocol: Protocol,
                 allow_partial: bool) -> str:
    """Tables I and II: one row per method at the experiment's one setting."""
    label = settings_label(exp.setting_dicts()[0])
    metrics = {m: aggregate(by[(m, label)]) for m in methods if by.get((m, label))}
    if not metrics:
        raise ValueError(f"no episode at {exp.name}'s setting {label!r}: the sweep does not contain it")
    text = markdown_table(metrics, exp.paper, protocol)
    write_table(path, header + text, min(x.episodes for x in metrics.values()), len(metrics), allow_partial)
    plot_table(metrics, exp.paper, path.with_suffix(".png"), f"{exp.title} ({protocol.value} protocol)")
    return text


def _write_grid(exp: Experiment, by: dict, methods: list[str], path: Path, header: str, allow_partial: bool) -> str:
    """Figure 3: SR per method and setting, and the three-panel plot."""
    columns = {settings_label(s): f"N={s['num_obstacles']}, sigma={s['noise_std']}" for s in exp.setting_dicts()}
    cells: dict[str, dict[str, Metrics]] = {
        m: {columns[lab]: aggregate(by[(m, lab)]) for lab in columns if by.get((m, lab))} for m in methods
    }
    text = "Success rate (SR) per setting, with its 95% Wilson interval.\n\n" + grid_markdown(
        cells, list(columns.values()))
    sizes = [x.episodes for row in cells.values() for x in row.values()]
    if not sizes:
        raise ValueError(f"no episode at any of {exp.name}'s settings: the sweep does not contain them")
    write_table(path, header + text, min(sizes), len(sizes), allow_partial)

    def lookup(method: str, setting: dict) -> Metrics | None:
        recs = by.get((method, settings_label(setting)))
        return aggregate(recs) if recs else None

    plot_figure3(lookup, methods, path.with_suffix(".png"))
    return text
