"""One line on stderr when numba compiles (rather than loads from its on-disk cache) a kernel of a package.

On an empty cache the first env step or filtered step compiles numba kernels for seconds to a minute; a
user who sees nothing thinks the program hangs. :func:`install` registers a listener on numba's compile
event, which fires on a cache miss only, and writes its line the first time a kernel of the named module
(or of a module under it) compiles in this process. The env's kernels (:mod:`crowd_gym.kernels`) and the
filter's (:mod:`safety_filter.kernels`) each install their own line.

Example::

    from crowd_gym import compile_notice
    compile_notice.install("my_package.kernels", "my_package: compiling kernels (once, then cached)")
"""

from __future__ import annotations

import sys

_installed: dict[str, bool] = {}
"""Module prefix -> whether its line was written in this process (a key per installed listener)."""


def _belongs(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def install(prefix: str, line: str) -> None:
    """Write ``line`` to stderr the first time this process compiles a numba kernel defined under ``prefix``.

    Args:
        prefix: a dotted module name; kernels of it and of its submodules count.
        line: the notice, written once per process.

    Installing the same prefix twice is a no-op.
    """
    if prefix in _installed:
        return
    from numba.core import event

    class _Notice(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            func = getattr(ev.data.get("dispatcher"), "py_func", None)
            if not _installed[prefix] and _belongs(getattr(func, "__module__", "") or "", prefix):
                _installed[prefix] = True
                print(line, file=sys.stderr, flush=True)

        def on_end(self, ev: event.Event) -> None:
            pass

    _installed[prefix] = False
    event.register("numba:compile", _Notice())


def written(prefix: str) -> bool:
    """Whether the line of ``prefix`` was written in this process (False if never installed)."""
    return _installed.get(prefix, False)
