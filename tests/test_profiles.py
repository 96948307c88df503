"""The authors'-code profile (crowd_bench.profiles) and the options it sets.

Covers: the profile applies every override and only those (whole and one item at a time); the defaults
of the new env and filter options reproduce the committed records (same keys, same episode); the new
options validate with errors naming the field and the allowed values; each option does what it says
(pdf-weighted samples, h_k against the nominal prediction, R^2 inflation, velocity DCBF); a short
episode runs under the profile.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import crowd_gym  # noqa: F401 - registers the env
from crowd_bench.methods import (
    AUTHORS_CODE_EXACT_NAME,
    AUTHORS_CODE_PRESETS,
    METHODS,
    Method,
    authors_code_name,
    authors_item_name,
    authors_without_name,
    build,
    profiled,
)
from crowd_bench.profiles import AUTHORS_CODE, PROFILES, Profile, ProfileItem, get_profile
from crowd_bench.runner import EpisodeSpec, run_spec
from crowd_gym import CrowdNavConfig
from crowd_gym.prediction import ConstantVelocityPredictor, draw_offsets, draw_pdf_weighted
from safety_filter import FilterConfig, SafetyFilter, make_config

TABLE1 = {"num_obstacles": 5, "noise_std": 0.05}
RECORDS = Path(__file__).resolve().parents[1] / "docs" / "results" / "records.csv"


def _changed(config, default) -> dict:
    """Fields of a dataclass instance that differ from ``default``'s."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
            if getattr(config, f.name) != getattr(default, f.name)}


def _check_applied(method: Method, env_over: dict, filter_over: dict) -> None:
    """The method's full env and filter configs carry exactly these overrides on top of the paper's."""
    env = CrowdNavConfig.from_kwargs(**method.env_overrides(TABLE1))
    base_env = CrowdNavConfig.from_kwargs(**TABLE1)
    for name, value in env_over.items():
        assert getattr(env, name) == value, name
    assert set(_changed(env, base_env)) <= set(env_over)
    cfg = make_config(method.filter, **dict(method.filter_options))
    base = make_config(method.filter)
    for name, value in filter_over.items():
        assert getattr(cfg, name) == value, name
    assert set(_changed(cfg, base)) <= set(filter_over)


# ----------------------------------------------------------------------------- the profile


def test_authors_code_profile_applies_every_override_and_only_those():
    method = METHODS[authors_code_name("Proposed")]
    env_over, filter_over = AUTHORS_CODE.env_overrides(), AUTHORS_CODE.filter_overrides()
    _check_applied(method, env_over, filter_over)
    # each item is really a change for the zone preset, except r2_inflation (distance barrier only) and
    # the items' restatements of defaults (beta_u, num_candidates, v_est, velocity_gamma, h_k_obstacle)
    cfg = make_config("Proposed", **dict(method.filter_options))
    changed = set(_changed(cfg, make_config("Proposed")))
    assert changed == {"max_obstacles", "adaptive_search", "derive_beta_bar", "zone_variant", "distance_inflation",
                       "velocity_bound", "h_k_center"}
    env = CrowdNavConfig.from_kwargs(**method.env_overrides(TABLE1))
    assert set(_changed(env, CrowdNavConfig.from_kwargs(**TABLE1))) == {"prediction_sampling", "num_samples",
                                                                          "obstacle_speeds"}


@pytest.mark.parametrize("item", AUTHORS_CODE.item_names)
def test_each_ablation_row_switches_on_one_item_only(item):
    method = METHODS[authors_item_name(item)]
    chosen = AUTHORS_CODE.select([item])[0]
    _check_applied(method, dict(chosen.env), dict(chosen.filter))
    others = [i for i in AUTHORS_CODE.items if i.name != item]
    cfg = make_config("Proposed", **dict(method.filter_options))
    for other in others:
        for name, value in other.filter:
            if name not in dict(chosen.filter) and value != getattr(FilterConfig(), name):
                assert getattr(cfg, name) != value, (item, name)


