"""A short demo: the default safety filter against the unfiltered go-to-goal policy in a dense crowd.

Both methods drive the same go-to-goal policy through the same seeded configurations (20 obstacles,
noise sigma = 0.05 m, the deploy protocol: an infeasible filter step continues with the filter's
fallback); one of them puts :data:`safety_filter.DEFAULT_PRESET` in front of it. Prints and writes a
small table (success, collision and timeout counts) and an animation of the first configuration, both
methods side by side.

    crowd-cvar-demo                      # 8 configurations of the `test` seed range, out/demo
    crowd-cvar-demo --configs 3 --no-gif
    python -m crowd_bench.demo --out somewhere --frames-every 4

Writes, under ``--out``: ``demo.md`` (the table) and ``demo.gif`` (the animation, unless ``--no-gif``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from crowd_bench.cli import HelpFormatter
from crowd_bench.methods import Method, get_method
from crowd_bench.records import EpisodeRecord
from crowd_bench.render import record_episode
from crowd_bench.runner import EpisodeSpec, run_spec, settings_label
from crowd_bench.schema import Outcome, Protocol
from crowd_bench.seeds import SEED_RANGES, seed_range

SETTINGS = {"num_obstacles": 20, "noise_std": 0.05}
"""The dense scene of the demo (``CrowdNavConfig`` overrides)."""
PROTOCOL = Protocol.DEPLOY
UNFILTERED = "Nominal (no filter)"
"""The benchmark's name of the unfiltered go-to-goal policy."""
COLUMNS = (Outcome.SUCCESS, Outcome.COLLISION, Outcome.TIMEOUT)


def demo_methods() -> tuple[Method, Method]:
    """The unfiltered go-to-goal policy and the same policy behind the default filter preset."""
    from safety_filter import DEFAULT_PRESET

    return get_method(UNFILTERED), Method(DEFAULT_PRESET, "nominal", DEFAULT_PRESET)


def run_table(methods: tuple[Method, ...], seeds: list[int], settings: dict) -> dict[str, list[EpisodeRecord]]:
    """Every method on every seed, episode by episode; records by method name (seed order).

    Raises:
        RuntimeError: an episode raised (its traceback is in the message).
    """
    out: dict[str, list[EpisodeRecord]] = {}
    for method in methods:
        records = [run_spec(EpisodeSpec.make(method, settings, seed, PROTOCOL)) for seed in seeds]
        failed = [r for r in records if r.failed]
        if failed:
            raise RuntimeError(f"{method.name}, seed {failed[0].seed}: the episode raised\n{failed[0].error}")
        out[method.name] = records
    return out


def table_markdown(results: dict[str, list[EpisodeRecord]], seeds: list[int], settings: dict) -> str:
    """The markdown table: per method, the number (and share) of successes, collisions and timeouts."""
    lines = [f"{len(seeds)} seeded configurations (seeds {seeds[0]}..{seeds[-1]}), {settings_label(settings)}, "
             f"{PROTOCOL.value} protocol; the same go-to-goal policy in every row.", "",
             "| method | SR | CR | timeouts | mean time to goal [s] |", "|---|---|---|---|---|"]
    for name, records in results.items():
        counts = [sum(r.outcome == c.value for r in records) for c in COLUMNS]
        cells = [f"{k}/{len(records)} ({k / len(records):.0%})" for k in counts]
        times = [r.time for r in records if r.outcome == Outcome.SUCCESS.value]
        mean_time = f"{np.mean(times):.1f}" if times else "-"
        lines.append(f"| {name} | {' | '.join(cells)} | {mean_time} |")
    return "\n".join(lines) + "\n"


def _labelled(frame: np.ndarray, label: str) -> np.ndarray:
    """``frame`` (H, W, 3) under a white strip (H + 40, W, 3) that shows ``label``."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + 40), (255, 255, 255))
    image.paste(Image.fromarray(frame), (0, 40))
    ImageDraw.Draw(image).text((10, 6), label, fill=(0, 0, 0), font=ImageFont.load_default(size=26))
    return np.asarray(image)


def side_by_side(methods: tuple[Method, ...], seed: int, settings: dict, frames_every: int) -> list[np.ndarray]:
    """Frames (H, K W, 3) of one seeded episode per method, next to each other (shorter runs hold their end)."""
    runs = []
    for method in methods:
        record, _, frames, _ = record_episode(method, settings, seed, frames_every, PROTOCOL)
        label = f"{method.name}: {record.outcome} at t = {record.time:.1f} s"
        runs.append([_labelled(f, label) for f in frames])
    length = max(len(frames) for frames in runs)
    return [np.concatenate([frames[min(k, len(frames) - 1)] for frames in runs], axis=1) for k in range(length)]


def save_gif(frames: list[np.ndarray], path: Path, fps: int) -> None:
    """Write ``frames`` (H, W, 3 uint8 each) as a looping GIF at half size, on one palette (fast to encode)."""
    from PIL import Image

    images = [Image.fromarray(f).resize((f.shape[1] // 2, f.shape[0] // 2)) for f in frames]
    palette = images[-1].quantize(colors=64, method=Image.Quantize.FASTOCTREE)
    indexed = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    indexed[0].save(path, save_all=True, append_images=indexed[1:], duration=int(1000 / fps), loop=0)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``crowd-cvar-demo``."""
    parser = argparse.ArgumentParser(prog="crowd-cvar-demo", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--configs", type=int, default=8, help="seeded configurations per method")
    parser.add_argument("--seeds", choices=list(SEED_RANGES), default="test", help="seed range")
    parser.add_argument("--frames-every", type=int, default=4, help="keep every n-th frame in the animation")
    parser.add_argument("--no-gif", action="store_true", help="write the table only")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    return parser


def main(argv: list[str] | None = None) -> dict[str, list[EpisodeRecord]]:
    """Run the demo; returns its records by method name."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.configs < 1 or args.frames_every < 1:
        parser.error("--configs and --frames-every must be >= 1")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out must be a folder, got the file {args.out}")
    start = time.perf_counter()
    methods = demo_methods()
    seeds = seed_range(args.seeds, args.configs)
    results = run_table(methods, seeds, SETTINGS)
    table = table_markdown(results, seeds, SETTINGS)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demo.md").write_text(f"# {methods[1].name} filter vs no filter\n\n{table}")
    print(table, end="")
    written = [args.out / "demo.md"]
    if not args.no_gif:
        frames = side_by_side(methods, seeds[0], SETTINGS, args.frames_every)
        save_gif(frames, args.out / "demo.gif", fps=max(1, 10 // args.frames_every))
        written.append(args.out / "demo.gif")
    print(f"wrote {' and '.join(map(str, written))} in {time.perf_counter() - start:.1f} s")
    return results


def cli() -> int:
    """Console entry point of ``crowd-cvar-demo``: run :func:`main` on ``sys.argv`` and exit 0."""
    main()
    return 0


if __name__ == "__main__":
    main()
