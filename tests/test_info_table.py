"""The result table of safety_filter.info: one declaration of the record fields, read by every engine and wrapper."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from safety_filter import SafetyFilter, calibration, engines, info, kernels
from safety_filter import filter as sfilter
from safety_filter.synthetic import go_to_goal, random_observation

KIND = {info.SCALAR: (), info.CONTROL: (2,)}


def test_every_filter_info_field_is_declared_once_with_a_known_shape_and_layer():
    names = [f.name for f in dataclasses.fields(info.FilterInfo)]
    assert [spec.name for spec in info.FIELDS] == names
    for spec in info.FIELDS:
        assert spec.shape in (info.SCALAR, info.OBSTACLE, info.CONTROL, info.OBJECT), spec
        assert spec.layer in (info.DECISION, info.CERTIFICATE, info.ABOVE), spec
    batch_columns = [f.name for f in dataclasses.fields(info.BatchInfo) if f.name not in ("reference", "extra",
                                                                                          "phase_time")]
    assert batch_columns == [s.name for s in info.FIELDS if s.layer == info.DECISION and s.stacked]


def test_the_derived_lists_come_from_the_table():
    assert sfilter.PER_OBSTACLE_INFO is info.PER_OBSTACLE_INFO
    assert set(info.PER_OBSTACLE_INFO) == {s.name for s in info.FIELDS if s.shape == info.OBSTACLE}
    assert "in_range" in info.PER_OBSTACLE_INFO and "beta_k" not in info.PER_OBSTACLE_INFO
    assert set(calibration.INFO_FIELDS) <= set(info.layer_fields(info.ABOVE))
    assert not set(calibration.INFO_FIELDS) & set(info.engine_info_fields())
    for engine in (engines.REFERENCE, *engines.ENGINES):
        assert set(info.engine_info_fields()) <= set(info.layer_fields(*engine.layers)), engine.name


def test_a_field_no_engine_fills_sends_both_configs_to_the_reference_path():
    paper, sound = SafetyFilter("Proposed").config, SafetyFilter("Proposed (sound)").config
    fields = info.engine_info_fields()
    assert engines.supports(engines.COMPILED_PAPER, paper, fields)
    assert engines.supports(engines.COMPILED_SOUND, sound, fields)
    assert engines.select(paper) is engines.COMPILED_PAPER  # the answer is cached per config
    assert not engines.supports(engines.COMPILED_PAPER, paper, (*fields, "a_new_field"))
    assert not engines.supports(engines.COMPILED_SOUND, sound, (*fields, "a_new_field"))


def test_bad_declarations_raise_naming_the_option():
    with pytest.raises(ValueError, match="layer 'engine'"):
        info.info_field(info.SCALAR, "float64", 0.0, "engine")
    with pytest.raises(ValueError, match="shape 'matrix'"):
        info.info_field("matrix", "float64", 0.0, info.DECISION)
    empty = info.empty_batch(2, 3)
    with pytest.raises(ValueError, match="'no_such_field'"):
        info.column(empty, "no_such_field")


def test_empty_batch_columns_have_the_declared_dtype_shape_and_fill():
    b, rows = 3, 4
    empty = info.empty_batch(b, rows)
    for spec in info.FIELDS:
        if not spec.stacked or spec.layer == info.ABOVE:
            continue
        col = info.column(empty, spec.name)
        assert col.dtype == np.dtype(spec.dtype), spec.name
        assert col.shape == (b, *KIND.get(spec.shape, (rows,))), spec.name
        fill = np.full(col.shape, spec.fill, dtype=spec.dtype)
        np.testing.assert_array_equal(col, fill, err_msg=spec.name)


@pytest.mark.parametrize("preset", ["Proposed", "Proposed (sound)", "Proposed (calibrated)"])
def test_a_step_matches_the_table_and_survives_a_batch_round_trip(preset):
    """Each field of a real step has the declared shape; written into a batch, ``env(i)`` gives it back."""
    rng = np.random.default_rng(3)
    obs = random_observation(rng, 5, 3)
    sf = SafetyFilter(preset)
    saved = kernels.use_compiled()
    kernels.set_compiled(False)
    try:
        _, step = sf.filter(obs, go_to_goal(obs))
    finally:
        kernels.set_compiled(saved)
    rows = obs["obstacle_mask"].shape[0]
    record = step.as_dict()
    for spec in info.FIELDS:
        if not spec.stacked:
            assert spec.name not in record
            continue
        value = np.asarray(record[spec.name])
        assert value.shape == KIND.get(spec.shape, (rows,)), spec.name
        assert np.can_cast(value.dtype, np.dtype(spec.dtype), casting="same_kind"), spec.name
    batch = info.empty_batch(2, rows)
    info.write_env(batch, 1, step, tuple(s.name for s in info.FIELDS))
    back = batch.env(1)
    assert back.pop("reference") is True
    assert set(back) == set(record)
    for key, want in record.items():
        np.testing.assert_array_equal(np.asarray(back[key]), np.asarray(want), err_msg=key)
