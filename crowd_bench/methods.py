"""The methods compared in the benchmark: a robot policy, optionally behind a safety-filter preset.

Every row of the paper's Tables I and II is a :class:`Method`. :func:`build` makes the env for a set
of ``CrowdNavConfig`` overrides (wrapped in the filter when the method has one) and the policy;
:meth:`Method.fingerprint` is everything about the method that can change an episode's outcome (the
full filter configuration, the policy weights' file hash), for the result keys.

A learned-risk policy (:data:`RISK_POLICIES`, trained with ``crowd-cvar-train --risk-action``) chooses
the filter's risk level and margin as well as its control: its env is behind
``safety_filter.risk_action.RiskActionWrapper`` (settings from the weights' metadata json) instead of
``SafetyFilterWrapper``, with the method's preset as the filter.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from crowd_bench.profiles import AUTHORS_CODE, AUTHORS_CODE_EXACT, NONLINEAR, get_profile
from crowd_gym import ENV_ID

RISK_POLICIES: dict[str, str] = {
    "crowdnav-learned-risk": "crowdnav_learned_risk",
    "crowdnav++-learned-risk": "crowdnav_pp_learned_risk",
    "crowdnav-learned-risk-dense": "crowdnav_learned_risk_dense",
}
"""Learned-risk policy name -> file stem of its shipped weights in ``agents/weights``."""
RL_POLICIES = ("crowdnav", "crowdnav++", "crowdnav-holonomic", "crowdnav++-holonomic", "crowdnav-filter-trained",
               "crowdnav-holonomic-sound-trained", "crowdnav++-holonomic-sound-trained", "crowdnav-diffcvar")
POLICIES = ("nominal", "orca", *RL_POLICIES, *RISK_POLICIES)
HOLONOMIC_RL_ENV = (("max_speed", 1.5),)
"""Env overrides the shipped holonomic RL policies were trained with (their json's ``env``)."""
ROBOTS = ("double_integrator", "holonomic")
EARLIER_NOMINAL_RULES = (("liveness_bias", 2.0), ("recovery_hold", 0.0), ("stall_speed", 0.05), ("stall_time", 2.0))
"""The sound preset's rules that change the nominal, before the choices of docs/PROTOCOL.md 2b: the deadlock
rule (bias 2 after 2 s below 0.05 m/s) and no recovery braking. The holonomic RL + sound filter rows keep them
(they were measured, and the sound-trained policies trained, with them; for the holonomic robot the bias is a
velocity [m/s] and neither rule was re-chosen), and so do the studies run before those choices (their sweeps
and ``scripts/sound_filter_study.py`` pin them)."""


@dataclass(frozen=True)
class Method:
    """A benchmark method.

    Attributes:
        name: row label.
        policy: one of :data:`POLICIES` or the path of a trained model zip.
        filter: a preset name of :data:`safety_filter.PRESETS`, or None for no filter.
        robot: robot model the method runs on (one of :data:`ROBOTS`).
        filter_options: ``FilterConfig`` overrides as sorted (name, value) pairs.
        env_options: ``CrowdNavConfig`` overrides the method itself needs (e.g. the robot speed its
            policy was trained for), as (name, value) pairs; an episode's settings override them.
    """

    name: str
    policy: str
    filter: str | None = None
    robot: str = "double_integrator"
    filter_options: tuple[tuple[str, Any], ...] = ()
    env_options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        """Validate the policy and robot names."""
        if self.policy not in POLICIES and not self.policy.endswith(".zip"):
            raise ValueError(
                f"Method.policy = {self.policy!r} is not allowed; choose one of {list(POLICIES)} or a model .zip path"
            )
        if self.robot not in ROBOTS:
            raise ValueError(f"Method.robot = {self.robot!r} is not allowed; choose one of {list(ROBOTS)}")
        if self.filter_options and self.filter is None:
            raise ValueError("Method.filter_options need Method.filter (a preset name)")
        if self.policy in RISK_POLICIES and self.filter is None:
            raise ValueError(f"Method.policy = {self.policy!r} chooses a filter's risk level: it needs Method.filter")
        options = {k: tuple(v) if isinstance(v, list) else v for k, v in dict(self.filter_options).items()}
        object.__setattr__(self, "filter_options", tuple(sorted(options.items())))

    def env_overrides(self, settings: dict[str, Any] | None = None) -> dict[str, Any]:
        """``CrowdNavConfig`` overrides of an episode: the robot model, the method's env options, then ``settings``."""
        return {"robot": self.robot, **dict(self.env_options), **(settings or {})}

    @property
    def uses_rl(self) -> bool:
        """The policy is a trained network (needs torch and stable-baselines3)."""
        return self.policy in RL_POLICIES or self.policy in RISK_POLICIES or self.policy.endswith(".zip")

    @property
    def learned_risk(self) -> bool:
        """The policy also chooses the filter's risk level (a :data:`RISK_POLICIES` name)."""
        return self.policy in RISK_POLICIES

    def with_filter_options(self, **options: Any) -> Method:
        """A copy with more ``FilterConfig`` overrides (a no-op for a method without a filter)."""
        if self.filter is None or not options:
            return self
        return dataclasses.replace(self, filter_options=tuple({**dict(self.filter_options), **options}.items()))

    def filter_config(self) -> dict[str, Any] | None:
        """The full ``FilterConfig`` of the method as a dict (None without a filter)."""
        if self.filter is None:
            return None
        from safety_filter import make_config

        return dataclasses.asdict(make_config(self.filter, **dict(self.filter_options)))

    def fingerprint(self) -> dict[str, Any]:
        """Everything about the method that can change an outcome (for the result key)."""
        return {
            "name": self.name,
            "policy": self.policy,
            "robot": self.robot,
            "filter": self.filter,
            "filter_config": self.filter_config(),
            "weights_sha256": weights_hash(self.policy) if self.uses_rl else None,
            **({"risk_action": risk_settings(self.policy)} if self.learned_risk else {}),
        }


def profiled(method: Method, profile: str, items: tuple[str, ...] | list[str] | None = None,
             name: str | None = None) -> Method:
    """``method`` run under ``profile`` (only the items ``items``; None: all of them).

    The profile's env overrides are added to the method's ``env_options`` and its filter overrides to the
    ``filter_options`` (a method without a filter takes the env overrides only); the method's own options
    win where both set a field. An episode's settings (e.g. ``num_obstacles``) still override everything.

    Args:
        method: the method as the paper-text protocol runs it.
        profile: a key of :data:`crowd_bench.profiles.PROFILES`.
        items: the item names to apply (None: every item of the profile).
        name: the new method's row label (default: the method's name).
    """
    prof = get_profile(profile)
    env = {**prof.env_overrides(items), **dict(method.env_options)}
    options = {**prof.filter_overrides(items), **dict(method.filter_options)} if method.filter else {}
    return dataclasses.replace(
        method, name=name or method.name, env_options=tuple(env.items()), filter_options=tuple(options.items())
    )


HOLONOMIC_RL_POLICIES = (("CrowdNav", "crowdnav-holonomic"), ("CrowdNav++", "crowdnav++-holonomic"),
                         ("CrowdNav (trained with sound filter)", "crowdnav-holonomic-sound-trained"),
                         ("CrowdNav++ (trained with sound filter)", "crowdnav++-holonomic-sound-trained"))
"""The shipped holonomic policies (row label, policy name)."""


def _holonomic_rl_rows(label: str, preset: str) -> list[Method]:
    """The shipped holonomic policies behind ``preset`` ("<policy> + <label>"), with the earlier nominal rules."""
    return [Method(f"{name} + {label}", policy, preset, robot="holonomic", env_options=HOLONOMIC_RL_ENV,
                   filter_options=EARLIER_NOMINAL_RULES) for name, policy in HOLONOMIC_RL_POLICIES]


def _filtered(preset: str) -> Method:
    return Method(preset, "nominal", preset)


AUTHORS_CODE_PRESETS = ("Proposed", "CVaR(Dist) beta=0.01", "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)",
                        "w/o zone: Dist-based", "w/o zone: Cone-based", "w/o adaptation: beta=0.01",
                        "w/o adaptation: beta=0.99")
"""The filter rows of Tables I and II that also run under the authors'-code profile, as "NAME (authors' code)"."""


def authors_code_name(preset: str) -> str:
    """Row label of ``preset`` under every item of the authors'-code profile."""
    return f"{preset} (authors' code)"


def authors_item_name(item: str) -> str:
    """Row label of "Proposed" with the single authors'-code item ``item`` (the one-at-a-time ablation)."""
    return f"Proposed + authors' {item}"


def authors_without_name(*items: str) -> str:
    """Row label of "Proposed" under every authors'-code item but ``items`` (the leave-one-out ablation)."""
    return f"Proposed (authors' code without {', '.join(items)})"


AUTHORS_CODE_OMITTED = (("beta_grid", "obstacle_speed"),)
"""Sets of authors'-code items left out together in extra "Proposed (authors' code without ...)" rows."""


AUTHORS_CODE_EXACT_NAME = "Proposed (authors' code, nonlinear barrier)"
"""Row label of "Proposed" under ``profile="authors_code_exact"`` (the profile plus the true nonlinear barrier)."""


def _authors_code_rows() -> list[Method]:
    """The authors'-code rows of :data:`METHODS`.

    Every preset of :data:`AUTHORS_CODE_PRESETS` under the whole profile; "Proposed" under each item alone,
    under every item but one, and with the nonlinear barrier (alone and with the whole profile).
    """
    proposed = _filtered("Proposed")
    names = AUTHORS_CODE.item_names
    rows = [profiled(_filtered(p), AUTHORS_CODE.name, name=authors_code_name(p)) for p in AUTHORS_CODE_PRESETS]
    rows += [profiled(proposed, AUTHORS_CODE.name, items=(item,), name=authors_item_name(item)) for item in names]
    omitted = [(item,) for item in names] + list(AUTHORS_CODE_OMITTED)
    rows += [profiled(proposed, AUTHORS_CODE.name, items=tuple(n for n in names if n not in out),
                      name=authors_without_name(*out)) for out in omitted]
    rows.append(profiled(proposed, AUTHORS_CODE_EXACT.name, items=(NONLINEAR.name,),
                         name=authors_item_name(NONLINEAR.name)))
    rows.append(profiled(proposed, AUTHORS_CODE_EXACT.name, name=AUTHORS_CODE_EXACT_NAME))
    return rows


METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        _filtered("Proposed"),
        _filtered("CVaR(Dist) beta=0.01"),
        _filtered("CVaR(Dist) beta=0.99"),
        _filtered("RCBF(Cone)"),
        _filtered("CBF(Cone)"),
        Method("ORCA", "orca", robot="holonomic"),
        Method("CrowdNav", "crowdnav-holonomic", robot="holonomic", env_options=HOLONOMIC_RL_ENV),
        Method("CrowdNav + filter", "crowdnav-holonomic", "Proposed", robot="holonomic", env_options=HOLONOMIC_RL_ENV),
        Method("CrowdNav++", "crowdnav++-holonomic", robot="holonomic", env_options=HOLONOMIC_RL_ENV),
        Method(
            "CrowdNav++ + filter", "crowdnav++-holonomic", "Proposed", robot="holonomic", env_options=HOLONOMIC_RL_ENV
        ),
        _filtered("Proposed (sound)"),
        _filtered("Proposed (calibrated)"),
        _filtered("Proposed (backup)"),
        _filtered("Proposed (backup, escape)"),
        _filtered("Proposed (dense)"),
        _filtered("Proposed (backup, near-clear escape)"),
        Method("Proposed (sound, first order)", "nominal", "Proposed (sound)",
               filter_options=(("second_order", False),)),
        Method("CrowdNav + sound filter", "crowdnav-holonomic", "Proposed (sound)", robot="holonomic",
               env_options=HOLONOMIC_RL_ENV, filter_options=EARLIER_NOMINAL_RULES),
        Method("CrowdNav++ + sound filter", "crowdnav++-holonomic", "Proposed (sound)", robot="holonomic",
               env_options=HOLONOMIC_RL_ENV, filter_options=EARLIER_NOMINAL_RULES),
        *_holonomic_rl_rows("calibrated filter", "Proposed (calibrated)"),
        *_holonomic_rl_rows("backup filter", "Proposed (backup)"),
        *_holonomic_rl_rows("near-clear escape filter", "Proposed (backup, near-clear escape)"),
        Method("ORCA + backup filter", "orca", "Proposed (backup)", robot="holonomic"),
        Method("ORCA + backup filter (escape)", "orca", "Proposed (backup, escape)", robot="holonomic"),
        Method("CrowdNav (trained on diffcvar)", "crowdnav-diffcvar", robot="holonomic"),
        Method("CrowdNav (trained on diffcvar) + backup filter", "crowdnav-diffcvar", "Proposed (backup)",
               robot="holonomic"),
        Method("CrowdNav (double integrator)", "crowdnav"),
        Method("CrowdNav (double integrator) + filter", "crowdnav", "Proposed"),
        Method("CrowdNav++ (double integrator)", "crowdnav++"),
        Method("CrowdNav++ (double integrator) + filter", "crowdnav++", "Proposed"),
        Method("CrowdNav + learned risk", "crowdnav-learned-risk", "Proposed"),
        Method("CrowdNav (trained with filter) + filter", "crowdnav-filter-trained", "Proposed"),
        Method("CrowdNav (trained with sound filter) + sound filter", "crowdnav-holonomic-sound-trained",
               "Proposed (sound)", robot="holonomic", env_options=HOLONOMIC_RL_ENV,
               filter_options=EARLIER_NOMINAL_RULES),
        Method("CrowdNav++ (trained with sound filter) + sound filter", "crowdnav++-holonomic-sound-trained",
               "Proposed (sound)", robot="holonomic", env_options=HOLONOMIC_RL_ENV,
               filter_options=EARLIER_NOMINAL_RULES),
        Method("CrowdNav + learned risk (dense)", "crowdnav-learned-risk-dense", "Proposed"),
        Method("CrowdNav++ + learned risk", "crowdnav++-learned-risk", "Proposed"),
        _filtered("w/o zone: Dist-based"),
        _filtered("w/o zone: Cone-based"),
        _filtered("w/o adaptation: beta=0.01"),
        _filtered("w/o adaptation: beta=0.99"),
        Method("Nominal (no filter)", "nominal"),
        *_authors_code_rows(),
    ]
}
"""Every method by name: the filter presets on the nominal controller, ORCA, the RL policies, and the filter
presets under the authors'-code profile (:mod:`crowd_bench.profiles`)."""


