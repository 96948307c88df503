"""The unicycle robot: the env's model, the filter's look-ahead transform, its certificate and the preset.

The filter's model (:class:`safety_filter.dynamics.Unicycle`) is checked against quantities the tests derive
themselves: the look-ahead point q = p + l e(theta) of the env's own step, the inverse map of the controls,
the inner square, the heading's box (inside the rotated rectangle, containing the square), and the body disc
after the env's step. The certificate is re-checked with the independent
checker (``tests/independent_check.py``) on a point observation built here, not by the filter.
"""

from __future__ import annotations

import math

import gymnasium as gym
import independent_check as ic
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import crowd_gym  # noqa: F401  (registers the env)
from agents import GoToGoal
from crowd_bench.methods import get_method
from crowd_bench.sweep import load_sweep, sweep_specs
from crowd_gym import CrowdNavConfig
from crowd_gym.presets import PRESETS
from crowd_gym.robot import RobotModel, unicycle_step
from safety_filter import DEFAULT_PRESET, SafetyFilter, SafetyFilterWrapper, make_dynamics
from safety_filter.dynamics import BOX_KEY, UNICYCLE_BOXES, SingleIntegrator, Unicycle
from safety_filter.vector import SafetyFilterVectorWrapper

BASE_KEYS = {"robot", "obstacles", "obstacle_mask", "prediction_samples", "prediction_weights", "predicted_positions"}
MODEL = Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=3.0, anchor="lookahead")


def _e(theta: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def test_the_control_transform_is_exact_both_ways():
    rng = np.random.default_rng(0)
    th = rng.uniform(-4.0, 4.0, 500)
    u = rng.uniform(-3.0, 3.0, (500, 2))
    q = rng.uniform(-3.0, 3.0, (500, 2))
    np.testing.assert_allclose(MODEL.to_unicycle(th, MODEL.to_point(th, u)), u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(MODEL.to_point(th, MODEL.to_unicycle(th, q)), q, rtol=0, atol=1e-12)
    # q_dot is the time derivative of q = p + l e(theta) under the unicycle's motion (central difference)
    h = 1e-6
    p = rng.normal(size=(500, 2))
    def q_at(t):
        return p + t * u[:, :1] * _e(th) + MODEL.lookahead * _e(th + t * u[:, 1])  # first order in p is enough
    fd = (q_at(h) - q_at(-h)) / (2 * h)
    np.testing.assert_allclose(fd, MODEL.to_point(th, u), rtol=0, atol=1e-6)


def test_every_point_control_maps_into_the_unicycle_box_and_the_box_is_the_largest_square():
    rng = np.random.default_rng(1)
    s = MODEL.point_speed
    assert s == pytest.approx(min(1.5, MODEL.lookahead * 3.0) / math.sqrt(2))
    th = rng.uniform(-np.pi, np.pi, 2000)
    q = rng.uniform(-s, s, (2000, 2))
    q[:8] = s * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]] * 2)  # the corners
    u = MODEL.to_unicycle(th, q)
    assert np.all(np.abs(u[:, 0]) <= 1.5 + 1e-12) and np.all(np.abs(u[:, 1]) <= 3.0 + 1e-12)
    # a slightly larger square leaves the box at theta = pi/4 (so the bound is tight, not just safe)
    out = MODEL.to_unicycle(np.pi / 4, 1.001 * s * np.array([1.0, 1.0]))
    assert abs(out[0]) > 1.5
    assert SafetyFilter("Proposed", MODEL).dynamics == SingleIntegrator(dt=0.1, max_speed=s)


