"""``FilterConfig`` by concern group: the declarations, the grouped reads and overrides, and what must not change.

Two data files were recorded from the flat ``FilterConfig`` before its fields were grouped and reordered, and are
never regenerated unless a preset or a message is meant to change: ``data/preset_fields.json`` (every field of the
defaults and of every preset, and each field's engine declaration) and ``data/config_errors.json`` (the
``ValueError`` message of 743 invalid configs, one per distinct message). The record keys are checked against the
committed records themselves: every point of every sweep file that writes into ``docs/results`` still has its key
(first seed) among the committed ``records.csv`` rows.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from pathlib import Path

import pytest

import safety_filter.config as config_module
from crowd_bench.methods import get_method
from crowd_bench.runner import EpisodeSpec
from crowd_bench.seeds import seed_range
from crowd_bench.sweep import load_sweep, points
from safety_filter import PRESETS, FilterConfig, make_config
from safety_filter.config import GROUP_NAMES, GROUP_OF, GROUPS

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


def _plain(cfg: FilterConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


# ----------------------------------------------------------------------------- nothing changed


def test_every_preset_and_the_defaults_keep_every_field_value():
    frozen = json.loads((DATA / "preset_fields.json").read_text())
    assert _plain(FilterConfig()) == frozen["defaults"]
    assert sorted(PRESETS) == sorted(frozen["presets"])
    for name, cfg in PRESETS.items():
        assert _plain(cfg) == frozen["presets"][name], name


def test_every_field_keeps_its_engine_declaration():
    frozen = json.loads((DATA / "preset_fields.json").read_text())["engines"]
    assert {f.name: sorted(f.metadata["engines"]) for f in dataclasses.fields(FilterConfig)} == frozen


def test_every_invalid_config_keeps_its_message():
    cases = json.loads((DATA / "config_errors.json").read_text())
    assert len(cases) > 700
    for base, overrides, message in cases:
        start = FilterConfig() if base == "defaults" else PRESETS[base]
        with pytest.raises(ValueError) as err:
            start.replace(**overrides)
        assert str(err.value) == message, overrides


def _committed_keys() -> set[str]:
    keys: set[str] = set()
    for path in (ROOT / "docs" / "results").rglob("records.csv"):
        with path.open(newline="") as f:
            keys.update(row["key"] for row in csv.DictReader(f))
    return keys


def _committed_sweeps() -> list[Path]:
    return [p for p in sorted((ROOT / "sweeps").glob("*.toml")) if "--out docs/results" in p.read_text()]


@pytest.mark.skipif(not (ROOT / "docs" / "results" / "records.csv").is_file(), reason="needs the committed records")
def test_every_committed_sweep_point_keeps_its_record_key():
    keys = _committed_keys()
    sweeps = _committed_sweeps()
    assert len(sweeps) > 40
    missing, presets = [], set()
    for path in sweeps:
        sweep = load_sweep(path)
        first_seed = seed_range(sweep.seeds, sweep.configs)[0]
        for point in points(sweep, [get_method(name) for name in sweep.methods]):
            presets.add(point.method.filter)
            if EpisodeSpec(point.method, point.env, first_seed, point.protocol).key not in keys:
                missing.append((path.name, point.method.name, point.values))
    assert not missing
    assert set(PRESETS) <= presets  # every preset is behind some committed record


# ----------------------------------------------------------------------------- the declarations


def test_every_field_declares_one_group_and_the_groups_are_declared_in_order():
    fields = dataclasses.fields(FilterConfig)
    order = [GROUP_NAMES.index(f.metadata["group"]) for f in fields]
    assert order == sorted(order)  # group by group, in GROUP_NAMES order
    assert set(order) == set(range(len(GROUP_NAMES)))  # no empty group
    assert [n for names in GROUPS.values() for n in names] == [f.name for f in fields]
    assert FilterConfig.GROUPS is GROUPS
    assert all(callable(getattr(FilterConfig, f"_check_{g}", None)) for g in GROUP_NAMES)


def test_a_declaration_with_an_unknown_group_fails():
    with pytest.raises(ValueError, match=r"option group = 'risks' is not allowed; choose one of \['barrier'"):
        config_module.option(config_module.COMPILED, 0.5, group="risks")


def test_fields_are_keyword_only():
    with pytest.raises(TypeError):
        FilterConfig("zone")  # type: ignore[misc]


# ----------------------------------------------------------------------------- reading and overriding by group


def test_group_reads_the_fields_of_one_group():
    cfg = make_config("Proposed (dense)")
    risk = cfg.group("risk")
    assert list(risk) == list(GROUPS["risk"])
    assert (risk["risk"], risk["beta"]) == ("fixed", 0.35)
    with pytest.raises(ValueError, match=r"unknown FilterConfig group 'risks'; valid groups: \['barrier'"):
        cfg.group("risks")


def test_replace_groups_equals_the_flat_replace_and_validates_once():
    base = make_config("Proposed (backup, escape)")
    grouped = base.replace_groups(risk={"beta": 0.3, "risk": "fixed"}, backup={"backup_clearance": 0.1})
    assert grouped == base.replace(beta=0.3, risk="fixed", backup_clearance=0.1)
    # groups that are only valid together go in one call
    sound = FilterConfig().replace_groups(formulation={"formulation": "sound"}, barrier={"h_k_obstacle": "current"})
    assert (sound.formulation, sound.h_k_obstacle) == ("sound", "current")
    with pytest.raises(ValueError, match=r"FilterConfig\.h_k_obstacle = 'predicted' is not allowed"):
        FilterConfig().replace_groups(formulation={"formulation": "sound"})
    with pytest.raises(ValueError, match=r"FilterConfig\.beta = 2 is not allowed"):
        base.replace_groups(risk={"beta": 2})


def test_beta_min_is_a_risk_field_validated_by_name():
    """The adaptive search's floor: in the risk group, 0 by default, a number in [0, 1], only with risk adaptive."""
    assert "beta_min" in GROUPS["risk"] and FilterConfig().beta_min == 0.0
    assert make_config("Proposed (backup, escape)", beta_min=0.35).group("risk")["beta_min"] == 0.35
    for bad in (-0.1, 1.5, float("nan"), "0.3", True):
        with pytest.raises(ValueError, match=r"FilterConfig\.beta_min = .* is not allowed; it must be a number in \[0"):
            FilterConfig(beta_min=bad)
    with pytest.raises(ValueError, match=r"FilterConfig\.beta_min = 0\.3 is not allowed with risk='fixed'"):
        make_config("Proposed (dense)", beta_min=0.3)
    assert make_config("Proposed (dense)", beta_min=0.0).risk == "fixed"


