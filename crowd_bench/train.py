"""Train a CrowdNav-style attention policy with PPO (stable-baselines3) on CrowdNav-CVaR-v0.

    crowd-cvar-train --policy crowdnav --timesteps 2000000 --out runs/crowdnav
    crowd-cvar-train --policy crowdnav++ --num-obstacles 5 --noise-std 0.05 --filter Proposed
    python scripts/train.py --policy crowdnav --timesteps 2048 --out runs/smoke

Writes to ``--out``: ``model.zip`` (final) and ``best_model.zip`` (best validation success rate), each
with its metadata json (``model.json`` / ``best_model.json``: command line, seed, budget, wall time,
steps/s, env and PPO settings, final evaluation), ``checkpoints/``, TensorBoard logs in ``tb/``
(``tensorboard --logdir <out>/tb``) and ``evaluations.jsonl`` (one line per periodic evaluation).

Seeds (``crowd_bench.seeds``): PPO (torch, numpy, action sampling) uses ``--seed``; training env i first
resets with seed ``TRAIN_SEED_BASE + 1000 * seed + i`` and then draws its scenarios from its own
generator; periodic evaluation uses the fixed validation seeds ``VALIDATION_SEED_BASE + k``; the final
evaluation the first ``--eval-episodes`` seeds of the benchmark's ``test`` range. The sets are disjoint.

Every evaluation runs the benchmark's episode loop (``crowd_bench.runner.run_episode``) under the
deploy protocol (infeasible filter steps do not end the episode, as in training). Without
``--val-episodes`` / ``--eval-episodes`` their sizes follow the budget (see ``--help``), and the final
evaluation of ``best_model.zip`` reuses that of ``model.zip`` when the two files are identical.

Training envs (``--vec-env``): by default the native vector env (``gym.make_vec(...,
vectorization_mode="vector_entry_point")``, all ``--n-envs`` scenes in numpy arrays) through the SB3
adapter ``agents.sb3_vec_env.Sb3VecEnv``, with the batched filter; ``dummy`` / ``subproc`` run single
envs (needed for ORCA obstacles). Both give the same trajectories per env for the same seeds.

The safety filter (``--filter PRESET``) sits in physical units inside ``RescaleAction``
(``safety_filter.SafetyFilterVectorWrapper`` on the native env, ``safety_filter.SafetyFilterWrapper``
on single envs); PPO stores the policy's action while the env executes the filtered one.

With ``--risk-action`` the policy also chooses the filter's risk level beta and a safety margin
(``safety_filter.risk_action.RiskActionVectorWrapper`` on the native env, ``RiskActionWrapper`` on single
envs: action in [-1, 1]^4, the preset applied at the policy's fixed beta, the preset's adaptive filter
as the fallback; a small cost per intervention and per infeasible step is added to the reward).
``--init-from MODEL.zip`` starts such a policy from a trained 2-d policy (its network, with beta and
margin starting at the action 0). The training throughput (env steps/s, with the filter in the loop)
is printed at the end of training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import gymnasium as gym
import numpy as np

import crowd_gym
from crowd_bench.cli import HelpFormatter, key_value, run_cli
from crowd_bench.metrics import aggregate
from crowd_bench.runner import run_episode
from crowd_bench.schema import EnvKey, Protocol
from crowd_bench.seeds import SEED_RANGES, TRAIN_SEED_BASE, VALIDATION_SEED_BASE
from crowd_gym.presets import PRESETS as ENV_PRESETS

if TYPE_CHECKING:  # pragma: no cover
    from safety_filter import FilterConfig

FilterSpec = Union[str, "FilterConfig", None]
"""The filter of a training or evaluation env: a preset name, a ``FilterConfig``, or None (no filter)."""

POLICIES = ("crowdnav", "crowdnav++")
TEST_SEED_BASE = SEED_RANGES["test"]


def auto_sizes(timesteps: int) -> tuple[int, int]:
    """(validation episodes, final test episodes) that fit a budget of ``timesteps`` env steps.

    About one validation episode per 30,000 steps (2..50) and one test episode per 15,000 steps (2..100):
    a 2,048-step smoke run evaluates on 2 + 2 episodes per setting, a 1.5M-step training on 50 + 100.
    """
    return min(50, max(2, timesteps // 30_000)), min(100, max(2, timesteps // 15_000))


# ---------------------------------------------------------------------------------------------- envs
@dataclass(frozen=True)
class RiskAction:
    """``--risk-action``: the policy chooses beta (and a margin) through ``RiskActionWrapper``.

    Attributes:
        margin_max: largest margin the policy may add [m] (0: no margin component, 3-d action).
        intervention_cost: reward subtracted per step on which the filter changed the control.
        infeasible_cost: reward subtracted per step on which the policy's level was infeasible.
    """

    margin_max: float = 0.3
    intervention_cost: float = 0.01
    infeasible_cost: float = 0.1

    def wrap(self, env: gym.Env, preset: str) -> gym.Env:
        """``env`` (physical units) behind ``RiskActionWrapper(env, preset, ...)``; actions in [-1, 1]."""
        from safety_filter.risk_action import RiskActionWrapper

        return RiskActionWrapper(env, preset, **self._settings())

    def wrap_vector(self, venv: gym.vector.VectorEnv, preset: str) -> gym.vector.VectorEnv:
        """``venv`` (physical units) behind ``RiskActionVectorWrapper(venv, preset, ...)``; actions in [-1, 1]."""
        from safety_filter.risk_action import RiskActionVectorWrapper

        return RiskActionVectorWrapper(venv, preset, **self._settings())

    def _settings(self) -> dict[str, float]:
        return {"margin_max": self.margin_max, "intervention_cost": self.intervention_cost,
                "infeasible_cost": self.infeasible_cost}


def filter_spec(args: argparse.Namespace) -> FilterSpec:
    """The filter of the training loop: the preset name, or its ``FilterConfig`` with ``--filter-option`` overrides."""
    if args.filter is None or not args.filter_option:
        return args.filter
    from safety_filter import make_config

    return make_config(args.filter, **dict(args.filter_option))


TRAIN_DEFAULTS: dict[str, Any] = {"num_obstacles": 5, "noise_std": 0.05, "robot": "double_integrator"}
"""The training env's obstacle count, sigma [m] and robot where the command line names neither them nor a preset."""


