#!/usr/bin/env bash
# One-command set-up and run on a fresh machine (Python >= 3.10 with venv).
#   bash scripts/run.sh demo    # install, then the demo under out/demo: the default filter vs no filter (table, GIF)
#   bash scripts/run.sh test    # install, then the whole test suite
#   bash scripts/run.sh setup   # install only (and compile the default filter preset's kernels into the cache)
# The virtual environment lives in .venv (override with VENV=...).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PY="${PYTHON:-python3}"

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        "$PY" -m venv "$VENV"
    fi
    "$VENV/bin/python" -m pip install -q --upgrade pip
    # torch first, pinned, so that the rl extra resolves to it and pulls nothing bigger. Where pip has a
    # CPU wheel of this release (a local wheel, or PyTorch's CPU index set through PIP_EXTRA_INDEX_URL)
    # it takes that one; from the default index alone it would take a multi-GB CUDA build.
    "$VENV/bin/python" -m pip install -q "torch==2.13.0"
    # rl: torch policies; dev: tests and ruff; dask, ray: the distributed engines the tests exercise.
    "$VENV/bin/python" -m pip install -q -e ".[rl,dev,dask,ray]"
    # ORCA (reference RVO2) bindings, the `orca` extra; installed with --no-deps here because pyrvo
    # declares a heavy simulator it never imports.
    "$VENV/bin/python" -m pip install -q --no-deps "pyrvo>=0.4"
    # Compile the default filter preset's numba kernels into the on-disk cache now (a minute or more,
    # once), so that the first filtered step of a user's process loads them in seconds.
    "$VENV/bin/python" -m safety_filter.kernels
    # And the env's kernels (seconds, once): one step of a single env and of the native vector env.
    "$VENV/bin/python" -c 'import gymnasium as gym, numpy as np, crowd_gym
env = gym.make(crowd_gym.ENV_ID); env.reset(seed=0); env.step(np.zeros(2))
envs = gym.make_vec(crowd_gym.ENV_ID, num_envs=2, vectorization_mode="vector_entry_point")
envs.reset(seed=0); envs.step(np.zeros((2, 2)))'
}

case "${1:-}" in
    setup) setup ;;
    test)
        setup
        shift
        exec "$VENV/bin/python" -m pytest "$@"
        ;;
    demo)
        setup
        shift
        # The paper's quick benchmark (Table I, 30 configurations) stays: crowd-cvar-benchmark --quick
        exec "$VENV/bin/crowd-cvar-demo" "$@"
        ;;
    *)
        echo "usage: bash scripts/run.sh {demo|test|setup} [extra args]" >&2
        exit 2
        ;;
esac
