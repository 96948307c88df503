"""crowd_bench: the benchmark harness of crowd-cvar.

One episode loop (:mod:`crowd_bench.runner`) with two protocols, the method table
(:mod:`crowd_bench.methods`), one outcome definition and aggregation with 95% Wilson intervals
(:mod:`crowd_bench.metrics`), content-hashed resumable result stores (:mod:`crowd_bench.store`),
parallel engines through joblib (:mod:`crowd_bench.engine`), TOML sweeps (:mod:`crowd_bench.sweep`),
the paper's tables (:mod:`crowd_bench.paper`, written by :mod:`crowd_bench.experiments`), reports
(:mod:`crowd_bench.reports`) and the command-line tools (``crowd-cvar-benchmark``, ``crowd-cvar-evaluate``,
``crowd-cvar-train``, ``crowd-cvar-render``, ``crowd-cvar-demo``; also ``python -m crowd_bench.benchmark`` and friends).

Layers, lowest first; a module imports only modules of its own layer or of lower ones (also inside
functions and for type hints), and no import circle exists (``tests/test_import_graph.py`` checks both):

* spec: ``schema``, ``seeds``, ``toml_file``, ``paper``, ``profiles``, ``methods``, ``records``, ``fixed_beta``
  (what an episode is and what its record holds).
* run: ``freeze``, ``runner``, ``vector_runner``, ``engine``, ``store``, ``harness`` (running episodes, storing
  records).
* report: ``metrics``, ``reports``, ``experiments`` (aggregates, tables and plots from records).
* cli: ``cli``, ``sweep``, ``benchmark``, ``evaluate``, ``train``, ``render``, ``demo`` (the commands and their
  options).
"""

from crowd_bench.methods import METHODS, Method, get_method
from crowd_bench.metrics import Metrics, Rate, aggregate, wilson_interval
from crowd_bench.records import EpisodeRecord
from crowd_bench.runner import EpisodeSpec, run_episode, run_spec
from crowd_bench.schema import Outcome, Protocol

__all__ = [
    "METHODS",
    "EpisodeRecord",
    "EpisodeSpec",
    "Method",
    "Metrics",
    "Outcome",
    "Protocol",
    "Rate",
    "aggregate",
    "get_method",
    "run_episode",
    "run_spec",
    "wilson_interval",
]
