"""The single step's array-operation shortcuts equal the key-by-key code they stand for.

The observation is validated in one buffer (:func:`safety_filter.problem._cast_buffer`) with the key-by-key checks
(:func:`safety_filter.problem._checked_arrays`, :func:`safety_filter.problem.check_values`) behind it for the
messages; the wrapper's report fills NaN in one copy (:meth:`FilterInfo.as_dict` with ``fill_value``).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from safety_filter import SafetyFilter, kernels
from safety_filter import problem as P
from safety_filter.info import PER_OBSTACLE_INFO, FilterInfo, packed_info
from safety_filter.synthetic import go_to_goal, random_observation


def _obs(seed: int, in_range: int = 3) -> dict[str, np.ndarray]:
    return random_observation(np.random.default_rng(seed), 6, in_range, num_samples=4)


@pytest.mark.parametrize("cast", ["env", "float64", "lists", "int_mask", "bool_mask"])
def test_the_one_buffer_arrays_equal_the_key_by_key_arrays(cast):
    obs = _obs(1)
    if cast == "float64":
        obs = {k: np.asarray(v, dtype=float) for k, v in obs.items()}
    elif cast == "lists":
        obs = {k: np.asarray(v).tolist() for k, v in obs.items()}
    elif cast == "int_mask":
        obs["obstacle_mask"] = np.asarray(obs["obstacle_mask"], dtype=np.int64)
    elif cast == "bool_mask":
        obs["obstacle_mask"] = np.asarray(obs["obstacle_mask"], dtype=bool)
    fast = P._cast_buffer(obs)
    assert fast is not None
    for a, b in zip(fast[1], P._checked_arrays(obs), strict=True):
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape
        assert np.array_equal(a, b)


def _bad(obs: dict, case: str) -> tuple[dict, str]:
    """``obs`` broken as ``case``; and the key its error must name."""
    obs = {k: np.array(v, dtype=float) for k, v in obs.items()}
    key = {"nan": "prediction_samples", "inf": "robot", "large": "obstacles", "complex": "prediction_weights",
           "text": "obstacle_mask", "shape": "prediction_weights", "missing": "robot", "ragged": "obstacles"}[case]
    if case == "nan":
        obs[key][0, 0, 0] = np.nan
    elif case == "inf":
        obs[key][1] = np.inf
    elif case == "large":
        obs[key][-1, 0] = 2 * P.MAX_MAGNITUDE
    elif case == "complex":
        obs[key] = obs[key] + 0j
    elif case == "text":
        obs[key] = np.array(["a"] * obs[key].size)
    elif case == "shape":
        obs[key] = obs[key][:, :-1]
    elif case == "missing":
        del obs[key]
    elif case == "ragged":
        obs[key] = [[0.0] * 5, [0.0] * 4]
    return obs, key


@pytest.mark.parametrize("case", ["nan", "inf", "large", "complex", "text", "shape", "missing", "ragged"])
def test_a_refused_buffer_leaves_the_message_to_the_key_by_key_checks(case):
    obs, key = _bad(_obs(2), case)
    cast = P._cast_buffer(obs)  # refused, or an entry beyond MAX_MAGNITUDE (NaN, inf); the shapes are not checked
    assert (cast is None or not np.abs(cast[0]).max() <= P.MAX_MAGNITUDE) == (case != "shape")
    with pytest.raises(ValueError) as fast_error:
        P.Scene.from_observation(obs)
    with pytest.raises(ValueError) as checked_error:
        P._check_shapes(*P._checked_arrays(obs))
    assert str(fast_error.value) == str(checked_error.value)
    if case != "ragged":  # numpy's own message for a ragged list
        assert re.search(re.escape(repr(key)), str(fast_error.value))


def _values_case(obs: dict, case: str) -> dict:
    obs = {k: np.array(v, dtype=float) for k, v in obs.items()}
    first = int(np.flatnonzero(obs["obstacle_mask"] == 1)[0])
    masked = int(np.flatnonzero(obs["obstacle_mask"] == 0)[0])
    if case == "half_mask":
        obs["obstacle_mask"][masked] = 0.5
    elif case == "two_mask":
        obs["obstacle_mask"][first] = 2.0
    elif case == "robot_radius":
        obs["robot"][6] = 0.0
    elif case == "in_range_radius":
        obs["obstacles"][first, 4] = -0.0
    elif case == "masked_radius":
        obs["obstacles"][masked, 4] = -0.1
    elif case == "negative_weight":
        obs["prediction_weights"][first, 0] = -0.2
    elif case == "zero_weights":
        obs["prediction_weights"][first] = 0.0
    return obs


CASES = ("half_mask", "two_mask", "robot_radius", "in_range_radius", "masked_radius", "negative_weight",
         "zero_weights")


@pytest.mark.parametrize("case", CASES)
def test_bad_values_raise_the_messages_of_the_key_by_key_checks(case):
    obs = _values_case(_obs(3), case)
    with pytest.raises(ValueError) as error:
        P.Scene.from_observation(obs)
    arrays = P._checked_arrays(obs)
    if case in ("negative_weight", "zero_weights"):
        expected = "negative entries" if case == "negative_weight" else "sums to 0"
        assert "observation['prediction_weights']" in str(error.value) and expected in str(error.value)
        P.check_values(*arrays[:3])  # the values themselves pass
    else:
        with pytest.raises(ValueError) as checked:
            P.check_values(*arrays[:3])
        assert str(error.value) == str(checked.value)


def test_masked_rows_may_hold_anything_the_checks_allow():
    """Zero radius and zero or negative weights on masked rows: accepted, as before (they are not read)."""
    obs = {k: np.array(v, dtype=float) for k, v in _obs(4).items()}
    masked = obs["obstacle_mask"] == 0
    obs["obstacles"][masked, 4] = 0.0
    obs["prediction_weights"][masked] = 0.0
    obs["prediction_weights"][np.flatnonzero(masked)[0], 0] = -1.0
    scene = P.Scene.from_observation(obs)
    assert scene.num_obstacles == int((~masked).sum())


@pytest.mark.parametrize("preset", ["Proposed", "Proposed (backup)"])
@pytest.mark.parametrize("fill", [0.0, -1.5])
def test_the_filled_report_equals_the_report_filled_key_by_key(preset, fill):
    kernels.warmup()
    obs = _obs(6)
    sf = SafetyFilter(preset)
    _, info = sf.filter(obs, go_to_goal(obs))
    plain, filled = info.as_dict(), info.as_dict(fill_value=fill)
    assert list(plain) == list(filled)
    for key, value in plain.items():
        if key in PER_OBSTACLE_INFO and key != "in_range" and isinstance(value, np.ndarray) and value.dtype.kind == "f":
            value = np.where(np.isnan(value), fill, value)
        if isinstance(value, np.ndarray):
            assert filled[key].dtype == value.dtype
            np.testing.assert_array_equal(filled[key], value)
            assert not np.shares_memory(filled[key], getattr(info, key))  # copies
        else:
            assert type(filled[key]) is type(value) and filled[key] == value
    h_k = filled["h_k"].copy()
    filled["cvar"][:] = 123.0  # the filled arrays share one block, but no entries
    np.testing.assert_array_equal(filled["h_k"], h_k)


def _packed(seed: int = 0) -> tuple[FilterInfo, FilterInfo]:
    """A packed info and the same record built field by field."""
    rng = np.random.default_rng(seed)
    names = ("h_k", "cvar", "margin")
    block = np.where(rng.random((3, 5)) < 0.4, np.nan, rng.normal(size=(3, 5)))
    fields = dict(beta_k=0.3, beta_bar_u=0.5, feasible=True, intervened=False, u_nominal=np.ones(2), u_safe=np.ones(2),
                  status="solved", num_solves=2, solve_time=0.0, num_in_range=3, in_range=rng.random(5) < 0.5,
                  delta=np.zeros(5), r_safe=np.ones(5), levels=np.full(5, 0.3), beta_bar_u_per_obstacle=np.ones(5))
    plain = FilterInfo(**fields, **{name: block[k].copy() for k, name in enumerate(names)})
    return packed_info(block, names, **fields), plain


@pytest.mark.parametrize("fill", [None, 0.0])
def test_a_packed_info_reports_as_the_same_info_built_field_by_field(fill):
    packed, plain = _packed()
    for name in FilterInfo.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(packed, name), getattr(plain, name))

    def same_report() -> None:
        a, b = packed.as_dict(fill_value=fill), plain.as_dict(fill_value=fill)
        assert list(a) == list(b)
        for key in b:
            np.testing.assert_array_equal(a[key], b[key])
            assert type(a[key]) is type(b[key])

    same_report()
    packed.h_k[0] = plain.h_k[0] = 7.0  # changed in place: still the block's row
    same_report()
    packed.cvar, plain.cvar = np.full(5, 2.0), np.full(5, 2.0)  # set anew: every field is copied on its own
    same_report()


def test_packed_info_refuses_a_block_that_does_not_fit():
    with pytest.raises(ValueError, match="packed_info"):
        packed_info(np.zeros((2, 3)), ("h_k",))
    with pytest.raises(ValueError, match="packed_info"):
        packed_info(np.zeros((1, 3)), ("in_range",))


@pytest.mark.parametrize("rows", [0, 4])
def test_the_empty_step_info_is_the_declared_fill(rows):
    from safety_filter.info import ABOVE, FIELDS, OBSTACLE, empty_step_info

    fields = dict(beta_k=0.5, beta_bar_u=0.5, feasible=True, intervened=False, u_nominal=np.ones(2), u_safe=np.ones(2),
                  status="no_obstacles", num_solves=0, solve_time=0.0, num_in_range=0, certified=True)
    fill = {spec.name: np.full(rows, spec.fill, dtype=spec.dtype) for spec in FIELDS
            if spec.shape == OBSTACLE and spec.layer != ABOVE}  # the declared fill of each engine per-obstacle field
    packed, plain = empty_step_info(rows, **fields), FilterInfo(**fields, **fill)
    for name in FilterInfo.__dataclass_fields__:
        a, b = getattr(packed, name), getattr(plain, name)
        assert type(a) is type(b) and getattr(a, "dtype", None) == getattr(b, "dtype", None)
        np.testing.assert_array_equal(a, b)
    for fill in (None, 0.0):
        a, b = packed.as_dict(fill_value=fill), plain.as_dict(fill_value=fill)
        assert list(a) == list(b)
        for key in b:
            np.testing.assert_array_equal(a[key], b[key])