def env_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """CrowdNavConfig overrides of the training env from the command line.

    ``--num-obstacles``, ``--noise-std`` and ``--robot`` win where given; otherwise an env preset
    (``--preset``, or ``--env preset=...``) keeps its own values, and without one :data:`TRAIN_DEFAULTS` apply.
    """
    overrides: dict[str, Any] = dict(args.env or [])
    if args.preset is not None:
        overrides["preset"] = args.preset
    for key, default in TRAIN_DEFAULTS.items():
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
        elif "preset" not in overrides:
            overrides[key] = default
    if args.reward:
        overrides["reward"] = dict(args.reward)
    return overrides


def make_raw_env(overrides: dict[str, Any], filter_preset: FilterSpec = None,
                 risk: RiskAction | None = None) -> gym.Env:
    """The env in physical units, with the safety filter wrapper if a preset is given.

    With ``risk`` (and a preset) the env is behind ``RiskActionWrapper`` instead, acting in [-1, 1]^3 or ^4.
    """
    env = gym.make(crowd_gym.ENV_ID, **overrides)
    if filter_preset and risk is not None:
        return risk.wrap(env, filter_preset)
    if filter_preset:
        from safety_filter import kernels
        from safety_filter.wrappers import SafetyFilterWrapper  # optional, imported only when asked for

        kernels.set_compile_mode("block")  # every training step on one engine, whatever the cache holds
        env = SafetyFilterWrapper(env, filter_preset)
    return env


def make_train_env(overrides: dict[str, Any], filter_preset: FilterSpec,
                   risk: RiskAction | None = None) -> Callable[[], gym.Env]:
    """Factory of one training env: raw env (+ filter) -> RescaleAction([-1, 1]) -> Monitor.

    With ``risk``: raw env -> ``RiskActionWrapper`` (already in [-1, 1]) -> Monitor.
    """
    from stable_baselines3.common.monitor import Monitor

    def _init() -> gym.Env:
        unit = np.ones(2, np.float32)
        if risk is not None and filter_preset:
            env = make_raw_env(overrides, filter_preset, risk)
        else:
            env = gym.wrappers.RescaleAction(make_raw_env(overrides, filter_preset), -unit, unit)
        return Monitor(env, info_keywords=(EnvKey.SUCCESS, EnvKey.COLLISION))

    return _init


