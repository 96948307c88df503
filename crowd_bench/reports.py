"""Reports: markdown tables with 95% Wilson intervals and PNG plots (matplotlib, Agg backend)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from crowd_bench.metrics import Estimate, Fraction, Metrics, Rate, metric_value
from crowd_bench.paper import FIG3_COUNTS, FIG3_SIGMA_SWEEP_COUNT, FIG3_SIGMAS, PaperRow
from crowd_bench.schema import Protocol


def fmt(x: float | None, digits: int = 3) -> str:
    """A number for a table: ``-`` for None, ``nan`` for NaN, else fixed-point."""
    if x is None:
        return "-"
    return "nan" if isinstance(x, float) and math.isnan(x) else f"{x:.{digits}f}"


def fmt_rate(rate: Rate | None, digits: int = 3) -> str:
    """A rate with its 95% Wilson interval, e.g. ``0.842 [0.766, 0.897]`` (``-`` for None)."""
    if rate is None or not rate.total:
        return "-"
    low, high = rate.interval
    return f"{fmt(rate.value, digits)} [{fmt(low, digits)}, {fmt(high, digits)}]"


def fmt_fraction(fraction: Fraction | None, digits: int = 3) -> str:
    """A pooled fraction with its denominator, e.g. ``0.081 (1234 scored)`` (``-`` for None or nothing scored)."""
    if fraction is None or not fraction.total:
        return "-"
    return f"{fmt(fraction.value, digits)} ({int(fraction.total)} scored)"


def fmt_metric(metrics: Metrics, name: str, digits: int = 3) -> str:
    """The cell of the field ``name`` of ``metrics``: a rate with its interval, a fraction, a number or ``-``."""
    value = getattr(metrics, name)
    if value is None or isinstance(value, Rate):
        return fmt_rate(value, digits)
    if isinstance(value, Fraction):
        return fmt_fraction(value, digits)
    return fmt(value, digits)


ACCOUNTING_COLUMNS: dict[str, str] = {
    "passive_cr": "passive CR [95% CI]",
    "at_fault_cr": "at-fault CR [95% CI]",
    "freeze": "freeze episodes [95% CI]",
    "frozen_time": "frozen time [s]",
    "miscoverage": "miscoverage (scored)",
}
"""Collision, freeze and coverage metrics, tabulated only where some row's records have them (their headers)."""


def accounting_metrics(metrics: Iterable[Metrics]) -> list[str]:
    """The :data:`ACCOUNTING_COLUMNS` that at least one of ``metrics`` knows, in order.

    Tables of records written before that accounting thus keep their columns.
    """
    rows = list(metrics)
    return [name for name in ACCOUNTING_COLUMNS if any(getattr(m, name) is not None for m in rows)]


PAPER_COLUMNS = ("SR [95% CI]", "FR [95% CI]", "CR [95% CI]", "Timeout [95% CI]", "ATL [m]", "ATT [s]",
                 "ms/step mean", "ms/step p95*")
DEPLOY_COLUMNS = ("SR [95% CI]", "CR [95% CI]", "Timeout [95% CI]", "infeasible steps [95% CI]",
                  "certified steps [95% CI]", "deadlock episodes [95% CI]", "fallback contacts [95% CI]",
                  "ATL [m]", "ATT [s]", "ms/step mean")
PUBLISHED_COLUMNS = ("paper SR", "paper FR", "paper CR", "paper ATL", "paper ATT")


def _paper_cells(m: Metrics) -> list[str]:
    return [fmt_rate(m.sr), fmt_rate(m.fr), fmt_rate(m.cr), fmt_rate(m.timeout), fmt(m.atl), fmt(m.att),
            fmt(m.step_ms_mean, 2), fmt(m.step_ms_p95, 2)]


def _deploy_cells(m: Metrics) -> list[str]:
    return [fmt_rate(m.sr), fmt_rate(m.cr), fmt_rate(m.timeout), fmt_rate(m.infeasible_steps),
            fmt_rate(m.certified_steps), fmt_rate(m.deadlock), fmt_rate(m.fallback_contact), fmt(m.atl),
            fmt(m.att), fmt(m.step_ms_mean, 2)]


def _published_cells(row: PaperRow | None) -> list[str]:
    if row is None:
        return ["-"] * len(PUBLISHED_COLUMNS)
    return [fmt(row.sr), fmt(row.fr), fmt(row.cr), fmt(row.atl), fmt(row.att)]


