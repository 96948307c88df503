"""Tests of the Figure 3 claim report (``scripts/figure3_claim.py``): the verdict and the variant labels."""

from __future__ import annotations

import csv

from scripts.figure3_claim import meets_claim, read_rates, variant_name

FIELDS = ["method", "env.num_obstacles", "env.noise_std", "sr", "cr", "timeout"]


def test_meets_claim_needs_the_lowest_cr_and_the_highest_sr_with_ties_counting():
    rates = {"sound": (0.9, 0.05, 0.05), "a": (0.9, 0.10, 0.0), "b": (0.5, 0.05, 0.0)}
    assert meets_claim(rates, "sound", ["a", "b"]) == (True, True)  # ties on both count
    rates["a"] = (0.95, 0.10, 0.0)
    assert meets_claim(rates, "sound", ["a", "b"]) == (True, False)
    rates["b"] = (0.5, 0.01, 0.0)
    assert meets_claim(rates, "sound", ["a", "b"]) == (False, False)


def test_variant_names_carry_the_swept_fields_and_drop_the_presets_values():
    row = {"filter.second_order": "True", "filter.lookahead": "1.0", "filter.second_order_gamma": "0.15",
           "filter.fallback": "min_risk", "filter.recovery_hold": "0.0", "filter.fallback_lookahead_mode": ""}
    assert variant_name(row) == "sound 2nd order T=1.0 gamma2=0.15"
    row.update({"filter.recovery_hold": "0.6", "filter.fallback_lookahead_mode": "hold"})
    assert variant_name(row) == "sound 2nd order T=1.0 gamma2=0.15 fallback look-ahead=hold recovery=0.6 s"
    assert variant_name({"filter.second_order": "False"}, "fixed") == "fixed"
    assert variant_name({"filter.second_order": "False"}) == "sound 1st order"


def test_read_rates_keys_the_rows_by_setting(tmp_path):
    path = tmp_path / "summary.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerow(dict(zip(FIELDS, ["x", "20", "0.05", "0.95", "0.0", "0.05"], strict=True)))
        w.writerow(dict(zip(FIELDS, ["y", "20", "0.05", "0.5", "0.2", "0.3"], strict=True)))
    rates = read_rates(path, lambda row: row["method"])
    assert rates == {(20, 0.05): {"x": (0.95, 0.0, 0.05), "y": (0.5, 0.2, 0.3)}}
