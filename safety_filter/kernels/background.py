"""The first run without a silent minute: compile the kernels in a child process, serve the reference engine meanwhile.

Why a child process. On an empty compilation cache the first filtered step of the default preset
(``"Proposed (backup)"``) spent about 86 s of CPU compiling (numba's compile events, per kernel), almost all
of it in the one sound-step kernel (:func:`safety_filter.kernels.sound.step` and the solver kernels it calls);
the calibration and backup kernels add about 5 s, the env's own kernels 3 s. No kernel outside the preset
compiled, and each kernel called from Python compiled for one signature (the arrays reach them through
:func:`safety_filter.kernels.kernel_array`). Inner kernels compiled twice or three times where a caller passed
a bare constant (numba compiles a literal ``0`` or ``False`` as its own argument type); the kernels now pass
typed constants (:data:`safety_filter.kernels.cvar.WEIGHTED`), one signature per kernel, which saved about 4%
(82.5 s). What is left is the size of the sound step itself, far above a first step of a few seconds, so the
compilation moves out of the user's way:

1. The interactive wrappers (:class:`~safety_filter.SafetyFilterWrapper`, the vector wrapper,
   :class:`~safety_filter.FilteredPolicy`, all through ``wrappers.filter_for``) announce their filter's config
   with :func:`expect`.
2. The first time the compiled engine is asked for (:func:`safety_filter.kernels.use_compiled`, the one place
   where the engines are chosen), :func:`ready` looks for this config's *ready stamp* (written after the
   config's kernels went into the on-disk cache). Found: the compiled engine runs from the first step, as
   before. Not found: one child process (``python -m safety_filter.kernels --config-file ...``) runs the
   config's first filtered steps, which compiles exactly its kernels into the cache, and writes the stamp;
   meanwhile every step runs on the reference engine, and one line on stderr says so
   (:data:`BACKGROUND_NOTICE`).
3. Once the stamp is there the process switches to the compiled engine (numba loads the kernels from the cache
   on their first call) and says so (:data:`SWITCHED_NOTICE`). If the child fails, the process compiles in
   itself as before (:data:`FAILED_NOTICE`).

Only the process's first kernels are served this way: once it has switched (or found its stamps) a later
config compiles in the process (with :data:`safety_filter.kernels.COMPILE_NOTICE`), the engine never
switches back. An on-disk lock (:data:`LOCK_NAME`, holding the child's pid) lets one child compile at a time:
parallel workers wait for it instead of compiling the same kernels each. A lock whose process is gone, or older
than :data:`LOCK_MAX_AGE_S`, is taken over.

The stamp of a config is keyed by the config's ``repr`` and a fingerprint of the installation (Python, numba,
and the size and modification time of every source file of ``safety_filter``: an edit anywhere may change the
kernels or their argument types). It lists the cache index files of the kernels the child used; a stamp whose
index files are gone does not count.

Reproducibility. The engines agree to 1e-9 on every record field (the equality matrix,
``tests/test_filter_matrix.py``), not bitwise, so a run that switches engines after a few steps is not
bit-identical to one that does not. Runs whose records must be reproducible use the ``"block"`` mode
(:func:`set_mode`, or ``CROWD_CVAR_COMPILE=block``): the first compiled call compiles in the process, as
without this module. The benchmark harness (``crowd_bench``) sets it; so do the tests. :func:`wait_until_compiled`
blocks a process in the background mode until it has switched. :class:`~safety_filter.SafetyFilter` used
directly (without a wrapper) announces nothing: alone in a process, it compiles there (the switch is per process:
while a wrapper's kernels compile, every filter of the process runs on the reference engine).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
import pickle
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

MODE_VAR = "CROWD_CVAR_COMPILE"
"""Environment variable: the compile mode, ``background`` (unset or empty: the default) or ``block`` (any other
value: a misspelt mode compiles in the process rather than mixing engines)."""
MODES = ("background", "block")
"""``background``: serve the reference engine while a child compiles; ``block``: compile in the process."""

BACKGROUND_NOTICE = ("safety_filter: the filter's kernels are not compiled yet: compiling in the background (a minute "
                     "or more, once; `python -m safety_filter.kernels` compiles them ahead); serving on the reference "
                     "engine meanwhile")
"""The line written to stderr when this process starts serving the reference engine (once per process)."""
SWITCHED_NOTICE = "safety_filter: the filter's kernels are compiled; switched to the compiled engine"
"""The line written to stderr when the process switches to the compiled engine."""
FAILED_NOTICE = ("safety_filter: compiling in the background failed (exit status {status}, log {log}); compiling in "
                 "this process instead")
"""The line written to stderr when the child failed (then the first compiled call compiles in the process)."""

STAMP_SUFFIX = ".ready"
"""Suffix of the ready stamps (``<key>.ready``, JSON) in :func:`cache_dir`."""
LOCK_NAME = "compile.lock"
"""The lock file in :func:`cache_dir`: present while a child compiles; holds its pid."""
LOG_NAME = "compile.log"
"""The child's stdout and stderr, in :func:`cache_dir`."""
LOCK_MAX_AGE_S = 1800.0
"""A lock older than this [s] is stale whatever its pid."""
POLL_S = 0.5
"""While waiting, :func:`ready` looks at the disk at most once per this many seconds [s]."""

