"""The risk level along one episode: the learned-risk policy's beta beside the adaptive filter's beta_k.

    python scripts/learned_risk_beta.py --seed 30000 --num-obstacles 5 --noise-std 0.05 \
        --out docs/results/learned_risk_beta.png

Runs a learned-risk benchmark method (``--learned``, default "CrowdNav + learned risk") and an
adaptive-filter method (``--adaptive``, default "CrowdNav + filter") on the same seeded configuration
and plots, per step, the risk level each one used (``info["safety_filter"]["beta_k"]``) and, for the
learned policy, the level it asked for (``beta_policy``) and its margin [m]; prints the mean of each
and the share of steps per ``beta_source``.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from crowd_bench.methods import build, get_method

LEARNED = ("CrowdNav + learned risk", "CrowdNav + learned risk (dense)", "CrowdNav++ + learned risk")
ADAPTIVE = ("CrowdNav + filter", "CrowdNav (double integrator) + filter", "CrowdNav (trained with filter) + filter")


def trace(method: str, settings: dict, seed: int) -> dict[str, list]:
    """Per-step ``beta_k``, ``beta_policy``, ``margin_policy`` and ``beta_source`` of one episode."""
    built = build(get_method(method), settings)
    obs, _ = built.env.reset(seed=seed)
    built.policy.reset()
    out: dict[str, list] = {"beta_k": [], "beta_policy": [], "margin_policy": [], "beta_source": []}
    done = False
    while not done:
        obs, _, terminated, truncated, info = built.env.step(built.policy.act(obs))
        sf = info["safety_filter"]
        for key in out:
            out[key].append(sf.get(key, np.nan))
        done = terminated or truncated
    built.env.close()
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point: trace both methods, print the means, save the figure."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=30000)
    p.add_argument("--num-obstacles", type=int, default=5)
    p.add_argument("--noise-std", type=float, default=0.05)
    p.add_argument("--learned", choices=LEARNED, default=LEARNED[0], help="the learned-risk method")
    p.add_argument("--adaptive", choices=ADAPTIVE, default=ADAPTIVE[0], help="the adaptive-filter method")
    p.add_argument("--out", type=Path, default=Path("learned_risk_beta.png"))
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = {"num_obstacles": args.num_obstacles, "noise_std": args.noise_std}
    fig, (ax, ax_m) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True, height_ratios=(3, 1))
    for method in (args.learned, args.adaptive):
        t = trace(method, settings, args.seed)
        steps = np.arange(len(t["beta_k"]))
        ax.plot(steps, t["beta_k"], label=f"{method}: beta_k used")
        msg = f"{method}: {len(steps)} steps, mean beta_k {np.nanmean(t['beta_k']):.3f}"
        if method == args.learned:
            ax.plot(steps, t["beta_policy"], ":", label=f"{method}: beta asked for")
            ax_m.plot(steps, t["margin_policy"], color="C0")
            shares = {k: round(v / len(steps), 3) for k, v in Counter(t["beta_source"]).items()}
            msg += (f", mean beta asked {np.mean(t['beta_policy']):.3f}, "
                    f"mean margin {np.mean(t['margin_policy']):.3f} m, beta_source shares {shares}")
        print(msg)
    ax.set_ylabel("risk level beta")
    ax.set_title(f"seed {args.seed}, {args.num_obstacles} obstacles, sigma {args.noise_std:g}")
    ax.legend(fontsize=7)
    ax_m.set_ylabel("margin [m]")
    ax_m.set_xlabel("step (dt = 0.1 s)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
