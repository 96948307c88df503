"""The compiled paper engine's single-step entry equals the batch of one, and its glue the numpy reference.

* :func:`safety_filter.compiled.single_step` (one kernel call: parse, box, next-state maps, step, record) gives the
  record of the engine's batch of one (:func:`safety_filter.engines.decide_single`), every field bit for bit, on random
  observations (with and without obstacles in range, steps the kernel leaves pending) and robot models; where it does
  not apply it declines (None) and the batch of one runs.
* its compiled pieces equal the numpy code they stand for: the control box and the next-state maps
  (:func:`safety_filter.kernels.single.box`, ``next_state``) the robot models', the cast ``np.concatenate``, the
  report's NaN fill (``nan_filled``) ``np.where``.
* its record (:func:`safety_filter.info.step_record`, rows made when first read) reports, pickles and copies as the
  record of its fields.
"""

from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from safety_filter import SafetyFilter, compiled, engines, kernels
from safety_filter import info as I
from safety_filter.dynamics import DoubleIntegrator, SingleIntegrator
from safety_filter.synthetic import go_to_goal, random_observation

pytestmark = pytest.mark.skipif(not kernels.NUMBA_AVAILABLE, reason="numba not installed")


def _encoded(value):
    """A value as comparable plain data: arrays by dtype, shape and bytes; scalars by type and repr."""
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, dict):
        return [(key, _encoded(v)) for key, v in value.items()]
    return (type(value).__name__, repr(value))


def _record(info: I.FilterInfo) -> list:
    """Every field (but the time) and both reports of ``info``."""
    fields = {name: getattr(info, name) for name in info.__dataclass_fields__ if name != "solve_time"}
    reports = [{k: v for k, v in info.as_dict(fill).items() if k != "solve_time"} for fill in (None, 0.0, -2.5)]
    return [_encoded(fields), *(_encoded(r) for r in reports)]


def _observations(seed: int) -> list[dict[str, np.ndarray]]:
    """Random observations: sparse, none in range, and crowded ones the kernel finds nothing for."""
    rng = np.random.default_rng(seed)
    out = [random_observation(rng, 8, 3, num_samples=6), random_observation(rng, 5, 0, num_samples=4)]
    out += [random_observation(rng, 16, 14, num_samples=10, min_distance=0.02, sensor_range=1.6) for _ in range(4)]
    return out


@pytest.mark.parametrize("dynamics", [DoubleIntegrator(), SingleIntegrator(), DoubleIntegrator(dt=0.05, max_accel=1.5)])
@pytest.mark.parametrize("preset", ["Proposed", "w/o zone: Dist-based", "w/o zone: Cone-based"])
def test_the_single_step_entry_is_the_batch_of_one(preset, dynamics):
    sf = SafetyFilter(preset, dynamics)
    engine = engines.select(sf.config, compiled=True)
    assert engine is engines.COMPILED_PAPER
    statuses = set()
    for seed in range(5):
        for obs in _observations(seed):
            rng = np.random.default_rng(seed)
            for u in (go_to_goal(obs), rng.normal(size=2) * 1e5, np.array([-0.0, 0.0])):
                fast = compiled.single_step(sf, obs, u)
                assert fast is not None
                _, ref = engines.decide_single(sf, engine, engines.single_input(sf, obs, u), 0.0)
                assert _record(fast) == _record(ref)
                statuses.add((fast.status, fast.fallback))
    assert ("no_obstacles", False) in statuses and ("solved", False) in statuses
    if dynamics.robot == "double_integrator" and preset == "Proposed":
        assert any(fallback for _, fallback in statuses)  # steps the kernel left pending


@pytest.mark.parametrize(("preset", "overrides"), [
    ("Proposed", {"risk": "mean"}), ("Proposed", {"risk": "fixed"}), ("Proposed", {"max_obstacles": 2}),
    ("Proposed", {"zone_variant": "obstacle_speed"}), ("Proposed", {"velocity_bound": "dcbf"}),
    ("Proposed", {"liveness": True}), ("Proposed (sound)", {}), ("CBF(Cone)", {})])
def test_the_single_step_entry_declines_what_it_does_not_cover(preset, overrides):
    obs = random_observation(np.random.default_rng(3), 6, 3, num_samples=5)
    assert compiled.single_step(SafetyFilter("Proposed"), obs, go_to_goal(obs)) is not None
    sf = SafetyFilter(preset, **overrides)
    assert compiled.single_step(sf, obs, go_to_goal(obs)) is None
    u, info = sf.filter(obs, go_to_goal(obs))  # the batch of one (or the reference) decides
    assert np.all(np.isfinite(u)) and info.status


@pytest.mark.parametrize("case", ["nan", "large", "mask", "weights", "radius", "shape", "list", "nominal", "strided",
                                  "read-only"])