_state: dict[str, Any] = {
    "mode": "background" if os.environ.get(MODE_VAR, "").strip().lower() in ("", "background") else "block",
    "settled": False,  # the process found or awaited its first kernels: later configs compile in the process
    "next_check": 0.0,
    "noticed": False,
    "job": None,  # (pid of this process, Popen) of the child it started
    "fingerprint": None,
    "recorded": None,  # a list while __main__ records the configs it warms
}
PENDING: dict[str, Any] = {}
"""Configs announced by :func:`expect` whose kernels are not ready yet, by key; empty when nothing waits.

:func:`safety_filter.kernels.use_compiled` asks :func:`ready` only while this is not empty."""
_SPAWNED: set[str] = set()


def mode() -> str:
    """The compile mode, one of :data:`MODES`."""
    return _state["mode"]


def set_mode(name: str) -> None:
    """Set the compile mode (one of :data:`MODES`); ``"block"`` also drops what waits (it compiles in the process).

    Raises:
        ValueError: an unknown mode.
    """
    if name not in MODES:
        raise ValueError(f"compile mode = {name!r} is not allowed; use one of {MODES}")
    _state["mode"] = name
    if name == "block":
        PENDING.clear()


def cache_dir() -> Path:
    """The folder of the stamps, the lock and the log (created): beside the kernels' numba cache.

    ``$NUMBA_CACHE_DIR/safety_filter`` where that variable is set, else this package's ``__pycache__``, else
    (not writable) a folder under the temporary directory.
    """
    env = os.environ.get("NUMBA_CACHE_DIR")
    folder = Path(env) / "safety_filter" if env else Path(__file__).resolve().parent / "__pycache__"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK):
            return folder
    except OSError:
        pass
    folder = Path(tempfile.gettempdir()) / f"crowd-cvar-kernels-{os.getuid() if hasattr(os, 'getuid') else 0}"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def fingerprint() -> str:
    """What the stamps depend on besides the config: Python, numba, the machine, every source of ``safety_filter``."""
    if _state["fingerprint"] is None:
        try:
            numba_version = importlib.metadata.version("numba")
        except importlib.metadata.PackageNotFoundError:
            numba_version = "none"
        parts = [sys.version, numba_version, platform.machine(), os.environ.get("NUMBA_CPU_NAME", ""),
                 os.environ.get("NUMBA_OPT", "")]
        package = Path(__file__).resolve().parent.parent
        for path in sorted(package.rglob("*.py")):
            st = path.stat()
            parts.append(f"{path.relative_to(package)}:{st.st_size}:{st.st_mtime_ns}")
        _state["fingerprint"] = hashlib.sha256("\n".join(parts).encode()).hexdigest()
    return _state["fingerprint"]


def config_key(config: Any) -> str:
    """The stamp key of a filter config (its ``repr`` and :func:`fingerprint`)."""
    return hashlib.sha256(f"{fingerprint()}\n{config!r}".encode()).hexdigest()[:24]


def expect(config: Any) -> None:
    """Announce that this process will filter with ``config`` (a ``FilterConfig``): its kernels may compile in a child.

    A no-op in the ``"block"`` mode and once the process has settled (its first kernels are ready).
    """
    if _state["recorded"] is not None:
        _state["recorded"].append(config)
    if _state["mode"] != "background" or _state["settled"]:
        return
    PENDING.setdefault(config_key(config), config)


def ready() -> bool:
    """Whether the announced configs' kernels are in the cache; starts their child where none runs.

    Looks at the disk at most every :data:`POLL_S` seconds (False in between). Writes the notices.
    """
    now = time.monotonic()
    if now < _state["next_check"]:
        return False
    _state["next_check"] = now + POLL_S
    job = _state["job"]
    if job is not None and job[0] == os.getpid():
        job[1].poll()  # reap a finished child
    for key in list(PENDING):
        if stamp_ok(key):
            del PENDING[key]
            continue
        if not _lock_free():
            _notice(BACKGROUND_NOTICE)
            return False
        if stamp_ok(key):  # the child wrote it and ended between the two looks
            del PENDING[key]
            continue
        own = job is not None and job[0] == os.getpid()
        if own and job[1].poll() is None:
            return False  # our child released the lock and is about to end
        if key in _SPAWNED:  # our child ended without the stamp
            status = job[1].returncode if own else "unknown"
            print(FAILED_NOTICE.format(status=status, log=cache_dir() / LOG_NAME), file=sys.stderr, flush=True)
            _settle()
            return True
        _spawn(key, PENDING[key])
        _notice(BACKGROUND_NOTICE)
        return False
    if _state["noticed"]:
        print(SWITCHED_NOTICE, file=sys.stderr, flush=True)
    _settle()
    return True


