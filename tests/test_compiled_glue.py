"""The compiled glue of the single-step path equals the numpy code it stands for.

* :func:`safety_filter.kernels.parse.check_batch` (the value checks and weight normalisation of
  :func:`safety_filter.problem.parse_batch`): the numpy code is the reference, on random batches (every array
  bit for bit) and on bad ones (the compiled check refuses, the numpy code raises).
* :func:`safety_filter.kernels.parse.row_sum` is numpy's pairwise sum, and :func:`safety_filter.kernels.paper.decide`'s
  mean prediction is ``np.einsum``'s, bit for bit.
* an engine's own record of env i (``Decided.env``, read from its outputs without the batch's record) is env i
  of the batch's record read column by column; a single step's deferred ``FilterInfo.problem``
  (:func:`safety_filter.info.defer_problem`) is the engine's last problem.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from safety_filter import SafetyFilter, engines, kernels
from safety_filter import problem as P
from safety_filter.info import (
    CERTIFICATE_INFO,
    FIELDS,
    SCALAR,
    BatchInfo,
    FilterInfo,
    column,
    engine_info_fields,
)
from safety_filter.synthetic import go_to_goal, random_observation

pytestmark = pytest.mark.skipif(not kernels.NUMBA_AVAILABLE, reason="numba not installed")


def _batch(seed: int, b: int = 3, rows: int = 6, in_range: int = 3, samples: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = [random_observation(rng, rows, in_range, num_samples=samples) for _ in range(b)]
    return {k: np.stack([np.asarray(o[k]) for o in obs]) for k in P.OBS_KEYS}


def _assert_same(a: P.ParsedBatch, b: P.ParsedBatch) -> None:
    for name in ("robot", "obstacles", "in_range", "samples", "weights", "u_nominal"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("samples", [1, 5, 20, 130])
def test_the_compiled_parse_equals_the_numpy_parse(seed, samples):
    obs = _batch(seed, samples=samples)
    rng = np.random.default_rng(seed + 100)
    obs["prediction_weights"] = obs["prediction_weights"] * rng.random(obs["prediction_weights"].shape) * 10
    u = rng.normal(size=(3, 2)) * 5
    check = kernels.module("parse").check_batch
    for bound in (None, 4.0):
        ref = P.parse_batch(obs, u, None, bound)
        _assert_same(P.parse_batch(obs, u, None, bound, check), ref)
        assert P._compiled_parse(obs, u, None, bound, check) is not None


def test_the_compiled_parse_leaves_ranking_to_the_numpy_code():
    obs = _batch(3, in_range=4)
    u = np.zeros((3, 2))
    check = kernels.module("parse").check_batch
    assert P._compiled_parse(obs, u, 2, 1e3, check) is None  # more in range than max_obstacles: numpy ranks
    _assert_same(P.parse_batch(obs, u, 2, 1e3, check), P.parse_batch(obs, u, 2, 1e3))
    assert P._compiled_parse(obs, u, 4, 1e3, check) is not None


def _broken(obs: dict[str, np.ndarray], case: str) -> dict[str, np.ndarray]:
    obs = {k: np.array(v, dtype=float) for k, v in obs.items()}
    mask = obs["obstacle_mask"]
    first_in = tuple(np.argwhere(mask == 1)[0])
    first_out = tuple(np.argwhere(mask == 0)[0])
    if case == "nan":
        obs["prediction_samples"][0, 0, 0, 0] = np.nan
    elif case == "large":
        obs["obstacles"][1, 0, 0] = 2 * P.MAX_MAGNITUDE
    elif case == "mask":
        mask[first_out] = 0.5
    elif case == "robot_radius":
        obs["robot"][2, 6] = 0.0
    elif case == "radius":
        obs["obstacles"][first_in + (4,)] = 0.0
    elif case == "negative_radius":
        obs["obstacles"][first_out + (4,)] = -1.0
    elif case == "negative_weight":
        obs["prediction_weights"][first_in + (0,)] = -0.1
    elif case == "zero_weights":
        obs["prediction_weights"][first_in] = 0.0
    return obs


@pytest.mark.parametrize("case", ["nan", "large", "mask", "robot_radius", "radius", "negative_radius",
                                  "negative_weight", "zero_weights", "nominal"])
def test_a_bad_batch_is_refused_and_worded_by_the_numpy_code(case):
    obs = _batch(5)
    u = np.zeros((3, 2))
    if case == "nominal":
        u[1, 0] = np.inf
    else:
        obs = _broken(obs, case)
    check = kernels.module("parse").check_batch
    assert P._compiled_parse(obs, u, None, 1e3, check) is None
    with pytest.raises(ValueError) as numpy_error:
        P.parse_batch(obs, u, None, 1e3)
    with pytest.raises(ValueError) as compiled_error:
        P.parse_batch(obs, u, None, 1e3, check)
    assert str(compiled_error.value) == str(numpy_error.value)


def test_masked_rows_may_hold_zero_weights_and_radii():
    obs = _broken(_batch(7), "zero_weights")
    mask = obs["obstacle_mask"]
    out = np.argwhere(mask == 0)
    obs["prediction_weights"][tuple(out[0])] = 0.0
    obs["obstacles"][tuple(out[0]) + (4,)] = 0.0
    obs["prediction_weights"][tuple(np.argwhere(mask == 1)[0])] = 1.0
    u = np.zeros((3, 2))
    check = kernels.module("parse").check_batch
    assert P._compiled_parse(obs, u, None, 1e3, check) is not None
    _assert_same(P.parse_batch(obs, u, None, 1e3, check), P.parse_batch(obs, u, None, 1e3))


@pytest.mark.parametrize("n", [*range(1, 40), 127, 128, 129, 200, 257, 1000])
def test_row_sum_is_numpys_sum(n):
    rng = np.random.default_rng(n)
    rows = rng.random((3, n)) ** 3 * 10.0 ** rng.integers(-6, 4, size=(3, 1))
    flat = rows.reshape(-1)
    row_sum = kernels.module("parse").row_sum
    assert [0.0 + row_sum(flat, k * n, n) for k in range(3)] == rows.sum(axis=1).tolist()


@pytest.mark.parametrize("samples", [1, 3, 8, 20, 33, 100])
def test_the_compiled_mean_prediction_is_einsums(samples):
    """``h_k`` at the predicted obstacle position: the kernel's weighted mean equals ``np.einsum``'s bit for bit."""
    sf = SafetyFilter("Proposed")
    obs = _batch(samples, samples=samples)
    u = np.stack([go_to_goal({k: v[i] for k, v in obs.items()}) for i in range(3)])
    data = engines.batch_input(sf, obs, u, None)
    parsed = data.parsed
    mean = np.einsum("bnl,bnlk->bnk", parsed.weights, parsed.samples)
    current = SafetyFilter(sf.config.replace(h_k_obstacle="current"))
    for f, now in ((sf, mean), (current, parsed.obstacles[..., 0:2])):
        decided = engines.COMPILED_PAPER.decide(f, data)
        reference = engines.COMPILED_PAPER.decide(f, _with_obstacle_now(data, now))
        assert decided.info.h_k.tobytes() == reference.info.h_k.tobytes()


def _with_obstacle_now(data: engines.EngineBatch, now: np.ndarray) -> engines.EngineBatch:
    """``data`` whose parsed samples are one atom at ``now`` per row (the kernel's mean of them is ``now`` exactly)."""
    parsed = data.parsed
    b, rows = parsed.in_range.shape
    one = P.ParsedBatch(parsed.robot, parsed.obstacles, parsed.in_range, np.ascontiguousarray(now[:, :, None, :]),
                        np.ones((b, rows, 1)), parsed.u_nominal)
    return engines.EngineBatch(one, data.u_target, data.bias, data.lower, data.upper, data.model)


def _column_record(info: BatchInfo, i: int) -> FilterInfo:
    """Env ``i`` of a batch as one step's record, read column by column (the engine fields; no problem)."""
    shapes = {spec.name: spec.shape for spec in FIELDS if spec.stacked}
    fields = {name: column(info, name)[i].item() if shapes[name] == SCALAR else column(info, name)[i].copy()
              for name in engine_info_fields() if name in shapes}
    return FilterInfo(**fields)


@pytest.mark.parametrize("preset", ["Proposed", "CVaR(Dist) beta=0.01", "CBF(Cone)", "Proposed (sound)"])
def test_an_engines_own_env_record_is_the_batchs_env(preset):
    """``Decided.env(i)`` (read from the kernel's outputs, no batch record) is env i of the batch's record."""
    sf = SafetyFilter(preset)
    engine = engines.select(sf.config, compiled=True)
    assert engine.decide is not None
    obs = _batch(12, b=4, in_range=3)
    obs["obstacle_mask"][1] = 0.0  # an env without obstacles in range
    u = np.stack([go_to_goal({k: v[i] for k, v in obs.items()}) for i in range(4)])
    data = engines.batch_input(sf, obs, u, None)
    built = engine.decide(sf, data)
    read = engine.decide(sf, data)
    for i in range(4):
        own = read.env(i)
        assert "info" not in vars(read)  # the batch's record was not built
        assert _fields(own) == _fields(_column_record(built.info, i))
        assert own.as_dict(0.0).keys() == _column_record(built.info, i).as_dict(0.0).keys()
        assert _fields(own) != _fields(_column_record(built.info, (i + 1) % 4))  # the record is env i's


@pytest.mark.parametrize("preset", ["Proposed", "Proposed (sound)"])
def test_a_compiled_batch_lists_its_columns_in_the_tables_order(preset):
    """``BatchInfo.extra`` (and so ``as_dict``) in :data:`~safety_filter.info.FIELDS` order, as a reference batch."""
    sf = SafetyFilter(preset)
    engine = engines.select(sf.config, compiled=True)
    obs = _batch(13, b=3, in_range=3)
    u = np.stack([go_to_goal({k: v[i] for k, v in obs.items()}) for i in range(3)])
    decided = engine.decide(sf, engines.batch_input(sf, obs, u, None))
    assert list(decided.info.extra) == list(CERTIFICATE_INFO)  # as_dict: the attributes, then these


def _fields(info: FilterInfo) -> dict:
    out = {}
    for name in info.__dataclass_fields__:
        value = getattr(info, name)
        out[name] = (value.dtype.str, value.shape, value.tobytes()) if isinstance(value, np.ndarray) else (
            type(value), repr(value))
    return out


def test_a_single_steps_deferred_problem_is_the_engines_last_problem():
    sf = SafetyFilter("Proposed (sound)")
    engine = engines.select(sf.config, compiled=True)
    assert engine is engines.COMPILED_SOUND
    obs = random_observation(np.random.default_rng(4), 6, 3, num_samples=5)
    u = go_to_goal(obs)
    data = engines.single_input(sf, obs, u)
    eager = engine.decide(sf, data).problem(0)
    _, info = engines.decide_single(sf, engine, data, 0.0)
    assert "problem" not in vars(info)  # not built yet
    copied = pickle.loads(pickle.dumps(info))  # pickling builds it
    for problem in (info.problem, copied.problem):
        assert problem is not None
        for name in problem.__dataclass_fields__:
            assert getattr(problem, name).tobytes() == getattr(eager, name).tobytes(), name
    assert info.problem is info.problem