VEC_ENVS = ("native", "dummy", "subproc")
"""``--vec-env`` choices: the native batched env (:func:`make_native_vec_env`), SB3's ``DummyVecEnv`` of
single envs (one process) or its ``SubprocVecEnv`` (one process per env)."""


def make_native_vec_env(overrides: dict[str, Any], n_envs: int, filter_preset: FilterSpec,
                        risk: RiskAction | None = None):
    """``n_envs`` scenes of the native vector env behind the batched filter, as an SB3 ``VecEnv``.

    ``gym.make_vec(..., vectorization_mode="vector_entry_point")`` -> (``RiskActionVectorWrapper`` with
    ``risk``; else ``SafetyFilterVectorWrapper`` if a preset is given, then ``RescaleAction([-1, 1])``)
    -> ``agents.sb3_vec_env.Sb3VecEnv`` -> ``VecMonitor``. Per env this is the ``DummyVecEnv`` of
    :func:`make_train_env` (same seeds, same trajectories), with the filter run once per level per step.
    """
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec_env import Sb3VecEnv

    venv = gym.make_vec(crowd_gym.ENV_ID, num_envs=n_envs, vectorization_mode="vector_entry_point", **overrides)
    if filter_preset and risk is not None:
        venv = risk.wrap_vector(venv, filter_preset)
    else:
        if filter_preset:
            from safety_filter import kernels
            from safety_filter.vector import SafetyFilterVectorWrapper

            kernels.set_compile_mode("block")  # every training step on one engine, whatever the cache holds
            venv = SafetyFilterVectorWrapper(venv, filter_preset)
        unit = np.ones(2, np.float32)
        venv = gym.wrappers.vector.RescaleAction(venv, -unit, unit)
    return VecMonitor(Sb3VecEnv(venv), info_keywords=(EnvKey.SUCCESS, EnvKey.COLLISION))