def wait_until_compiled(timeout: float | None = None) -> bool:
    """Block until the announced configs' kernels are ready (the compiled engine runs from then on).

    Args:
        timeout: the most seconds to wait (None: no limit).

    Returns:
        True when ready, False when ``timeout`` passed first.
    """
    end = None if timeout is None else time.monotonic() + timeout
    while PENDING and not ready():
        if end is not None and time.monotonic() >= end:
            return False
        time.sleep(POLL_S / 5)
    return True


def stamp_ok(key: str) -> bool:
    """Whether the ready stamp of ``key`` is there and every cache index file it lists still exists."""
    path = cache_dir() / f"{key}{STAMP_SUFFIX}"
    try:
        indexes = json.loads(path.read_text())["indexes"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return all(os.path.exists(p) for p in indexes)


def write_stamps(configs: list[Any], wall_s: float) -> list[Path]:
    """Write the ready stamps of ``configs`` (their kernels were just run in this process); returns their paths.

    Each lists the cache index files of the kernels this process has compiled or loaded, the seconds it took
    (``wall_s``) and the CPU seconds of the process so far.
    """
    body = json.dumps({"indexes": _index_files(), "wall_s": round(wall_s, 3), "cpu_s": round(time.process_time(), 3)})
    paths = []
    for key in dict.fromkeys(config_key(c) for c in configs):
        path = cache_dir() / f"{key}{STAMP_SUFFIX}"
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(body)
        os.replace(tmp, path)
        paths.append(path)
    return paths


def read_stamp(config: Any) -> dict[str, Any] | None:
    """The stamp of ``config`` (``indexes``, ``wall_s``, ``cpu_s``), or None where there is none."""
    try:
        return json.loads((cache_dir() / f"{config_key(config)}{STAMP_SUFFIX}").read_text())
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def recording():
    """Within: every config given to :func:`expect` is collected, in the yielded list (for :func:`write_stamps`)."""
    saved, _state["recorded"] = _state["recorded"], []
    try:
        yield _state["recorded"]
    finally:
        _state["recorded"] = saved


def release_lock() -> None:
    """Remove :data:`LOCK_NAME` if it holds this process's pid (the child calls this when it ends)."""
    path = cache_dir() / LOCK_NAME
    with contextlib.suppress(OSError, ValueError):
        if int(path.read_text().split()[0]) == os.getpid():
            path.unlink()


def child_command(config_file: Path) -> list[str]:
    """The child's command line: warm the config pickled in ``config_file`` and write its stamp."""
    return [sys.executable, "-m", "safety_filter.kernels", "--config-file", str(config_file)]


# ---------------------------------------------------------------------------------------- helpers
def _settle() -> None:
    PENDING.clear()
    _state["settled"] = True


def _notice(line: str) -> None:
    if not _state["noticed"]:
        _state["noticed"] = True
        print(line, file=sys.stderr, flush=True)


def _lock_free() -> bool:
    """No live child holds the lock (a stale lock is removed)."""
    path = cache_dir() / LOCK_NAME
    try:
        age = time.time() - path.stat().st_mtime
        text = path.read_text().split()
    except OSError:
        return True
    if age < LOCK_MAX_AGE_S:
        if not text:
            return age > 30.0  # being written
        with contextlib.suppress(ValueError):
            if _alive(int(text[0])):
                return False
    with contextlib.suppress(OSError):
        path.unlink()
    return True


def _alive(pid: int) -> bool:
    job = _state["job"]
    if job is not None and job[0] == os.getpid() and job[1].pid == pid:
        return job[1].poll() is None  # our own child (a finished one is a zombie until reaped)
    if os.name == "nt":
        return True  # no signal 0 there: the lock's age decides
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _spawn(key: str, config: Any) -> None:
    """Take the lock and start the child for ``config`` (nothing where another process took the lock first)."""
    folder = cache_dir()
    try:
        fd = os.open(folder / LOCK_NAME, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    _SPAWNED.add(key)
    try:
        config_file = folder / f"{key}.config.pkl"
        config_file.write_bytes(pickle.dumps(config))
        env = dict(os.environ, **{MODE_VAR: "block"})
        root = str(Path(__file__).resolve().parent.parent.parent)  # this checkout's safety_filter, in the child too
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        with open(folder / LOG_NAME, "wb") as log:
            job = subprocess.Popen(child_command(config_file), stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                   env=env, start_new_session=True)
        _state["job"] = (os.getpid(), job)
        os.write(fd, f"{job.pid}\n".encode())
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(folder / LOCK_NAME)
    finally:
        os.close(fd)


def _index_files() -> list[str]:
    """The cache index files of every kernel of this package that this process has compiled or loaded."""
    paths = []
    for name, module in list(sys.modules.items()):
        if not name.startswith(__package__ + ".") or module is None:
            continue
        for obj in vars(module).values():
            if getattr(obj, "py_func", None) is None or not getattr(obj, "overloads", None):
                continue
            if obj.py_func.__module__ != name:
                continue
            with contextlib.suppress(AttributeError):
                path = obj._cache._cache_file._index_path  # numba's cache layout (absent: the stamp lists fewer)
                if os.path.exists(path):
                    paths.append(str(path))
    return sorted(set(paths))
