"""Named seed ranges: development and test configurations kept apart.

Configuration ``i`` of a range is ``reset(seed=base + i)``. Choose settings on ``dev``, report on
``test`` (no design choice was made on it), and keep ``paper`` for the committed reproduction tables
(the range the first release's tables used). Training uses its own disjoint ranges.
"""

from __future__ import annotations

SEED_RANGES: dict[str, int] = {
    "paper": 10_000,  # committed reproduction tables (docs/results)
    "dev": 20_000,  # development: every design choice is measured here
    "test": 30_000,  # held-out test configurations, reported, never tuned on
    "calibration": 40_000,  # calibration and Monte Carlo runs of scripts/calibration.py, never tuned on
}
"""Range name -> first seed. Each range holds up to :data:`RANGE_SIZE` configurations."""

RANGE_SIZE = 10_000
TRAIN_SEED_BASE = 1_000_000  # RL training envs: TRAIN_SEED_BASE + 1000 * seed + env index
VALIDATION_SEED_BASE = 500_000  # RL periodic validation episodes


def seed_range(name: str, configs: int) -> list[int]:
    """The first ``configs`` seeds of the range called ``name``.

    Args:
        name: one of :data:`SEED_RANGES`.
        configs: number of configurations, 1 .. :data:`RANGE_SIZE`.

    Raises:
        ValueError: unknown range or a count outside 1 .. RANGE_SIZE.
    """
    if name not in SEED_RANGES:
        raise ValueError(f"seeds = {name!r} is not allowed; choose one of {list(SEED_RANGES)}")
    if not isinstance(configs, int) or not 1 <= configs <= RANGE_SIZE:
        raise ValueError(f"configs = {configs!r} is not allowed; choose an int in [1, {RANGE_SIZE}]")
    base = SEED_RANGES[name]
    return list(range(base, base + configs))


def range_of(seed: int) -> str | None:
    """The name of the range that holds ``seed`` (None when it lies in none)."""
    for name, base in SEED_RANGES.items():
        if base <= seed < base + RANGE_SIZE:
            return name
    return None
