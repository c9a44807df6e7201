"""bench.py produces a complete, well-formed result (no timing assertions: the machine is noisy)."""

from __future__ import annotations

import gc

import pytest

from firmware_protocol.bench import BASELINE, format_protocol_bench, run_protocol_bench


def test_bench_reports_every_path_with_consistent_statistics():
    gc_was_enabled = gc.isenabled()
    result = run_protocol_bench(cycles=300)
    assert gc.isenabled() == gc_was_enabled  # restored
    assert result["cycles"] == 300 and result["baseline"] == BASELINE
    assert set(result["paths"]) == {"can", "serial", "can_cycle", "serial_cycle", "can_sync", "serial_sync", BASELINE}
    for stats in result["paths"].values():
        assert 0 < stats["median_us"] <= stats["p99_us"]
        assert stats["within_budget"] == (stats["p99_us"] <= result["budget_p99_us"])
    assert result["paths"][BASELINE]["ratio_to_baseline"] == pytest.approx(1.0)
    table = format_protocol_bench(result)
    for name in result["paths"]:
        assert name in table
    assert "p99" in table


def test_bench_refuses_too_few_cycles_for_a_p99():
    with pytest.raises(ValueError):
        run_protocol_bench(cycles=10)
