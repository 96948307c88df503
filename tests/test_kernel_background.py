"""The first run on an empty cache: the reference engine serves while a child compiles (kernels.background).

The child is a stand-in script that writes the ready stamp when the test lets it (a file appears): no test
depends on how long anything takes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from filter_equality import assert_same_info

import crowd_gym
from safety_filter import DEFAULT_PRESET, SafetyFilter, SafetyFilterWrapper, compiled, kernels
from safety_filter.kernels import background

pytestmark = pytest.mark.skipif(not kernels.NUMBA_AVAILABLE, reason="needs numba")

FAKE_CHILD = textwrap.dedent("""
    import json, os, sys, time
    from pathlib import Path
    config_file = Path(sys.argv[1])
    folder = config_file.parent
    while not (folder / "go").exists():
        time.sleep(0.02)
    if (folder / "fail").exists():
        sys.exit(3)
    key = config_file.name.split(".")[0]
    (folder / (key + ".ready")).write_text(json.dumps({"indexes": [], "wall_s": 1.0, "cpu_s": 1.0}))
    (folder / "compile.lock").unlink()
""")


@pytest.fixture
def cold(tmp_path, monkeypatch):
    """The background mode on an empty stamp folder (``tmp_path``), a stand-in child, no disk-poll pause."""
    script = tmp_path / "child.py"
    script.write_text(FAKE_CHILD)
    folder = tmp_path / "cache"
    folder.mkdir()
    monkeypatch.setattr(background, "cache_dir", lambda: folder)
    monkeypatch.setattr(background, "child_command", lambda path: [sys.executable, str(script), str(path)])
    monkeypatch.setattr(background, "POLL_S", 0.0)
    for key, value in (("settled", False), ("noticed", False), ("next_check", 0.0), ("job", None)):
        monkeypatch.setitem(background._state, key, value)
    background.PENDING.clear()
    background._SPAWNED.clear()
    saved = kernels.compiled_default()
    kernels.set_compiled(True)
    background.set_mode("background")
    yield folder
    job = background._state["job"]
    if job is not None and job[1].poll() is None:
        (folder / "go").touch()
        job[1].wait(timeout=60)
    background.set_mode("block")
    background._SPAWNED.clear()
    kernels.set_compiled(saved)


def _release(folder: Path, fail: bool = False) -> None:
    """Let the stand-in child finish (writing the stamp, or exiting 3 with ``fail``) and wait for it."""
    if fail:
        (folder / "fail").touch()
    (folder / "go").touch()
    background._state["job"][1].wait(timeout=60)


def _env() -> SafetyFilterWrapper:
    return SafetyFilterWrapper(gym.make(crowd_gym.ENV_ID, num_obstacles=20), DEFAULT_PRESET)


def _count_compiled_steps(monkeypatch) -> list[int]:
    calls = [0]
    run_kernel = compiled.run_kernel

    def counting(*args, **kwargs):
        calls[0] += 1
        return run_kernel(*args, **kwargs)

    monkeypatch.setattr(compiled, "run_kernel", counting)
    return calls


def test_cold_cache_serves_the_reference_engine_then_switches(cold, monkeypatch, capfd):
    calls = _count_compiled_steps(monkeypatch)
    env = _env()
    obs, _ = env.reset(seed=0)
    u = np.clip(obs["robot"][4:6] - obs["robot"][:2], -1.0, 1.0)
    served = env.safety_filter.filter(obs, u)  # cold: the child runs, the step is the reference engine's
    assert calls[0] == 0 and not kernels.use_compiled() and background.PENDING
    assert (cold / background.LOCK_NAME).exists()
    err = capfd.readouterr().err
    assert err.count(background.BACKGROUND_NOTICE) == 1
    assert "compiling in the background" in err and "serving on the reference engine meanwhile" in err
    env.safety_filter.filter(obs, u)
    assert calls[0] == 0 and background.BACKGROUND_NOTICE not in capfd.readouterr().err  # one notice

    _release(cold)
    assert kernels.wait_until_compiled(timeout=60)
    assert kernels.use_compiled() and not background.PENDING
    assert capfd.readouterr().err.strip() == background.SWITCHED_NOTICE
    fresh = SafetyFilter.for_env(env, DEFAULT_PRESET).filter(obs, u)  # a fresh filter: the same first step
    assert calls[0] >= 1
    np.testing.assert_allclose(served[0], fresh[0], atol=1e-9, rtol=0)
    assert_same_info(served[1], fresh[1])


def test_a_ready_stamp_runs_compiled_from_the_first_step(cold, monkeypatch, capfd):
    background.write_stamps([SafetyFilter(DEFAULT_PRESET).config], 0.0)
    calls = _count_compiled_steps(monkeypatch)
    env = _env()
    obs, _ = env.reset(seed=0)
    env.step(np.zeros(2))
    assert calls[0] >= 1 and background._state["job"] is None
    assert background.BACKGROUND_NOTICE not in capfd.readouterr().err


def test_a_stamp_whose_cache_files_are_gone_does_not_count(cold):
    config = SafetyFilter(DEFAULT_PRESET).config
    index = cold / "kernel.nbi"
    index.write_text("")
    (cold / f"{background.config_key(config)}{background.STAMP_SUFFIX}").write_text(
        f'{{"indexes": ["{index}"], "wall_s": 0, "cpu_s": 0}}')
    assert background.stamp_ok(background.config_key(config))
    index.unlink()
    assert not background.stamp_ok(background.config_key(config))


def test_a_live_lock_waits_and_a_stale_one_is_taken_over(cold, monkeypatch):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (cold / background.LOCK_NAME).write_text(f"{sleeper.pid}\n")
        kernels.expect(SafetyFilter(DEFAULT_PRESET).config)
        assert not kernels.use_compiled()
        assert background._state["job"] is None  # another process compiles: this one waits, starts nothing
        assert not kernels.wait_until_compiled(timeout=0.05)
    finally:
        sleeper.kill()
        sleeper.wait()
    assert not kernels.use_compiled()  # the holder is gone: this process takes the lock, starts its child
    job = background._state["job"]
    assert job is not None and (cold / background.LOCK_NAME).read_text().split()[0] == str(job[1].pid)
    _release(cold)
    assert kernels.use_compiled()


def test_a_failed_child_compiles_in_the_process(cold, capfd):
    kernels.expect(SafetyFilter(DEFAULT_PRESET).config)
    assert not kernels.use_compiled()
    _release(cold, fail=True)
    assert kernels.use_compiled() and background._state["settled"]
    err = capfd.readouterr().err
    assert "compiling in the background failed (exit status 3" in err and "compiling in this process" in err


def test_block_mode_and_a_settled_process_never_wait(cold):
    background.set_mode("block")
    kernels.expect(SafetyFilter(DEFAULT_PRESET).config)
    assert not background.PENDING and kernels.use_compiled()
    background.set_mode("background")
    background._state["settled"] = True
    kernels.expect(SafetyFilter(DEFAULT_PRESET).config)
    assert not background.PENDING and kernels.use_compiled()


def test_the_setting_itself_survives_a_cold_cache(cold):
    kernels.expect(SafetyFilter(DEFAULT_PRESET).config)
    assert not kernels.use_compiled() and kernels.compiled_default()


def test_unknown_mode_is_refused_and_a_misspelt_variable_blocks():
    with pytest.raises(ValueError, match="compile mode = 'later' is not allowed"):
        kernels.set_compile_mode("later")
    env = {**os.environ, background.MODE_VAR: "blocking"}
    out = subprocess.run([sys.executable, "-c", "from safety_filter import kernels; print(kernels.compile_mode())"],
                         capture_output=True, text=True, env=env, timeout=120, check=True)
    assert out.stdout == "block\n"


def test_the_stamp_key_follows_the_config():
    a, b = SafetyFilter(DEFAULT_PRESET).config, SafetyFilter(DEFAULT_PRESET, kappa=3.0).config
    assert background.config_key(a) == background.config_key(SafetyFilter(DEFAULT_PRESET).config)
    assert background.config_key(a) != background.config_key(b)


def test_the_warm_up_child_writes_the_stamp_and_the_benchmark_clears_it(tmp_path, monkeypatch):
    from safety_filter.kernels import __main__ as warm
    from scripts import bench_first_step

    monkeypatch.setattr(background, "cache_dir", lambda: tmp_path)
    config = SafetyFilter(DEFAULT_PRESET).config
    warm.warm_config(config, steps=1)
    assert background.stamp_ok(background.config_key(config))
    assert background.read_stamp(config)["indexes"]  # the kernels it ran, as numba's index files
    assert background.STAMP_SUFFIX in bench_first_step.CACHE_SUFFIXES