def _inside_rotated_rectangle(model: Unicycle, theta: np.ndarray, q: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """q_dot (..., 2) at headings (...,) lies in R(theta) ([-v_max, v_max] x [-l w_max, l w_max]) (definitions)."""
    e = _e(theta)
    along = np.sum(q * e, axis=-1)
    across = q[..., 1] * e[..., 0] - q[..., 0] * e[..., 1]
    return (np.abs(along) <= model.max_speed + tol) & (np.abs(across) <= model.lookahead * model.max_turn_rate + tol)


@pytest.mark.parametrize("lookahead", [None, 0.6, 0.4, 0.25, 2.0])
def test_the_heading_box_is_inside_the_rotated_rectangle_and_contains_the_square(lookahead):
    """Random headings and nominals: the box's corners (so the whole box) map into the unicycle's box, the box
    contains the rotation-invariant square, equals the rectangle at theta = 0 and pi / 2, and no box that contains
    the square and fits has a larger area (a grid search)."""
    model = Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=1.57, lookahead=lookahead)
    v, a, s = 1.5, model.lookahead * 1.57, model.point_speed
    rng = np.random.default_rng(4)
    th = np.concatenate([rng.uniform(-2 * np.pi, 2 * np.pi, 3000), np.arange(-4, 5) * np.pi / 4])
    lo, hi = model.point_box(th)
    assert lo.shape == hi.shape == (th.size, 2)
    np.testing.assert_array_equal(lo, -hi)
    assert np.any(hi > 1.01 * s)
    assert np.all(hi >= s * (1 - 1e-12))  # today's square inside (up to the box's relative shrink)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            corner = np.stack([np.where(sx > 0, hi[:, 0], lo[:, 0]), np.where(sy > 0, hi[:, 1], lo[:, 1])], axis=-1)
            assert np.all(_inside_rotated_rectangle(model, th, corner))
            u = model.to_unicycle(th, corner)
            assert np.all(np.abs(u[:, 0]) <= 1.5) and np.all(np.abs(u[:, 1]) <= 1.57)  # no clip, to the bit
    # random nominals (v, omega) in the unicycle's box, mapped to q_dot and clipped to the step's box: inside
    nominal = rng.uniform([-1.5, -1.57], [1.5, 1.57], (th.size, 2))
    q = np.clip(model.to_point(th, nominal), lo, hi)
    assert np.all(_inside_rotated_rectangle(model, th, q))
    inside = rng.uniform(lo, hi)
    assert np.all(_inside_rotated_rectangle(model, th, inside))
    # the rectangle itself at theta = 0 and pi / 2
    np.testing.assert_allclose(model.point_box(np.array([0.0, np.pi / 2]))[1], [[v, a], [a, v]], rtol=1e-9)
    # largest area among the boxes [-x, x] x [-y, y] (x, y >= s) inside, on a grid
    xs = np.linspace(s, max(v, a), 400)
    gx, gy = np.meshgrid(xs, xs)
    for theta in rng.uniform(0, np.pi / 2, 6):
        c, sn = abs(math.cos(theta)), abs(math.sin(theta))
        fits = (c * gx + sn * gy <= v) & (sn * gx + c * gy <= a)
        box = model.point_box(np.array(theta))[1]
        assert box[0] * box[1] >= np.max(np.where(fits, gx * gy, 0.0)) * (1 - 1e-9)
    # the square option is today's box, at every heading
    square = Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=1.57, lookahead=lookahead, box="square")
    np.testing.assert_array_equal(square.point_box(th)[1], np.full((th.size, 2), s))


def test_the_point_observation_carries_the_heading_box_to_every_engine_path():
    """No obstacle in range: a forward nominal at theta = 0 passes at v_max (the square clips it to v_max / sqrt 2),
    single and batch, and a nominal the rectangle does not admit along y is clipped to the box."""
    model = Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=1.57)
    env = gym.make("CrowdNav-CVaR-v0", preset="diffcvar-unicycle", sensor_range=0.5)
    obs, _ = env.reset(seed=0)
    obs = dict(obs)
    obs["robot_heading"] = np.array([0.0, 0.0], np.float32)
    point = model.point_observation(obs)
    np.testing.assert_array_equal(point[BOX_KEY], np.stack(model.point_box(np.array(0.0))))
    for box, speed in (("heading", 1.5), ("square", model.point_speed)):
        sf = SafetyFilter(DEFAULT_PRESET, Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=1.57, box=box))
        u, info = sf.filter(obs, np.array([1.5, 0.0]))
        assert info.num_in_range == 0
        np.testing.assert_allclose(u, [speed, 0.0], atol=1e-9)
        batch = {k: np.stack([np.asarray(val)] * 3) for k, val in obs.items()}
        batch["robot_heading"] = np.array([[0.0, 0.0], [np.pi / 2, 0.0], [np.pi / 4, 0.0]])
        ub, _ = sf.filter_batch(batch, np.array([[1.5, 0.0], [1.5, 0.0], [1.5, 0.0]]))
        np.testing.assert_allclose(ub[:2], [[speed, 0.0], [speed, 0.0]], atol=1e-9)
        np.testing.assert_allclose(ub[2], [1.5, 0.0], atol=1e-9)  # at pi / 4 the square's corner is v_max ahead
        np.testing.assert_allclose(sf.filter(obs, np.array([0.0, 1.57]))[0][1], min(1.57, speed / model.lookahead),
                                   atol=1e-9)