def markdown_table(metrics: dict[str, Metrics], paper: dict[str, PaperRow], protocol: Protocol) -> str:
    """One row per method: our metrics (with intervals) for ``protocol``, beside the published ones.

    The collision, freeze and coverage columns (:data:`ACCOUNTING_COLUMNS`) come last (after the published
    ones, so the other columns keep their places), each only where some method's records have it.
    """
    deploy = protocol is Protocol.DEPLOY
    extras = accounting_metrics(metrics.values())
    columns = ["Method", *(DEPLOY_COLUMNS if deploy else PAPER_COLUMNS), *PUBLISHED_COLUMNS,
               *(ACCOUNTING_COLUMNS[k] for k in extras)]
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join(["---"] * len(columns)) + "|"]
    for name, m in metrics.items():
        ours = _deploy_cells(m) if deploy else _paper_cells(m)
        cells = ours + _published_cells(paper.get(name)) + [fmt_metric(m, k) for k in extras]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def grid_markdown(cells: dict[str, dict[str, Metrics]], columns: Sequence[str], metric: str = "sr") -> str:
    """Methods x settings table of one metric with its interval (Figure 3's SR per setting)."""
    lines = ["| Method | " + " | ".join(columns) + " |", "|" + "|".join(["---"] * (len(columns) + 1)) + "|"]
    for method, row in cells.items():
        out = []
        for col in columns:
            m = row.get(col)
            value = getattr(m, metric) if m is not None else None
            out.append(fmt_rate(value) if isinstance(value, Rate) else fmt(value) if m is not None else "")
        lines.append(f"| {method} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_table(metrics: dict[str, Metrics], paper: dict[str, PaperRow], path: Path, title: str) -> None:
    """Bar charts of SR, CR and FR (ours with 95% intervals, beside the paper's) as a PNG."""
    import numpy as np

    plt = _pyplot()
    names = list(metrics)
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    panels = (("sr", "success rate"), ("cr", "collision rate"), ("fr", "feasibility rate"))
    for ax, (key, label) in zip(axes, panels, strict=True):
        est = [metric_value(metrics[n], key) for n in names]
        vals = np.array([[e.value, e.low, e.high] for e in est], float).reshape(len(names), 3)
        err = np.abs(vals[:, 1:].T - vals[:, 0])
        theirs = [getattr(paper[n], key) if n in paper else None for n in names]
        theirs = [np.nan if v is None else v for v in theirs]
        ax.bar(x - 0.2, vals[:, 0], 0.4, yerr=np.nan_to_num(err), capsize=2, label="crowd-cvar (95% CI)",
               color="tab:blue")
        ax.bar(x + 0.2, theirs, 0.4, label="paper", color="tab:gray")
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
        ax.set_title(label)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


VARIANT_SUFFIX = " (authors' code)"
"""Rows drawn as a dashed variant of the row without this suffix (same colour, no band)."""


def plot_figure3(lookup: Callable[[str, dict], Metrics | None], methods: Sequence[str], path: Path) -> None:
    """Figure 3's three panels of SR (95% bands): N at sigma 0, N at sigma 0.05, sigma at N = 15.

    Args:
        lookup: (method, env settings) -> metrics, or None where nothing ran.
        methods: lines to draw.
        path: PNG to write.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.0), sharey=True)
    panels = [
        ("SR vs. number of obstacles (sigma = 0.0)",
         [(n, {"num_obstacles": n, "noise_std": 0.0}) for n in FIG3_COUNTS], "number of obstacles"),
        ("SR vs. number of obstacles (sigma = 0.05)",
         [(n, {"num_obstacles": n, "noise_std": 0.05}) for n in FIG3_COUNTS], "number of obstacles"),
        (f"SR vs. noise level ({FIG3_SIGMA_SWEEP_COUNT} obstacles)",
         [(s, {"num_obstacles": FIG3_SIGMA_SWEEP_COUNT, "noise_std": s}) for s in FIG3_SIGMAS], "sigma [m]"),
    ]
    for ax, (title, points, xlabel) in zip(axes, panels, strict=True):
        colors: dict[str, str] = {}
        for m in methods:
            xs, ys, lo, hi = [], [], [], []
            for x, s in points:
                metrics = lookup(m, s)
                if metrics is not None:
                    e = metric_value(metrics, "sr")
                    xs.append(x), ys.append(e.value), lo.append(e.low), hi.append(e.high)
            if xs:
                base = m.removesuffix(VARIANT_SUFFIX)
                if base != m and base in colors:  # a variant of a drawn row: its colour, dashed, no band
                    ax.plot(xs, ys, marker="x", label=m, linestyle="--", linewidth=1.2, color=colors[base])
                    continue
                (line,) = ax.plot(xs, ys, marker="o", label=m, linewidth=2.5 if m == "Proposed" else 1.2)
                colors[m] = line.get_color()
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.1)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate (95% band)")
    axes[0].set_ylim(-0.02, 1.02)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=max(1, min(len(labels), 5)), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass(frozen=True)
class PlotPoint:
    """One point of a line: the swept field's value and the metric's estimate there."""

    x: float
    y: Estimate


def plot_metric(series: dict[str, list[PlotPoint]], metric: str, field: str, path: Path) -> None:
    """One line per group of ``metric`` against a swept ``field``, with 95% bands for rates.

    Args:
        series: group label -> points sorted by x.
        metric: y-axis label (the metric's name).
        field: x-axis label (the swept field's name).
        path: PNG to write.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for label, points in series.items():
        xs = [p.x for p in points]
        (line,) = ax.plot(xs, [p.y.value for p in points], marker="o", label=label)
        lows, highs = [p.y.low for p in points], [p.y.high for p in points]
        if all(v == v for v in lows + highs):
            ax.fill_between(xs, lows, highs, color=line.get_color(), alpha=0.12)
    ax.set_xlabel(field)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