def get_method(name: str) -> Method:
    """The method called ``name``; raises ``ValueError`` with the valid names."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid names: {list(METHODS)}")
    return METHODS[name]


@functools.cache
def rl_available() -> bool:
    """True when torch and stable-baselines3 import and the shipped weights exist."""
    try:
        from agents import rl
    except ImportError:
        return False
    return all(rl.resolve(name)[0].is_file() for name in RL_POLICIES)


@functools.cache
def orca_available() -> bool:
    """True when the RVO2 binding (``pyrvo``, the ``orca`` extra) imports."""
    try:
        import pyrvo  # noqa: F401
    except ImportError:
        return False
    return True


def unavailable_reason(method: Method) -> str | None:
    """Why ``method`` cannot run here (the extra to install), or None when it can."""
    if method.uses_rl and not rl_available():
        return "needs the rl extra: pip install 'crowd-cvar[rl]'"
    if method.learned_risk and not policy_path(method.policy).is_file():
        return f"its weights {policy_path(method.policy).name} are not installed"
    if method.policy == "orca" and not orca_available():
        return "needs the RVO2 binding: pip install 'crowd-cvar[orca]'"
    return None


@dataclass(frozen=True)
class Availability:
    """Methods that can run here, and why each other one cannot (name -> the extra to install)."""

    methods: list[Method]
    skipped: dict[str, str]


def split_available(names: list[str] | tuple[str, ...]) -> Availability:
    """Sort the methods called ``names`` into those that can run here and those that cannot."""
    methods, skipped = [], {}
    for name in names:
        method = get_method(name)
        reason = unavailable_reason(method)
        if reason is None:
            methods.append(method)
        else:
            skipped[name] = reason
    return Availability(methods, skipped)


def policy_path(policy: str) -> Path:
    """The weights zip of an RL policy: a :data:`RISK_POLICIES` name, a shipped name or a model zip path."""
    from agents import rl

    if policy in RISK_POLICIES:
        return rl.weights_dir() / f"{RISK_POLICIES[policy]}.zip"
    return Path(rl.resolve(policy)[0])


@functools.cache
def weights_hash(policy: str) -> str:
    """SHA-256 of the policy's weights file (shipped name or model zip path)."""
    return hashlib.sha256(policy_path(policy).read_bytes()).hexdigest()