def test_the_env_config_picks_the_filter_model_and_the_keys_of_other_robots_ignore_it():
    from crowd_bench.runner import EpisodeSpec
    from crowd_gym.config import UNICYCLE_BOXES as ENV_BOXES

    assert ENV_BOXES == UNICYCLE_BOXES
    cfg = CrowdNavConfig.from_kwargs(preset="diffcvar-unicycle", unicycle_lookahead=0.4, unicycle_box="square")
    model = make_dynamics(cfg)
    assert model.lookahead == 0.4 and model.box == "square" and model.max_turn_rate == 1.57
    assert make_dynamics(CrowdNavConfig.from_kwargs(preset="diffcvar-unicycle")).box == "heading"
    policy = GoToGoal.for_env(gym.make("CrowdNav-CVaR-v0", robot="unicycle", unicycle_lookahead=0.4))
    assert policy.unicycle.lookahead == 0.4
    with pytest.raises(ValueError, match="unicycle_box"):
        CrowdNavConfig(unicycle_box="disc")
    method = get_method(DEFAULT_PRESET)
    holonomic = [EpisodeSpec.make(method, {"preset": "diffcvar", "robot": "holonomic", **extra}, 30000, "deploy").key
                 for extra in ({}, {"unicycle_box": "square"}, {"unicycle_lookahead": 0.4})]
    assert len(set(holonomic)) == 1
    keys = {EpisodeSpec.make(method, {"preset": "diffcvar-unicycle", "robot": "unicycle", "unicycle_box": box},
                             30000, "deploy").key for box in UNICYCLE_BOXES}
    assert len(keys) == 2


def test_the_body_stays_within_the_grown_radius_of_the_predicted_point():
    """The env's exact arc step: |p_{k+1} - (q_k + dt q_dot)| <= l + eps, and eps is needed."""
    rng = np.random.default_rng(2)
    env_model = RobotModel.from_config(CrowdNavConfig(robot="unicycle", max_speed=1.5, max_turn_rate=3.0))
    b = 5000
    state = np.zeros((b, 4))
    state[:, :2] = rng.normal(size=(b, 2))
    th = rng.uniform(-np.pi, np.pi, b)
    u = np.column_stack([rng.uniform(-1.5, 1.5, b), rng.uniform(-3.0, 3.0, b)])
    u[:100] = [1.5, 3.0]  # the extreme controls
    nxt, th_next, omega = unicycle_step(env_model, state, th, u)
    np.testing.assert_array_equal(omega, u[:, 1])
    q_model = state[:, :2] + MODEL.lookahead * _e(th) + 0.1 * MODEL.to_point(th, u)
    gap = np.linalg.norm(nxt[:, :2] - q_model, axis=1)
    assert gap.max() <= MODEL.radius_growth + 1e-12
    assert gap.max() > MODEL.lookahead + 0.5 * (MODEL.radius_growth - MODEL.lookahead)  # eps is not slack
    # anchor="body": the body centre predicted as p_k + dt q_dot is within eps + l dt omega_max of the env's
    body = Unicycle(dt=0.1, max_speed=1.5, max_turn_rate=3.0)  # the default anchor
    assert body.anchor == "body"
    eps = 0.5 * 0.1**2 * 3.0 * (1.5 + MODEL.lookahead * 3.0)
    assert body.radius_growth == pytest.approx(eps + 0.1 * MODEL.lookahead * 3.0)
    gap_body = np.linalg.norm(nxt[:, :2] - (state[:, :2] + 0.1 * body.to_point(th, u)), axis=1)
    assert gap_body.max() <= body.radius_growth + 1e-12
    assert gap_body.max() > 0.8 * body.radius_growth  # and the bound is nearly reached
    # the heading advances by dt omega, and the state's velocity is v along the new heading
    np.testing.assert_allclose(np.cos(th_next), np.cos(th + 0.1 * u[:, 1]), atol=1e-12)
    np.testing.assert_allclose(nxt[:, 2:], u[:, :1] * _e(th + 0.1 * u[:, 1]), atol=1e-12)


def _point_observation(obs: dict, growth: float, lookahead: float) -> dict:
    """The look-ahead point's observation, built here from the definitions (not by the filter)."""
    theta = float(obs["robot_heading"][0])
    robot = np.asarray(obs["robot"], dtype=float).copy()
    robot[0:2] += lookahead * np.array([math.cos(theta), math.sin(theta)])
    robot[6] += growth
    return {**obs, "robot": robot}


