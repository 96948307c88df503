"""Profiles: named sets of env and filter overrides that change HOW a method is run, not which method.

``profile="paper"`` is the project's default reading of the paper (no overrides). ``profile="authors_code"``
follows the authors' public implementation wherever the paper leaves a choice open or states it
differently (docs/PROTOCOL.md, section 4). Each of its overrides is a named :class:`ProfileItem`, so that
an ablation can switch them on one at a time (:func:`crowd_bench.methods.profiled` with ``items=``).

====================  ======================================================================================
item                  overrides (env: ``CrowdNavConfig``; filter: ``FilterConfig``)
====================  ======================================================================================
``samples``           env ``prediction_sampling="pdf_weighted"``, ``num_samples=15``: L = 15 untruncated
                      Gaussian draws weighted by their density (effective spread sigma / sqrt(2))
``nearest_5``         filter ``max_obstacles=5``: the 5 nearest sensed obstacles
``beta_grid``         filter ``adaptive_search="grid"``, ``num_candidates=10``, ``derive_beta_bar=False``,
                      ``beta_u=0.5``: beta_k = the first feasible of 0.05, 0.10, ..., 0.50 (searched upward)
``zone_speed``        filter ``zone_variant="obstacle_speed"``, ``v_est=1.0``: Delta scaled by ||v_o|| / 1 m/s
``r2_inflation``      filter ``distance_inflation=1.05``: h^D = ||p_rel||^2 - 1.05 R^2 (distance barrier only)
``velocity_dcbf``     filter ``velocity_bound="dcbf"``, ``velocity_gamma=0.1``: the speed limit as a DCBF
``obstacle_speed``    env ``obstacle_speeds=(2.0,)``: every obstacle's preferred speed is 2 m/s
``h_k_nominal``       filter ``h_k_obstacle="predicted"``, ``h_k_center="nominal"``: h_k against p_o + dt v_o
====================  ======================================================================================

``profile="authors_code_exact"`` adds the item ``nonlinear`` (filter ``nonlinear_solve=True``: the true,
not linearised barrier, :mod:`safety_filter.nonlinear`), which is opt-in because it costs several times more
per step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ProfileItem:
    """One choice of a profile: the env and filter overrides that make it.

    Attributes:
        name: short identifier (used in method names and ``items=`` selections).
        description: what the choice is, in words (for reports).
        env: ``CrowdNavConfig`` overrides as (field, value) pairs.
        filter: ``FilterConfig`` overrides as (field, value) pairs.
    """

    name: str
    description: str
    env: tuple[tuple[str, Any], ...] = ()
    filter: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Profile:
    """A named, ordered set of :class:`ProfileItem`.

    Attributes:
        name: the profile's name (a key of :data:`PROFILES`).
        items: its choices, in a fixed order.
    """

    name: str
    items: tuple[ProfileItem, ...]

    def __post_init__(self) -> None:
        """Refuse two items with the same name or two items that set the same field."""
        names = [item.name for item in self.items]
        if len(set(names)) != len(names):
            raise ValueError(f"Profile {self.name!r} has repeated item names {names}")
        for scope in ("env", "filter"):
            fields = [f for item in self.items for f, _ in getattr(item, scope)]
            if len(set(fields)) != len(fields):
                raise ValueError(f"Profile {self.name!r}: two items set the same {scope} field ({fields})")

    @property
    def item_names(self) -> tuple[str, ...]:
        """The items' names, in order."""
        return tuple(item.name for item in self.items)

    def select(self, items: tuple[str, ...] | list[str] | None = None) -> tuple[ProfileItem, ...]:
        """The items called ``items`` (None: all), in the profile's order.

        Raises:
            ValueError: an unknown item name (the message lists the valid ones).
        """
        if items is None:
            return self.items
        unknown = sorted(set(items) - set(self.item_names))
        if unknown:
            raise ValueError(f"profile {self.name!r} has no item(s) {unknown}; valid items: {list(self.item_names)}")
        return tuple(item for item in self.items if item.name in items)

    def env_overrides(self, items: tuple[str, ...] | list[str] | None = None) -> dict[str, Any]:
        """``CrowdNavConfig`` overrides of the selected items (None: all)."""
        return {k: v for item in self.select(items) for k, v in item.env}

    def filter_overrides(self, items: tuple[str, ...] | list[str] | None = None) -> dict[str, Any]:
        """``FilterConfig`` overrides of the selected items (None: all)."""
        return {k: v for item in self.select(items) for k, v in item.filter}


AUTHORS_CODE = Profile(
    "authors_code",
    (
        ProfileItem(
            "samples", "L = 15 untruncated Gaussian samples weighted by their pdf (spread sigma/sqrt(2))",
            env=(("prediction_sampling", "pdf_weighted"), ("num_samples", 15)),
        ),
        ProfileItem("nearest_5", "only the 5 nearest sensed obstacles", filter=(("max_obstacles", 5),)),
        ProfileItem(
            "beta_grid", "beta_k = first feasible of 0.05, 0.10, ..., 0.50 (no derived beta_bar_u)",
            filter=(("adaptive_search", "grid"), ("num_candidates", 10), ("derive_beta_bar", False), ("beta_u", 0.5)),
        ),
        ProfileItem(
            "zone_speed", "Delta scaled by the obstacle's absolute speed / 1 m/s",
            filter=(("zone_variant", "obstacle_speed"), ("v_est", 1.0)),
        ),
        ProfileItem("r2_inflation", "R^2 inflated by 1.05 in the distance barrier",
                    filter=(("distance_inflation", 1.05),)),
        ProfileItem(
            "velocity_dcbf", "speed limit as a per-axis DCBF with gamma 0.1",
            filter=(("velocity_bound", "dcbf"), ("velocity_gamma", 0.1)),
        ),
        ProfileItem("obstacle_speed", "obstacle preferred speed 2 m/s", env=(("obstacle_speeds", (2.0,)),)),
        ProfileItem(
            "h_k_nominal", "h_k against the noise-free prediction p_o + dt v_o",
            filter=(("h_k_obstacle", "predicted"), ("h_k_center", "nominal")),
        ),
    ),
)
"""The authors' public code where the paper is silent or says otherwise (docs/PROTOCOL.md, section 4)."""

NONLINEAR = ProfileItem(
    "nonlinear", "the true nonlinear barrier h_{k+1}(u): control lattice + local refinement, checked on the "
    "true constraint (no linearisation)", filter=(("nonlinear_solve", True),),
)
"""The authors solve the nonlinear problem (with IPOPT); opt-in: it is several times slower per step."""
AUTHORS_CODE_EXACT = Profile("authors_code_exact", (*AUTHORS_CODE.items, NONLINEAR))
"""``authors_code`` plus :data:`NONLINEAR`."""

PROFILES: dict[str, Profile] = {"paper": Profile("paper", ()), "authors_code": AUTHORS_CODE,
                                "authors_code_exact": AUTHORS_CODE_EXACT}
"""Every profile by name; "paper" has no overrides."""


def get_profile(name: str) -> Profile:
    """The profile called ``name``; raises ``ValueError`` with the valid names."""
    if name not in PROFILES:
        raise ValueError(f"profile = {name!r} is not allowed; choose one of {list(PROFILES)}")
    return PROFILES[name]
