"""One equality matrix: ``filter_batch`` per env == ``filter`` on that env, and the numpy reference == the compiled
path, for every engine x formulation x barrier kind x risk policy x options x batch of env scenes.

Each cell is a named test (``engine-formulation-barrier-risk[-options]-scenes``). A batch holds B scenes of
``CrowdNav-CVaR-v0`` with 5 or 20 obstacles, each from its own episode (reset with its own seed, then a few
steps of the go-to-goal policy under the sound filter, so that obstacles are in range and the filter acts); the filter
sees each scene as the first step of a new episode. The sound formulation supports the "adaptive" and "fixed" risk
policies only. Every formulation also has the "adaptive" policy with a floor ``beta_min`` on its search
(:data:`FLOORS`). The paper formulation's cells of the other policies also run under the authors'-code filter
options (:data:`OPTIONS`), on scenes with the authors' pdf-weighted samples and fast obstacles besides one of the
default scenes.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
from filter_equality import assert_batch_equals_single_steps, assert_same_info, compiled_path, stack

import crowd_gym  # noqa: F401  (registers the env)
from safety_filter import SafetyFilter, engines, kernels
from safety_filter.barriers import Barrier
from safety_filter.config import RISK_POLICIES
from safety_filter.synthetic import go_to_goal

ENGINES = ("numpy", "compiled")
BARRIERS = tuple(b.value for b in Barrier)
SOUND_RISKS = ("adaptive", "fixed")
FLOORS = {"adaptive_floor35": 0.35, "adaptive_floor60": 0.6}
"""Cells of the "adaptive" policy with a floor ``beta_min`` (``FilterConfig.beta_min``) on its search: 0.35, below
beta_u = 0.5 and so below every cap; 0.6, above the distance and cone barriers' caps beta_u (the cap wins: one level)
and among the zone barriers' derived caps beta_bar_u,i."""
BASE = {"paper": "Proposed", "sound": "Proposed (sound)"}
"""The preset each formulation's cells start from (its barrier and risk policy replaced)."""
SCENES = {"n5-s0": (5, 0), "n5-s1": (5, 1), "n20-s0": (20, 0), "n20-s1": (20, 1), "n5-pdf-s0": (5, 0),
          "n20-pdf-s1": (20, 1)}
"""Batches: (obstacles per env, seed); a ``-pdf`` batch's env has :data:`AUTHORS_ENV`."""
AUTHORS_ENV = {"prediction_sampling": "pdf_weighted", "num_samples": 15, "obstacle_speeds": (2.0,)}
"""The authors'-code env (``crowd_bench.profiles.AUTHORS_CODE``): pdf-weighted samples (their weighted mean is not
the noise-free prediction) and obstacles at 2 m/s."""
OPTIONS = {
    "": ({}, ("n5-s0", "n5-s1", "n20-s0", "n20-s1")),
    "authors": ({"h_k_obstacle": "predicted", "h_k_center": "nominal", "distance_inflation": 1.05,
                 "velocity_bound": "dcbf", "velocity_gamma": 0.1}, ("n5-s0", "n5-pdf-s0", "n20-pdf-s1")),
}
"""Filter options of a formulation's cells (name: overrides, and the scenes they run on); the sound formulation's
cells run without options."""
BATCH_SIZE = 4
MAX_STEPS = 40
"""Steps of the go-to-goal policy under the sound filter before a scene is taken (drawn per scene in
[0, MAX_STEPS])."""

CELLS = [
    pytest.param(engine, formulation, barrier, risk, options, scenes,
                 id="-".join(p for p in (engine, formulation, barrier, risk, options, scenes) if p))
    for engine in ENGINES
    for formulation in BASE
    for barrier in BARRIERS
    for risk in (*(RISK_POLICIES if formulation == "paper" else SOUND_RISKS), *FLOORS)
    for options in (OPTIONS if formulation == "paper" and risk not in FLOORS else ("",))
    for scenes in OPTIONS[options][1]
]


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernels():
    kernels.warmup()
    assert kernels.NUMBA_AVAILABLE  # numba is a dependency: its absence must fail, not skip


@functools.cache
def _scenes(name: str) -> tuple[dict[str, np.ndarray], np.ndarray, tuple[dict[str, np.ndarray], ...]]:
    """Batch ``name`` of :data:`SCENES`: ``(batch, u_nominal (B, 2), observations)``, built once per session."""
    num_obstacles, seed = SCENES[name]
    rng = np.random.default_rng(seed)
    env = gym.make("CrowdNav-CVaR-v0", num_obstacles=num_obstacles, noise_std=0.05,
                   **(AUTHORS_ENV if "-pdf" in name else {}))
    driver = SafetyFilter.for_env(env, "Proposed (sound)")
    observations = []
    with compiled_path(True):
        for i in range(BATCH_SIZE):
            obs, _ = env.reset(seed=1000 * seed + 10 * num_obstacles + i)
            driver.reset()
            for _ in range(int(rng.integers(0, MAX_STEPS + 1))):
                action, _ = driver.filter(obs, go_to_goal(obs))
                obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
                if terminated or truncated:
                    break
            observations.append({key: np.array(value) for key, value in obs.items()})
    env.close()
    u = np.array([go_to_goal(o) + rng.normal(0.0, 1.5, 2) for o in observations])
    return stack(observations), u, tuple(observations)