def test_every_table_preset_has_an_authors_code_row_with_the_whole_profile():
    for preset in AUTHORS_CODE_PRESETS:
        method = METHODS[authors_code_name(preset)]
        assert method.filter == preset
        _check_applied(method, AUTHORS_CODE.env_overrides(), AUTHORS_CODE.filter_overrides())


def test_paper_profile_changes_nothing_and_the_methods_own_options_win():
    base = METHODS["CrowdNav + filter"]
    assert profiled(base, "paper") == base
    mixed = profiled(Method("x", "nominal", "Proposed", filter_options=(("max_obstacles", 3),),
                            env_options=(("num_samples", 7),)), "authors_code")
    assert dict(mixed.filter_options)["max_obstacles"] == 3
    assert dict(mixed.env_options)["num_samples"] == 7
    no_filter = profiled(METHODS["ORCA"], "authors_code")
    assert no_filter.filter_options == ()
    assert dict(no_filter.env_options)["prediction_sampling"] == "pdf_weighted"


def test_profile_lookups_name_the_valid_values():
    with pytest.raises(ValueError, match=r"profile = 'authors'.*\['paper', 'authors_code', 'authors_code_exact'\]"):
        get_profile("authors")
    with pytest.raises(ValueError, match=r"no item\(s\) \['beta'\].*samples"):
        AUTHORS_CODE.select(["beta"])
    with pytest.raises(ValueError, match="same filter field"):
        Profile("bad", (ProfileItem("a", "", filter=(("gamma", 0.2),)), ProfileItem("b", "", filter=(("gamma", 0.3),))))
    with pytest.raises(ValueError, match="repeated item names"):
        Profile("bad", (ProfileItem("a", ""), ProfileItem("a", "")))
    assert set(PROFILES) == {"paper", "authors_code", "authors_code_exact"}


# ----------------------------------------------------------------------------- defaults unchanged


def test_new_options_default_to_the_previous_behaviour():
    assert CrowdNavConfig().prediction_sampling == "truncated"
    cfg = FilterConfig()
    assert (cfg.h_k_center, cfg.distance_inflation, cfg.velocity_bound) == ("mean", 1.0, "box")


def test_record_keys_ignore_the_new_fields_at_their_neutral_values():
    plain = EpisodeSpec.make(METHODS["Proposed"], TABLE1, 10000)
    spelled = Method("Proposed", "nominal", "Proposed",
                     filter_options=(("h_k_center", "mean"), ("velocity_bound", "box"), ("distance_inflation", 1.0)),
                     env_options=(("prediction_sampling", "truncated"),))
    assert EpisodeSpec.make(spelled, TABLE1, 10000).key == plain.key
    other = Method("Proposed", "nominal", "Proposed", filter_options=(("velocity_bound", "dcbf"),))
    assert EpisodeSpec.make(other, TABLE1, 10000).key != plain.key


@pytest.mark.skipif(not RECORDS.is_file(), reason="needs the committed docs/results/records.csv")
def test_the_first_committed_proposed_episode_is_reproduced_under_its_key():
    rows = [r for r in csv.DictReader(RECORDS.open()) if r["method"] == "Proposed" and r["seed"] == "10000"
            and r["protocol"] == "paper" and r["settings"] == "noise_std=0.05;num_obstacles=5"]
    assert len(rows) == 1
    spec = EpisodeSpec.make(METHODS["Proposed"], TABLE1, 10000)
    assert spec.key == rows[0]["key"]
    record = run_spec(spec)
    assert record.outcome == rows[0]["outcome"]
    assert record.steps == int(rows[0]["steps"])
    assert record.path_length == float(rows[0]["path_length"])