def make_vec_env(overrides: dict[str, Any], n_envs: int, filter_preset: FilterSpec, vec_env: str,
                 risk: RiskAction | None = None):
    """``n_envs`` training envs: the native batched env, or single envs in a dummy / subprocess vector env."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if vec_env == "native":
        return make_native_vec_env(overrides, n_envs, filter_preset, risk)
    fns = [make_train_env(overrides, filter_preset, risk) for _ in range(n_envs)]
    if vec_env == "subproc":
        return SubprocVecEnv(fns, start_method="fork")
    return DummyVecEnv(fns)


# ---------------------------------------------------------------------------------------------- evaluation
def evaluate(
    policy: Any,
    overrides: dict[str, Any],
    seeds: Sequence[int],
    filter_preset: FilterSpec = None,
    progress: bool = False,
    desc: str = "evaluation",
    risk: RiskAction | None = None,
) -> dict[str, float]:
    """Run one episode per seed with ``policy.act`` (physical units), deploy protocol; rates and means.

    With ``risk`` the env is behind ``RiskActionWrapper`` and ``policy.act`` returns its [-1, 1] action.

    Returns:
        episodes, success_rate, collision_rate, timeout_rate, other_rate (0 under the deploy protocol),
        mean_time (over successes; None if none), mean_reward.
    """
    from tqdm import tqdm

    env = make_raw_env(overrides, filter_preset, risk)
    returns: list[float] = []
    records = []
    try:
        for seed in tqdm(list(seeds), desc=desc, unit="ep", disable=not progress, dynamic_ncols=True):
            total = [0.0]

            def add_reward(_obs, _action, info, total=total):
                total[0] += float(sum(info[EnvKey.REWARD_TERMS].values()))

            records.append(run_episode(env, policy, int(seed), Protocol.DEPLOY, on_step=add_reward))
            returns.append(total[0])
    finally:
        env.close()
    if not records:
        return {"episodes": 0, "success_rate": 0.0, "collision_rate": 0.0, "timeout_rate": 0.0, "other_rate": 0.0,
                "mean_time": None, "mean_reward": None}
    m = aggregate(records)
    other = (m.episodes - m.sr.count - m.cr.count - m.timeout.count) / m.episodes  # failed or infeasible
    return {
        "episodes": len(records),
        "success_rate": m.sr.value,
        "collision_rate": m.cr.value,
        "timeout_rate": m.timeout.value,
        "other_rate": other,
        "mean_time": None if m.att != m.att else float(m.att),
        "mean_reward": float(np.mean(returns)),
    }


# ---------------------------------------------------------------------------------------------- callbacks
def _callbacks():
    """Callback classes (defined lazily so that ``--help`` works without stable-baselines3)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    from agents.rl import SB3Policy

    class ProgressBar(BaseCallback):
        """tqdm bar over env steps (SB3's own bar needs ``rich``)."""

        def __init__(self, total: int) -> None:
            super().__init__()
            self.total = total
            self.bar: tqdm | None = None

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=self.total, unit="step", unit_scale=True, mininterval=2.0, dynamic_ncols=True)

        def _on_step(self) -> bool:
            assert self.bar is not None
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    class Evaluation(BaseCallback):
        """Every ``every`` env steps: deterministic episodes on the validation seeds.

        Logs eval/* to TensorBoard and ``evaluations.jsonl``, keeps the best model by success rate (then
        fewer collisions).
        """

        def __init__(self, every: int, seeds: Sequence[int], overrides: dict[str, Any], limit: float,
                     out: Path, filter_preset: FilterSpec, risk: RiskAction | None = None) -> None:
            super().__init__()
            self.every, self.seeds, self.overrides, self.limit = every, list(seeds), overrides, limit
            self.out, self.filter_preset, self.risk = out, filter_preset, risk
            self.next_at = every
            self.best: tuple[float, float] | None = None
            self.best_result: dict[str, Any] | None = None
            self.last_result: dict[str, Any] | None = None
            self.seconds = 0.0

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_at:
                self.next_at += self.every
                self.run()
            return True

        def run(self) -> dict[str, Any]:
            start = time.perf_counter()
            result = evaluate(SB3Policy(self.model, self.limit), self.overrides, self.seeds, self.filter_preset,
                              risk=self.risk)
            result["timesteps"] = int(self.num_timesteps)
            for key in ("success_rate", "collision_rate", "timeout_rate", "mean_time", "mean_reward"):
                if result[key] is not None:
                    self.logger.record(f"eval/{key}", result[key])
            self.logger.dump(self.num_timesteps)
            with (self.out / "evaluations.jsonl").open("a") as fh:
                fh.write(json.dumps(result) + "\n")
            self.last_result = result
            score = (result["success_rate"], -result["collision_rate"])
            if self.best is None or score >= self.best:  # ties: the later model
                self.best, self.best_result = score, result
                self.model.save(self.out / "best_model.zip")
            self.seconds += time.perf_counter() - start
            print(f"[eval @ {self.num_timesteps}] SR {result['success_rate']:.2f} CR {result['collision_rate']:.2f} "
                  f"TO {result['timeout_rate']:.2f}", file=sys.stderr, flush=True)
            return result

    return ProgressBar, Evaluation


# ---------------------------------------------------------------------------------------------- training
def ppo_settings(args: argparse.Namespace) -> dict[str, Any]:
    """PPO hyper-parameters (JSON-friendly) from the command line."""
    return {
        "n_steps": args.n_steps,
        "batch_size": args.batch_size,
        "n_epochs": args.n_epochs,
        "learning_rate": args.lr,
        "gamma": args.gamma,
        "gae_lambda": args.gae_lambda,
        "clip_range": args.clip_range,
        "ent_coef": args.ent_coef,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "target_kl": args.target_kl,
    }


def policy_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """SB3 policy keyword arguments: the attention extractor, the MLP heads, tanh, the initial log std."""
    import torch as th

    from agents.extractors import EXTRACTORS

    return {
        "features_extractor_class": EXTRACTORS[args.policy],
        "net_arch": {"pi": list(args.net_arch), "vf": list(args.net_arch)},
        "activation_fn": th.nn.Tanh,
        "log_std_init": args.log_std_init,
    }


