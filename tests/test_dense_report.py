"""scripts/dense_report.py: every row of a setting is printed on the same seeds, per sample size."""

from __future__ import annotations

from scripts.dense_report import table


def _episodes(outcomes: str, first_seed: int = 30000) -> dict[int, dict]:
    """seed -> record of a row whose episodes end as ``outcomes`` ("s" success, "c" collision, "t" timeout)."""
    names = {"s": "success", "c": "collision", "t": "timeout"}
    return {first_seed + i: {"seed": first_seed + i, "outcome": names[o]} for i, o in enumerate(outcomes)}


def test_rows_share_their_seeds_at_every_sample_size():
    rows = {"a": {(15, 0.15): _episodes("sstc")}, "b": {(15, 0.15): _episodes("cs")}}
    lines = table(rows)[2:]
    assert [line.split(" | ")[2:4] for line in lines] == [["4", "a"], ["2", "a"], ["2", "b"]]
    assert "0.500 [" in lines[0].split(" | ")[4] and lines[0].endswith("| 30003 |")
    # on the two seeds b has, a succeeded twice and b collided once (seed 30000)
    assert lines[1].split(" | ")[4].startswith("1.000") and lines[2].split(" | ")[5].startswith("0.500")
    assert lines[1].endswith("| - |") and lines[2].endswith("| 30000 |")


def test_settings_print_noisiest_first_and_a_row_without_the_setting_is_left_out():
    rows = {"a": {(5, 0.0): _episodes("s"), (20, 0.05): _episodes("t")}, "b": {(5, 0.0): _episodes("s")}}
    lines = table(rows)[2:]
    assert [line.split(" | ")[:4] for line in lines] == [["| 20", "0.05", "1", "a"], ["| 5", "0.0", "1", "a"],
                                                         ["| 5", "0.0", "1", "b"]]