def test_default_predictor_draws_what_it_drew_before():
    a = ConstantVelocityPredictor(0.1, 0.05, 20, 5)
    a.reset(4, np.random.default_rng(3))
    expected = draw_offsets(np.random.default_rng(3), 4, 20, 0.05)
    samples, weights, _ = a.predict(np.zeros((4, 2)), np.zeros((4, 2)), np.random.default_rng(0))
    np.testing.assert_array_equal(samples, expected)
    np.testing.assert_array_equal(weights, np.full((4, 20), 1 / 20))


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(("field", "value", "allowed"), [
    ("h_k_center", "sample", r"\['mean', 'nominal'\]"),
    ("velocity_bound", "norm", r"\['box', 'dcbf'\]"),
    ("distance_inflation", 0.9, r"\[1.0, 4.0\]"),
    ("velocity_gamma", 0.0, r"\(0.0, 1.0\]"),
])
def test_new_filter_options_validate(field, value, allowed):
    with pytest.raises(ValueError, match=rf"FilterConfig\.{field} = .*{allowed}"):
        FilterConfig(**{field: value})


def test_prediction_sampling_validates():
    allowed = r"\['truncated', 'pdf_weighted'\]"
    with pytest.raises(ValueError, match=rf"CrowdNavConfig\.prediction_sampling = 'pdf'.*{allowed}"):
        CrowdNavConfig(prediction_sampling="pdf")
    with pytest.raises(ValueError, match="prediction_sampling"):
        gym.make("CrowdNav-CVaR-v0", prediction_sampling=1)


# ----------------------------------------------------------------------------- what the options do


def test_pdf_weighted_samples_are_untruncated_density_weighted_with_spread_sigma_over_sqrt2():
    rng = np.random.default_rng(0)
    offsets, weights = draw_pdf_weighted(rng, 2, 40_000, 0.05)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0)
    z = offsets / 0.05
    assert np.abs(z).max() > 3.5  # not truncated at 3 sigma
    density = np.exp(-0.5 * (z**2).sum(axis=-1))
    np.testing.assert_allclose(weights, density / density.sum(axis=1, keepdims=True), rtol=1e-9)
    spread = np.sqrt(np.einsum("nl,nlk->nk", weights, offsets**2))
    np.testing.assert_allclose(spread / 0.05, 1 / math.sqrt(2), rtol=0.03)


def test_pdf_weighted_env_matches_its_vector_twin():
    kw = {"prediction_sampling": "pdf_weighted", "num_samples": 15}
    single = gym.make("CrowdNav-CVaR-v0", **kw)
    vec = gym.make_vec("CrowdNav-CVaR-v0", num_envs=2, vectorization_mode="vector_entry_point", **kw)
    obs_v, _ = vec.reset(seed=[7, 8])
    for i, seed in enumerate((7, 8)):
        obs, _ = single.reset(seed=seed)
        for key in ("prediction_samples", "prediction_weights"):
            np.testing.assert_array_equal(obs_v[key][i], obs[key])
    w = obs["prediction_weights"]
    assert not np.allclose(w, 1 / 15)  # the weights are not uniform
    vec.close()


def _scene(num_samples: int = 15, spread: float = 0.05, seed: int = 0) -> dict:
    """An observation with one obstacle ahead of the robot and pdf-weighted samples."""
    rng = np.random.default_rng(seed)
    offsets, weights = draw_pdf_weighted(rng, 1, num_samples, spread)
    p_o, v_o = np.array([0.2, 1.6]), np.array([0.0, -0.8])
    return {
        "robot": np.array([0.0, 0.0, 0.0, 1.0, 0.0, 6.0, 0.38]),
        "obstacles": np.array([[*p_o, *v_o, 0.4]]),
        "obstacle_mask": np.array([1.0]),
        "prediction_samples": (p_o + 0.1 * v_o + offsets),
        "prediction_weights": weights,
    }


def _moved(obs: dict, position: list[float], velocity: list[float]) -> dict:
    """``obs`` with its obstacle at ``position`` [m] moving at ``velocity`` [m/s], the same sample offsets."""
    o = obs["obstacles"][0]
    offsets = obs["prediction_samples"] - (o[:2] + 0.1 * o[2:4])
    o[:2], o[2:4] = position, velocity
    obs["prediction_samples"] = o[:2] + 0.1 * o[2:4] + offsets
    return obs


