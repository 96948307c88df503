"""Compiled (numba) hot path of the filter, and the one switch that decides whether it runs.

The kernels (:mod:`.cvar`, :mod:`.exact`, :mod:`.search`, :mod:`.batch`, :mod:`.step`, :mod:`.sound`; the engines'
entries :mod:`.paper` and :mod:`.sound_entry`, the paper engine's single step :mod:`.single`, the parse's checks
:mod:`.parse`) are
``@numba.njit(cache=True)`` translations of the pure-numpy reference implementations in :mod:`safety_filter.risk`,
:mod:`safety_filter.solvers.exact` and :mod:`safety_filter.adaptive`; the tests compare both paths
on random problems (same feasibility decisions, same controls to 1e-9). They work on the data of a
:class:`~safety_filter.problem.LinearizedProblem` (offsets, gradients, weights, right-hand sides),
so any barrier kind that produces such a problem runs on them without a new kernel.

Which path runs is decided here and nowhere else, by :func:`use_compiled`:

* an explicit argument (``compiled=True`` / ``False`` of the public functions) wins;
* otherwise the module default, set by :func:`set_compiled` and initialised from the environment
  variable ``CROWD_CVAR_NO_NUMBA`` (``1`` / ``true`` / ``yes`` select the numpy path);
* without numba installed the numpy path always runs.

Each kernel is compiled on its first call (only the kernels a preset uses are ever compiled) and cached on
disk (``cache=True``); :func:`warmup` compiles (or loads) every kernel on tiny inputs, and
``python -m safety_filter.kernels`` compiles what a preset needs by running its first filtered steps (the
set-up script runs it). A process that compiles (rather than loads) a kernel says so once, in one line on
stderr (:data:`COMPILE_NOTICE`): on an empty cache that takes a minute or more.

The first run on an empty cache (:mod:`.background`): the interactive wrappers announce their filter's config
(:func:`expect`); until its kernels are in the cache, :func:`use_compiled` answers False (the reference
engine runs) while a child process compiles them, then True. This is the only place where "not compiled yet"
turns into the reference engine. :func:`set_compile_mode` (``"block"``, or ``CROWD_CVAR_COMPILE=block``)
compiles in the process instead, for runs whose records must not depend on timing (the benchmark harness, the
tests); :func:`wait_until_compiled` blocks until the switch.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
from types import ModuleType
from typing import Any

import numpy as np

from crowd_gym import compile_notice

from . import background

# numba is a dependency; without it the numpy reference path still works. It is imported only when
# a kernel module is first used, which keeps ``import safety_filter`` light.
NUMBA_AVAILABLE = importlib.util.find_spec("numba") is not None

ENV_VAR = "CROWD_CVAR_NO_NUMBA"
"""Environment variable: ``1`` / ``true`` / ``yes`` select the numpy reference path by default."""


def _default_from_env() -> bool:
    return NUMBA_AVAILABLE and os.environ.get(ENV_VAR, "").strip().lower() not in ("1", "true", "yes")


_state = {"compiled": _default_from_env()}

COMPILE_NOTICE = ("safety_filter: compiling the filter's numba kernels (once, then cached on disk; a minute or "
                  "more on an empty cache; `python -m safety_filter.kernels` compiles them ahead)")
"""The one line written to stderr, once per process, when a kernel is compiled rather than loaded from the cache."""


def notice_compilation() -> None:
    """Write :data:`COMPILE_NOTICE` to stderr the first time this process compiles one of these kernels.

    Installs a listener on numba's compile event (:func:`crowd_gym.compile_notice.install`: fired on a cache
    miss only, never when a kernel is loaded from the on-disk cache); the kernel modules call this on import.
    Installing twice is a no-op.
    """
    compile_notice.install(__name__, COMPILE_NOTICE)


def use_compiled(compiled: bool | None = None) -> bool:
    """Whether the compiled path runs: ``compiled`` if given (and numba is installed), else the default.

    The default is False, whatever :func:`set_compiled` said, while the kernels of a config announced by
    :func:`expect` compile in the background (:func:`.background.ready`); to save and restore the setting
    itself use :func:`compiled_default`.

    Args:
        compiled: True / False to force a path for one call, None for the module default.

    Raises:
        TypeError: ``compiled`` is not None, True or False.
    """
    if compiled is None:
        return _state["compiled"] and (not background.PENDING or background.ready())
    if not isinstance(compiled, bool):
        raise TypeError(f"compiled = {compiled!r} is not allowed; use None, True or False")
    return compiled and NUMBA_AVAILABLE


@functools.cache
def module(name: str) -> ModuleType:
    """The kernel module ``safety_filter.kernels.<name>``, imported on first use and then served from a cache.

    The engines call it on their per-step path: numba (and the module's kernels) load only when a compiled
    step first runs, and later calls cost one cached lookup instead of an import statement.
    """
    return importlib.import_module(f"{__name__}.{name}")


def compiled_default() -> bool:
    """The module default of :func:`set_compiled` (whether or not the kernels are compiled yet)."""
    return _state["compiled"]


def expect(config: Any) -> None:
    """Announce a filter config this process will run (a wrapper does): see :func:`.background.expect`."""
    if _state["compiled"]:
        background.expect(config)


def set_compile_mode(mode: str) -> None:
    """``"background"`` (the default) or ``"block"``: see :func:`.background.set_mode`."""
    background.set_mode(mode)


def compile_mode() -> str:
    """The compile mode (``CROWD_CVAR_COMPILE`` or :func:`set_compile_mode`)."""
    return background.mode()


def wait_until_compiled(timeout: float | None = None) -> bool:
    """Block until the announced configs' kernels are compiled: see :func:`.background.wait_until_compiled`."""
    return background.wait_until_compiled(timeout)


def set_compiled(enabled: bool) -> None:
    """Set the module default (True: compiled kernels, False: numpy reference path)."""
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled = {enabled!r} is not allowed; use True or False")
    _state["compiled"] = enabled and NUMBA_AVAILABLE


def kernel_array(x: Any, dtype: Any = None) -> np.ndarray:
    """``x`` as a C-contiguous, writable array (one compiled signature for every call); ``x`` itself where it is one.

    Args:
        x: an array or array-like.
        dtype: the dtype wanted (None: ``x``'s own).
    """
    if type(x) is np.ndarray and (dtype is None or x.dtype == dtype):
        flags = x.flags
        if flags.c_contiguous and flags.writeable:
            return x
    return np.array(x, dtype=dtype, order="C")


def warmup() -> None:
    """Compile (or load from the on-disk cache) every kernel by calling it on tiny inputs."""
    if not NUMBA_AVAILABLE:
        return
    from . import cvar, exact, paper, parse, search, single, sound, sound_entry, step

    cvar.warmup()
    exact.warmup()
    parse.warmup()
    search.warmup()
    step.warmup()
    paper.warmup()
    single.warmup()
    sound.warmup()
    sound_entry.warmup()


__all__ = ["COMPILE_NOTICE", "ENV_VAR", "NUMBA_AVAILABLE", "compile_mode", "compiled_default", "expect",
           "kernel_array", "module", "notice_compilation", "set_compile_mode", "set_compiled", "use_compiled",
           "wait_until_compiled", "warmup"]