def test_replace_groups_names_the_group_and_its_fields_for_a_field_of_another_group():
    with pytest.raises(ValueError) as err:
        FilterConfig().replace_groups(risk={"lookahead": 1.0})
    text = str(err.value)
    assert "group 'risk' has no field 'lookahead' (a field of group 'formulation')" in text
    assert str(list(GROUPS["risk"])) in text
    with pytest.raises(ValueError, match=r"group 'risk' has no field 'betta'; its fields: \['risk', 'beta'"):
        FilterConfig().replace_groups(risk={"betta": 0.3})
    with pytest.raises(ValueError, match=r"unknown FilterConfig group 'solver'"):
        FilterConfig().replace_groups(solver={"tol": 1e-6})
    with pytest.raises(ValueError, match=r"FilterConfig group 'risk' = 0.3 is not allowed; use a dict of its fields"):
        FilterConfig().replace_groups(risk=0.3)


@pytest.mark.parametrize("name", list(PRESETS))
def test_changes_rebuild_every_preset_from_the_defaults(name):
    cfg = PRESETS[name]
    changes = cfg.changes()
    assert FilterConfig().replace_groups(**changes) == cfg
    for group, changed in changes.items():
        assert all(GROUP_OF[field] == group for field in changed)
        assert all(changed[f] != getattr(FilterConfig(), f) for f in changed)


def test_describe_reads_a_preset_by_group():
    assert FilterConfig().describe() == "the defaults"
    assert PRESETS["CVaR(Dist) beta=0.01"].describe() == "barrier: distance; risk: fixed, beta=0.01"
    dense = PRESETS["Proposed (dense)"]
    assert dense.describe(PRESETS["Proposed (backup, escape)"]) == "risk: fixed, beta=0.35"
    assert PRESETS["Proposed (backup)"].describe(PRESETS["Proposed (calibrated)"]) == (
        "backup: on, backup_clearance=0.2")
    text = dense.describe()
    assert [part.split(":")[0] for part in text.split("; ")] == list(dense.changes())
    assert "formulation: sound, lookahead=1.0" in text and "liveness: on," in text


# ----------------------------------------------------------------------------- the module's preset table


def _table_rows(doc: str) -> dict[str, dict[str, str]]:
    """The module docstring's preset table: preset -> {column: text of its (wrapped) cell}."""
    lines = doc.splitlines()
    borders = [i for i, line in enumerate(lines) if re.fullmatch(r"=+( +=+)+", line)]
    spans = [m.span() for m in re.finditer(r"=+", lines[borders[0]])]
    spans[-1] = (spans[-1][0], None)
    header = [lines[borders[0] + 1][a:b].strip() for a, b in spans]
    rows: dict[str, dict[str, str]] = {}
    current: dict[str, str] | None = None
    for line in lines[borders[1] + 1:borders[2]]:
        cells = [line[a:b].strip() for a, b in spans]
        if cells[0]:
            current = rows.setdefault(cells[0].strip('`"'), dict.fromkeys(header, ""))
        for column, cell in zip(header, cells, strict=True):
            current[column] = f"{current[column]} {cell}".strip()
    return rows


def test_the_module_table_names_each_preset_and_its_barrier_and_risk():
    rows = _table_rows(config_module.__doc__)
    assert list(rows) == list(PRESETS)
    for name, row in rows.items():
        assert row["barrier"] == PRESETS[name].barrier.replace("_", " "), name
        assert row["risk"] == PRESETS[name].risk, name


def test_the_api_page_lists_every_group_in_order():
    text = (ROOT / "docs" / "api.md").read_text()
    section = text.split("## FilterConfig by concern", 1)[1].split("\n## ", 1)[0]
    assert re.findall(r"^\| `(\w+)` \|", section, flags=re.M) == list(GROUP_NAMES)