def test_h_k_center_nominal_uses_the_noise_free_prediction():
    obs = _scene()
    nominal = obs["obstacles"][0, :2] + 0.1 * obs["obstacles"][0, 2:4]
    mean = np.einsum("l,lk->k", obs["prediction_weights"][0], obs["prediction_samples"][0])
    assert np.linalg.norm(mean - nominal) > 1e-4
    for center, point in (("nominal", nominal), ("mean", mean)):
        _, info = SafetyFilter("CVaR(Dist) beta=0.99", h_k_center=center).filter(obs, np.zeros(2))
        expected = np.sum((obs["robot"][:2] - point) ** 2) - (0.38 + 0.4) ** 2
        assert info.h_k[0] == pytest.approx(expected, rel=1e-12)


def test_distance_inflation_scales_r2_of_the_distance_barrier_only():
    obs = _scene()
    _, plain = SafetyFilter("CVaR(Dist) beta=0.99", h_k_obstacle="current").filter(obs, np.zeros(2))
    _, inflated = SafetyFilter("CVaR(Dist) beta=0.99", h_k_obstacle="current", distance_inflation=1.05).filter(
        obs, np.zeros(2))
    d2 = np.sum((obs["robot"][:2] - obs["obstacles"][0, :2]) ** 2)
    assert plain.h_k[0] == pytest.approx(d2 - 0.78**2, rel=1e-12)
    assert inflated.h_k[0] == pytest.approx(d2 - 1.05 * 0.78**2, rel=1e-12)
    u_nom = np.array([0.5, 3.0])
    zone = [SafetyFilter("Proposed", distance_inflation=s).filter(obs, u_nom) for s in (1.0, 1.05)]
    np.testing.assert_array_equal(zone[0][0], zone[1][0])
    assert zone[0][1].h_k[0] == zone[1][1].h_k[0]


def test_velocity_dcbf_tightens_the_box_as_the_authors_constraint():
    sf = SafetyFilter("Proposed", velocity_bound="dcbf", velocity_gamma=0.1)
    box = SafetyFilter("Proposed")
    for v in ([0.0, 0.0], [1.5, -1.0], [2.0, -2.0]):
        v = np.array(v)
        lo, hi = sf.control_box(v)
        np.testing.assert_allclose(hi, np.minimum(3.0, 0.1 * (2.0 - v) / 0.1))
        np.testing.assert_allclose(lo, np.maximum(-3.0, -0.1 * (2.0 + v) / 0.1))
        blo, bhi = box.control_box(v)
        assert np.all(lo >= blo) and np.all(hi <= bhi)
    far = {**_scene(), "obstacle_mask": np.array([0.0])}
    u, _ = sf.filter(far, np.array([3.0, 3.0]))
    np.testing.assert_allclose(u, [2.0, 1.0])  # robot velocity (0, 1): hi = (2 - v) per axis
    holonomic = SafetyFilter.for_env({"robot": "holonomic"}, "Proposed", velocity_bound="dcbf")
    np.testing.assert_array_equal(holonomic.control_box(np.zeros(2))[1], [2.0, 2.0])


# ----------------------------------------------------------------------------- an episode under the profile


def test_a_short_episode_runs_under_the_profile():
    built = build(METHODS[authors_code_name("Proposed")], {"num_obstacles": 5, "noise_std": 0.05})
    env = built.env
    config = env.unwrapped.config
    assert (config.prediction_sampling, config.num_samples, config.obstacle_speeds) == ("pdf_weighted", 15, (2.0,))
    obs, _ = env.reset(seed=10003)
    assert obs["prediction_samples"].shape[1] == 15
    for _ in range(25):
        obs, _, terminated, truncated, info = env.step(built.policy.act(obs))
        assert np.isfinite(info["safety_filter"]["u_safe"]).all()
        assert info["safety_filter"]["num_in_range"] <= 5
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("item", AUTHORS_CODE.item_names)
def test_leave_one_out_rows_apply_every_item_but_one(item):
    method = METHODS[authors_without_name(item)]
    rest = [n for n in AUTHORS_CODE.item_names if n != item]
    _check_applied(method, AUTHORS_CODE.env_overrides(rest), AUTHORS_CODE.filter_overrides(rest))
    dropped = AUTHORS_CODE.select([item])[0]
    env = CrowdNavConfig.from_kwargs(**method.env_overrides(TABLE1))
    for name, _ in dropped.env:
        assert getattr(env, name) == getattr(CrowdNavConfig.from_kwargs(**TABLE1), name)