@functools.cache
def risk_settings(policy: str) -> dict[str, Any]:
    """``RiskActionWrapper`` settings a learned-risk policy was trained with (its metadata ``risk_action``).

    Raises:
        ValueError: the metadata json has no ``risk_action`` entry.
    """
    from agents import rl

    settings = rl.read_metadata(policy_path(policy)).get("risk_action")
    if not isinstance(settings, dict):
        raise ValueError(f"{policy_path(policy)} has no metadata json with a 'risk_action' entry")
    return dict(settings)


def make_policy(policy: str, env: gym.Env):
    """The :class:`agents.base.Policy` called ``policy`` for ``env``."""
    if policy == "nominal":
        from agents.nominal import GoToGoal

        return GoToGoal.for_env(env)
    if policy == "orca":
        from agents.orca import OrcaPolicy

        return OrcaPolicy.for_env(env)
    from agents.rl import load_policy

    return load_policy(policy, env=env)  # the action limit it was trained with (its metadata json)


@dataclass(frozen=True)
class Built:
    """A method made runnable: its env (behind the filter wrapper when it has one) and its policy.

    Attributes:
        env: a ``CrowdNav-CVaR-v0`` Gymnasium env.
        policy: an :class:`agents.base.Policy` (``act`` in physical units).
    """

    env: gym.Env
    policy: Any


