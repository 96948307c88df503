"""The paper's experiments: Table I, Table II and Figure 3 (methods, settings, published numbers).

Each :class:`Experiment` is a grid of methods x env settings; the sweep files ``sweeps/table1.toml``,
``sweeps/table2.toml`` and ``sweeps/figure3.toml`` describe the same grids declaratively (a test checks
that they expand to the same episodes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from crowd_bench.schema import Protocol


@dataclass(frozen=True)
class PaperRow:
    """A published row: SR, FR (None = "-"), CR, ATL [m], ATT [s]."""

    sr: float
    fr: float | None
    cr: float
    atl: float
    att: float


PAPER_TABLE1: dict[str, PaperRow] = {
    "Proposed": PaperRow(0.917, 1.000, 0.058, 13.036, 13.092),
    "CVaR(Dist) beta=0.01": PaperRow(0.008, 0.008, 0.000, 11.492, 9.600),
    "CVaR(Dist) beta=0.99": PaperRow(0.575, 0.683, 0.108, 11.571, 9.238),
    "RCBF(Cone)": PaperRow(0.267, 0.267, 0.000, 11.697, 8.175),
    "CBF(Cone)": PaperRow(0.450, 0.750, 0.300, 11.456, 8.117),
    "ORCA": PaperRow(0.417, None, 0.583, 11.424, 6.822),
    "CrowdNav": PaperRow(0.642, None, 0.358, 13.459, 8.260),
    "CrowdNav++": PaperRow(0.833, None, 0.167, 14.266, 8.451),
}
"""The paper's Table I (5 obstacles, sigma = 0.05)."""
PAPER_TABLE2: dict[str, PaperRow] = {
    "Proposed": PaperRow(0.917, 1.000, 0.058, 13.036, 13.092),
    "w/o zone: Dist-based": PaperRow(0.859, 1.000, 0.133, 13.198, 13.914),
    "w/o zone: Cone-based": PaperRow(0.548, 0.615, 0.067, 13.529, 11.793),
    "w/o adaptation: beta=0.01": PaperRow(0.681, 0.689, 0.007, 13.395, 13.000),
    "w/o adaptation: beta=0.99": PaperRow(0.741, 0.793, 0.052, 13.253, 12.566),
}
"""The paper's Table II (ablations, same setting)."""

TABLE_SETTINGS: dict[str, Any] = {"num_obstacles": 5, "noise_std": 0.05}
FIG3_COUNTS = (5, 10, 15, 20)
FIG3_SIGMAS = (0.0, 0.025, 0.05, 0.075, 0.15)
FIG3_SIGMA_SWEEP_COUNT = 15

PAPER_ROWS = ("Proposed", "CVaR(Dist) beta=0.01", "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)", "ORCA",
              "CrowdNav", "CrowdNav++", "CrowdNav + filter", "CrowdNav++ + filter")
"""The methods of the paper's Table I and Figure 3."""
AUTHORS_CODE_ROWS = ("Proposed (authors' code)", "CVaR(Dist) beta=0.01 (authors' code)",
                     "CVaR(Dist) beta=0.99 (authors' code)", "RCBF(Cone) (authors' code)", "CBF(Cone) (authors' code)")
"""The filter rows under the authors'-code profile (``crowd_bench.profiles``), beside the paper-text rows."""
FIGURE3 = (*PAPER_ROWS, *AUTHORS_CODE_ROWS)
TABLE1 = (*PAPER_ROWS, "Proposed (sound)", "Proposed (sound, first order)", "CrowdNav + sound filter",
          "CrowdNav++ + sound filter",
          "CrowdNav (double integrator)", "CrowdNav++ (double integrator)",
          "CrowdNav (double integrator) + filter", "CrowdNav++ (double integrator) + filter", *AUTHORS_CODE_ROWS)
DEPLOY = ("Proposed (sound)", "Proposed (sound, first order)", "Proposed", "CVaR(Dist) beta=0.01",
          "CVaR(Dist) beta=0.99", "RCBF(Cone)", "CBF(Cone)",
          "CrowdNav + sound filter", "CrowdNav++ + sound filter", "CrowdNav + filter", "CrowdNav++ + filter")
"""The filter methods and the RL + filter rows of the deployment-protocol tables (``sweeps/deploy_*.toml``)."""
TABLE2 = ("Proposed", "w/o zone: Dist-based", "w/o zone: Cone-based", "w/o adaptation: beta=0.01",
          "w/o adaptation: beta=0.99", "Proposed (authors' code)", "w/o zone: Dist-based (authors' code)",
          "w/o zone: Cone-based (authors' code)", "w/o adaptation: beta=0.01 (authors' code)",
          "w/o adaptation: beta=0.99 (authors' code)")


def figure3_settings() -> list[dict[str, Any]]:
    """The 11 distinct settings of Figure 3's three panels (N sweeps at sigma 0 and 0.05, sigma sweep at N = 15)."""
    grid = [{"num_obstacles": n, "noise_std": s} for s in (0.0, 0.05) for n in FIG3_COUNTS]
    grid += [{"num_obstacles": FIG3_SIGMA_SWEEP_COUNT, "noise_std": s} for s in FIG3_SIGMAS]
    unique = {tuple(sorted(s.items())): s for s in grid}
    return list(unique.values())


@dataclass(frozen=True)
class Experiment:
    """One of the paper's experiments.

    Attributes:
        name: "table1", "table2" or "fig3".
        stem: stem of its output files ("table1", "table2", "figure3").
        title: heading of its report.
        methods: method names (rows).
        settings: env overrides of each setting (columns of Figure 3; one setting for the tables).
        paper: the published rows (empty for Figure 3).
    """

    name: str
    stem: str
    title: str
    methods: tuple[str, ...]
    settings: tuple[tuple[tuple[str, Any], ...], ...]
    paper: dict[str, PaperRow]

    @property
    def is_table(self) -> bool:
        """A one-setting table (Tables I and II) rather than Figure 3's grid."""
        return len(self.settings) == 1

    def report_stem(self, protocol: Protocol) -> str:
        """Stem of the report files for ``protocol`` (``table1``; deploy: ``table1_deploy``)."""
        return self.stem if protocol is Protocol.PAPER else f"{self.stem}_{protocol.value}"

    def setting_dicts(self) -> list[dict[str, Any]]:
        """The settings as dicts."""
        return [dict(s) for s in self.settings]


def _settings(*dicts: dict[str, Any]) -> tuple[tuple[tuple[str, Any], ...], ...]:
    return tuple(tuple(sorted(d.items())) for d in dicts)


EXPERIMENTS: dict[str, Experiment] = {
    "table1": Experiment("table1", "table1", "Table I: 5 obstacles, sigma = 0.05", TABLE1, _settings(TABLE_SETTINGS),
                         PAPER_TABLE1),
    "table2": Experiment("table2", "table2", "Table II (ablations): 5 obstacles, sigma = 0.05", TABLE2,
                         _settings(TABLE_SETTINGS), PAPER_TABLE2),
    "fig3": Experiment("fig3", "figure3", "Figure 3", FIGURE3, _settings(*figure3_settings()), {}),
}
"""Every experiment of the paper by name."""


def get_experiment(name: str) -> Experiment:
    """The experiment called ``name``; raises ``ValueError`` with the valid names."""
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment = {name!r} is not allowed; choose one of {list(EXPERIMENTS)}")
    return EXPERIMENTS[name]