def test_rows_without_several_items_drop_exactly_those():
    method = METHODS[authors_without_name("beta_grid", "obstacle_speed")]
    rest = [n for n in AUTHORS_CODE.item_names if n not in ("beta_grid", "obstacle_speed")]
    _check_applied(method, AUTHORS_CODE.env_overrides(rest), AUTHORS_CODE.filter_overrides(rest))
    assert "obstacle_speeds" not in dict(method.env_options)
    assert "adaptive_search" not in dict(method.filter_options)


def test_nonlinear_rows_add_only_the_true_barrier():
    exact = METHODS[AUTHORS_CODE_EXACT_NAME]
    assert dict(exact.filter_options) == {**AUTHORS_CODE.filter_overrides(), "nonlinear_solve": True}
    alone = METHODS[authors_item_name("nonlinear")]
    assert dict(alone.filter_options) == {"nonlinear_solve": True}
    assert alone.env_options == ()


# ----------------------------------------------------------------------------- the nonlinear barrier


def test_nonlinear_options_validate():
    with pytest.raises(ValueError, match=r"FilterConfig\.nonlinear_solve = 'yes'.*True or False"):
        FilterConfig(nonlinear_solve="yes")
    with pytest.raises(ValueError, match=r"FilterConfig\.nonlinear_grid = 1 .*int in \[2, 401\]"):
        FilterConfig(nonlinear_grid=1)


def _true_margin(obs: dict, u: np.ndarray, beta: float, gamma: float = 0.1) -> float:
    """CVaR_beta of the true zone barrier at the next state minus (1 - gamma) h_k, from scratch (numpy)."""
    robot, o = obs["robot"], obs["obstacles"][0]
    p, v = robot[:2], robot[2:4]
    p1, v1 = p + 0.1 * v + 0.005 * u, v + 0.1 * u
    r2 = (robot[6] + o[4]) ** 2

    def zone(p_rel, v_rel):
        n = np.linalg.norm(p_rel, axis=-1) * np.linalg.norm(v_rel)
        cos = np.where(n > 1e-9, p_rel @ v_rel / np.where(n > 1e-9, n, 1.0), 0.0)
        return np.sum(p_rel**2, axis=-1) - r2 * (1 + np.logaddexp(0.0, -10 * cos) / 10)

    w = obs["prediction_weights"][0] / obs["prediction_weights"][0].sum()
    centre = w @ obs["prediction_samples"][0]
    h_k = zone(p - centre, v - o[2:4])
    h = zone(p1 - obs["prediction_samples"][0], v1 - o[2:4])
    order = np.argsort(h)
    mass = np.clip(beta - (np.cumsum(w[order]) - w[order]), 0.0, w[order])
    return float(np.sum(mass * h[order]) / beta - (1 - gamma) * h_k)


@pytest.mark.parametrize("seed", range(4))
def test_nonlinear_solution_is_truly_feasible_and_beats_every_feasible_lattice_point(seed):
    obs = _moved(_scene(seed=seed), [0.1 * seed, 1.2], [0.3, -0.2])
    obs["robot"][2:4] = [0.0, 0.5]
    u_nom = np.array([0.0, 3.0])
    assert _true_margin(obs, u_nom, 0.99) < 0  # the nominal violates the true constraint
    sf = SafetyFilter("w/o adaptation: beta=0.99", nonlinear_solve=True, nonlinear_grid=15)
    u, info = sf.filter(obs, u_nom)
    assert info.feasible
    assert _true_margin(obs, u, 0.99) >= -1e-8
    lo, hi = sf.control_box(obs["robot"][2:4])
    grid = [np.array([x, y]) for x in np.linspace(lo[0], hi[0], 15) for y in np.linspace(lo[1], hi[1], 15)]
    feasible = [g for g in grid if _true_margin(obs, g, 0.99) >= 0]
    assert feasible
    assert np.linalg.norm(u - u_nom) <= min(np.linalg.norm(g - u_nom) for g in feasible) + 1e-9
    assert info.certified or np.nanmin(info.cvar_dist) < 0  # a true-feasible zone step may still predict contact


