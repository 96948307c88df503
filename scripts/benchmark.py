"""Reproduce the paper's evaluation: Tables I and II and Figure 3 on one seeded protocol.

Every method runs on the same seeded configurations (configuration i is ``reset(seed=base_seed + i)``:
the same obstacles, goals, speeds, radii and noise sequence for every method). Writes, under ``--out``:
``episodes.csv`` (one row per episode; reruns resume from it), ``table1.md``, ``table2.md``,
``figure3.md``, ``table1.png`` and ``figure3.png``.

    python -m scripts.benchmark --quick                                   # 30 configurations, Table I
    python -m scripts.benchmark --experiments table1 table2 --configs 120 --out docs/results
    python -m scripts.benchmark --experiments fig3 --configs 60 --out docs/results
    python -m scripts.benchmark --experiments table1 --methods "Proposed" --configs 120   # one row
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict
from pathlib import Path

from agents.methods import FIGURE3, TABLE1, TABLE2, build, get_method, rl_available
from crowd_gym.evaluation import Metrics, Task, aggregate, run_tasks, settings_label

# The paper's Table I (5 obstacles, sigma = 0.05) and Table II: SR, FR, CR, ATL, ATT (FR None = "-").
PAPER_TABLE1 = {
    "Proposed": (0.917, 1.000, 0.058, 13.036, 13.092),
    "CVaR(Dist) beta=0.01": (0.008, 0.008, 0.000, 11.492, 9.600),
    "CVaR(Dist) beta=0.99": (0.575, 0.683, 0.108, 11.571, 9.238),
    "RCBF(Cone)": (0.267, 0.267, 0.000, 11.697, 8.175),
    "CBF(Cone)": (0.450, 0.750, 0.300, 11.456, 8.117),
    "ORCA": (0.417, None, 0.583, 11.424, 6.822),
    "CrowdNav": (0.642, None, 0.358, 13.459, 8.260),
    "CrowdNav++": (0.833, None, 0.167, 14.266, 8.451),
}
PAPER_TABLE2 = {
    "Proposed": (0.917, 1.000, 0.058, 13.036, 13.092),
    "w/o zone: Dist-based": (0.859, 1.000, 0.133, 13.198, 13.914),
    "w/o zone: Cone-based": (0.548, 0.615, 0.067, 13.529, 11.793),
    "w/o adaptation: beta=0.01": (0.681, 0.689, 0.007, 13.395, 13.000),
    "w/o adaptation: beta=0.99": (0.741, 0.793, 0.052, 13.253, 12.566),
}
TABLE_SETTINGS = {"num_obstacles": 5, "noise_std": 0.05}
FIG3_COUNTS = (5, 10, 15, 20)
FIG3_SIGMAS = (0.0, 0.025, 0.05, 0.075, 0.15)
FIG3_SIGMA_SWEEP_COUNT = 15
RL_METHODS = {"CrowdNav", "CrowdNav++", "CrowdNav + filter", "CrowdNav++ + filter"}


def figure3_settings() -> list[dict]:
    grid = [{"num_obstacles": n, "noise_std": s} for s in (0.0, 0.05) for n in FIG3_COUNTS]
    grid += [{"num_obstacles": FIG3_SIGMA_SWEEP_COUNT, "noise_std": s} for s in FIG3_SIGMAS]
    unique = {settings_label(s): s for s in grid}
    return list(unique.values())


def experiment_plan(experiments: list[str], methods: list[str] | None) -> dict[str, tuple[list[str], list[dict]]]:
    """Experiment name -> (method names, list of settings)."""
    plan = {
        "table1": (TABLE1, [TABLE_SETTINGS]),
        "table2": (TABLE2, [TABLE_SETTINGS]),
        "fig3": (FIGURE3, figure3_settings()),
    }
    out = {}
    have_rl = rl_available()
    for name in experiments:
        names, settings = plan[name]
        names = [m for m in names if (methods is None or m in methods) and (have_rl or m not in RL_METHODS)]
        out[name] = (names, settings)
    if not have_rl:
        print("note: RL rows skipped (install the rl extra: pip install -e '.[rl]')")
    return out


def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "-"
    return "nan" if isinstance(x, float) and math.isnan(x) else f"{x:.{digits}f}"


def markdown_table(metrics: dict[str, Metrics], paper: dict[str, tuple]) -> str:
    head = ("| Method | SR | FR | CR | Timeout | ATL [m] | ATT [s] | ms/step mean | ms/step p95* "
            "| paper SR | paper FR | paper CR | paper ATL | paper ATT |")
    lines = [head, "|" + "|".join(["---"] * 14) + "|"]
    for name, m in metrics.items():
        p = paper.get(name, (None,) * 5)
        lines.append(
            f"| {name} | {_fmt(m.sr)} | {_fmt(m.fr)} | {_fmt(m.cr)} | {_fmt(m.timeout_rate)} | {_fmt(m.atl)} "
            f"| {_fmt(m.att)} | {_fmt(m.step_ms_mean, 2)} | {_fmt(m.step_ms_p95, 2)} | "
            + " | ".join(_fmt(v) for v in p)
            + " |"
        )
    return "\n".join(lines) + "\n"


def plot_table(metrics: dict[str, Metrics], paper: dict[str, tuple], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(metrics)
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    for ax, key, idx, label in zip(axes, ("sr", "cr", "fr"), (0, 2, 1), ("success rate", "collision rate",
                                                                          "feasibility rate")):
        ours = [getattr(metrics[n], key) if getattr(metrics[n], key) is not None else np.nan for n in names]
        theirs = [paper.get(n, (np.nan,) * 5)[idx] for n in names]
        theirs = [np.nan if v is None else v for v in theirs]
        ax.bar(x - 0.2, ours, 0.4, label="crowd-cvar", color="tab:blue")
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


def plot_figure3(records_by: dict, methods: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5.0), sharey=True)
    panels = [
        ("SR vs. number of obstacles (sigma = 0.0)", [(n, {"num_obstacles": n, "noise_std": 0.0}) for n in FIG3_COUNTS],
         "number of obstacles"),
        ("SR vs. number of obstacles (sigma = 0.05)",
         [(n, {"num_obstacles": n, "noise_std": 0.05}) for n in FIG3_COUNTS], "number of obstacles"),
        (f"SR vs. noise level ({FIG3_SIGMA_SWEEP_COUNT} obstacles)",
         [(s, {"num_obstacles": FIG3_SIGMA_SWEEP_COUNT, "noise_std": s}) for s in FIG3_SIGMAS], "sigma [m]"),
    ]
    for ax, (title, points, xlabel) in zip(axes, panels):
        for m in methods:
            xs, ys = [], []
            for x, s in points:
                recs = records_by.get((m, settings_label(s)))
                if recs:
                    xs.append(x)
                    ys.append(aggregate(recs).sr)
            if xs:
                ax.plot(xs, ys, marker="o", label=m, linewidth=2.5 if m == "Proposed" else 1.2)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(-0.02, 1.02)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def figure3_markdown(records_by: dict, methods: list[str]) -> str:
    settings = figure3_settings()
    head = "| Method | " + " | ".join(f"N={s['num_obstacles']}, sigma={s['noise_std']}" for s in settings) + " |"
    lines = [head, "|" + "|".join(["---"] * (len(settings) + 1)) + "|"]
    for m in methods:
        cells = []
        for s in settings:
            recs = records_by.get((m, settings_label(s)))
            cells.append(_fmt(aggregate(recs).sr) if recs else "")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "Success rate (SR) per setting.\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiments", nargs="+", choices=["table1", "table2", "fig3"], default=["table1"])
    parser.add_argument("--configs", type=int, default=120, help="seeded configurations per setting (paper: 120)")
    parser.add_argument("--base-seed", type=int, default=10_000, help="configuration i uses seed base_seed + i")
    parser.add_argument("--methods", nargs="+", default=None, help="only these method names")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("out/benchmark"))
    parser.add_argument("--quick", action="store_true", help="Table I on 30 configurations into out/quick")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.experiments, args.configs, args.out = ["table1"], 30, Path("out/quick")
    if args.configs < 1:
        parser.error("--configs must be >= 1")
    for m in args.methods or []:
        get_method(m)

    plan = experiment_plan(args.experiments, args.methods)
    tasks = [
        Task(m, tuple(sorted(s.items())), args.base_seed + i)
        for names, settings in plan.values()
        for m in names
        for s in settings
        for i in range(args.configs)
    ]
    tasks = list({t.key: t for t in tasks}.values())
    print(f"{len(tasks)} episodes: {', '.join(plan)}; {args.configs} configurations; {args.workers} workers")
    start = time.perf_counter()
    records = run_tasks(tasks, build, args.out / "episodes.csv", workers=args.workers,
                        progress=not args.no_progress)
    wall = time.perf_counter() - start
    records_by = defaultdict(list)
    for r in records:
        records_by[(r.method, r.settings)].append(r)

    args.out.mkdir(parents=True, exist_ok=True)
    table_label = settings_label(TABLE_SETTINGS)
    for name, paper, title in (("table1", PAPER_TABLE1, "Table I: 5 obstacles, sigma = 0.05"),
                               ("table2", PAPER_TABLE2, "Table II (ablations): 5 obstacles, sigma = 0.05")):
        if name not in plan:
            continue
        metrics = {m: aggregate(records_by[(m, table_label)]) for m in plan[name][0]}
        text = markdown_table(metrics, paper)
        header = (f"# {title}\n\n{args.configs} seeded configurations per method (seeds {args.base_seed}.."
                  f"{args.base_seed + args.configs - 1}). ms/step: policy + filter compute time per step; "
                  "p95*: median over episodes of each episode's 95th percentile.\n\n")
        (args.out / f"{name}.md").write_text(header + text)
        plot_table(metrics, paper, args.out / f"{name}.png", title)
        print(f"\n{title}\n{text}")
    if "fig3" in plan:
        text = figure3_markdown(records_by, plan["fig3"][0])
        (args.out / "figure3.md").write_text(f"# Figure 3\n\n{args.configs} configurations per point.\n\n" + text)
        plot_figure3(records_by, plan["fig3"][0], args.out / "figure3.png")
        print(text)
    print(f"wall time {wall:.1f} s for {len(tasks)} episodes; outputs in {args.out}/")


if __name__ == "__main__":
    main()
