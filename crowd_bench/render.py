"""Render one seeded episode: an animation (GIF or MP4) and a Figure 4-style panel.

The panel shows (a) a snapshot at the closest approach with the filter's dynamic zones and beta_k,
(b) beta_k over time with beta_bar_u and beta_u, (c) the control input (safe and nominal), (d) the
smallest barrier value h_k over the obstacles in range and (e) the distance to the closest obstacle.

    crowd-cvar-render --method Proposed --num-obstacles 20 --seed 3 --out docs/results
    python -m crowd_bench.render --method "CrowdNav + filter" --protocol deploy --format mp4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from crowd_bench.cli import HelpFormatter, run_cli
from crowd_bench.methods import METHODS, Method, build, get_method, unavailable_reason
from crowd_bench.runner import run_episode, settings_label
from crowd_bench.schema import EnvKey, FilterKey, Protocol


def record_episode(method: str | Method, settings: dict, seed: int, frames_every: int = 1,
                   protocol: Protocol = Protocol.PAPER):
    """Run one episode with rendering (``method``: a :data:`METHODS` name or a :class:`Method`).

    Returns:
        (record, per-step log dict of arrays, animation frames, the frame at the closest approach).
    """
    built = build(method, {**settings, "render_mode": "rgb_array"})
    env, policy = built.env, built.policy
    log: dict[str, list] = {k: [] for k in ("t", "u", "u_nominal", "beta_k", "beta_bar_u", "h_min", "gap",
                                            "feasible")}
    frames: list[np.ndarray] = []
    closest: dict[str, object] = {"gap": np.inf, "frame": None}

    def on_step(obs, action, info):
        core = env.unwrapped
        sf = info.get(EnvKey.FILTER_INFO)
        log["t"].append(info[EnvKey.ELAPSED_TIME])
        gap = float(np.min(core._gaps()))
        log["gap"].append(gap)
        if gap < closest["gap"]:
            closest.update(gap=gap, frame=env.render())
        if sf is not None:
            log["u"].append(np.asarray(sf[FilterKey.U_SAFE], float))
            log["u_nominal"].append(np.asarray(sf[FilterKey.U_NOMINAL], float))
            log["beta_k"].append(float(sf[FilterKey.BETA_K]))
            log["beta_bar_u"].append(float(sf[FilterKey.BETA_BAR_U]))
            h = np.asarray(sf[FilterKey.H_K], float)[np.asarray(sf.get("in_range", True), bool)]
            log["h_min"].append(float(np.nanmin(h)) if np.isfinite(h).any() else np.nan)
            log["feasible"].append(bool(sf[FilterKey.FEASIBLE]))
        else:
            log["u"].append(np.asarray(action, float))
        if len(log["t"]) % frames_every == 0:
            frames.append(env.render())

    name = method if isinstance(method, str) else method.name
    record = run_episode(env, policy, seed, protocol, method=name, settings=settings_label(settings),
                         on_step=on_step)
    if len(log["t"]) % frames_every:
        frames.append(env.render())  # always end the animation on the final state
    env.close()
    return record, {k: np.asarray(v) for k, v in log.items()}, frames, closest["frame"]


def save_animation(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """Write ``frames`` (H, W, 3 uint8 each) as a GIF (half size) or an MP4 (imageio-ffmpeg)."""
    if path.suffix == ".mp4":
        import imageio.v2 as imageio  # from the dev extra's moviepy/imageio-ffmpeg

        imageio.mimsave(path, frames, fps=fps)
        return
    from PIL import Image

    images = [Image.fromarray(f).resize((f.shape[1] // 2, f.shape[0] // 2)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def save_panel(log: dict, snapshot: np.ndarray, beta_u: float | None, path: Path, title: str) -> None:
    """Write the Figure 4-style panel (snapshot, beta_k, control, h_k, gap over time) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = log["t"]
    critical = int(np.argmin(log["gap"]))
    fig = plt.figure(figsize=(15, 6.5))
    grid = fig.add_gridspec(2, 4)
    ax = fig.add_subplot(grid[:, :2])
    ax.imshow(snapshot)
    ax.set_axis_off()
    ax.set_title(f"(a) snapshot at t = {t[critical]:.1f} s (closest approach)")
    ax = fig.add_subplot(grid[0, 2])
    if len(log["beta_k"]):
        ax.plot(t, log["beta_k"], label="beta_k")
        ax.plot(t, log["beta_bar_u"], "--", label="beta_bar_u")
        if beta_u is not None:
            ax.axhline(beta_u, color="gray", linestyle=":", label="beta_u")
        ax.legend(fontsize=8)
    ax.set_title("(b) risk level")
    ax = fig.add_subplot(grid[0, 3])
    u = np.atleast_2d(log["u"])
    ax.plot(t, u[:, 0], label="u_x")
    ax.plot(t, u[:, 1], label="u_y")
    if len(log["u_nominal"]):
        un = np.atleast_2d(log["u_nominal"])
        ax.plot(t, un[:, 0], ":", color="C0", label="nominal u_x")
        ax.plot(t, un[:, 1], ":", color="C1", label="nominal u_y")
    ax.legend(fontsize=7)
    ax.set_title("(c) control input")
    ax = fig.add_subplot(grid[1, 2])
    if len(log["h_min"]):
        ax.plot(t, log["h_min"])
        ax.axhline(0.0, color="red", linewidth=0.8)
    ax.set_title("(d) min barrier value h_k")
    ax = fig.add_subplot(grid[1, 3])
    ax.plot(t, log["gap"])
    ax.axhline(0.0, color="red", linewidth=0.8)
    ax.set_title("(e) distance to closest obstacle [m]")
    for a in fig.axes[1:]:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``crowd-cvar-render``."""
    parser = argparse.ArgumentParser(prog="crowd-cvar-render", description=__doc__, formatter_class=HelpFormatter,
                                     epilog="methods: " + "; ".join(METHODS))
    parser.add_argument("--method", default="Proposed", help="a method name (see the list below)")
    parser.add_argument("--num-obstacles", type=int, default=20, help="obstacles N")
    parser.add_argument("--noise-std", type=float, default=0.05, help="sigma [m]")
    parser.add_argument("--seed", type=int, default=3, help="reset seed of the configuration")
    parser.add_argument("--protocol", choices=[p.value for p in Protocol], default=Protocol.PAPER.value,
                        help="paper: stop at the first infeasible filter step; deploy: continue with the fallback")
    parser.add_argument("--format", choices=["gif", "mp4"], default="gif", help="animation format")
    parser.add_argument("--frames-every", type=int, default=2, help="keep every n-th frame in the animation")
    parser.add_argument("--out", type=Path, default=Path("out/render"), help="output folder")
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``crowd-cvar-render``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.method not in METHODS:
        parser.error(f"unknown method {args.method!r}; valid names: {list(METHODS)}")
    if args.frames_every < 1:
        parser.error("--frames-every must be >= 1")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out must be a folder, got the file {args.out}")
    method = get_method(args.method)
    reason = unavailable_reason(method)
    if reason:
        parser.error(f"{args.method} {reason}")
    settings = {"num_obstacles": args.num_obstacles, "noise_std": args.noise_std}
    from crowd_gym import CrowdNavConfig

    try:
        CrowdNavConfig.from_kwargs(**method.env_overrides(settings))
    except (ValueError, TypeError) as err:
        option = next((f"--{k.replace('_', '-')}" for k in settings if k in str(err)), "--num-obstacles/--noise-std")
        parser.error(f"{option}: {err}")
    record, log, frames, snapshot = record_episode(args.method, settings, args.seed, args.frames_every,
                                                   Protocol.parse(args.protocol))
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"episode_{args.method.replace(' ', '_').replace('/', '')}_n{args.num_obstacles}_seed{args.seed}"
    stem = "".join(c for c in stem if c.isalnum() or c in "._-+=")
    anim = args.out / f"{stem}.{args.format}"
    save_animation(frames, anim, fps=max(1, 10 // args.frames_every))
    beta_u = None
    if method.filter is not None:
        from safety_filter import make_config
        from safety_filter.risk_policy import risk_policy

        cfg = make_config(method.filter)
        beta_u = cfg.beta_u if risk_policy(cfg).adaptive else None
    panel = args.out / f"{stem}_panel.png"
    save_panel(log, snapshot, beta_u, panel,
               f"{args.method}, {args.num_obstacles} obstacles, sigma = {args.noise_std}, seed {args.seed}: "
               f"{record.outcome} at t = {record.time:.1f} s")
    print(f"{record.outcome} after {record.steps} steps ({record.time:.1f} s, path {record.path_length:.2f} m)")
    print(f"wrote {anim} and {panel}")


def cli() -> int:
    """Console entry point: run :func:`main` on ``sys.argv``; errors while running are one line (exit 2)."""
    return run_cli("crowd-cvar-render", main)


if __name__ == "__main__":
    sys.exit(cli())
