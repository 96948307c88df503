"""Train a CrowdNav-style attention policy with PPO (stable-baselines3) on CrowdNav-CVaR-v0.

    python scripts/train.py --policy crowdnav --timesteps 2000000 --out runs/crowdnav
    crowd-cvar-train --policy crowdnav++ --num-obstacles 5 --noise-std 0.05 --filter Proposed

Writes to ``--out``: ``model.zip`` (final) and ``best_model.zip`` (best validation success rate), each
with its metadata json (``model.json`` / ``best_model.json``: command line, seed, budget, wall time,
steps/s, env and PPO settings, final evaluation), ``checkpoints/``, TensorBoard logs in ``tb/``
(``tensorboard --logdir <out>/tb``) and ``evaluations.jsonl`` (one line per periodic evaluation).

Seeds: PPO (torch, numpy, action sampling) uses ``--seed``; training env i first resets with seed
``TRAIN_SEED_BASE + 1000 * seed + i`` and then draws its scenarios from its own generator; periodic
evaluation uses the fixed validation seeds ``VALIDATION_SEED_BASE + k``; the final evaluation the
test seeds ``0 .. eval_episodes - 1`` (the benchmark's range). The three sets are disjoint.

The safety filter (``--filter PRESET``) wraps each training env (``safety_filter.SafetyFilterWrapper``,
physical units, inside ``RescaleAction``); PPO stores the policy's action while the env executes the
filtered one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import crowd_gym
from scripts.cli import key_value

POLICIES = ("crowdnav", "crowdnav++")
TRAIN_SEED_BASE = 1_000_000
VALIDATION_SEED_BASE = 500_000


# ---------------------------------------------------------------------------------------------- envs
def env_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """CrowdNavConfig overrides of the training env from the command line."""
    overrides: dict[str, Any] = dict(args.env or [])
    overrides.update(num_obstacles=args.num_obstacles, noise_std=args.noise_std, robot=args.robot)
    if args.reward:
        overrides["reward"] = dict(args.reward)
    return overrides


def make_raw_env(overrides: dict[str, Any], filter_preset: str | None = None) -> gym.Env:
    """The env in physical units, with the safety filter wrapper if a preset is given."""
    env = gym.make(crowd_gym.ENV_ID, **overrides)
    if filter_preset:
        from safety_filter.wrappers import SafetyFilterWrapper  # optional, imported only when asked for

        env = SafetyFilterWrapper(env, filter_preset)
    return env


def make_train_env(overrides: dict[str, Any], filter_preset: str | None) -> Callable[[], gym.Env]:
    """Factory of one training env: raw env (+ filter) -> RescaleAction([-1, 1]) -> Monitor."""
    from stable_baselines3.common.monitor import Monitor

    def _init() -> gym.Env:
        unit = np.ones(2, np.float32)
        env = gym.wrappers.RescaleAction(make_raw_env(overrides, filter_preset), -unit, unit)
        return Monitor(env, info_keywords=("is_success", "collision"))

    return _init


def make_vec_env(overrides: dict[str, Any], n_envs: int, filter_preset: str | None, vec_env: str):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [make_train_env(overrides, filter_preset) for _ in range(n_envs)]
    if vec_env == "subproc":
        return SubprocVecEnv(fns, start_method="fork")
    return DummyVecEnv(fns)


# ---------------------------------------------------------------------------------------------- evaluation
def evaluate(
    policy: Any,
    overrides: dict[str, Any],
    seeds: Sequence[int],
    filter_preset: str | None = None,
) -> dict[str, float]:
    """Run one episode per seed with ``policy.act`` (physical units); rates and means over episodes.

    :return: episodes, success_rate, collision_rate, timeout_rate, other_rate (episodes ended by
        anything else, e.g. an infeasible filter), mean_time (over successes; None if none), mean_reward.
    """
    env = make_raw_env(overrides, filter_preset)
    outcomes = {"success": 0, "collision": 0, "timeout": 0, "other": 0}
    times: list[float] = []
    returns: list[float] = []
    try:
        for seed in seeds:
            obs, info = env.reset(seed=int(seed))
            policy.reset()
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy.act(obs))
                total += float(reward)
                done = terminated or truncated
            if info.get("is_success"):
                outcomes["success"] += 1
                times.append(float(info["elapsed_time"]))
            elif info.get("collision"):
                outcomes["collision"] += 1
            elif info.get("timeout"):
                outcomes["timeout"] += 1
            else:
                outcomes["other"] += 1
            returns.append(total)
    finally:
        env.close()
    n = max(len(seeds), 1)
    return {
        "episodes": len(seeds),
        **{f"{k}_rate": v / n for k, v in outcomes.items()},
        "mean_time": float(np.mean(times)) if times else None,
        "mean_reward": float(np.mean(returns)) if returns else None,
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
        """Every ``every`` env steps: deterministic episodes on the validation seeds; logs eval/* to
        TensorBoard and ``evaluations.jsonl``, keeps the best model by success rate (then fewer collisions)."""

        def __init__(self, every: int, seeds: Sequence[int], overrides: dict[str, Any], limit: float,
                     out: Path, filter_preset: str | None) -> None:
            super().__init__()
            self.every, self.seeds, self.overrides, self.limit = every, list(seeds), overrides, limit
            self.out, self.filter_preset = out, filter_preset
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
            result = evaluate(SB3Policy(self.model, self.limit), self.overrides, self.seeds, self.filter_preset)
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

    venv = make_vec_env(overrides, args.n_envs, args.filter, args.vec_env)
    if args.normalize_reward:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=args.gamma)
    model = PPO("MultiInputPolicy", venv, policy_kwargs=policy_kwargs(args), tensorboard_log=str(out / "tb"),
                seed=args.seed, device="cpu", verbose=0, **ppo_settings(args))
    venv.seed(TRAIN_SEED_BASE + 1000 * args.seed)  # PPO seeded the envs with `seed`: keep them off the test seeds
    return model


def _summary(res: dict[str, Any]) -> str:
    time_s = "-" if res["mean_time"] is None else f"{res['mean_time']:.2f} s"
    return f"SR {res['success_rate']:.3f} CR {res['collision_rate']:.3f} TO {res['timeout_rate']:.3f} time {time_s}"


def final_evaluation(path: Path, action_limit: float, args: argparse.Namespace, overrides: dict[str, Any]) -> dict:
    """Test episodes (seeds 0..eval_episodes-1) at each ``--final-noise-std``, without and (if trained with one)
    with the filter; keys like "sigma=0" and "sigma=0.05 filter=Proposed"."""
    from stable_baselines3 import PPO

    from agents.rl import SB3Policy

    policy = SB3Policy(PPO.load(path, device="cpu"), action_limit)
    results = {}
    for preset in dict.fromkeys([None, args.filter]):
        for sigma in args.final_noise_std:
            key = f"sigma={sigma:g}" + (f" filter={preset}" if preset else "")
            results[key] = evaluate(policy, {**overrides, "noise_std": sigma}, range(args.eval_episodes), preset)
            print(f"{path.name}: test seeds 0..{args.eval_episodes - 1}, {key}: {_summary(results[key])}", flush=True)
    return results


def run_metadata(args: argparse.Namespace, overrides: dict[str, Any], action_limit: float, steps: int,
                 wall: float, eval_seconds: float) -> dict[str, Any]:
    """Everything needed to reproduce and judge a run (written as ``<model>.json``)."""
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
        "wall_time_s": round(wall, 1),
        "steps_per_s": round(steps / wall, 1),
        "steps_per_s_without_eval": round(steps / max(wall - eval_seconds, 1e-9), 1),
        "env": {**overrides, "action_limit": action_limit},
        "ppo": ppo_settings(args),
        "normalize_reward": args.normalize_reward,
        "net_arch": list(args.net_arch),
        "log_std_init": args.log_std_init,
        "seeds": {
            "train_env_base": TRAIN_SEED_BASE + 1000 * args.seed,
            "validation": [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + args.val_episodes - 1],
            "test": [0, args.eval_episodes - 1],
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
    eval_sigma = args.noise_std if args.eval_noise_std is None else args.eval_noise_std
    validation = range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + args.val_episodes)
    evaluation = Evaluation(args.eval_every, validation, {**overrides, "noise_std": eval_sigma}, action_limit, out,
                            args.filter)
    checkpoints = CheckpointCallback(max(args.checkpoint_every // args.n_envs, 1), str(out / "checkpoints"), "ppo")
    callbacks = [evaluation, checkpoints] + ([] if args.no_progress else [ProgressBar(args.timesteps)])

    start = time.perf_counter()
    model.learn(args.timesteps, callback=CallbackList(callbacks), tb_log_name=args.policy.replace("+", "p"))
    wall = time.perf_counter() - start
    steps = int(model.num_timesteps)
    model.get_env().close()
    rate, rate_no_eval = steps / wall, steps / max(wall - evaluation.seconds, 1e-9)
    print(f"trained {steps} env steps in {wall:.0f} s: {rate:.0f} env steps/s "
          f"({rate_no_eval:.0f} env steps/s without the periodic evaluations)", flush=True)

    if evaluation.last_result is None or evaluation.last_result["timesteps"] != steps:
        evaluation.run()  # validation of the final model (it may also become best_model)
    model.save(out / "model.zip")

    metadata = run_metadata(args, overrides, action_limit, steps, wall, evaluation.seconds)
    written = {}
    for stem, validation_result in (("model", evaluation.last_result), ("best_model", evaluation.best_result)):
        path = out / f"{stem}.zip"
        meta = {**metadata, "model": path.name, "validation_eval": validation_result,
                "final_eval": final_evaluation(path, action_limit, args, overrides)}
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
        written[stem] = meta
    return written["model"]


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", choices=POLICIES, default="crowdnav", help="features extractor (default crowdnav)")
    p.add_argument("--num-obstacles", type=int, default=5)
    p.add_argument("--noise-std", type=float, default=0.05, help="sigma of the training env [m]")
    p.add_argument("--robot", choices=("double_integrator", "holonomic"), default="double_integrator")
    p.add_argument("--env", type=key_value, action="append", metavar="KEY=VALUE",
                   help="any other CrowdNavConfig override, repeatable (e.g. --env time_limit=30)")
    p.add_argument("--reward", type=key_value, action="append", metavar="KEY=VALUE",
                   help="RewardConfig override, repeatable (e.g. --reward collision_penalty=-20)")
    p.add_argument("--timesteps", type=int, default=2_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--vec-env", choices=("dummy", "subproc"), default="dummy")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--filter", metavar="PRESET", default=None, help="safety filter preset in the training loop")
    p.add_argument("--out", default="runs/train", help="output folder")
    ppo = p.add_argument_group("PPO")
    ppo.add_argument("--n-steps", type=int, default=256, help="rollout length per env")
    ppo.add_argument("--batch-size", type=int, default=512)
    ppo.add_argument("--n-epochs", type=int, default=5)
    ppo.add_argument("--lr", type=float, default=3e-4)
    ppo.add_argument("--gamma", type=float, default=0.99)
    ppo.add_argument("--gae-lambda", type=float, default=0.95)
    ppo.add_argument("--clip-range", type=float, default=0.2)
    ppo.add_argument("--ent-coef", type=float, default=0.0)
    ppo.add_argument("--target-kl", type=float, default=None)
    ppo.add_argument("--net-arch", type=int, nargs="+", default=[64, 64], help="actor and critic hidden sizes")
    ppo.add_argument("--log-std-init", type=float, default=-0.5)
    ppo.add_argument("--no-normalize-reward", dest="normalize_reward", action="store_false",
                     help="do not scale rewards with VecNormalize (observations are never normalised)")
    ev = p.add_argument_group("evaluation and logging")
    ev.add_argument("--eval-every", type=int, default=100_000, help="env steps between validation runs")
    ev.add_argument("--val-episodes", type=int, default=50)
    ev.add_argument("--eval-noise-std", type=float, default=None,
                    help="sigma of the validation env (default: the training sigma)")
    ev.add_argument("--eval-episodes", type=int, default=100, help="final test episodes (seeds 0..n-1)")
    ev.add_argument("--final-noise-std", type=float, nargs="+", default=[0.0, 0.05])
    ev.add_argument("--checkpoint-every", type=int, default=500_000, help="env steps between checkpoints")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    args.argv = None if argv is None else list(argv)
    return train(args)


if __name__ == "__main__":
    main()
