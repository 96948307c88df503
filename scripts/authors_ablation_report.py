"""Write the tables of docs/results/authors_ablation.md from the ablation sweeps' summaries.

    crowd-cvar-benchmark --sweep sweeps/authors_ablation.toml --workers 1 --out docs/results/authors_ablation
    crowd-cvar-benchmark --sweep sweeps/authors_ablation_fig3.toml --workers 1 --out docs/results/authors_ablation
    python -m scripts.authors_ablation_report

The tables come from ``authors_ablation_summary.csv`` and ``authors_ablation_fig3_summary.csv`` (those runs),
``docs/results/table1_summary.csv`` and ``table2_summary.csv`` (the paper-text rows) and
``docs/results/figure3.md`` (the paper-text cone barriers at Figure 3's points); the published numbers are
``crowd_bench.paper``'s. Everything from the line ``## What the ablation says`` on is kept as it is.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from crowd_bench.methods import AUTHORS_CODE_PRESETS, authors_code_name
from crowd_bench.paper import PAPER_TABLE1, PAPER_TABLE2, PaperRow

RESULTS = Path("docs/results")
MARKER = "## What the ablation says"
RATES = ("sr", "fr", "cr")


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _rate(row: dict[str, str], name: str) -> str:
    return f"{float(row[name]):.3f} [{float(row[name + '_low']):.3f}, {float(row[name + '_high']):.3f}]"


def _inside(row: dict[str, str], name: str, value: float | None) -> str:
    if value is None:
        return "-"
    return "yes" if float(row[name + "_low"]) <= value <= float(row[name + "_high"]) else "no"


def _table1_rows(rows: list[dict[str, str]], paper: PaperRow) -> list[str]:
    out = ["| row | SR [95% CI] | FR [95% CI] | CR [95% CI] | timeout | ATL [m] | ATT [s] | ms/step | "
           f"SR {paper.sr:.3f} inside | FR {paper.fr:.3f} inside |", "|---" * 10 + "|",
           f"| published (paper) | {paper.sr:.3f} | {paper.fr:.3f} | {paper.cr:.3f} | - | {paper.atl:.3f} | "
           f"{paper.att:.3f} | - | - | - |"]
    for r in rows:
        out.append(f"| {r['method']} | {_rate(r, 'sr')} | {_rate(r, 'fr')} | {_rate(r, 'cr')} | "
                   f"{float(r['timeout']):.3f} | {float(r['atl']):.3f} | {float(r['att']):.3f} | "
                   f"{float(r['step_ms_mean']):.2f} | {_inside(r, 'sr', paper.sr)} | {_inside(r, 'fr', paper.fr)} |")
    return out


def _presets(rows: dict[str, dict[str, str]], text: dict[str, dict[str, str]]) -> list[str]:
    out = ["| preset | paper text SR / FR / CR | authors' code SR [95% CI] | FR [95% CI] | CR [95% CI] | "
           "published SR / FR / CR |", "|---" * 6 + "|"]
    published = {**PAPER_TABLE1, **PAPER_TABLE2}
    for preset in AUTHORS_CODE_PRESETS:
        r = rows.get(authors_code_name(preset))
        t = text.get(preset)
        if r is None or t is None:
            continue
        p = published[preset]
        base = " / ".join(f"{float(t[k]):.3f}" for k in RATES)
        pub = f"{p.sr:.3f} / {p.fr:.3f} / {p.cr:.3f}" if p.fr is not None else f"{p.sr:.3f} / - / {p.cr:.3f}"
        out.append(f"| {preset} | {base} | {_rate(r, 'sr')} | {_rate(r, 'fr')} | {_rate(r, 'cr')} | {pub} |")
    return out


def _figure3_sr(path: Path) -> dict[tuple[str, str], str]:
    """SR of the first-release Figure 3 table: (method, column header) -> value."""
    lines = [line for line in path.read_text().splitlines() if line.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    out = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) != len(header):
            break
        out.update({(cells[0], h): v for h, v in zip(header[1:], cells[1:], strict=True)})
    return out


def _fig3(rows: list[dict[str, str]], fig3: dict[tuple[str, str], str]) -> list[str]:
    sigmas = sorted({r["env.noise_std"] for r in rows}, key=float)
    head = " | ".join(f"sigma {s}: SR [95% CI] | FR | CR" for s in sigmas)
    out = [f"| row | {head} |", "|---" * (1 + 3 * len(sigmas)) + "|"]
    for cone in ("RCBF(Cone)", "CBF(Cone)"):
        cells = " | ".join(f"{fig3.get((cone, f'N=15, sigma={float(s)}'), '?')} | - | -" for s in sigmas)
        out.append(f"| {cone} (paper text, `figure3.md`) | {cells} |")
    by_method: dict[str, dict[str, dict[str, str]]] = {}
    for r in rows:
        by_method.setdefault(r["method"], {})[r["env.noise_std"]] = r
    for method, per in by_method.items():
        cells = " | ".join(f"{_rate(per[s], 'sr')} | {float(per[s]['fr']):.3f} | {float(per[s]['cr']):.3f}"
                           for s in sigmas)
        out.append(f"| {method} | {cells} |")
    return out


def render(results: Path) -> str:
    """The generated part of authors_ablation.md."""
    folder = results / "authors_ablation"
    table1 = _read(folder / "authors_ablation_summary.csv")
    proposed = [r for r in table1 if r["method"].startswith("Proposed")]
    others = {r["method"]: r for r in table1 if not r["method"].startswith("Proposed")}
    text = {r["method"]: r for r in _read(results / "table1_summary.csv") + _read(results / "table2_summary.csv")}
    fig3 = _read(folder / "authors_ablation_fig3_summary.csv")
    parts = [
        "# The authors'-code profile, one choice at a time",
        "",
        "Each row runs the Proposed filter (or a preset) with some of the items of `profile=\"authors_code\"`",
        "(`crowd_bench/profiles.py`, docs/PROTOCOL.md section 4) switched on: `Proposed + authors' ITEM` one item,",
        "`Proposed (authors' code)` every item, `... without ITEM` every item but those named. Paper protocol",
        "(an episode ends at its first infeasible step), the 120 configurations `reset(seed=10000 + i)` of Table I",
        "(range `paper`), 95% Wilson intervals. Commands:",
        "",
        "```",
        "crowd-cvar-benchmark --sweep sweeps/authors_ablation.toml --workers 1 --out docs/results/authors_ablation",
        "crowd-cvar-benchmark --sweep sweeps/authors_ablation_fig3.toml --workers 1 --out docs/results/authors_ablation",  # noqa: E501
        "python -m scripts.authors_ablation_report   # these tables",
        "```",
        "",
        "ms/step: policy + filter per step, measured while the 2 cores were shared with other runs (compare",
        "within this table only). `r2_inflation` is not a row of the Proposed ablation: it changes the distance",
        "barrier only (tested: the zone filter's output is identical with it); `nearest_5` changes nothing at 5",
        "obstacles.",
        "",
        "## Table I's setting: 5 obstacles, sigma 0.05",
        "",
        *_table1_rows(proposed, PAPER_TABLE1["Proposed"]),
        "",
        "## Tables I and II's other filter rows under the whole profile",
        "",
        "Paper text: `docs/results/table1_summary.csv` and `table2_summary.csv` (same 120 configurations).",
        "",
        *_presets(others, text),
        "",
        "## Figure 3's hardest points: 15 obstacles, sigma 0 and sigma 0.15",
        "",
        *_fig3(fig3, _figure3_sr(results / "figure3.md")),
        "",
    ]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> None:
    """Rewrite the generated part of ``docs/results/authors_ablation.md``, keeping its hand-written findings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="the results folder")
    args = parser.parse_args(argv)
    target = args.results / "authors_ablation.md"
    kept = ""
    if target.is_file():
        old = target.read_text()
        if MARKER in old:
            kept = old[old.index(MARKER):]
    target.write_text(render(args.results) + ("\n" + kept if kept else ""))
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