def build(method: Method | str, settings: dict[str, Any]) -> Built:
    """The env for ``settings`` (CrowdNavConfig overrides) behind the method's filter, and its policy."""
    m = get_method(method) if isinstance(method, str) else method
    env = gym.make(ENV_ID, **m.env_overrides(settings))
    if m.learned_risk:
        return _build_learned_risk(m, env)
    policy = make_policy(m.policy, env)
    if m.filter is not None:
        from safety_filter import SafetyFilterWrapper, kernels

        kernels.set_compile_mode("block")  # every step of a benchmark on one engine, whatever the cache holds
        env = SafetyFilterWrapper(env, m.filter, record_time=True, **dict(m.filter_options))  # step time metric
    return Built(env, policy)


def _build_learned_risk(m: Method, env: gym.Env) -> Built:
    """``env`` behind ``RiskActionWrapper`` (the method's preset, the weights' settings) and the policy.

    The policy's ``act`` returns the wrapper's normalised action (control, beta, margin) in [-1, 1].
    """
    from agents.rl import load_policy
    from safety_filter import make_config
    from safety_filter.risk_action import RiskActionWrapper

    assert m.filter is not None  # checked by Method
    config = make_config(m.filter, **dict(m.filter_options))
    wrapped = RiskActionWrapper(env, config, record_time=True, **risk_settings(m.policy))
    return Built(wrapped, load_policy(policy_path(m.policy), action_limit=1.0, env=wrapped))
