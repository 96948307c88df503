"""The paper's Figure 3 claim for the sound preset: the choice on DEVELOPMENT configurations, the check on TEST ones.

Reads the summaries of ``sweeps/dev_sound_second_order.toml``, ``dev_sound_cascade.toml`` and
``dev_sound_liveness_claim.toml`` (variants of ``"Proposed (sound)"``, :data:`VARIANT_SWEEPS`) and
``sweeps/dev_filters.toml`` (the other filter methods) under ``docs/results/dev_sound`` and prints, per
Figure 3 setting, SR / CR / timeout of every variant and filter, then for each variant the settings where
it has the lowest CR of all filters (ties count) AND an SR at least that of every other filter (the
paper's Figure 3 claim, issue target of the deploy protocol). The rule that chose the preset: most
settings meeting both; the Table I setting (5 obstacles, sigma 0.05) must keep CR <= 0.01.

    crowd-cvar-benchmark --sweep sweeps/dev_sound_second_order.toml --out docs/results/dev_sound --vector-envs 8
    crowd-cvar-benchmark --sweep sweeps/dev_sound_cascade.toml --out docs/results/dev_sound --vector-envs 8
    crowd-cvar-benchmark --sweep sweeps/dev_sound_liveness_claim.toml --out docs/results/dev_sound --vector-envs 8
    crowd-cvar-benchmark --sweep sweeps/dev_filters.toml --out docs/results/dev_sound --vector-envs 8
    python -m scripts.figure3_claim

``--test``: the same claim on the TEST configurations of the deploy tables
(``crowd-cvar-benchmark --sweep sweeps/deploy_figure3.toml --out docs/results/deploy --vector-envs 16``),
per setting the sound preset beside the best of the other filters (the table in docs/results.md):

    python -m scripts.figure3_claim --test
    python -m scripts.figure3_claim --test --method "Proposed (sound, first order)"
"""

from __future__ import annotations

import argparse
import csv
from collections.abc import Callable
from pathlib import Path

Setting = tuple[int, float]
Rates = tuple[float, float, float]  # SR, CR, timeout


def _blank(value: str | None) -> bool:
    return value in (None, "", "-", "None", "nan")


CHOSEN_LIVENESS = "sound 2nd order T=1.0 gamma2=0.15 stall 0.15 m/s over 1 s, bias 6"
VARIANT_SWEEPS: tuple[tuple[str, str | None], ...] = (
    ("dev_sound_second_order_summary.csv", None),
    ("dev_sound_cascade_summary.csv", None),
    ("dev_sound_liveness_claim_summary.csv", CHOSEN_LIVENESS),
    ("dev_sound_fallback_lookahead_summary.csv", CHOSEN_LIVENESS),
    ("dev_sound_recovery_summary.csv", CHOSEN_LIVENESS),
)
"""Summaries of sound-preset variants, each with the label of the filter fields its sweep fixes (does not sweep),
or None where the rows are named by their swept fields alone (:func:`variant_name`)."""


def variant_name(row: dict[str, str], fixed: str | None = None) -> str:
    """A readable label of a sound-preset variant row: ``fixed`` (or its swept fields), then its fallback fields."""
    if fixed is not None:
        return fixed + _fallback_suffix(row)
    first = row.get("filter.second_order") in ("False", "false")
    parts = ["sound 1st order" if first else "sound 2nd order"]
    if not _blank(row.get("filter.lookahead")):
        parts.append(f"T={row['filter.lookahead']}")
    if not first:
        gamma2 = row.get("filter.second_order_gamma")
        parts.append(f"gamma2={'0.1' if _blank(gamma2) else gamma2}")
    return " ".join(parts) + _fallback_suffix(row)


def _fallback_suffix(row: dict[str, str]) -> str:
    """The swept fallback fields of a row (empty at the preset's values)."""
    parts = []
    if row.get("filter.fallback") not in (None, "", "-", "min_risk"):
        parts.append(f"fallback={row['filter.fallback']}")
    if not _blank(row.get("filter.fallback_lookahead_mode")):
        parts.append(f"fallback look-ahead={row['filter.fallback_lookahead_mode']}")
    if not _blank(row.get("filter.recovery_hold")) and float(row["filter.recovery_hold"]) > 0:
        parts.append(f"recovery={float(row['filter.recovery_hold']):g} s")
    return "".join(" " + p for p in parts)


def read_rates(path: Path, label: Callable[[dict[str, str]], str]) -> dict[Setting, dict[str, Rates]]:
    """``{(N, sigma): {label: (SR, CR, timeout)}}`` of a sweep summary CSV; ``label(row)`` names a row."""
    out: dict[Setting, dict[str, Rates]] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            key = (int(row["env.num_obstacles"]), float(row["env.noise_std"]))
            out.setdefault(key, {})[label(row)] = (float(row["sr"]), float(row["cr"]), float(row["timeout"]))
    return out


