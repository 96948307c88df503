"""``python scripts/benchmark.py ARGS`` is ``crowd-cvar-benchmark ARGS``.

The command lives in ``crowd_bench.benchmark``.
"""

from crowd_bench.benchmark import main

if __name__ == "__main__":
    main()
