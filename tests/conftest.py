"""Test-session set-up: the filter's kernels compile in the test process (never in a background child).

The equality tests compare the compiled engine with the reference engine; in the background compile mode a
cold cache would make both sides the reference engine. Subprocesses of the tests inherit the variable.
"""

import os

os.environ["CROWD_CVAR_COMPILE"] = "block"

from safety_filter import kernels  # noqa: E402  (after the variable: the mode is read at import)

kernels.set_compile_mode("block")
