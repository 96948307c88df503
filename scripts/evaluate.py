"""``python scripts/evaluate.py ARGS`` is ``crowd-cvar-evaluate ARGS``.

The command lives in ``crowd_bench.evaluate``.
"""

from crowd_bench.evaluate import main

if __name__ == "__main__":
    main()