def build_model(args: argparse.Namespace, overrides: dict[str, Any], out: Path):
    """PPO with the chosen extractor on ``n_envs`` training envs (rewards scaled by VecNormalize if asked)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    venv = make_vec_env(overrides, args.n_envs, filter_spec(args), args.vec_env, risk_action(args))
    if args.normalize_reward:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=args.gamma)
    model = PPO("MultiInputPolicy", venv, policy_kwargs=policy_kwargs(args), tensorboard_log=str(out / "tb"),
                seed=args.seed, device="cpu", verbose=0, **ppo_settings(args))
    venv.seed(TRAIN_SEED_BASE + 1000 * args.seed)  # PPO seeded the envs with `seed`: keep them off the test seeds
    if args.init_from:
        init_from(model, Path(args.init_from))
    return model


def risk_action(args: argparse.Namespace) -> RiskAction | None:
    """The ``--risk-action`` settings, or None without that option."""
    if not args.risk_action:
        return None
    return RiskAction(args.margin_max, args.intervention_cost, args.infeasible_cost)


def policy_limit(args: argparse.Namespace, action_limit: float) -> float:
    """Scale of the policy's [-1, 1] action for ``SB3Policy``: 1 with ``--risk-action`` (the wrapper maps it)."""
    return 1.0 if args.risk_action else action_limit


def init_from(model: Any, path: Path) -> None:
    """Copy the weights of a trained model into ``model`` wherever the shapes agree.

    The action head and the log std, whose first dimension grows from 2 (control) to 3 or 4 (control,
    beta, margin), get the trained rows for the control and zero weights (action 0: the middle of the
    beta and margin ranges) for the rest, so the new policy starts as the trained one.
    """
    from stable_baselines3 import PPO

    source = PPO.load(path, device="cpu").policy.state_dict()
    target = model.policy.state_dict()
    for name, value in target.items():
        old = source.get(name)
        if old is None:
            continue
        if old.shape == value.shape:
            target[name] = old.clone()
        elif old.ndim == value.ndim and old.shape[1:] == value.shape[1:] and old.shape[0] < value.shape[0]:
            grown = value.clone()
            if name.startswith("action_net"):
                grown.zero_()
            grown[: old.shape[0]] = old
            target[name] = grown
    model.policy.load_state_dict(target)


def _summary(res: dict[str, Any]) -> str:
    """One line of an evaluation result."""
    time_s = "-" if res["mean_time"] is None else f"{res['mean_time']:.2f} s"
    return f"SR {res['success_rate']:.3f} CR {res['collision_rate']:.3f} TO {res['timeout_rate']:.3f} time {time_s}"


def final_evaluation(path: Path, action_limit: float, args: argparse.Namespace, overrides: dict[str, Any]) -> dict:
    """Test episodes (the first ``eval_episodes`` seeds of the ``test`` range) at each ``--final-noise-std``.

    Without and (if trained with one) with the filter; keys like "sigma=0" and "sigma=0.05 filter=Proposed".
    """
    from stable_baselines3 import PPO

    from agents.rl import SB3Policy

    policy = SB3Policy(PPO.load(path, device="cpu"), policy_limit(args, action_limit))
    seeds = range(TEST_SEED_BASE, TEST_SEED_BASE + args.eval_episodes)
    results = {}
    presets = [args.filter] if args.risk_action else [None, args.filter]  # a risk action needs its filter
    for preset in dict.fromkeys(presets):
        for sigma in args.final_noise_std:
            key = f"sigma={sigma:g}" + (f" filter={preset}" if preset else "")
            results[key] = evaluate(policy, {**overrides, "noise_std": sigma}, seeds,
                                    filter_spec(args) if preset else None,
                                    progress=not args.no_progress, desc=f"{path.name} {key}", risk=risk_action(args))
            print(f"{path.name}: test seeds {seeds.start}..{seeds.stop - 1}, {key}: {_summary(results[key])}",
                  flush=True)
    return results


def recorded_env(overrides: dict[str, Any], action_limit: float) -> dict[str, Any]:
    """The metadata's ``env``: the overrides, the robot model and, for a preset, its ``max_speed``, and the limit.

    A preset's robot is written out so that the weights' robot can be checked against an env
    (:func:`agents.metadata.check_env_matches`) without expanding the preset.
    """
    env: dict[str, Any] = dict(overrides)
    if "preset" in env:
        config = crowd_gym.CrowdNavConfig.from_kwargs(**{k: v for k, v in overrides.items() if k != "reward"})
        env.setdefault("robot", config.robot)
        env.setdefault("max_speed", config.max_speed)
    return {**env, "action_limit": action_limit}