@pytest.mark.parametrize(("preset", "anchor"), [(DEFAULT_PRESET, "lookahead"), ("Proposed (sound)", "lookahead"),
                                                (DEFAULT_PRESET, "body")])
def test_certified_unicycle_steps_keep_the_body_disc_clear_of_their_own_samples(preset, anchor):
    """Rollouts on random scenes: the executed (v, omega) is the certified point control, inside the box, and
    no certified step has samples that predict contact for the body disc where the env moved it."""
    overrides = {"calibration": False} if preset == DEFAULT_PRESET else {}  # the samples are then the observation's
    eps = 0.5 * 0.1**2 * 3.0 * (1.5 + MODEL.lookahead * 3.0)
    growth = (MODEL.lookahead if anchor == "lookahead" else 0.1 * MODEL.lookahead * 3.0) + eps
    offset = MODEL.lookahead if anchor == "lookahead" else 0.0  # the point model's position ahead of the body
    # the checker's per-axis box holds the rotated rectangle; the rectangle itself is checked below
    checker = ic.RobotModel("holonomic", dt=0.1, max_speed=math.hypot(1.5, MODEL.lookahead * 3.0))
    square = min(1.5, MODEL.lookahead * 3.0) / math.sqrt(2)
    beyond_square = 0
    certified = steps = 0
    for seed in range(3):
        env = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", preset="diffcvar-unicycle", time_limit=8.0,
                                           max_turn_rate=MODEL.max_turn_rate, unicycle_anchor=anchor), preset,
                                  **overrides)
        policy = GoToGoal.for_env(env)
        obs, _ = env.reset(seed=1000 + seed)
        for _ in range(80):
            theta, radius = float(obs["robot_heading"][0]), float(obs["robot"][6])
            prev = obs
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            sf = info["safety_filter"]
            u = np.asarray(sf["u_safe"], dtype=float)
            assert abs(u[0]) <= 1.5 + 1e-9 and abs(u[1]) <= 3.0 + 1e-9  # executed unclipped
            np.testing.assert_allclose(env.unwrapped._state.turn_rate[0], u[1], atol=1e-12)
            q_dot = np.array([math.cos(theta) * u[0] - math.sin(theta) * MODEL.lookahead * u[1],
                              math.sin(theta) * u[0] + math.cos(theta) * MODEL.lookahead * u[1]])
            assert _inside_rotated_rectangle(MODEL, np.array(theta), q_dot, 1e-9)
            beyond_square += bool(np.max(np.abs(q_dot)) > square + 1e-6)
            steps += 1
            if sf["certified"] and sf["num_in_range"]:
                certified += 1
                check = ic.check_step(_point_observation(prev, growth, offset), q_dot, checker,
                                      sf["levels"], margin=0.0, tol=1e-5)
                assert check.in_box and check.contact_free
                rows = np.flatnonzero(sf["in_range"])
                body = env.unwrapped.robot.position  # after the env's step
                samples = np.asarray(prev["prediction_samples"], dtype=float)[rows]
                weights = np.asarray(prev["prediction_weights"], dtype=float)[rows]
                r = radius + np.asarray(prev["obstacles"], dtype=float)[rows, 4]
                h_body = np.sum((body - samples) ** 2, axis=-1) - (r[:, None]) ** 2
                assert np.all(ic.cvar(h_body, weights, sf["levels"][rows]) >= -1e-5)
            if terminated or truncated:
                break
    assert certified >= 0.5 * steps
    assert beyond_square > 0  # the heading's box is used, not only the square


def test_the_unicycle_env_and_its_filtered_env_pass_check_env():
    env = gym.make("CrowdNav-CVaR-v0", robot="unicycle", num_obstacles=4)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert set(obs) == BASE_KEYS | {"robot_heading"} and obs["robot_heading"][0] == pytest.approx(math.pi / 2)
    assert env.observation_space.contains(obs)
    filtered = SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", robot="unicycle", num_obstacles=4))
    assert filtered.safety_filter.robot_model == make_dynamics(env.unwrapped.config)
    check_env(filtered, skip_render_check=True)
    frame = gym.make("CrowdNav-CVaR-v0", robot="unicycle", render_mode="rgb_array")
    frame.reset(seed=0)
    assert frame.render().shape == (600, 600, 3)


