"""Command-line helpers shared by the crowd-cvar commands (argument types, common options)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowd_bench.engine import BACKENDS, Engine
from crowd_bench.schema import Protocol
from crowd_bench.seeds import RANGE_SIZE, SEED_RANGES


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Keeps the docstring's layout and shows every option's default.

    Options that default to None (or flags) state their default in their own help text.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or isinstance(action.default, bool):
            return action.help or ""
        return super()._get_help_string(action)


def key_value(text: str) -> tuple[str, Any]:
    """``"KEY=VALUE"`` -> (key, value) for ``argparse``'s ``type=``.

    The value is parsed as JSON when it can be (numbers, ``true``/``false``, lists), else kept as text.
    """
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


DEFAULT_CONFIGS = 120
DEFAULT_SEEDS = "paper"
DEFAULT_VECTOR_ENVS = 16
"""Scenes a task steps in lockstep by default (``--vector-envs``): the same records as episode by episode
(:mod:`crowd_bench.vector_runner`), about half the wall time of the quick benchmark."""


def add_run_options(parser: argparse.ArgumentParser, out: str) -> None:
    """Seeds, protocol, engine, output and progress options of every episode-running command.

    ``--configs``, ``--seeds`` and ``--protocol`` default to None (resolved by :func:`resolved`), so
    that a sweep file's own values apply unless they are given.
    """
    run = parser.add_argument_group("episodes")
    run.add_argument("--configs", type=int, default=None,
                     help=f"seeded configurations per setting (default: {DEFAULT_CONFIGS}, or the sweep file's)")
    run.add_argument("--seeds", choices=list(SEED_RANGES), default=None,
                     help=f"named seed range (default: {DEFAULT_SEEDS}, or the sweep file's): "
                          + ", ".join(f"{k} = {v}.." for k, v in SEED_RANGES.items()))
    run.add_argument("--protocol", choices=[p.value for p in Protocol], default=None,
                     help="paper: an infeasible filter step ends the episode; deploy: episodes continue through "
                          "infeasible steps with the filter's fallback (default: paper, or the sweep file's)")
    run.add_argument("--out", type=Path, default=Path(out), help="output folder")
    run.add_argument("--retry-failed", action="store_true", help="rerun episodes stored as failed")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    eng = parser.add_argument_group("engine")
    eng.add_argument("--backend", choices=BACKENDS, default="processes",
                     help="processes: local worker processes; dask / ray: a cluster (extras crowd-cvar[dask], [ray])")
    eng.add_argument("--address", default=None, help="scheduler address of an existing Dask or Ray cluster")
    eng.add_argument("--workers", type=int, default=2, help="parallel workers")
    eng.add_argument("--batch", type=int, default=4, help="episodes per task")
    eng.add_argument("--vector-envs", type=int, default=DEFAULT_VECTOR_ENVS, metavar="N",
                     help="run each task's episodes N scenes at a time in lockstep (native vector env, one batched "
                          "filter call and one batched policy forward per step; the same records); 0: episode by "
                          f"episode (default: {DEFAULT_VECTOR_ENVS})")


def check_run_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Engine:
    """Validate the common options through ``parser.error``; returns the engine."""
    if args.configs is not None and not 1 <= args.configs <= RANGE_SIZE:
        parser.error(f"--configs must be in [1, {RANGE_SIZE}], got {args.configs}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out must be a folder, got the file {args.out}")
    try:
        return Engine(args.backend, args.workers, args.address, args.batch, args.vector_envs)
    except ValueError as err:
        parser.error(str(err))
        raise  # unreachable: parser.error exits


@dataclass(frozen=True)
class RunChoice:
    """The episodes asked for: configurations per setting, seed range name, protocol."""

    configs: int
    seeds: str
    protocol: Protocol


def resolved(args: argparse.Namespace) -> RunChoice:
    """The command line's configurations, seed range and protocol with the defaults filled in."""
    configs = DEFAULT_CONFIGS if args.configs is None else args.configs
    return RunChoice(configs, args.seeds or DEFAULT_SEEDS, Protocol.parse(args.protocol or Protocol.PAPER.value))


TRACEBACK_ENV = "CROWD_CVAR_TRACEBACK"
"""Set this environment variable to 1 to see the full traceback instead of the one-line error."""


def run_cli(prog: str, main: Callable[[], Any], status: Callable[[Any], int] | None = None) -> int:
    """Run a command's ``main()``; errors of its surroundings become one line ``PROG: error: ...`` (exit 2).

    Bad options are already one line (``parser.error``). This catches what only shows while running:
    an unreachable cluster address (``OSError``, e.g. Dask's connect timeout), a missing extra
    (``ImportError``), a file that cannot be read or written (``OSError``) and a value refused deep
    inside (``ValueError``). With ``CROWD_CVAR_TRACEBACK=1`` the traceback is shown instead.

    Args:
        prog: the command's name, for the message.
        main: the command's entry point, called without arguments.
        status: maps ``main``'s result to the exit status (0 by default).

    Returns:
        The exit status.
    """
    try:
        result = main()
    except (OSError, ImportError, ValueError) as err:
        if os.environ.get(TRACEBACK_ENV) == "1":
            raise
        print(f"{prog}: error: {type(err).__name__}: {err} (set {TRACEBACK_ENV}=1 for the traceback)",
              file=sys.stderr)
        return 2
    return status(result) if status is not None else 0