def _filter(formulation: str, barrier: str, risk: str, options: str = "") -> SafetyFilter:
    if risk in FLOORS:
        return SafetyFilter(BASE[formulation], barrier=barrier, risk="adaptive", beta=0.2, beta_min=FLOORS[risk],
                            **OPTIONS[options][0])
    return SafetyFilter(BASE[formulation], barrier=barrier, risk=risk, beta=0.2, **OPTIONS[options][0])


_REFERENCE: dict[tuple[str, ...], tuple[np.ndarray, tuple[dict, ...]]] = {}
"""The numpy reference path's batch answers by cell (formulation, barrier, risk, options, scenes): ``(u_safe (B, 2),
BatchInfo.env(i) per env)``, kept by the numpy cells for the compiled ones."""


def _reference(formulation: str, barrier: str, risk: str, options: str,
               scenes: str) -> tuple[np.ndarray, tuple[dict, ...]]:
    """The numpy reference path's batch answer of a cell (the numpy cell's, or computed here)."""
    key = (formulation, barrier, risk, options, scenes)
    if key not in _REFERENCE:
        batch, u, _ = _scenes(scenes)
        with compiled_path(False):
            u_safe, info = _filter(formulation, barrier, risk, options).filter_batch(batch, u)
        _REFERENCE[key] = (u_safe, tuple(info.env(i) for i in range(len(u))))
    return _REFERENCE[key]


@pytest.mark.parametrize(("engine", "formulation", "barrier", "risk", "options", "scenes"), CELLS)
def test_batch_equals_single_steps_and_reference_equals_compiled(engine, formulation, barrier, risk, options, scenes):
    """On ``engine``: ``filter_batch`` per env == ``filter`` (u_safe to 1e-9, every field the batch carries); on the
    compiled engine also the batch == the numpy reference's batch, env by env."""
    batch, u, observations = _scenes(scenes)
    with compiled_path(engine == "compiled"):
        u_safe, info = assert_batch_equals_single_steps(_filter(formulation, barrier, risk, options), batch, u,
                                                        list(observations))
    if engine == "numpy":
        _REFERENCE[(formulation, barrier, risk, options, scenes)] = (u_safe,
                                                                     tuple(info.env(i) for i in range(len(u))))
    else:
        u_ref, envs_ref = _reference(formulation, barrier, risk, options, scenes)
        np.testing.assert_allclose(u_safe, u_ref, atol=1e-9, rtol=0)
        for i, want in enumerate(envs_ref):
            assert_same_info(info.env(i), want)


def test_the_scenes_exercise_the_filter():
    """The batches are not trivial: obstacles in range in most scenes, and the filter intervenes in some."""
    in_range = intervened = 0
    for name in SCENES:
        batch, u, _ = _scenes(name)
        with compiled_path(True):
            _, info = SafetyFilter("Proposed").filter_batch(batch, u)
        in_range += int(np.sum(info.num_in_range > 0))
        intervened += int(np.sum(info.intervened))
    assert in_range >= len(SCENES) * BATCH_SIZE // 2 and intervened >= 2


@pytest.mark.parametrize("formulation", list(BASE))
def test_the_floor_cells_search_from_their_floor(formulation):
    """The floor cells are not the plain adaptive cells: on the zone barrier beta_k >= min(beta_min, beta_bar_u) on
    every env with an obstacle in range, it differs from the plain search's somewhere, and each obstacle's level
    lies in [min(beta_min, beta_bar_u,i), beta_bar_u,i] (the cap wins over the floor)."""
    changed = 0
    for name in OPTIONS[""][1]:
        plain = _reference(formulation, "zone", "adaptive", "", name)[1]
        for risk, floor in FLOORS.items():
            for env, base in zip(_reference(formulation, "zone", risk, "", name)[1], plain, strict=True):
                if env["num_in_range"] == 0:
                    continue
                assert env["beta_k"] >= min(floor, env["beta_bar_u"]) - 1e-12
                levels, caps = env["levels"], env["beta_bar_u_per_obstacle"]
                rows = ~np.isnan(levels)  # the obstacles in range
                assert np.all(levels[rows] <= caps[rows] + 1e-12)
                assert np.all(levels[rows] >= np.minimum(floor, caps[rows]) - 1e-12)
                changed += env["beta_k"] != base["beta_k"]
    assert changed >= 4


@pytest.mark.parametrize("barrier", ["distance", "cone", "zone"])
def test_the_authors_options_take_the_compiled_paper_engine(barrier):
    """The options cells of the compiled barriers run on the compiled paper engine (not the reference again)."""
    for risk in RISK_POLICIES:
        assert engines.select(_filter("paper", barrier, risk, "authors").config, True) is engines.COMPILED_PAPER


def test_the_authors_options_change_the_step_on_their_scenes():
    """Each option changes what the cells compare: h_k (nominal centre, pdf-weighted samples), r_safe (the
    distance barrier's inflation) and the returned control (the velocity DCBF's box)."""
    batch, u, _ = _scenes("n5-pdf-s0")
    base = SafetyFilter("CVaR(Dist) beta=0.99")
    with compiled_path(True):
        _, plain = base.filter_batch(batch, u)
        for option, value, field in (("h_k_center", "nominal", "h_k"), ("distance_inflation", 1.05, "r_safe"),
                                     ("velocity_bound", "dcbf", "u_safe")):
            _, changed = SafetyFilter(base.config.replace(**{option: value})).filter_batch(batch, u)
            got, want = getattr(changed, field), getattr(plain, field)
            assert not np.allclose(np.nan_to_num(got), np.nan_to_num(want), atol=1e-6, rtol=0), option