def meets_claim(rates: dict[str, Rates], name: str, others: list[str]) -> tuple[bool, bool]:
    """(lowest CR among ``others`` and ``name``, SR at least every other's) at one setting."""
    sr, cr, _ = rates[name]
    return cr <= min(rates[o][1] for o in others), sr >= max(rates[o][0] for o in others)


SOUND = "Proposed (sound)"
RL_ROW = "CrowdNav + sound filter"
FILTERS = ("Proposed", "CVaR(Dist) beta=0.01", "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)")
"""The other filter methods on the go-to-goal controller."""


def test_table(path: Path, method: str = SOUND) -> None:
    """Print, per setting of a deploy sweep summary, ``method`` (the sound preset) beside the best other filter."""
    rates = read_rates(path, lambda row: row["method"])
    print("| N | sigma | sound SR | sound CR | sound timeout | best other SR | lowest other CR | "
          f"sound has the lowest CR and the highest SR | {RL_ROW} SR / CR |")
    print("|---|---|---|---|---|---|---|---|---|")
    met = 0
    panels = sorted(rates, key=lambda s: (s[1] not in (0.0, 0.05), s[1] if s[1] in (0.0, 0.05) else 0.0, s[0], s[1]))
    for n, sigma in panels:  # the N sweeps at sigma 0 and 0.05, then the sigma sweep
        cells = rates[(n, sigma)]
        others = [m for m in FILTERS if m in cells]
        sr, cr, to = cells[method]
        best = max(others, key=lambda m: cells[m][0])
        lowest_cr, higher_sr = meets_claim(cells, method, others)
        met += lowest_cr and higher_sr
        verdict = "yes" if lowest_cr and higher_sr else "no: " + ", ".join(
            [w for w, bad in (("higher CR", not lowest_cr), ("lower SR", not higher_sr)) if bad])
        rl = "{:.3f} / {:.3f}".format(*cells[RL_ROW][:2]) if RL_ROW in cells else "-"
        print(f"| {n} | {sigma:g} | {sr:.3f} | {cr:.3f} | {to:.3f} | {cells[best][0]:.3f} ({best}) | "
              f"{min(cells[m][1] for m in others):.3f} | {verdict} | {rl} |")
    print(f"\nthe claim holds at {met} of {len(rates)} settings")


def main(argv: list[str] | None = None) -> None:
    """Print the development table and the claim count per variant (or, ``--test``, the test table)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=Path("docs/results/dev_sound"))
    ap.add_argument("--test", nargs="?", type=Path, const=Path("docs/results/deploy/deploy_figure3_summary.csv"),
                    default=None, help="a deploy sweep summary of TEST configurations (default: deploy_figure3)")
    ap.add_argument("--method", default=SOUND, help="the row checked against the other filters (--test)")
    args = ap.parse_args(argv)
    if args.test is not None:
        test_table(args.test, args.method)
        return
    variants: dict[Setting, dict[str, Rates]] = {}
    for name, label in VARIANT_SWEEPS:
        path = args.dir / name
        if path.exists():
            for setting, cells in read_rates(path, lambda row, x=label: variant_name(row, x)).items():
                variants.setdefault(setting, {}).update(cells)
    filters = read_rates(args.dir / "dev_filters_summary.csv", lambda row: row["method"])
    settings = sorted(variants)
    names = sorted({v for s in settings for v in variants[s]})
    others = sorted({m for s in settings for m in filters.get(s, {})})
    print("SR / CR / timeout, 40 development configurations per cell (deploy protocol)\n")
    print("| setting | " + " | ".join(names + others) + " |")
    print("|---" * (1 + len(names) + len(others)) + "|")
    for s in settings:
        cells = {**variants[s], **filters.get(s, {})}
        print(f"| N={s[0]}, sigma={s[1]:g} | "
              + " | ".join("{:.3f} / {:.3f} / {:.3f}".format(*cells[n]) if n in cells else "-"
                           for n in names + others) + " |")
    print("\nsettings where the variant has the lowest CR and an SR at least every other filter's (of "
          f"{len(settings)}); CR at N=5, sigma=0.05; CR and timeout averaged over the settings\n")
    print("| variant | lowest CR | SR >= others | both | not met at | CR (5, 0.05) | mean CR | mean timeout |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        verdicts = {s: meets_claim({**variants[s], **filters[s]}, name, others) for s in settings if s in filters}
        both = [s for s, (a, b) in verdicts.items() if a and b]
        missed = ", ".join(f"({n}, {sg:g})" for (n, sg) in verdicts if (n, sg) not in both) or "-"
        cr5 = variants.get((5, 0.05), {}).get(name, (float("nan"),) * 3)[1]
        cells = [variants[s][name] for s in settings if name in variants[s]]
        mean_cr, mean_to = (sum(c[i] for c in cells) / len(cells) for i in (1, 2))
        print(f"| {name} | {sum(a for a, _ in verdicts.values())} | {sum(b for _, b in verdicts.values())} | "
              f"{len(both)} | {missed} | {cr5:.3f} | {mean_cr:.3f} | {mean_to:.3f} |")


if __name__ == "__main__":
    main()