def test_a_refused_observation_goes_to_the_batch_of_one(case):
    sf = SafetyFilter("Proposed")
    obs = {k: np.array(v) for k, v in random_observation(np.random.default_rng(5), 6, 3, num_samples=5).items()}
    u = go_to_goal(obs)
    if case == "nan":
        obs["prediction_samples"][0, 0, 0] = np.nan
    elif case == "large":
        obs["robot"][0] = 1e7
    elif case == "mask":
        obs["obstacle_mask"][0] = 2
    elif case == "weights":
        obs["prediction_weights"][np.flatnonzero(obs["obstacle_mask"])[0]] = 0.0
    elif case == "radius":
        obs["obstacles"][np.flatnonzero(obs["obstacle_mask"])[0], 4] = 0.0
    elif case == "shape":
        obs["prediction_weights"] = obs["prediction_weights"][:, :-1]
    elif case == "list":
        obs["robot"] = obs["robot"].tolist()
    elif case == "nominal":
        u = np.array([np.inf, 0.0])
    elif case == "strided":  # a nominal of another layout: declined (then the batch of one decides, no error)
        u = np.repeat(u, 2)[::2]
    elif case == "read-only":
        u = u.copy()
        u.flags.writeable = False
    assert compiled.single_step(sf, obs, u) is None
    if case in ("strided", "read-only"):
        assert np.all(np.isfinite(sf.filter(obs, u)[0]))
    elif case != "list":
        with pytest.raises(ValueError):
            sf.filter(obs, u)


def test_the_compiled_box_and_next_state_equal_the_robot_models():
    ksingle = kernels.module("single")
    rng = np.random.default_rng(0)
    models = ((DoubleIntegrator(), ksingle.DOUBLE_INTEGRATOR), (SingleIntegrator(), ksingle.SINGLE_INTEGRATOR),
              (DoubleIntegrator(dt=0.07, max_accel=1.3, max_speed=0.9), ksingle.DOUBLE_INTEGRATOR))
    for dynamics, kind in models:
        for scale in (0.5, 2.0, 10.0):  # beyond max_speed: the box of maximal braking
            p, v = rng.normal(size=(2, 2)) * scale
            lo, hi = np.empty(2), np.empty(2)
            ksingle.box(kind, dynamics.dt, getattr(dynamics, "max_accel", 0.0), dynamics.max_speed, v, lo, hi)
            want = dynamics.control_box(v)
            assert lo.tobytes() == want[0].tobytes() and hi.tobytes() == want[1].tobytes()
            p0, v0 = np.empty(2), np.empty(2)
            ksingle.next_state(kind, dynamics.dt, p, v, p0, v0)
            maps = dynamics.next_maps(p, v)
            assert p0.tobytes() == maps.p0.tobytes() and v0.tobytes() == maps.v0.tobytes()


def test_the_compiled_cast_is_numpys_concatenate():
    ksingle = kernels.module("single")
    rng = np.random.default_rng(1)
    for data, mask in ksingle.CAST_DTYPES:
        entries = [rng.normal(size=shape).astype(data) for shape in ((7,), (4, 5), (4,), (4, 3, 2), (4, 3))]
        entries[2] = (rng.random(4) < 0.5).astype(mask)
        entries[3] = np.asfortranarray(entries[3])  # any layout
        want = np.concatenate(entries, axis=None, dtype=float)
        assert ksingle.cast(*entries).tobytes() == want.tobytes()


@pytest.mark.parametrize("fill", [0.0, -1.5, np.inf])
def test_the_compiled_nan_fill_is_numpys_where(fill):
    rng = np.random.default_rng(2)
    block = rng.normal(size=(10, 7))
    block[rng.random(block.shape) < 0.3] = np.nan
    block[0, :3] = (np.inf, -np.inf, -0.0)
    want = np.where(np.isnan(block), fill, block)
    assert kernels.module("single").nan_filled(block, fill).tobytes() == want.tobytes()
    assert I.nan_filled(block, fill).tobytes() == want.tobytes()
    assert I.nan_filled(block[:, ::2], fill).tobytes() == want[:, ::2].tobytes()  # not contiguous: numpy's


def test_the_entrys_scalars_are_the_records():
    assert kernels.module("single").RESULT[kernels.module("single").R_SCALARS:] == I.STEP_SCALARS


def _single(seed: int = 7) -> tuple[I.FilterInfo, I.FilterInfo]:
    """A single step's record and the batch of one's (the reference of its reports)."""
    sf = SafetyFilter("Proposed")
    obs = random_observation(np.random.default_rng(seed), 6, 3, num_samples=5)
    u = go_to_goal(obs)
    fast = compiled.single_step(sf, obs, u)
    _, ref = engines.decide_single(sf, engines.COMPILED_PAPER, engines.single_input(sf, obs, u), 0.0)
    fast.solve_time = ref.solve_time = 0.0
    return fast, ref


def test_a_single_records_rows_are_made_when_read_and_stay_the_same():
    fast, ref = _single()
    assert "h_k" not in vars(fast)
    assert fast.h_k is fast.h_k
    assert _record(fast) == _record(ref)
    with pytest.raises(AttributeError):
        _ = fast.no_such_field


@pytest.mark.parametrize("change", ["pickle", "copy", "deepcopy", "replace", "in place", "anew", "read then anew"])
def test_a_single_record_reports_what_its_fields_hold(change):
    fast, ref = _single()
    if change == "pickle":
        fast = pickle.loads(pickle.dumps(fast))
    elif change == "copy":
        fast = copy.copy(fast)
    elif change == "deepcopy":
        fast = copy.deepcopy(fast)
    elif change == "replace":
        fast = dataclasses.replace(fast)
    elif change == "in place":
        fast.cvar[0] = ref.cvar[0] = 7.0
    elif change == "anew":
        fast.margin = ref.margin = np.full(ref.margin.shape, 3.0)
    else:
        _ = fast.rhs
        fast.rhs = ref.rhs = np.zeros(ref.rhs.shape)
    assert _record(fast) == _record(ref)
    assert repr(fast) == repr(ref)