@pytest.mark.parametrize("robot", ["double_integrator", "holonomic"])
def test_the_other_robots_keep_their_observation_layout(robot):
    env = gym.make("CrowdNav-CVaR-v0", robot=robot)
    obs, _ = env.reset(seed=0)
    assert set(obs) == BASE_KEYS and set(env.observation_space.spaces) == BASE_KEYS
    assert obs["robot"].shape == (7,)
    envs = gym.make_vec("CrowdNav-CVaR-v0", num_envs=2, vectorization_mode="vector_entry_point", robot=robot)
    assert set(envs.reset(seed=0)[0]) == BASE_KEYS


def test_the_native_vector_env_equals_single_unicycle_envs_and_the_batch_filter_equals_the_single_one():
    kwargs = {"preset": "diffcvar-unicycle", "time_limit": 2.0}
    envs = SafetyFilterVectorWrapper(
        gym.make_vec("CrowdNav-CVaR-v0", num_envs=2, vectorization_mode="vector_entry_point", **kwargs), "Proposed")
    singles = [SafetyFilterWrapper(gym.make("CrowdNav-CVaR-v0", **kwargs), "Proposed") for _ in range(2)]
    assert isinstance(envs.safety_filter.robot_model, Unicycle)
    obs, _ = envs.reset(seed=[3, 4])
    single = [e.reset(seed=s)[0] for e, s in zip(singles, [3, 4], strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(15):
        for i in range(2):
            for key in single[i]:
                np.testing.assert_array_equal(obs[key][i], single[i][key])
        actions = rng.uniform([-1.5, -3.0], [1.5, 3.0], (2, 2))
        obs, _, _, _, info = envs.step(actions)
        outs = [e.step(a) for e, a in zip(singles, actions, strict=True)]
        single = [o[0] for o in outs]
        for i in range(2):
            np.testing.assert_allclose(info["safety_filter"]["u_safe"][i], outs[i][4]["safety_filter"]["u_safe"],
                                       atol=1e-7)


def test_go_to_goal_acts_inside_the_box_and_pursues_the_goal():
    env = gym.make("CrowdNav-CVaR-v0", robot="unicycle", max_speed=1.5, num_obstacles=1)
    policy = GoToGoal.for_env(env)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        o = dict(obs)
        o["robot_heading"] = np.array([rng.uniform(-np.pi, np.pi), 0.0], np.float32)
        o["robot"] = obs["robot"].copy()
        o["robot"][:2] = rng.uniform(-6, 6, 2)
        a = policy.act(o)
        assert env.action_space.contains(a.astype(np.float32))
        e = o["robot"][4:6] - o["robot"][:2]
        th = float(o["robot_heading"][0])
        assert np.sign(a[0]) == np.sign(e @ [math.cos(th), math.sin(th)]) or abs(a[0]) < 1e-9
    with pytest.raises(ValueError, match="robot_heading"):
        SafetyFilter.for_env(env).filter({k: v for k, v in obs.items() if k != "robot_heading"}, np.zeros(2))


def test_the_unicycle_preset_and_its_sweep():
    cfg = CrowdNavConfig.from_kwargs(preset="diffcvar-unicycle")
    assert cfg == CrowdNavConfig.from_kwargs(preset="diffcvar").replace(
        robot="unicycle", max_turn_rate=1.57, goal_tolerance=0.6, robot_goal_min_distance=6.0)
    assert "diffcvar-unicycle" in PRESETS
    sweep = load_sweep("sweeps/diffcvar_unicycle.toml")
    specs = [s for _, s in sweep_specs(sweep, [get_method(m) for m in sweep.methods], [30000])]
    models = sorted((s.env_config()["robot"], s.env_config()["unicycle_box"], s.env_config()["unicycle_anchor"])
                    for s in specs)
    assert models == [("unicycle", "heading", "body"), ("unicycle", "square", "lookahead")]  # the default, the former
    assert list(sweep.methods) == ["Proposed (backup)"]  # the default when its records were made (kept)


def test_orca_drives_the_unicycle_with_actions_inside_its_box():
    pytest.importorskip("pyrvo")
    from agents.orca import OrcaPolicy

    env = gym.make("CrowdNav-CVaR-v0", robot="unicycle", max_speed=1.5, num_obstacles=3, noise_std=0.0)
    policy = OrcaPolicy.for_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        action = policy.act(obs)
        assert env.action_space.contains(action.astype(np.float32))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert info["is_success"]
    with pytest.raises(ValueError, match="robot='holonomic'"):
        OrcaPolicy.for_env(gym.make("CrowdNav-CVaR-v0"))
