"""``python scripts/train.py ARGS`` is ``crowd-cvar-train ARGS``.

The command lives in ``crowd_bench.train``.
"""

from crowd_bench.train import main, make_train_env

__all__ = ["main", "make_train_env"]

if __name__ == "__main__":
    main()