def run_metadata(args: argparse.Namespace, overrides: dict[str, Any], action_limit: float, steps: int,
                 wall: float, eval_seconds: float) -> dict[str, Any]:
    """Everything needed to reproduce and judge a run (written as ``<model>.json``).

    Args:
        args: the parsed command line.
        overrides: env overrides of the training env.
        action_limit: physical action bound.
        steps: env steps trained.
        wall: wall time of ``model.learn`` [s] (periodic evaluations included).
        eval_seconds: time of the periodic evaluations during ``model.learn`` [s] (not the final ones).
    """
    import stable_baselines3
    import torch as th

    argv = sys.argv[1:] if args.argv is None else args.argv
    return {
        "policy": args.policy,
        "command": shlex.join(["python", "scripts/train.py", *argv]),
        "seed": args.seed,
        "timesteps": steps,
        "n_envs": args.n_envs,
        "vec_env": args.vec_env,
        "threads": args.threads,
        "filter": args.filter,
        "filter_options": dict(args.filter_option or []),
        "risk_action": None if not args.risk_action else dataclasses.asdict(risk_action(args)),
        "init_from": args.init_from,
        "wall_time_s": round(wall, 1),
        "steps_per_s": round(steps / wall, 1),
        "steps_per_s_without_eval": round(steps / max(wall - eval_seconds, 1e-9), 1),
        "env": recorded_env(overrides, action_limit),
        "ppo": ppo_settings(args),
        "normalize_reward": args.normalize_reward,
        "net_arch": list(args.net_arch),
        "log_std_init": args.log_std_init,
        "seeds": {
            "train_env_base": TRAIN_SEED_BASE + 1000 * args.seed,
            "validation": [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + args.val_episodes - 1],
            "test": [TEST_SEED_BASE, TEST_SEED_BASE + args.eval_episodes - 1],
        },
        "versions": {
            "python": platform.python_version(),
            "torch": th.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gym.__version__,
        },
        "cpu_count": os.cpu_count(),
    }


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Train, evaluate and save; returns the metadata written next to ``model.zip``."""
    import torch as th
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    th.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluations.jsonl").unlink(missing_ok=True)
    overrides = env_overrides(args)
    probe = make_raw_env(overrides)
    action_limit = float(probe.action_space.high[0])
    probe.close()
    model = build_model(args, overrides, out)

    ProgressBar, Evaluation = _callbacks()
    eval_env = overrides if args.eval_noise_std is None else {**overrides, "noise_std": args.eval_noise_std}
    validation = range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + args.val_episodes)
    evaluation = Evaluation(args.eval_every, validation, eval_env,
                            policy_limit(args, action_limit), out, filter_spec(args), risk_action(args))
    checkpoints = CheckpointCallback(max(args.checkpoint_every // args.n_envs, 1), str(out / "checkpoints"), "ppo")
    callbacks = [evaluation, checkpoints] + ([] if args.no_progress else [ProgressBar(args.timesteps)])

    start = time.perf_counter()
    model.learn(args.timesteps, callback=CallbackList(callbacks), tb_log_name=args.policy.replace("+", "p"))
    wall = time.perf_counter() - start
    steps = int(model.num_timesteps)
    model.get_env().close()
    eval_seconds = evaluation.seconds  # the periodic evaluations inside `wall`, before the final validation
    rate, rate_no_eval = steps / wall, steps / max(wall - eval_seconds, 1e-9)
    loop = "" if args.filter is None else f" with the filter {args.filter!r}" + (
        " (risk action)" if args.risk_action else "") + " in the loop"
    print(f"trained {steps} env steps{loop} in {wall:.0f} s: {rate:.0f} env steps/s "
          f"({rate_no_eval:.0f} env steps/s without the periodic evaluations)", flush=True)

    if evaluation.last_result is None or evaluation.last_result["timesteps"] != steps:
        evaluation.run()  # validation of the final model (it may also become best_model)
    model.save(out / "model.zip")

    metadata = run_metadata(args, overrides, action_limit, steps, wall, eval_seconds)
    written: dict[str, Any] = {}
    finals: dict[int, dict] = {}
    for stem, validation_result in (("model", evaluation.last_result), ("best_model", evaluation.best_result)):
        path = out / f"{stem}.zip"
        saved_at = int(validation_result["timesteps"])  # best_model.zip is often the final model itself
        if saved_at not in finals:
            finals[saved_at] = final_evaluation(path, action_limit, args, overrides)
        meta = {**metadata, "model": path.name, "validation_eval": validation_result, "final_eval": finals[saved_at]}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
        written[stem] = meta
    return written["model"]


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The command line of ``crowd-cvar-train``."""
    from safety_filter import PRESETS

    p = argparse.ArgumentParser(prog="crowd-cvar-train", description=__doc__, formatter_class=HelpFormatter,
                                epilog=f"policies: {', '.join(POLICIES)}. filter presets (--filter): "
                                       + "; ".join(PRESETS))
    p.add_argument("--policy", choices=POLICIES, default="crowdnav", help="features extractor")
    p.add_argument("--preset", choices=list(ENV_PRESETS), default=None,
                   help="a named env preset (crowd_gym.presets), e.g. diffcvar; the options below override it")
    p.add_argument("--num-obstacles", type=int, default=None,
                   help=f"training env obstacles (default: the preset's, else {TRAIN_DEFAULTS['num_obstacles']})")
    p.add_argument("--noise-std", type=float, default=None,
                   help=f"sigma of the training env [m] (default: the preset's, else {TRAIN_DEFAULTS['noise_std']})")
    p.add_argument("--robot", choices=("double_integrator", "holonomic"), default=None,
                   help=f"robot model (default: the preset's, else {TRAIN_DEFAULTS['robot']})")
    p.add_argument("--env", type=key_value, action="append", metavar="KEY=VALUE",
                   help="any other CrowdNavConfig override, repeatable (e.g. --env time_limit=30)")
    p.add_argument("--reward", type=key_value, action="append", metavar="KEY=VALUE",
                   help="RewardConfig override, repeatable (e.g. --reward collision_penalty=-20)")
    p.add_argument("--timesteps", type=int, default=2_000_000, help="env steps of training")
    p.add_argument("--seed", type=int, default=0,
                   help="PPO seed (torch, numpy, action sampling; training env seeds derive from it)")
    p.add_argument("--n-envs", type=int, default=8, help="training envs")
    p.add_argument("--vec-env", choices=VEC_ENVS, default="native",
                   help="vector env: the native batched env with the batched filter (one process), single envs "
                        "in one process (dummy) or in subprocesses (subproc); ORCA obstacles need dummy or subproc")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--filter", metavar="PRESET", default=None,
                   help="safety filter preset in the training loop (default: none; presets listed below)")
    p.add_argument("--filter-option", type=key_value, action="append", metavar="KEY=VALUE",
                   help="FilterConfig override of --filter (repeatable), e.g. second_order=false")
    p.add_argument("--risk-action", action="store_true",
                   help="the policy also chooses the filter's risk level beta and a margin (needs --filter)")
    p.add_argument("--margin-max", type=float, default=0.3,
                   help="largest margin [m] of --risk-action (0: beta only, a 3-d action)")
    p.add_argument("--intervention-cost", type=float, default=0.01,
                   help="--risk-action: reward subtracted per step the filter changes the control")
    p.add_argument("--infeasible-cost", type=float, default=0.1,
                   help="--risk-action: reward subtracted per step the policy's beta is infeasible")
    p.add_argument("--init-from", metavar="MODEL.zip", default=None,
                   help="start from a trained model's weights (a 2-d policy grows the beta/margin outputs)")
    p.add_argument("--out", default="runs/train", help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the model.zip, best_model.zip and metadata json already in --out (refused otherwise)")
    ppo = p.add_argument_group("PPO")
    ppo.add_argument("--n-steps", type=int, default=256, help="rollout length per env")
    ppo.add_argument("--batch-size", type=int, default=512, help="minibatch size")
    ppo.add_argument("--n-epochs", type=int, default=5, help="epochs per rollout")
    ppo.add_argument("--lr", type=float, default=3e-4, help="learning rate")
    ppo.add_argument("--gamma", type=float, default=0.99, help="discount factor")
    ppo.add_argument("--gae-lambda", type=float, default=0.95, help="GAE lambda")
    ppo.add_argument("--clip-range", type=float, default=0.2, help="PPO clip range")
    ppo.add_argument("--ent-coef", type=float, default=0.0, help="entropy coefficient")
    ppo.add_argument("--target-kl", type=float, default=None,
                     help="stop an update early above this KL divergence (default: never)")
    ppo.add_argument("--net-arch", type=int, nargs="+", default=[64, 64], help="actor and critic hidden sizes")
    ppo.add_argument("--log-std-init", type=float, default=-0.5, help="initial log std of the Gaussian policy")
    ppo.add_argument("--no-normalize-reward", dest="normalize_reward", action="store_false",
                     help="do not scale rewards with VecNormalize (observations are never normalised)")
    ev = p.add_argument_group("evaluation and logging")
    ev.add_argument("--eval-every", type=int, default=100_000, help="env steps between validation runs")
    ev.add_argument("--val-episodes", type=int, default=None,
                    help="episodes per validation run (default: timesteps / 30000, clipped to 2..50)")
    ev.add_argument("--eval-noise-std", type=float, default=None,
                    help="sigma of the validation env (default: the training sigma)")
    ev.add_argument("--eval-episodes", type=int, default=None,
                    help=f"final test episodes, seeds {TEST_SEED_BASE}.. "
                         "(default: timesteps / 15000, clipped to 2..100)")
    ev.add_argument("--final-noise-std", type=float, nargs="+", default=[0.0, 0.05],
                    help="sigmas [m] of the final test evaluation")
    ev.add_argument("--checkpoint-every", type=int, default=500_000, help="env steps between checkpoints")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


TRAINING_OUTPUTS = ("model.zip", "best_model.zip", "model.json")
"""Files of a finished training run in ``--out``, which a new run replaces only with ``--overwrite``."""


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject bad values through ``parser.error`` and fill in the budget-sized defaults."""
    for name in ("timesteps", "n_envs", "n_steps", "batch_size", "n_epochs", "threads", "eval_every",
                 "checkpoint_every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    val, test = auto_sizes(args.timesteps)
    args.val_episodes = val if args.val_episodes is None else args.val_episodes
    args.eval_episodes = test if args.eval_episodes is None else args.eval_episodes
    if args.val_episodes < 1 or args.eval_episodes < 1:
        parser.error("--val-episodes and --eval-episodes must be >= 1")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        parser.error(f"--out must be a folder, got the file {args.out}")
    trained = [name for name in TRAINING_OUTPUTS if (Path(args.out) / name).exists()]
    if trained and not args.overwrite:
        parser.error(f"--out {args.out} already holds {', '.join(trained)} from an earlier run; pass --overwrite to "
                     "replace them, or choose another --out")
    try:
        crowd_gym.CrowdNavConfig.from_kwargs(**env_overrides(args))
        if args.filter is not None:
            from safety_filter import make_config

            make_config(args.filter, **dict(args.filter_option or []))
        elif args.filter_option:
            parser.error("--filter-option needs --filter PRESET")
        if args.risk_action:
            from safety_filter.risk_action import RiskActionSpace

            RiskActionSpace(1e-3, 0.5, args.margin_max)
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    if args.vec_env == "native":
        try:
            crowd_gym.CrowdNavVectorEnv(1, **env_overrides(args))  # refuses what it cannot batch
        except ValueError as err:
            parser.error(f"--vec-env native: {err} (or train on single envs: --vec-env dummy or subproc)")
    if args.risk_action and args.filter is None:
        parser.error("--risk-action needs --filter PRESET (the filter whose risk level the policy chooses)")
    if args.init_from is not None and not Path(args.init_from).is_file():
        parser.error(f"--init-from: no model at {args.init_from}")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Entry point of ``crowd-cvar-train``; returns the metadata written next to ``model.zip``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
    args.argv = None if argv is None else list(argv)
    return train(args)


def cli() -> int:
    """Console entry point: run :func:`main` on ``sys.argv``; errors while running are one line (exit 2)."""
    return run_cli("crowd-cvar-train", main)


if __name__ == "__main__":
    sys.exit(cli())