def test_nonlinear_declares_infeasible_when_no_control_meets_the_true_constraint():
    obs = _scene(spread=0.0)
    obs["robot"][2:4] = [0.0, 2.0]  # fast toward an obstacle just ahead
    obs["obstacles"][0, :2] = [0.0, 0.85]
    obs["obstacles"][0, 2:4] = [0.0, -1.2]
    obs["prediction_samples"] = np.broadcast_to(obs["obstacles"][0, :2] + 0.1 * obs["obstacles"][0, 2:4], (1, 15, 2))
    u, info = SafetyFilter("w/o adaptation: beta=0.99", nonlinear_solve=True).filter(obs, np.zeros(2))
    assert not info.feasible
    lo, hi = SafetyFilter("Proposed").control_box(obs["robot"][2:4])
    corners = [np.array([x, y]) for x in np.linspace(lo[0], hi[0], 9) for y in np.linspace(lo[1], hi[1], 9)]
    assert max(_true_margin(obs, g, 0.99) for g in corners) < 0


# ----------------------------------------------------------------------------- the report script


def _summary_row(method: str, sr: float, fr: float, **extra: str) -> dict:
    row = {"method": method, "episodes": "120", "failed": "0", **extra}
    for name, value in (("sr", sr), ("fr", fr), ("cr", 0.05), ("timeout", 0.0), ("atl", 13.0), ("att", 14.0),
                        ("step_ms_mean", 2.0)):
        row.update({name: str(value), f"{name}_low": str(value - 0.05), f"{name}_high": str(value + 0.05)})
    return row


def _write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_report_script_marks_the_published_numbers_and_keeps_the_findings(tmp_path):
    from scripts import authors_ablation_report as report

    folder = tmp_path / "authors_ablation"
    folder.mkdir()
    _write_csv(folder / "authors_ablation_summary.csv", [
        _summary_row("Proposed", 0.84, 0.86), _summary_row("Proposed + authors' velocity_dcbf", 0.80, 0.97),
        _summary_row(authors_code_name("CBF(Cone)"), 0.30, 0.70),
    ])
    _write_csv(folder / "authors_ablation_fig3_summary.csv", [
        _summary_row("Proposed", 0.04, 0.3, **{"env.noise_std": "0.0"}),
        _summary_row("Proposed", 0.0, 0.02, **{"env.noise_std": "0.15"}),
    ])
    _write_csv(tmp_path / "table1_summary.csv", [_summary_row("CBF(Cone)", 0.33, 0.65)])
    _write_csv(tmp_path / "table2_summary.csv", [_summary_row("Proposed", 0.84, 0.86)])
    (tmp_path / "figure3.md").write_text(
        "| Method | N=15, sigma=0.0 | N=15, sigma=0.15 |\n|---|---|---|\n| RCBF(Cone) | 0.258 | 0.117 |\n")
    (tmp_path / "authors_ablation.md").write_text(f"old tables\n{report.MARKER}\nhand-written findings\n")
    report.main(["--results", str(tmp_path)])
    text = (tmp_path / "authors_ablation.md").read_text()
    assert "old tables" not in text and text.endswith(f"{report.MARKER}\nhand-written findings\n")
    line = next(row for row in text.splitlines() if row.startswith("| Proposed + authors' velocity_dcbf |"))
    assert line.endswith("| no | yes |")  # [0.75, 0.85] misses SR 0.917; [0.92, 1.02] holds FR 1.000
    assert "| CBF(Cone) | 0.330 / 0.650 / 0.050 |" in text
    assert "| RCBF(Cone) (paper text, `figure3.md`) | 0.258 | - | - | 0.117 | - | - |" in text
