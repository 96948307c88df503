"""Per-horizon-step miscoverage of the backup rollout's calibrated predictions (``calibration_horizon``).

Development configurations only (seeds 20000.., deploy protocol, go-to-goal): the default preset with
``calibration_horizon=True`` in the benchmark's env and policy (``crowd_bench.methods.build``), at 20 obstacles
and sigma 0 with Social-Force and straight-line ("linear") obstacles. Per rollout step j (the prediction j + 1
steps ahead: the samples carried forward at the observed velocity), over every scored row and step of the
episodes (``HorizonCalibrator.scored`` / ``missed`` / ``missed_one_step``): the miss rate against the q_j applied
to that prediction (the target is ``calibration_alpha``), the miss rate of the one-step radius q_0 applied at the
same step (the radius of every rollout step without the option), and the mean q_j [m] over the in-range rows.

``python -m scripts.calibration_horizon_coverage`` (``--configs``, default 20 per cell).
"""

from __future__ import annotations

import argparse

import numpy as np

PRESET = "Proposed (backup, escape)"
CELLS = {"sfm 20/0": {"num_obstacles": 20, "noise_std": 0.0, "obstacle_policy": "sfm"},
         "linear 20/0": {"num_obstacles": 20, "noise_std": 0.0, "obstacle_policy": "linear"}}
DEV_SEED = 20000


def run_cell(settings: dict, configs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(scored, missed, missed_one_step, mean q_j [m])`` per rollout step j over ``configs`` episodes, (J,)."""
    from crowd_bench.methods import Method, build

    method = Method("horizon coverage", "nominal", filter=PRESET, filter_options=(("calibration_horizon", True),))
    built = build(method, dict(settings))
    env, policy = built.env, built.policy
    q_sum, q_count = 0.0, 0
    for seed in range(DEV_SEED, DEV_SEED + configs):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        while True:
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            state = env.safety_filter.calibrator().horizon._state
            latest = state.applied[(state.t - 1) % state.applied.shape[0]]  # (B, R, J): this step's q_j
            q = np.where(state.valid[..., None], latest, np.nan)
            q_sum, q_count = q_sum + np.nansum(q, axis=(0, 1)), q_count + np.isfinite(q).sum(axis=(0, 1))
            if terminated or truncated:
                break
    hc = env.safety_filter.calibrator().horizon
    return hc.scored, hc.missed, hc.missed_one_step, q_sum / np.maximum(q_count, 1)


def main() -> None:
    """Print the table of each cell."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=int, default=20, help="development configurations per cell")
    args = parser.parse_args()
    for name, settings in CELLS.items():
        scored, missed, one_step, q = run_cell(settings, args.configs)
        print(f"{name}: {args.configs} development configurations (seeds {DEV_SEED}..), {PRESET} + "
              "calibration_horizon")
        print("   j  scored  miss(q_j)  miss(q_0)  mean q_j [m]")
        for j in range(scored.size):
            n = max(int(scored[j]), 1)
            print(f"  {j:2d}  {int(scored[j]):6d}  {missed[j] / n:9.4f}  {one_step[j] / n:9.4f}  {q[j]:12.3f}")


if __name__ == "__main__":
    main()
