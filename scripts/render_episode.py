"""``python scripts/render_episode.py ARGS`` is ``crowd-cvar-render ARGS``.

The command lives in ``crowd_bench.render``.
"""

from crowd_bench.render import main

if __name__ == "__main__":
    main()
