"""When the filter's kernels compile: a one-line notice on a cache miss only, and the warm-up command."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from safety_filter import DEFAULT_PRESET, kernels
from safety_filter.kernels import __main__ as warm

ROOT = Path(__file__).resolve().parents[1]
SMALL_KERNEL = ("import numpy as np\nfrom safety_filter.kernels import cvar\n"
                "print(cvar.cvar_rows(np.ones((1, 3)), np.full((1, 3), 1 / 3), np.array([0.5]))[0])\n")

pytestmark = pytest.mark.skipif(not kernels.NUMBA_AVAILABLE, reason="needs numba")


def _run(code: str, cache: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=600, check=True)


def test_compiling_prints_one_notice_and_loading_from_the_cache_prints_none(tmp_path):
    first = _run(SMALL_KERNEL, tmp_path)
    assert first.stderr.count(kernels.COMPILE_NOTICE) == 1  # several kernels compiled, one line
    assert [line for line in first.stderr.splitlines() if line.strip()] == [kernels.COMPILE_NOTICE]
    assert any(tmp_path.rglob("*.nbi"))  # the compiled kernels went to the cache
    second = _run(SMALL_KERNEL, tmp_path)
    assert kernels.COMPILE_NOTICE not in second.stderr
    assert second.stdout == first.stdout == "1.0\n"


@pytest.mark.parametrize("module", ["batch", "exact", "search", "sound", "step"])
def test_every_kernel_module_imports_the_one_that_installs_the_notice(module, tmp_path):
    out = _run(f"import sys\nimport safety_filter.kernels.{module}\n"
               "print('safety_filter.kernels.cvar' in sys.modules)\n", tmp_path)
    assert out.stdout == "True\n"


def test_warm_up_command_runs_the_default_preset(capsys):
    warm.main([])
    assert capsys.readouterr().out.startswith(f"kernels of {DEFAULT_PRESET!r} ready (")


def test_warm_up_refuses_an_unknown_preset():
    with pytest.raises(ValueError, match="preset = 'nope' is unknown"):
        warm.warm_preset("nope")


def test_first_step_benchmark_script_runs_as_a_file():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_first_step.py"), "--help"],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT,
                          timeout=120, check=False)
    assert done.returncode == 0 and "--clear-cache" in done.stdout, done.stderr


ENV_STEP = ("import gymnasium as gym\nimport crowd_gym\nenv = gym.make('CrowdNav-CVaR-v0', num_obstacles=3)\n"
            "env.reset(seed=0)\nprint(env.step(env.action_space.sample() * 0)[1] is not None)\n")


def test_the_env_kernels_print_their_own_notice_on_a_cache_miss_only(tmp_path):
    from crowd_gym import kernels as env_kernels

    first = _run(ENV_STEP, tmp_path)
    assert [line for line in first.stderr.splitlines() if line.strip()] == [env_kernels.COMPILE_NOTICE]
    second = _run(ENV_STEP, tmp_path)
    assert env_kernels.COMPILE_NOTICE not in second.stderr
    assert second.stdout == first.stdout == "True\n"


def test_a_notice_names_its_prefix_and_is_written_once_per_process(capsys):
    import numba

    from crowd_gym import compile_notice

    compile_notice.install("no_such_package.kernels", "other line")
    compile_notice.install(__name__, "this module's line")
    compile_notice.install(__name__, "this module's line")  # installing again adds no listener
    assert not compile_notice.written(__name__)
    numba.njit(lambda x: x + 1)(1)
    numba.njit(lambda x: x * 2.0)(1.0)
    assert capsys.readouterr().err.splitlines() == ["this module's line"]
    assert compile_notice.written(__name__) and not compile_notice.written("no_such_package.kernels")


def test_warm_up_all_reaches_the_layers_kernels_that_only_hard_steps_call():
    code = ("import numba\nfrom safety_filter.kernels import __main__ as warm, backup, calibration\n"
            "warm.main(['--all'])\n"
            "for module in (backup, calibration):\n"
            "    for name, value in vars(module).items():\n"
            "        if isinstance(value, numba.core.registry.CPUDispatcher) and not name.startswith('_'):\n"
            "            print(module.__name__, name, len(value.signatures))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the default cache: a fresh process loads what --all calls
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=900, check=True).stdout
    rows = [line.split() for line in out.splitlines() if line.startswith("safety_filter.kernels.")]
    assert {row[1] for row in rows} >= {"wide", "search", "update"}  # the escape, the backup search, calibration
    # every entry the compiled layers call from Python was compiled or loaded; ``margins`` runs inside ``check``
    # only, and ``horizon`` serves the numpy search of the escape (the reference engine's steps)
    assert [row for row in rows if row[2] == "0" and row[1] not in ("margins", "horizon")] == []
