"""scripts/bench_filter.py's vector breakdown: exclusive times per part, and every timed function restored."""

from __future__ import annotations

import pytest

from safety_filter import SafetyFilter, kernels

pytest.importorskip("numba")

from scripts import bench_filter  # noqa: E402  (after the skip: the script needs the compiled kernels)


def test_spent_counts_a_nested_call_to_its_own_part_only(monkeypatch):
    """The outer part gets its time less the inner call's; the inner part gets the inner call's."""
    ticks = iter([0.0, 1.0, 4.0, 10.0])  # outer starts, inner starts, inner ends, outer ends
    monkeypatch.setattr(bench_filter, "clock", lambda: next(ticks))
    spent = bench_filter.Spent()
    inner = spent.timed("env step", lambda: "inner")
    outer = spent.timed("Python around them", lambda: inner())
    assert outer() == "inner"
    assert spent.total["env step"] == 3.0
    assert spent.total["Python around them"] == 7.0
    assert sum(spent.total.values()) == 10.0


def test_vector_breakdown_times_every_part_and_restores_what_it_timed():
    kernels.warmup()
    before = [getattr(kernels.module(m), name) for m, name in bench_filter.BREAKDOWN_KERNELS]
    methods = [SafetyFilter.__dict__[name] for name in ("prepare", "decide_reference")]
    parts = bench_filter.vector_breakdown(4, 5, 3, "vector_entry_point", "Proposed")
    assert tuple(parts) == bench_filter.PARTS
    assert all(ms >= 0.0 for ms in parts.values())
    assert parts["filter kernels"] > 0.0 and parts["env step"] > 0.0 and parts["Python around them"] > 0.0
    assert [getattr(kernels.module(m), name) for m, name in bench_filter.BREAKDOWN_KERNELS] == before
    assert [SafetyFilter.__dict__[name] for name in ("prepare", "decide_reference")] == methods
    assert bench_filter.compiled.not_found.__module__ == "safety_filter.compiled"
